"""Recordings that survive (issue 19): the recorder process never overwrites an earlier run,
loses at most about flush_period_s (0.2 s) plus what waits in its queue when killed with SIGKILL
(1 s asked: the rest is margin for a starved process on a loaded machine) and leaves
files that the official tools recover, and stops within a bound shorter than the systemd
unit's TimeoutStopSec however much is queued (that bound against the unit and compose:
tests/test_deploy_defects.py)."""

import hashlib
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from conftest import HealthWatch, PREFIX, free_port, open_router, venv_bin
from mcap_cli import mcap_doctor, mcap_recover, require_mcap_cli

pytestmark = pytest.mark.slow


def _sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class Publisher:
    """HumanPose samples with sequence numbers 1, 2, ... at ``rate_hz``; ``sent`` holds
    (seq, time.time()) of each, so a test knows what was on the bus when."""

    def __init__(self, session, rate_hz: float = 500.0):
        import zenoh

        from cellguard.runtime.streams import encoding_for
        from cellguard.v1 import messages_pb2 as pb

        self.pb = pb
        self.forearm = pb.Segment(name="forearm", a=pb.Vec3(x=0.5, z=0.3), b=pb.Vec3(x=0.7, z=0.3), radius_m=0.05)
        self.pub = session.declare_publisher(PREFIX + "human", encoding=zenoh.Encoding(encoding_for(pb.HumanPose)),
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        self.period_s = 1.0 / rate_hz
        self.sent: list[tuple[int, float]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        from cellguard.runtime.messages import Stamper

        st = Stamper("test")
        next_s = time.monotonic()
        while not self.stop.is_set():
            msg = st.stamp(self.pb.HumanPose(person_id="p", segments=[self.forearm]))
            self.pub.put(msg.SerializeToString())
            self.sent.append((msg.header.seq, time.time()))
            next_s += self.period_s
            time.sleep(max(0.0, next_s - time.monotonic()))

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5)
        self.pub.undeclare()


def _recorder(endpoint, out, log, *extra):
    return subprocess.Popen([venv_bin("cellguard-recorder"), "-m", "client", "-e", endpoint, "--out", str(out),
                             *extra], stdout=log, stderr=log)


def _seqs(path):
    from cellguard.tools.report import iter_recording

    return [m.header.seq for s, _t, m, _l in iter_recording(str(path)) if s == "human"]


def test_a_restart_starts_a_new_run_and_leaves_the_last_one_as_it_was(tmp_path):
    from cellguard.telemetry.recording_files import RECORDING_LINK, segments

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "rec"
    with open_router(endpoint) as session, open(tmp_path / "recorder.log", "wb") as log:
        watch = HealthWatch(session)
        runs = []
        for n in (1, 2):
            watch.latest.pop("recorder", None)
            rec = _recorder(endpoint, out, log, "--rerun", "false")
            try:
                watch.wait_for("recorder", lambda h: h.state == "OK", timeout_s=60)
                with Publisher(session, rate_hz=200):
                    time.sleep(1.0)
            finally:
                rec.send_signal(signal.SIGINT)
                assert rec.wait(30) == 0, (tmp_path / "recorder.log").read_text()
            runs.append({s.path: _sha(s.path) for s in segments(str(out))})
    first_run = runs[0]
    assert len(first_run) == 1
    for path, digest in first_run.items():
        assert runs[1][path] == digest                          # untouched by the second start
    assert len({p for p in runs[1]} - set(first_run)) == 1      # the second run: a new file
    link = out / RECORDING_LINK
    assert link.is_symlink() and str(link.resolve()) not in first_run
    assert len(_seqs(link)) >= 100                               # the link: the newest run
    # `cellguard report DIR/recording.mcap` still works, on the newest run
    proc = subprocess.run([venv_bin("cellguard"), "report", str(link), "--no-figures", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "report.json").exists()


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    """A recorder (with its Rerun view) killed with SIGKILL 3 s into a 500 Hz stream."""
    tmp = tmp_path_factory.mktemp("killed")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router(endpoint) as session, open(tmp / "recorder.log", "wb") as log:
        watch = HealthWatch(session)
        rec = _recorder(endpoint, tmp / "rec", log)
        try:
            watch.wait_for("recorder", lambda h: h.state == "OK", timeout_s=60)
            with Publisher(session) as pub:
                time.sleep(3.0)
                rec.send_signal(signal.SIGKILL)
                killed_at = time.time()
                rec.wait(10)
                time.sleep(0.2)
        finally:
            if rec.poll() is None:
                rec.kill()
                rec.wait(10)
    from cellguard.telemetry.recording_files import segments

    segs = segments(str(tmp / "rec"))
    return {"tmp": tmp, "sent": list(pub.sent), "killed_at": killed_at,
            "mcap": [s.path for s in segs if s.kind == "recording"],
            "rrd": [s.path for s in segs if s.kind == "workspace"]}


def _lost_s(seqs, sent, killed_at) -> float:
    """How long before the kill the first sample missing from the file was sent (0: none missing)."""
    have = set(seqs)
    missing = [t for seq, t in sent if t < killed_at and seq not in have]
    return max(0.0, killed_at - min(missing)) if missing else 0.0


def test_after_sigkill_at_most_one_second_is_lost(killed):
    (mcap,) = killed["mcap"]
    seqs = _seqs(mcap)                          # the Python reader: up to the last whole record
    assert seqs == list(range(1, len(seqs) + 1))
    before = [seq for seq, t in killed["sent"] if t < killed["killed_at"]]
    assert len(before) > 1000
    lost_s = _lost_s(seqs, killed["sent"], killed["killed_at"])
    print(f"recorded {len(seqs)} of {len(before)} sent before the kill; lost the last {lost_s:.3f} s")
    assert lost_s <= 1.0


def test_after_sigkill_mcap_recover_gives_a_file_mcap_doctor_passes(killed):
    require_mcap_cli()
    (mcap,) = killed["mcap"]
    recovered = str(killed["tmp"] / "recovered.mcap")
    mcap_recover(mcap, recovered)
    mcap_doctor(recovered)
    seqs = _seqs(recovered)
    assert _lost_s(seqs, killed["sent"], killed["killed_at"]) <= 1.0


def test_after_sigkill_the_workspace_rrd_loads(killed):
    (rrd,) = killed["rrd"]
    proc = subprocess.run([venv_bin("rerun"), "rrd", "stats", rrd], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    proc = subprocess.run([venv_bin("rerun"), "rrd", "print", rrd], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "/world/human" in proc.stdout                 # the arm, logged while it ran


def test_a_flooded_recorder_stops_within_its_bound_with_its_files_finished(tmp_path):
    """Publishers that go on sending at full speed while the recorder is asked to stop: it
    records for stop_drain_s at most, counts what it left, and finishes the file."""
    from cellguard.telemetry.recording_files import segments
    from cellguard_recorder.main import RecorderSettings, stop_deadline_s

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    drain_s = 0.5
    bound_s = stop_deadline_s(RecorderSettings(stop_drain_s=drain_s))
    with open_router(endpoint) as session, open(tmp_path / "recorder.log", "wb") as log:
        watch = HealthWatch(session)
        rec = _recorder(endpoint, tmp_path / "rec", log, "--rerun", "false", "--stop-drain-s", str(drain_s))
        try:
            watch.wait_for("recorder", lambda h: h.state == "OK", timeout_s=60)
            with Publisher(session, rate_hz=1e6):            # as fast as it goes
                time.sleep(1.0)
                rec.send_signal(signal.SIGINT)
                t0 = time.monotonic()
                code = rec.wait(bound_s + 5)
                took_s = time.monotonic() - t0
        finally:
            if rec.poll() is None:
                rec.kill()
                rec.wait(10)
    text = (tmp_path / "recorder.log").read_text()
    assert code == 0, text
    print(f"stopped {took_s:.2f} s after SIGINT (bound {bound_s:.1f} s)")
    assert took_s < bound_s, text
    (mcap,) = [s.path for s in segments(str(tmp_path / "rec"))]
    from cellguard.tools.report import recording_summary

    info = recording_summary(mcap)
    assert not info["unfinished"] and info["metadata"]["recorder"]      # finished: summary and counts

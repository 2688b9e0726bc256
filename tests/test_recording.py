"""Recording compatibility: rerun-sdk's MCAP check and conversion, decoding from the embedded
schemas alone, configuration as metadata, and the recorder losing nothing."""

import contextlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import HealthWatch, PREFIX, free_port, open_router, venv_bin

pytestmark = pytest.mark.slow
HERE = Path(__file__).resolve().parent
SERVICES = ("mocap", "joints", "distance", "governor", "recorder", "abb-gateway")
# stream -> (service, health counters whose sum is what it published)
PUBLISHED = {"human": ("mocap", ("published",)), "joints/raw": ("abb-gateway", ("joint_frames",)),
             "robot_state": ("joints", ("published", "stale_published")),
             "separation": ("distance", ("published_valid", "published_invalid")),
             "speed_cmd": ("governor", ("commands",)), "actuation": ("abb-gateway", ("frames_written",))}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    proc = subprocess.run([venv_bin("cellguard"), "up", "--duration", "6", "--out", str(out), "--no-rerun",
                           "-l", f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return out


def test_passes_reruns_mcap_check(run_dir):
    proc = subprocess.run([venv_bin("rerun"), "mcap", "check", str(run_dir / "recording.mcap")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = [line.split() for line in proc.stdout.splitlines() if "cellguard/@v1/" in line]
    assert len(rows) >= 12
    for row in rows:
        assert row[0] == "ok" and row[-1] == "—", row


def test_rerun_converts_it_with_the_protobuf_decoder(run_dir, tmp_path):
    rrd = tmp_path / "recording.rrd"
    proc = subprocess.run([venv_bin("rerun"), "mcap", "convert", str(run_dir / "recording.mcap"), "-o", str(rrd)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert rrd.stat().st_size > 10000


def embedded_decode(path):
    proc = subprocess.run([sys.executable, str(HERE / "mcap_embedded_decode.py"), str(path)],
                          capture_output=True, text=True, timeout=300, cwd="/")
    assert proc.returncode == 0, proc.stderr
    return [json.loads(line) for line in proc.stdout.splitlines()]


def test_decodes_from_embedded_schemas_with_config_metadata_and_counts(run_dir):
    from cellguard.tools.report import recording_summary

    records = embedded_decode(run_dir / "recording.mcap")
    info = recording_summary(str(run_dir / "recording.mcap"))
    decoded = {}
    for r in records:
        if "topic" in r:
            decoded[r["topic"]] = decoded.get(r["topic"], 0) + 1
    assert decoded == info["counts"]                       # every message decodes, topic = key expression
    assert all(t.startswith("cellguard/@v1/cell1/irb120/") for t in decoded)
    metadata = {r["metadata"]: r["data"] for r in records if "metadata" in r}
    for svc in SERVICES:
        assert json.loads(metadata[f"config/{svc}"]["json"])["settings"] is not None
    assert {t: int(n) for t, n in metadata["recorder"].items()} == info["counts"]


def test_counts_in_the_file_against_counts_published(run_dir):
    """What each service counted as published, against the file. The recorder drops nothing
    (see the known-count test); a difference here is Zenoh's publisher-side congestion control
    (DROP) on a starved machine, reported, and bounded."""
    from cellguard.tools.report import compute_report

    r = compute_report(str(run_dir / "recording.mcap"))
    counts = {t[len(PREFIX):]: n for t, n in r["message_counts"].items()}
    lost = {}
    for stream, (svc, names) in PUBLISHED.items():
        published = sum(r["final_counters"][svc].get(n, 0) for n in names)
        assert counts[stream] <= published, stream
        lost[stream] = published - counts[stream]
        assert lost[stream] <= max(5, 0.02 * published), (stream, published, counts[stream])
    print("published - recorded:", lost)


def test_recorder_loses_nothing_of_a_known_count(tmp_path):
    """A test publisher puts a known number of messages (congestion control BLOCK, so the bus
    drops none); the file holds exactly that many, every sequence number once."""
    import zenoh

    from cellguard.runtime.messages import Stamper
    from cellguard.tools.report import iter_recording
    from cellguard.runtime.streams import encoding_for
    from cellguard.v1 import messages_pb2 as pb

    n = 4000
    with running_recorder(tmp_path) as (session, _watch):
        pubs = {s: session.declare_publisher(PREFIX + s, encoding=zenoh.Encoding(encoding_for(t)),
                                             congestion_control=zenoh.CongestionControl.BLOCK, express=True)
                for s, t in (("human", pb.HumanPose), ("separation", pb.Separation))}
        stampers = {s: Stamper("test") for s in pubs}
        for i in range(n):
            for s, t in (("human", pb.HumanPose), ("separation", pb.Separation)):
                pubs[s].put(stampers[s].stamp(t()).SerializeToString())
            if i % 500 == 0:
                time.sleep(0.01)
        time.sleep(0.5)
        for p in pubs.values():
            p.undeclare()
    seqs = {"human": [], "separation": []}
    log_after_stamp_ns = []
    for stream, _t, msg, log_ns in iter_recording(str(tmp_path / "recording.mcap"), streams=set(seqs)):
        seqs[stream].append(msg.header.seq)
        log_after_stamp_ns.append(log_ns - msg.header.stamp_ns)
    for stream, s in seqs.items():
        assert sorted(s) == list(range(1, n + 1)), f"{stream}: {len(s)} of {n}"
    # The log time is the router's timestamp of the sample: after the publisher stamped it
    # (same clock here), and not the later moment the recorder took it from its queue.
    assert min(log_after_stamp_ns) >= 0
    assert sorted(log_after_stamp_ns)[len(log_after_stamp_ns) // 2] < 1_000_000


def test_a_backlog_renews_the_queue_and_loses_nothing(tmp_path):
    """A burst faster than the recorder writes leaves a backlog in its queue; once drained the
    queue is renewed (queue_renewals in health: the memory the backlog grew is freed) and the
    file still holds every sample exactly once."""
    import zenoh

    from cellguard.runtime.messages import Stamper
    from cellguard.tools.report import iter_recording
    from cellguard.runtime.streams import encoding_for
    from cellguard.v1 import messages_pb2 as pb
    from cellguard_recorder.main import RENEW_AFTER_BACKLOG

    n = 8 * RENEW_AFTER_BACKLOG
    with running_recorder(tmp_path) as (session, watch):
        pub = session.declare_publisher(PREFIX + "human", encoding=zenoh.Encoding(encoding_for(pb.HumanPose)),
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        st = Stamper("test")
        pose = pb.HumanPose(person_id="p", segments=[pb.Segment(name="forearm", radius_m=0.05)] * 4)
        for _ in range(n):
            pub.put(st.stamp(pose).SerializeToString())
        health = watch.wait_for("recorder", lambda h: h.counters.get("queue_renewals", 0) >= 1, timeout_s=30)
        assert health.counters["queue_peak"] >= RENEW_AFTER_BACKLOG
        pub.undeclare()
    seqs = [msg.header.seq for _s, _t, msg, _ns in iter_recording(str(tmp_path / "recording.mcap"), streams={"human"})]
    assert seqs == list(range(1, n + 1)), f"{len(seqs)} of {n}"


def test_log_time_is_the_samples_zenoh_timestamp_else_now():
    import zenoh

    from cellguard_recorder.sample_queue import log_time_ns as _log_time_ns

    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    with zenoh.open(conf) as session:
        ts = session.new_timestamp()

    class Stamped:
        timestamp = ts

    class Unstamped:
        timestamp = None

    assert abs(_log_time_ns(Stamped) - ts.get_time().timestamp() * 1e9) < 2_000   # datetime: us
    before = time.time_ns()
    assert before <= _log_time_ns(Unstamped) <= time.time_ns()


@contextlib.contextmanager
def running_recorder(tmp_path):
    """A recorder (client of a test router) recording to tmp_path, OK in its health: yields
    (router session, HealthWatch); stopped with SIGINT at the end, exit 0 asserted."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router(endpoint) as session:
        watch = HealthWatch(session)
        log = open(tmp_path / "recorder.log", "wb")
        rec = subprocess.Popen([venv_bin("cellguard-recorder"), "-m", "client", "-e", endpoint, "--out", str(tmp_path),
                                "--rerun", "false"], stdout=log, stderr=log)
        try:
            watch.wait_for("recorder", lambda h: h.state == "OK", timeout_s=60)
            time.sleep(0.5)
            yield session, watch
        finally:
            rec.send_signal(signal.SIGINT)
            code = rec.wait(60)
            log.close()
    assert code == 0, (tmp_path / "recorder.log").read_text()


def test_the_recorder_counts_the_samples_that_never_reached_it(tmp_path):
    """Gaps in a publisher's sequence are counted per stream (missed_samples, missed.<stream>):
    49 human samples missing between 100 and 150; a publisher that restarts at 1 is no gap."""
    import zenoh

    from cellguard.runtime.streams import encoding_for
    from cellguard.v1 import messages_pb2 as pb

    with running_recorder(tmp_path) as (session, watch):
        pub = session.declare_publisher(PREFIX + "human", encoding=zenoh.Encoding(encoding_for(pb.HumanPose)),
                                        congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        for seq in [*range(1, 101), *range(150, 201), *range(1, 11)]:
            m = pb.HumanPose()
            m.header.seq, m.header.stamp_ns, m.header.source_id = seq, time.time_ns(), "mocap/test"
            pub.put(m.SerializeToString())
        h = watch.wait_for("recorder", lambda h: h.counters.get("recorded", 0) >= 161, timeout_s=30)
    assert h.counters["missed_samples"] == 49 and h.counters["missed.human"] == 49, dict(h.counters)

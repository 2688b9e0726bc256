"""libmotioncapture's backends as cellguard-mocap sources, where no tracker server exists here:
each backend is present in the installed library, and a tracker that is absent or does not
offer a mapped rigid body stops the service at start, naming why (it never publishes)."""

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from conftest import free_port, venv_bin
from natnet_server import body_map, mock_rigid_bodies

pytest.importorskip("motioncapture", reason="libmotioncapture's binding (motioncapture) is not installed")

ARM = {"p1": {"right_elbow": "p1_right_elbow", "right_wrist": "p1_right_wrist", "right_hand_tip": "p1_right_hand_tip"}}


def mocap(tmp_path, mocap_cfg: dict, timeout_s: float = 60):
    cfg = tmp_path / "cell.json5"
    cfg.write_text(json.dumps({"mocap": mocap_cfg}))
    t0 = time.monotonic()
    proc = subprocess.run([venv_bin("cellguard-mocap"), "-e", f"tcp/127.0.0.1:{free_port()}", "-c", str(cfg)],
                          capture_output=True, text=True, timeout=timeout_s)
    return proc, time.monotonic() - t0


def test_qualisys_without_a_server_is_refused_at_start(tmp_path):
    proc, _ = mocap(tmp_path, {"source": "qualisys", "tracker_host": "127.0.0.1",
                               "tracker_options": {"port": str(free_port())}, "body_map": ARM})
    assert proc.returncode == 2, proc.stderr
    assert "qualisys at 127.0.0.1" in proc.stderr and "Error connecting QTM" in proc.stderr


def test_a_vicon_connect_that_never_returns_ends_the_process_after_the_timeout(tmp_path):
    # libmotioncapture's Vicon connect waits for ever and holds the GIL: only the C-level timer ends it
    proc, took_s = mocap(tmp_path, {"source": "vicon", "tracker_host": "127.0.0.1", "connect_timeout_s": 1.0,
                                    "body_map": ARM})
    assert proc.returncode != 0
    assert "connecting to vicon 127.0.0.1" in proc.stderr and "within 1 s" in proc.stderr
    assert took_s < 30


def test_mock_refuses_a_body_map_naming_a_rigid_body_it_does_not_offer(tmp_path):
    bm = body_map()
    bm["p2"]["head_top"] = "p2_head"
    proc, _ = mocap(tmp_path, {"source": "mock", "body_map": bm, "tracker_wait_s": 0.3,
                               "tracker_options": {"rigid_bodies": mock_rigid_bodies(), "frequency": "100"}})
    assert proc.returncode == 2, proc.stderr
    assert "body_map.p2.head_top" in proc.stderr and "'p2_head'" in proc.stderr and "p2_head_top" in proc.stderr


def _vrpn_server() -> str | None:
    path = os.environ.get("CELLGUARD_VRPN_SERVER") or shutil.which("vrpn_server")
    return path if path and Path(path).exists() else None


@pytest.mark.slow
def test_vrpn_trackers_from_the_vrpn_projects_own_server_reach_the_adapter(tmp_path):
    """VRPN's own vrpn_server (built from the VRPN project's source; CELLGUARD_VRPN_SERVER or
    vrpn_server on PATH) with NULL trackers named like the body map's rigid bodies."""
    server = _vrpn_server()
    if server is None:
        pytest.skip("VRPN's vrpn_server is not built here (build it from the VRPN project's source and set "
                    "CELLGUARD_VRPN_SERVER; the source cannot be fetched in CI)")
    port = free_port()
    names = ["p1_right_elbow", "p1_right_wrist", "p1_right_hand_tip"]
    (tmp_path / "vrpn.cfg").write_text("".join(f"vrpn_Tracker_NULL {n} 1 100.0\n" for n in names))
    srv = subprocess.Popen([server, "-f", str(tmp_path / "vrpn.cfg"), "-millisleep", "1", str(port)],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=tmp_path)
    try:
        time.sleep(1.0)
        assert srv.poll() is None, srv.stdout.read().decode(errors="replace")
        bm = {"p1": {"right_elbow": "p1_right_elbow", "right_wrist": {"rigid_body": "p1_right_wrist",
                                                                     "offset_m": [0.25, 0, 0]},
                     "right_hand_tip": {"rigid_body": "p1_right_hand_tip", "offset_m": [0.45, 0, 0]}}}
        # a rigid body the VRPN server does not serve is refused, naming the ones it does
        bad = json.loads(json.dumps(bm))
        bad["p1"]["right_elbow"] = "p1_elbow"
        proc, _ = mocap(tmp_path, {"source": "vrpn", "tracker_host": f"127.0.0.1:{port}", "tracker_wait_s": 2.0,
                                   "body_map": bad})
        assert proc.returncode == 2 and "'p1_elbow'" in proc.stderr and "p1_right_elbow" in proc.stderr, proc.stderr
        # the right map: the server's tracker reports reach separation's input as a HumanPose
        from cellguard.v1 import messages_pb2 as pb
        from conftest import Services, open_router

        endpoint = f"tcp/127.0.0.1:{free_port()}"
        cfg = tmp_path / "good.json5"
        cfg.write_text(json.dumps({"mocap": {"source": "vrpn", "tracker_host": f"127.0.0.1:{port}",
                                             "tracker_wait_s": 2.0, "body_map": bm}}))
        poses = []
        router = open_router(endpoint)
        sub = router.declare_subscriber("cellguard/@v1/cell1/irb120/human",
                                        lambda smp: poses.append(pb.HumanPose.FromString(smp.payload.to_bytes())))
        services = Services(endpoint, tmp_path)
        try:
            services.start("mocap", "-c", str(cfg))
            deadline = time.monotonic() + 30
            while len(poses) < 20 and time.monotonic() < deadline:
                time.sleep(0.05)
            codes = services.stop_all()
        finally:
            sub.undeclare()
            router.close()
        assert len(poses) >= 20, services.log("mocap")
        assert codes["mocap"] == 0, services.log("mocap")
        seg = {s.name: s for s in poses[-1].segments}
        # NULL trackers sit at the origin, unrotated: the points are the offsets
        assert (seg["right_forearm"].b.x, seg["right_hand"].b.x) == pytest.approx((0.25, 0.45))
        assert "envelope" in seg                      # one arm tracked: the rest is enveloped
    finally:
        srv.terminate()
        srv.wait(10)


SCHED_FIFO = 1


def _policies(pid: int) -> dict[str, int]:
    """{thread name (tid): scheduling policy} of every thread of a process (/proc stat field 41)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            comm = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue                       # the thread ended meanwhile
        out[f"{comm} ({task.name})"] = int(fields[38])
    return out


def test_the_tracker_reader_thread_runs_at_the_services_rt_priority(tmp_path):
    """The tracker library's reader is started before the service runtime (a bad body map is
    refused before anything is published); --rt-priority reaches it too, and every other thread."""
    if os.geteuid() != 0:
        pytest.skip("SCHED_FIFO needs root or CAP_SYS_NICE here")
    cfg = tmp_path / "cell.json5"
    cfg.write_text(json.dumps({"mocap": {"source": "mock", "body_map": body_map(), "tracker_wait_s": 2.0,
                                         "tracker_options": {"rigid_bodies": mock_rigid_bodies(), "frequency": "100"}}}))
    proc = subprocess.Popen([venv_bin("cellguard-mocap"), "-e", f"tcp/127.0.0.1:{free_port()}", "-c", str(cfg),
                             "--rt-priority", "3"], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if SCHED_FIFO in _policies(proc.pid).values():
                break                      # the runtime has applied --rt-priority
            time.sleep(0.2)
        time.sleep(1.0)                    # its own threads started, the reader's frames flowing
        assert proc.poll() is None, proc.stderr.read()
        policies = _policies(proc.pid)
        assert len(policies) > 2, policies
        assert {name: p for name, p in policies.items() if p != SCHED_FIFO} == {}, policies
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(30)

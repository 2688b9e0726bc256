"""Tracker sources through the whole cell (``cellguard up -c``): two whole-body people.

- libmotioncapture's own ``mock`` backend (static rigid bodies) end to end: its frames reach
  ``separation``, which names the nearest person and segment the geometry says.
(The NatNet whole loop with an occluded hand: test_mocap_occlusion_loop.py.)
"""

import json
import subprocess
import time

import pytest

from conftest import free_port, venv_bin
from natnet_server import body_map, mock_rigid_bodies
from test_end_to_end import by_stream, children_alive, decode_embedded

pytest.importorskip("natnet", reason="the natnet package is not installed (make setup installs it)")
pytest.importorskip("motioncapture", reason="libmotioncapture's binding (motioncapture) is not installed")
pytestmark = pytest.mark.slow


def run_cell(tmp_path, mocap: dict, duration_s: float, *, when_running=None):
    """``cellguard up`` for duration_s; ``when_running()`` is called once the governor runs the robot."""
    out = tmp_path / "run"
    cfg = tmp_path / "cell.json5"
    cfg.write_text(json.dumps({"mocap": mocap}))
    proc = subprocess.Popen([venv_bin("cellguard"), "up", "--duration", str(duration_s), "--out", str(out), "-c", str(cfg),
                             "-l", f"tcp/127.0.0.1:{free_port()}", "--no-rerun"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    if when_running is not None:
        governor_log = out / "governor.log"
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            if governor_log.exists() and "-> RUN" in governor_log.read_text(errors="replace"):
                time.sleep(1.0)
                when_running()
                break
            time.sleep(0.1)
        else:
            proc.kill()
            pytest.fail("the cell never ran the robot")
    stdout, stderr = proc.communicate(timeout=duration_s + 120)
    mocap_log = (out / "mocap.log").read_text(errors="replace") if (out / "mocap.log").exists() else ""
    assert proc.returncode == 0, f"stdout:\n{stdout}\nstderr:\n{stderr}\nmocap:\n{mocap_log}"
    assert not children_alive(out)
    return decode_embedded(out / "recording.mcap")


def _segments(pose_json):
    from cellguard.core.workspace import HumanSegment

    out = {}
    for s in pose_json["segments"]:
        seg = HumanSegment(s["name"], (s["a"]["x"], s["a"]["y"], s["a"]["z"]), (s["b"]["x"], s["b"]["y"], s["b"]["z"]),
                           s["radius_m"])
        out.setdefault(s["person_id"], []).append(seg)
    return out


def check_nearest_matches_geometry(records, *, n_checks=40):
    """For valid separations: the person and segment named are the geometry's nearest."""
    from cellguard.core.robot_model import load_robot_model
    from cellguard.core.workspace import Workspace

    ws = Workspace(load_robot_model())
    humans = {int(p["header"]["stamp_ns"]): p for p in by_stream(records, "human")}
    states = {int(s["joints_stamp_ns"]): s for s in by_stream(records, "robot_state")}
    seps = [s for s in by_stream(records, "separation") if s["valid"]
            and int(s["human_stamp_ns"]) in humans and int(s["joints_stamp_ns"]) in states]
    assert len(seps) > n_checks
    checked = 0
    for sep in seps[:: max(1, len(seps) // n_checks)]:
        pose = humans[int(sep["human_stamp_ns"])]
        q = states[int(sep["joints_stamp_ns"])]["positions_rad"]
        per_person = {person: ws.min_distance(q, segs) for person, segs in _segments(pose).items()}
        nearest = min(per_person, key=lambda k: per_person[k].distance_m)
        assert sep["human_person_id"] == nearest
        truth = per_person[nearest]
        assert sep["distance_m"] == pytest.approx(truth.distance_m, abs=1e-6)
        assert sep["human_segment"] == truth.human_segment
        checked += 1
    return checked


def test_libmotioncapture_mock_frames_reach_separation_with_person_and_segment(tmp_path):
    records = run_cell(tmp_path, {"source": "mock", "body_map": body_map(),
                                  "tracker_options": {"rigid_bodies": mock_rigid_bodies(), "frequency": "240"}}, 6)
    poses = by_stream(records, "human")
    assert len(poses) > 240 * 2
    assert all(len(p["segments"]) == 18 for p in poses)
    assert check_nearest_matches_geometry(records) > 20
    seps = [s for s in by_stream(records, "separation") if s["valid"]]
    assert {s["human_person_id"] for s in seps} == {"p1"}      # p2 stands 1.6 m further out
    health = [m for m in by_stream(records, "health/mocap")]
    assert any(h["state"] == "OK" and "publishing from mock" in h["reason"] for h in health)

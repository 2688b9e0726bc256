"""The whole cell (``cellguard up``) with two whole-body people over NatNet (tests/natnet_server.py,
checked against two third-party decoders in test_natnet.py): the separation names the nearest
person and segment the geometry says; then the nearest hand is occluded: its radius grows while
it is held, and past occlusion_hold_s the human input goes stale and the robot is stopped."""

import numpy as np
import pytest

from cellguard.tools.report import compute_report
from natnet_server import OCCLUDE_FOR_S
from test_end_to_end import by_stream
from test_mocap_whole_loop import check_nearest_matches_geometry, run_cell

pytest.importorskip("natnet", reason="the natnet package is not installed (make setup installs it)")
pytestmark = pytest.mark.slow


def test_two_people_natnet_whole_loop_nearest_then_occluded_hand_grows_and_stops_the_robot(tmp_path):
    from test_natnet import NatNetProcess

    rate = 120.0                               # (240 and 360 Hz: test_natnet.py; here the whole cell)
    trigger = tmp_path / "occlude-now"
    srv = NatNetProcess(scene="occlude", rate_hz=rate, trigger_file=trigger)
    try:
        records = run_cell(tmp_path, srv.mocap_config()["mocap"], 20.0, when_running=trigger.touch)
    finally:
        srv.close()
    poses = by_stream(records, "human")
    assert check_nearest_matches_geometry(records) > 20
    # The report gives the latency from our receive and from the tracker's frame time: NatNet
    # stamps every frame, and the tracker's time (mapped by the windowed-minimum offset) is never
    # after our receive. The latency from the tracker is there for every measuring actuation
    # whose human sample is in the recording (a loaded bus drops some on the recorder's link),
    # wherever the sample sits in log time (the router's arrival time: it can come after).
    sensor_of = {int(p["header"]["stamp_ns"]): int(p["header"]["sensor_stamp_ns"]) for p in poses}
    assert all(0 < sensor_ns <= stamp_ns for stamp_ns, sensor_ns in sensor_of.items())
    measuring = [a for a in by_stream(records, "actuation")
                 if a["fresh"] and a["trigger"] == "HUMAN" and int(a["origin_stamp_ns"]) > 0]
    from_tracker_ms = [(int(a["actuated_stamp_ns"]) - sensor_of[int(a["origin_stamp_ns"])]) * 1e-6
                       for a in measuring if int(a["origin_stamp_ns"]) in sensor_of]
    report = compute_report(str(tmp_path / "run" / "recording.mcap"))
    ours, tracker = report["latency_ms"], report["latency_from_tracker_ms"]
    assert ours["n"] == len(measuring) > 100 and len(from_tracker_ms) > 100
    assert tracker["n"] == len(from_tracker_ms), (ours["n"], tracker["n"], len(from_tracker_ms))
    assert (tracker["min"], tracker["max"]) == pytest.approx((min(from_tracker_ms), max(from_tracker_ms)), abs=1e-6)
    assert tracker["min"] >= ours["min"]
    # The occlusion, in the tracker's time (the server may fall behind on a loaded host and
    # send frames bunched): from the last pose that saw p1's right hand tip. (Not from the first
    # held pose back by its age: a hold age is the longer of the tracker's age and ours, and
    # ours is the longer when that frame reached us late.)
    def hand(p):
        return next(s for s in p["segments"] if s["person_id"] == "p1" and s["name"] == "right_hand")

    def scene_s(p):
        return (int(p["header"]["sensor_stamp_ns"]) - int(p["header"]["sensor_offset_ns"])) * 1e-9
    first = next(i for i, p in enumerate(poses) if hand(p)["hold_age_s"] > 0)
    assert first > 0 and hand(poses[first - 1])["hold_age_s"] == 0
    lost_scene_s = scene_s(poses[first - 1])
    held = []
    for p in poses[first:]:
        dt = scene_s(p) - lost_scene_s
        if dt > OCCLUDE_FOR_S - 0.5 / rate:
            break
        h = hand(p)
        assert 0 < h["hold_age_s"] <= 0.1 + 1e-9, f"pose {dt:.3f} s into the occlusion: hold {h['hold_age_s']}"
        assert h["hold_age_s"] >= dt - 1e-6
        assert h["radius_m"] == pytest.approx(h["base_radius_m"] + 2.0 * h["hold_age_s"])
        held.append(p)
    assert len(held) > 0.05 * rate
    lost_wall = int(poses[first]["header"]["stamp_ns"])
    last_held_wall = max(int(p["header"]["stamp_ns"]) for p in held)
    # The robot ran when the hand was lost, and was stopped once the held hand went stale.
    cmds = by_stream(records, "speed_cmd")
    last_before = max((c for c in cmds if int(c["header"]["stamp_ns"]) < lost_wall), key=lambda c: int(c["header"]["stamp_ns"]))
    assert last_before["mode"] == "RUN", (last_before["state"], last_before["reason"])
    seps = by_stream(records, "separation")
    sep_before = max((s for s in seps if int(s["header"]["stamp_ns"]) < lost_wall), key=lambda s: int(s["header"]["stamp_ns"]))
    assert sep_before["valid"] and sep_before["human_person_id"] == "p1", sep_before
    # the newest human pose then is the last held one: 50 ms later the input is stale
    stale = [c for c in cmds if last_held_wall + int(0.04e9) < int(c["header"]["stamp_ns"]) < last_held_wall + int(0.3e9)
             and c["mode"] == "STOP" and float(c["override_percent"]) == 0.0 and "human pose is" in c["reason"]]
    assert stale, "the robot was not stopped when the occluded hand went stale"

"""The body map and the tracker adapter's pure logic (no bus): cellguard.core.body, cellguard_mocap.tracker."""

import math

import numpy as np
import pytest

from cellguard.core.body import (
    BODY_POINTS,
    DEFAULT_RADII_M,
    SEGMENT_NAMES,
    BodyMapError,
    envelope_reach_m,
    parse_body_map,
)
from cellguard.runtime.messages import Stamper
from cellguard_mocap.tracker import ClockOffset, FrameOrder, PoseBuilder, TrackerFrame

FULL = {p: f"A_{p}" for p in BODY_POINTS}
ARM = {"right_elbow": "RElbow", "right_wrist": "RWrist", "right_hand_tip": "RHand"}


def frame(bodies, receive_ns, number=None, sensor_ns=None):
    return TrackerFrame({k: (*v, 1.0, 0.0, 0.0, 0.0) if len(v) == 3 else v for k, v in bodies.items()},
                        receive_ns, number, sensor_ns)


def full_bodies(prefix="A", dx=0.0):
    out = {}
    for i, p in enumerate(BODY_POINTS):
        out[f"{prefix}_{p}"] = (1.0 + dx + 0.01 * i, 0.1 * i, 0.05 * i)
    return out


# ---------------------------------------------------------------- body map
def test_a_full_map_gives_every_segment_with_the_table_radii():
    bm = parse_body_map({"alice": FULL})
    (alice,) = bm.people
    assert alice.segments == SEGMENT_NAMES and len(SEGMENT_NAMES) == 9
    radii = dict(alice.radii_m)
    assert radii["left_forearm"] == DEFAULT_RADII_M["forearm"] and radii["torso"] == DEFAULT_RADII_M["torso"]
    assert alice.not_watched() == ()


def test_radii_from_calibration_override_the_table():
    bm = parse_body_map({"alice": {**ARM, "radii_m": {"right_hand": 0.07}}}, radii_m={"forearm": 0.045})
    assert dict(bm.people[0].radii_m) == {"right_forearm": 0.045, "right_hand": 0.07}


@pytest.mark.parametrize("spec, words", [
    ({"a": {"right_knee": "K"}}, ["right_knee", "unknown body point", "right_elbow"]),
    ({"a": {"right_elbow": "X", "right_wrist": "X"}}, ["right_wrist", "'X'", "given twice"]),
    ({"a": {"right_elbow": "E"}}, ["right_elbow", "missing point", "right_wrist"]),
    ({"a": {"left_hip": "H", "right_hip": "H2"}}, ["left_hip", "neck"]),
    ({"a": {"right_elbow": "E", "right_wrist": "W"}, "b": {"right_elbow": "E", "right_wrist": "W2"}},
     ["body_map.b.right_elbow", "'E'", "already belongs to a"]),
    ({"a": {"right_elbow": {"rigid_body": "E", "offset_m": [0, 0]}, "right_wrist": "W"}}, ["offset_m"]),
    ({}, ["body_map"]),
    ({"a": {"right_elbow": {"marker": "a/RElb", "offset_m": [0, 0, 0.1]}, "right_wrist": "W"}},
     ["right_elbow.offset_m", "no orientation"]),
    ({"a": {"right_elbow": {"marker": "RElb"}, "right_wrist": "W"}}, ["right_elbow.marker", "<marker set>/<marker name>"]),
    ({"a": {"right_elbow": {"marker": "a/M"}, "right_wrist": {"marker": "a/M"}}}, ["right_wrist", "marker 'a/M'", "given twice"]),
])
def test_a_bad_map_is_refused_naming_the_entry(spec, words):
    with pytest.raises(BodyMapError) as exc:
        parse_body_map(spec)
    for w in words:
        assert w in str(exc.value)


def test_a_rigid_body_the_tracker_does_not_offer_is_refused_with_the_offered_names():
    bm = parse_body_map({"alice": ARM})
    bm.check_offered({"RElbow", "RWrist", "RHand", "Wand"})
    with pytest.raises(BodyMapError) as exc:
        bm.check_offered({"RElbow", "RWrist", "Wand"})
    msg = str(exc.value)
    assert "'RHand'" in msg and "RElbow, RWrist, Wand" in msg and "right_hand_tip" in msg


def test_a_labelled_marker_is_a_body_point_and_one_the_tracker_lacks_is_refused_with_its_markers():
    from cellguard.core.body import marker_key

    bm = parse_body_map({"alice": {"right_elbow": {"marker": "alice/RElb"}, "right_wrist": "RWrist"}})
    assert bm.markers() == (marker_key("alice", "RElb"),)
    bm.check_offered({"RWrist", marker_key("alice", "RElb")})
    with pytest.raises(BodyMapError) as exc:
        bm.check_offered({"RWrist", "Wand", marker_key("alice", "RElbow"), marker_key("alice", "RWri")})
    msg = str(exc.value)
    assert "marker 'alice/RElb'" in msg and "markers: alice/RElbow, alice/RWri" in msg and "Wand" not in msg
    b = PoseBuilder(bm, np.eye(4), envelope=False)
    frame = TrackerFrame({"RWrist": (0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0),
                          marker_key("alice", "RElb"): (0.0, 0.0, 1.3, 1.0, 0.0, 0.0, 0.0)}, 1_000_000, 1)
    pose = b.update(frame, Stamper("t")).pose
    fore = {s.name: s for s in pose.segments}["right_forearm"]
    assert (fore.a.z, fore.b.z) == pytest.approx((1.3, 1.0))


# ---------------------------------------------------------------- frame order, clock
def test_frame_order_drops_duplicates_and_reordered_and_sees_a_restart():
    order = FrameOrder(restart_gap_frames=100)
    assert [order.check(n) for n in (1, 2, 2, 1, 3, 500, 499, 5, 6)] == [
        "ok", "ok", "duplicate", "reordered", "ok", "ok", "reordered", "restart", "ok"]


def test_clock_offset_is_the_windowed_minimum_delay():
    off = ClockOffset(window=4)
    # tracker time 0, 10, 20 ... ; receive with delays 5, 3, 7, 9, 8, 6 (ns)
    delays = [5, 3, 7, 9, 8, 6]
    got = [off.update(1000 + 10 * i + d, 10 * i) for i, d in enumerate(delays)]
    assert got == [1005, 1003, 1003, 1003, 1003, 1006]   # the 3 leaves the 4-frame window at the 6th


# ---------------------------------------------------------------- pose builder
def test_two_whole_bodies_become_one_pose_in_the_base_frame():
    base_from_mocap = np.eye(4)
    base_from_mocap[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]     # 90 deg about z
    base_from_mocap[:3, 3] = [0.5, 0.0, -0.2]
    bm = parse_body_map({"alice": FULL, "bob": {p: f"B_{p}" for p in BODY_POINTS}})
    b = PoseBuilder(bm, base_from_mocap)
    bodies = {**full_bodies("A"), **full_bodies("B", dx=1.0)}
    res = b.update(frame(bodies, 10**18, 1, 5 * 10**9), Stamper("mocap/test"))
    pose = res.pose
    assert pose is not None and len(pose.segments) == 18 and pose.person_id == ""
    seg = {(s.person_id, s.name): s for s in pose.segments}
    x, y, z = bodies["B_right_elbow"]
    assert (seg["bob", "right_forearm"].a.x, seg["bob", "right_forearm"].a.y, seg["bob", "right_forearm"].a.z) == \
        pytest.approx((0.5 - y, x, z - 0.2))
    hips = (np.array(bodies["A_left_hip"]) + bodies["A_right_hip"]) / 2
    torso = seg["alice", "torso"]
    assert (torso.b.x, torso.b.y, torso.b.z) == pytest.approx((0.5 - hips[1], hips[0], hips[2] - 0.2))
    assert pose.header.stamp_ns == 10**18 and pose.header.sensor_stamp_ns == 10**18
    assert pose.header.sensor_offset_ns == 10**18 - 5 * 10**9


def test_a_point_offset_is_applied_in_the_rigid_body_frame():
    bm = parse_body_map({"a": {"right_elbow": "E", "right_wrist": {"rigid_body": "W", "offset_m": [0.1, 0, 0]}}})
    b = PoseBuilder(bm, np.eye(4))
    q = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))            # 90 deg about z (w, x, y, z)
    res = b.update(TrackerFrame({"E": (0, 0, 0, 1, 0, 0, 0), "W": (1.0, 2.0, 3.0, *q)}, 1), Stamper("t"))
    s = res.pose.segments[0]
    assert (s.b.x, s.b.y, s.b.z) == pytest.approx((1.0, 2.1, 3.0))


def test_occlusion_holds_the_point_with_a_growing_radius_then_refuses_the_frame():
    bm = parse_body_map({"a": ARM})
    b = PoseBuilder(bm, np.eye(4), occlusion_hold_s=0.1, hold_speed_mps=2.0, envelope=False)
    st = Stamper("t")
    full = {"RElbow": (0, 0, 0), "RWrist": (0.3, 0, 0), "RHand": (0.5, 0, 0)}
    t0 = 10**12
    assert b.update(frame(full, t0, 1), st).pose is not None
    lost = {k: v for k, v in full.items() if k != "RHand"}
    res = b.update(frame(lost, t0 + 40_000_000, 2), st)               # 40 ms later
    hand = {s.name: s for s in res.pose.segments}["right_hand"]
    assert hand.hold_age_s == pytest.approx(0.04)
    assert hand.radius_m == pytest.approx(DEFAULT_RADII_M["hand"] + 2.0 * 0.04)
    assert (hand.b.x, hand.b.y, hand.b.z) == (0.5, 0, 0)              # held where it was last seen
    fore = {s.name: s for s in res.pose.segments}["right_forearm"]
    assert fore.hold_age_s == 0 and fore.radius_m == DEFAULT_RADII_M["forearm"]
    res = b.update(frame(lost, t0 + 101_000_000, 3), st)              # past occlusion_hold_s
    assert res.pose is None and "right_hand_tip" in res.problem and "lost for 101 ms" in res.problem
    assert b.counters["held_frames.a.right_hand_tip"] == 1 and b.counters["stale_frames.a.right_hand_tip"] == 1
    assert b.update(frame(full, t0 + 110_000_000, 4), st).pose is not None   # seen again: published again


@pytest.mark.parametrize("bad", [(math.nan, 0, 0), (0, math.inf, 0), (0, 0, 25.0)])
def test_nan_infinite_or_out_of_range_coordinates_are_held_not_used(bad):
    bm = parse_body_map({"a": ARM})
    b = PoseBuilder(bm, np.eye(4), coordinate_limit_m=20.0, envelope=False)
    st = Stamper("t")
    full = {"RElbow": (0, 0, 0), "RWrist": (0.3, 0, 0), "RHand": (0.5, 0, 0)}
    b.update(frame(full, 1_000_000, 1), st)
    res = b.update(frame({**full, "RHand": bad}, 2_000_000, 2), st)
    hand = {s.name: s for s in res.pose.segments}["right_hand"]
    assert (hand.b.x, hand.b.y, hand.b.z) == (0.5, 0, 0) and hand.hold_age_s == pytest.approx(0.001)
    assert b.counters["bad_points.a.right_hand_tip"] == 1


def test_a_point_never_seen_refuses_the_frame_and_duplicates_are_dropped():
    bm = parse_body_map({"a": ARM})
    b = PoseBuilder(bm, np.eye(4), envelope=False)
    st = Stamper("t")
    res = b.update(frame({"RElbow": (0, 0, 0), "RWrist": (0.3, 0, 0)}, 1, 1), st)
    assert res.pose is None and "not tracked yet" in res.problem
    full = {"RElbow": (0, 0, 0), "RWrist": (0.3, 0, 0), "RHand": (0.5, 0, 0)}
    assert b.update(frame(full, 2, 2), st).pose.header.seq == 1
    assert b.update(frame(full, 3, 2), st).pose is None
    assert b.update(frame(full, 4, 1), st).pose is None
    assert b.counters == {"duplicate_frames": 1, "reordered_frames": 1}
    assert b.update(frame(full, 5, 3), st).pose.header.seq == 2


def test_a_partly_tracked_person_gets_the_declared_envelope_or_is_reported_unwatched():
    bm = parse_body_map({"a": ARM})
    full = {"RElbow": (0, 0, 0), "RWrist": (0.3, 0, 0), "RHand": (0.5, 0, 0)}
    with_env = PoseBuilder(bm, np.eye(4), envelope=True)
    pose = with_env.update(frame(full, 1, 1), Stamper("t")).pose
    env = {s.name: s for s in pose.segments}["envelope"]
    assert env.radius_m == pytest.approx(envelope_reach_m("right_elbow")) and env.radius_m > 1.5
    assert (env.a.x, env.a.y, env.a.z) == (0, 0, 0)                  # around the elbow
    assert with_env.watch_summary() == ""
    without = PoseBuilder(bm, np.eye(4), envelope=False)
    assert "envelope" not in {s.name for s in without.update(frame(full, 1, 1), Stamper("t")).pose.segments}
    summary = without.watch_summary()
    assert summary.startswith("not watched: a: ") and "torso" in summary and "left_hand" in summary


def test_unknown_rigid_bodies_are_counted_once():
    b = PoseBuilder(parse_body_map({"a": ARM}), np.eye(4))
    assert b.unknown_bodies(["RElbow", "Wand"]) == ["Wand"]
    assert b.unknown_bodies(["Wand", "Chair"]) == ["Chair"]
    assert b.counters["unknown_rigid_bodies"] == 2


# ---------------------------------------------------------------- calibrate-body
def test_calibrate_body_scales_the_table_by_the_persons_lengths(tmp_path):
    import io

    from cellguard.tools.calibrate_body import main

    rng = np.random.default_rng(7)
    rows = ["time_s,right_shoulder_x,right_shoulder_y,right_shoulder_z,right_elbow_x,right_elbow_y,right_elbow_z,"
            "right_wrist_x,right_wrist_y,right_wrist_z"]
    for i in range(50):
        s = np.array([0.0, 0.0, 1.4]) + rng.normal(0, 0.001, 3)
        e = s + [0.0, 0.0, -0.32]              # upper arm 0.32 m (table 0.40): radius scaled by 0.8
        w = e + [0.25, 0.0, 0.0] + rng.normal(0, 0.001, 3)
        rows.append(",".join(str(v) for v in [i * 0.01, *s, *e, *w]))
    rows.append("0.5,,,,0,0,1,0.25,0,1")                   # a frame with the shoulder unseen
    path = tmp_path / "rec.csv"
    path.write_text("\n".join(rows) + "\n")
    out, err = io.StringIO(), io.StringIO()
    assert main([str(path)], stdout=out, stderr=err) == 0, err.getvalue()
    cal = __import__("json").loads(out.getvalue())
    assert set(cal["radii_m"]) == {"right_upper_arm", "right_forearm"}
    ua = cal["segments"]["right_upper_arm"]
    assert ua["length_m"] == pytest.approx(0.32, abs=0.003)
    assert ua["radius_m"] == pytest.approx(DEFAULT_RADII_M["upper_arm"] * 0.8 + 0.01 + 3 * ua["length_jitter_m"], abs=1e-9)
    assert ua["n_frames"] == 50 and cal["segments"]["right_forearm"]["n_frames"] == 51
    # the output feeds the body map
    bm = parse_body_map({"a": {"right_shoulder": "S", "right_elbow": "E", "right_wrist": "W"}}, radii_m=cal["radii_m"])
    assert dict(bm.people[0].radii_m)["right_upper_arm"] == cal["radii_m"]["right_upper_arm"]
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,knee_x\n0,1\n")
    assert main([str(bad)], stdout=io.StringIO(), stderr=err) == 1 and "no body point columns" in err.getvalue()


def test_the_hold_age_is_the_trackers_when_its_frames_arrive_bunched():
    bm = parse_body_map({"a": ARM})
    b = PoseBuilder(bm, np.eye(4), occlusion_hold_s=0.1, envelope=False)
    st = Stamper("t")
    full = {"RElbow": (0, 0, 0), "RWrist": (0.3, 0, 0), "RHand": (0.5, 0, 0)}
    lost = {k: v for k, v in full.items() if k != "RHand"}
    t0 = 10**12
    b.update(frame(full, t0, 1, 0), st)
    # 80 ms of tracker time delivered 10 ms after the last frame (held back on the way)
    res = b.update(frame(lost, t0 + 10_000_000, 2, 80_000_000), st)
    hand = {s.name: s for s in res.pose.segments}["right_hand"]
    assert hand.hold_age_s == pytest.approx(0.08)
    res = b.update(frame(lost, t0 + 12_000_000, 3, 110_000_000), st)
    assert res.pose is None and "lost for 110 ms" in res.problem

"""cellguard_mocap.fixed_layout against protobuf's own encoder and decoder, and the tracker
adapter's poses (packed into that layout) against a plain model of its rules."""

import math
import random

import numpy as np
import pytest

from cellguard.core.body import BODY_POINTS, SEGMENTS, envelope_reach_m, parse_body_map
from cellguard.runtime.messages import Stamper
from cellguard.v1 import messages_pb2 as pb
from cellguard_mocap.fixed_layout import FixedDoubleLayout, LayoutError
from cellguard_mocap.tracker import PoseBuilder, TrackerFrame


def _segments(names=("left_forearm", "torso", "envelope")):
    msg = pb.HumanPose()
    slots = []
    for i, name in enumerate(names):
        seg = msg.segments.add(name=name, person_id=f"p{i}", base_radius_m=0.05 + i, shape=pb.Segment.CAPSULE)
        slots += [(seg.a, "x"), (seg.a, "y"), (seg.a, "z"), (seg.b, "x"), (seg.b, "y"), (seg.b, "z"),
                  (seg, "radius_m"), (seg, "hold_age_s")]
    return msg, slots


def _filled(values, names=("left_forearm", "torso", "envelope")):
    msg, slots = _segments(names)
    for (m, field), v in zip(slots, values):
        setattr(m, field, v)
    return msg


def test_the_packed_values_decode_as_protobuf_fills_them_zeros_and_signs_included():
    rng = random.Random(3)
    layout = FixedDoubleLayout(*_segments())
    specials = [0.0, -0.0, 1e-300, -1e300, 5e-324, math.pi]
    for _ in range(200):
        values = [rng.choice(specials) if rng.random() < 0.2 else rng.uniform(-30, 30) for _ in range(layout.n_slots)]
        decoded = pb.HumanPose.FromString(layout.encode(values))
        assert decoded == _filled(values)
        got = [v for s in decoded.segments for v in (s.a.x, s.a.y, s.a.z, s.b.x, s.b.y, s.b.z, s.radius_m, s.hold_age_s)]
        assert [math.copysign(1, v) for v in got] == [math.copysign(1, v) for v in values]
        assert [s.base_radius_m for s in decoded.segments] == [0.05, 1.05, 2.05]


def test_without_zeros_the_bytes_are_protobufs_own():
    rng = random.Random(4)
    layout = FixedDoubleLayout(*_segments())
    for _ in range(50):
        values = [rng.uniform(0.001, 20) * rng.choice((-1, 1)) for _ in range(layout.n_slots)]
        assert layout.encode(values) == _filled(values).SerializeToString()


def test_slots_out_of_encoding_order_or_a_wrong_count_are_refused():
    msg, slots = _segments()
    with pytest.raises(LayoutError, match="order"):
        FixedDoubleLayout(msg, [slots[1], slots[0]] + slots[2:])
    layout = FixedDoubleLayout(*_segments())
    with pytest.raises(ValueError):
        layout.encode([1.0] * (layout.n_slots - 1))


# ---------------------------------------------------------------- the adapter against a model
def _model_pose(spec, base_from_mocap, history, *, hold_speed_mps=2.0):
    """Every segment (person, name) -> (a, b, radius, hold age) from the rules alone: each point
    in the base frame at its last tracked position, aged since; hips averaged; an envelope is a
    1 mm capsule up from its anchor."""
    out = {}
    for person, points in spec.items():
        bm = parse_body_map({person: points})
        (pm,) = bm.people
        pos, age = {}, {}
        for name, _ in pm.points:
            t_ns, xyz = history[person][name]
            pos[name] = base_from_mocap[:3, :3] @ np.asarray(xyz) + base_from_mocap[:3, 3]
            age[name] = t_ns
        hips = [h for h in ("left_hip", "right_hip") if h in pos]
        if hips:
            pos["hip_centre"] = sum(pos[h] for h in hips) / len(hips)
            age["hip_centre"] = max(age[h] for h in hips)
        for seg in pm.segments:
            a, b = SEGMENTS[seg]
            hold = max(age[a], age[b])
            out[person, seg] = (pos[a], pos[b], dict(pm.radii_m)[seg] + hold_speed_mps * hold, hold)
        from cellguard.core.body import envelope_anchor
        anchor = envelope_anchor(pm)
        if anchor:
            hold = age[anchor]
            out[person, "envelope"] = (pos[anchor], pos[anchor] + [0, 0, 1e-3],
                                       envelope_reach_m(anchor) + hold_speed_mps * hold, hold)
    return out


def test_poses_match_a_plain_model_of_the_rules_over_random_frames_with_losses():
    rng = random.Random(11)
    spec = {"whole": {p: f"W_{p}" for p in BODY_POINTS},
            "torso_only": {"neck": "T_neck", "left_hip": "T_lhip", "right_hip": "T_rhip", "head_top": "T_head"},
            "one_hip": {"neck": "H_neck", "right_hip": "H_rhip", "right_shoulder": "H_rsh", "right_elbow": "H_rel"}}
    base = np.eye(4)
    c, s = math.cos(0.7), math.sin(0.7)
    base[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    base[:3, 3] = [0.4, -0.3, 0.1]
    builder = PoseBuilder(parse_body_map(spec), base, occlusion_hold_s=0.1)
    body_of = {(person, point): body for person, pts in spec.items() for point, body in pts.items()}
    history = {person: {} for person in spec}        # point -> (hold age s, last tracked xyz)
    last_ns, lost_until = {}, {}
    st = Stamper("t")
    held_poses = 0
    for k in range(400):
        now = 10**15 + k * 2_777_778                 # 360 Hz
        bodies = {}
        for key, body in body_of.items():
            if k > 0 and key not in lost_until and rng.random() < 0.03:
                lost_until[key] = k + rng.randint(1, 20)           # lost for up to 55 ms
            if lost_until.get(key, -1) >= k:
                if rng.random() < 0.3:                            # or sent, but unusable
                    bodies[body] = (rng.choice((math.nan, math.inf, 25.0)), 0.0, 1.0, 1.0, 0.0, 0.0, 0.0)
                continue
            lost_until.pop(key, None)
            bodies[body] = (rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(0, 2), 1.0, 0.0, 0.0, 0.0)
            history[key[0]][key[1]] = (0.0, bodies[body][:3])
            last_ns[key] = now
        for key in body_of:
            if last_ns[key] != now:
                history[key[0]][key[1]] = ((now - last_ns[key]) * 1e-9, history[key[0]][key[1]][1])
        pose = builder.update(TrackerFrame(bodies, now, k + 1), st).pose
        assert pose is not None
        want = _model_pose(spec, base, history)
        got = {(sg.person_id, sg.name): sg for sg in pose.segments}
        assert set(got) == set(want)
        for key, (a, b, radius, hold) in want.items():
            sg = got[key]
            assert (sg.a.x, sg.a.y, sg.a.z, sg.b.x, sg.b.y, sg.b.z) == pytest.approx((*a, *b), abs=1e-12), key
            assert sg.radius_m == pytest.approx(radius, abs=1e-12) and sg.hold_age_s == pytest.approx(hold, abs=1e-12)
            assert sg.base_radius_m == pytest.approx(radius - 2.0 * hold, abs=1e-12)
        held_poses += any(sg.hold_age_s > 0 for sg in pose.segments)
        assert pose.header.seq == k + 1 and pose.header.stamp_ns == now
    assert 50 < held_poses < 400


def test_a_frame_with_every_point_tracked_is_sent_as_protobuf_would_send_it():
    spec = {"a": {p: f"A_{p}" for p in BODY_POINTS}, "b": {"right_elbow": "E", "right_wrist": "W", "right_hand_tip": "H"}}
    builder = PoseBuilder(parse_body_map(spec), np.eye(4))
    rng = random.Random(5)
    names = [body for pts in spec.values() for body in pts.values()]
    st = Stamper("t")
    for k in range(20):
        bodies = {n: (rng.uniform(0.1, 2), rng.uniform(0.1, 2), rng.uniform(0.1, 2), 1.0, 0.0, 0.0, 0.0) for n in names}
        res = builder.update(TrackerFrame(bodies, 10**12 + k * 10**6, k + 1, k * 10**6), st)
        assert res.payload == res.pose.SerializeToString()          # byte for byte: no 0.0 is sent
        assert all(s.hold_age_s == 0 and s.radius_m == s.base_radius_m for s in res.pose.segments)


def test_a_reused_message_stamped_for_hours_does_not_grow_the_process():
    import resource

    # protobuf (upb) gives every string set on a message new memory in the message's arena, kept
    # until the message is freed: the adapter's one header, stamped per frame, grew 16 bytes a
    # frame (20 MB an hour at 360 Hz) while the source id was set each time
    msg, st = pb.HumanPose(), Stamper("mocap/natnet")
    st.stamp(msg, 1)
    before_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for k in range(400_000):                    # 18 minutes at 360 Hz
        st.stamp(msg, k)
    grown_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before_kb
    assert grown_kb < 2000, f"{grown_kb} kB for 400,000 stamps"
    assert msg.header.source_id == "mocap/natnet" and msg.header.seq == 400_001

"""The published pose of the arm sources (sim, replay, scripted): forearm and hand in the base frame.

``settings`` is a ``cellguard_mocap.main.MocapSettings`` (its two radii, its person id).
"""

from __future__ import annotations

import numpy as np

from cellguard.runtime.messages import Stamper, set_vec3
from cellguard.v1 import messages_pb2 as pb


def segments_in_base(markers, base_from_mocap: np.ndarray, settings):
    """(name, a, b, radius_m) of the forearm and hand; points in the base frame."""
    pts = np.stack([markers.elbow, markers.wrist, markers.hand_tip])
    pts = pts @ base_from_mocap[:3, :3].T + base_from_mocap[:3, 3]
    return [("forearm", pts[0], pts[1], settings.forearm_radius_m),
            ("hand", pts[1], pts[2], settings.hand_radius_m)]


def build_pose(markers, base_from_mocap, settings, stamper: Stamper, stamp_ns: int) -> pb.HumanPose:
    msg = pb.HumanPose(person_id=settings.person_id)
    for name, a, b, radius in segments_in_base(markers, base_from_mocap, settings):
        seg = msg.segments.add(name=name, radius_m=radius, shape=pb.Segment.CAPSULE)
        set_vec3(seg.a, a)
        set_vec3(seg.b, b)
    stamper.stamp(msg, stamp_ns)
    return msg

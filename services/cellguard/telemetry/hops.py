"""The hops of the safety loop and the sensing-to-actuation latency of one Actuation record.

One definition for the recorder's live metrics (``cellguard.telemetry.metrics``) and the report
recomputed from a recording (``cellguard.tools.report``).
"""

from __future__ import annotations

from cellguard.v1 import messages_pb2 as pb

# hop -> (stage, stamp) at its start, (stage, stamp) at its end; stamps from the Actuation's
# trace. "origin" is the human sample's stamp (origin_stamp_ns). Consecutive hops share their
# boundaries, so the hops of one record add up to its sensing-to-actuation latency.
HOPS = {
    "mocap": (("origin", ""), ("mocap", "publish_ns")),
    "mocap_to_distance": (("mocap", "publish_ns"), ("distance", "receive_ns")),
    "distance_compute": (("distance", "receive_ns"), ("distance", "publish_ns")),
    "distance_to_governor": (("distance", "publish_ns"), ("governor", "receive_ns")),
    "governor_compute": (("governor", "receive_ns"), ("governor", "publish_ns")),
    "governor_to_gateway": (("governor", "publish_ns"), ("gateway", "receive_ns")),
    "gateway_write": (("gateway", "receive_ns"), ("gateway", "publish_ns")),
}
TOTAL = "total"


def sensing_to_actuation_ms(actuation: pb.Actuation) -> float | None:
    """Latency of one actuation record, or None when it does not measure one.

    Measured for the first write of each governor command (``fresh``) whose separation was
    recomputed because of a new human sample: from that sample's ``stamp_ns`` (sensing) to
    ``actuated_stamp_ns`` (right after the bytes were written to the controller).
    """
    if not actuation.fresh or actuation.trigger != pb.Separation.HUMAN or actuation.origin_stamp_ns <= 0:
        return None
    return (actuation.actuated_stamp_ns - actuation.origin_stamp_ns) * 1e-6


def hops_ms(actuation: pb.Actuation) -> dict[str, float] | None:
    """The hops of one measuring actuation record (ms), or None if it measures none or its
    trace lacks a stage. Keys: ``HOPS`` and ``total``."""
    if sensing_to_actuation_ms(actuation) is None:
        return None
    stamps = {"origin": {"": actuation.origin_stamp_ns}}
    for t in actuation.trace:
        if t.stage not in stamps:
            stamps[t.stage] = {"receive_ns": t.receive_ns, "publish_ns": t.publish_ns}
    out = {}
    try:
        for hop, ((s0, f0), (s1, f1)) in HOPS.items():
            out[hop] = (stamps[s1][f1] - stamps[s0][f0]) * 1e-6
    except KeyError:
        return None
    out[TOTAL] = (actuation.actuated_stamp_ns - actuation.origin_stamp_ns) * 1e-6
    return out

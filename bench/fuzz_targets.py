"""Fuzz targets: the cell's parsers and gates, each as one ``check(data) -> outcome`` function.

Used by the coverage-guided fuzz benchmark (``bench/bench_fuzz.py`` runs them under atheris,
libFuzzer for Python) and by the regression tests (``tests/test_fuzz_corpus.py`` replays the
committed corpus through them). A check never lets an exception out except ``AssertionError``
for a broken safety property (the fuzzer's crash); any other exception escaping is a crash too.
The outcome names how the input was answered: ``valid`` or ``refused:<why>``, so every bad input
is counted and its safe outcome is known.

Targets:
- ``wire``: ``cellguard.runtime.wire.FrameParser`` as the gateway runs it (JOINT_POSITION expected) and
  as the controller emulator runs it (speed frames expected), fed in fuzzer-chosen chunks.
  Properties: never raises; each frame returned is byte-exact in the input and in range; no
  error is counted exactly when the input is whole valid or skippable frames; once broken, it
  returns nothing.
- ``protobuf``: ``cellguard.runtime.messages.decode`` for every stream's message type (the first byte
  picks the stream), then the consumer's own checks where a decision follows: a separation
  through the governor (``on_separation``: any command above 0 % needs a valid, fresh, finite
  separation) and a joint sample through the joints service's checker (finite, in limits).
- ``gate``: the gateway's command gate (``CommandGate.accept``) on speed-command payloads; the
  first byte can re-seal the CRC, set the source and put the stamp near now, so mutations reach
  the checks behind the CRC. Properties: an accepted command passes the CRC, comes from the
  governor, has a sequence above the last, a stamp within the age limit and values in range;
  everything else is refused with MessageError (and the gateway writes stop for it).
"""

from __future__ import annotations

import math
import struct
import time
from functools import lru_cache

from cellguard.runtime import wire
from cellguard.runtime.bus import Received
from cellguard.runtime.messages import MessageError, check_speed_command, decode, seal_speed_command
from cellguard.runtime.streams import STREAM_TYPES, encoding_for, key
from cellguard.v1 import messages_pb2 as pb

TARGETS = ("wire", "protobuf", "gate")

# The streams whose decoders are fuzzed (families by one member each).
FUZZED_STREAMS = tuple(s + "governor" if s.endswith("/") else s for s in STREAM_TYPES)


# ----------------------------------------------------------------- wire

PARSER_ROLES = (("gateway", (wire.MSG_JOINT_POSITION, wire.MSG_CONTROLLER_STATUS)), ("controller", (wire.MSG_SPEED,)))


def _frame_ok(frame) -> bool:
    if isinstance(frame, wire.JointPositionFrame):
        return all(math.isfinite(p) for p in frame.positions_rad)
    if isinstance(frame, wire.ControllerStatusFrame):
        return (frame.applied_override_percent == wire.APPLIED_NONE or 0.0 <= frame.applied_override_percent <= 100.0) \
            and 0.0 <= frame.commanded_override_percent <= 100.0 and frame.program_state in wire.PROGRAM_STATES \
            and frame.held in wire.TRI_STATES and frame.settled in wire.TRI_STATES
    return (0.0 <= frame.override_percent <= 100.0 and frame.mode in wire.MODES
            and wire.VALID_FOR_MIN_MS <= frame.valid_for_ms <= wire.VALID_FOR_MAX_MS)


def check_wire(data: bytes) -> str:
    """Control bytes: [role, n_cuts, cut...], then the stream."""
    if len(data) < 2:
        return "refused:short-input"
    role, expected = PARSER_ROLES[data[0] % len(PARSER_ROLES)]
    n_cuts = data[1] % 8
    cuts_raw, stream = data[2:2 + n_cuts], data[2 + n_cuts:]
    cuts = sorted({min(len(stream), int(c) * 3) for c in cuts_raw} | {0, len(stream)})
    parser = wire.FrameParser(expected_types=expected)
    frames = []
    for a, b in zip(cuts, cuts[1:]):
        was_broken = parser.broken
        got = parser.feed(stream[a:b])
        assert not (was_broken and got), "a broken parser returned frames"
        frames += got
    parser.finish()
    # Every frame returned is in range and is exactly the bytes it came from.
    offset_hits = 0
    for f in frames:
        assert _frame_ok(f), f"out-of-range frame returned: {f}"
        encoded = wire.encode(f)
        assert encoded in stream, f"frame {f} is not byte-exact in the input"
        offset_hits += len(encoded)
    skipped_bytes = sum((wire.FRAME_LENGTH_BY_TYPE.get(t, 0) + 4) * n for t, n in parser.skipped.items())
    whole = offset_hits + skipped_bytes == len(stream)
    if parser.error_count == 0:
        assert whole, "bytes neither returned, skipped nor counted as an error"
    events = parser.drain_events()
    for event in events:
        assert event.kind in set(wire.ErrorKind) and event.message
    if parser.error_count:
        assert events, "errors counted without a message"
        return f"refused:{role}:{events[0].kind}"       # the first error met
    return f"valid:{role}"


# ----------------------------------------------------------------- protobuf decoders


@lru_cache(maxsize=1)
def _joint_checker():
    from cellguard.core.robot_model import load_robot_model
    from cellguard_joints.main import JointChecker, JointsSettings

    chain = load_robot_model(None).chain
    return JointChecker(chain.lower_rad, chain.upper_rad, JointsSettings().limit_tolerance_rad)


@lru_cache(maxsize=1)
def _running_governor():
    """A governor that has run on valid separations until it commands RUN (its restart hold
    passed), and the time of its last decision: each fuzzed separation meets a moving robot."""
    from cellguard.runtime.messages import Stamper
    from cellguard_governor.governor import Governor
    from cellguard_governor.settings import GovernorSettings

    gov = Governor(GovernorSettings())
    st = Stamper("distance")
    now = 1_700_000_000_000_000_000
    for _ in range(400):
        now += 2_000_000
        sep = pb.Separation(valid=True, distance_m=1.0, trigger=pb.Separation.HUMAN, human_stamp_ns=now)
        st.stamp(sep, now)
        cmd = gov.on_separation(sep, now)
    assert cmd.mode == pb.SpeedCommand.RUN and cmd.override_percent == 100.0, (gov.state, gov.reason)
    return gov, now, st.seq


def _governor_decision(sep: pb.Separation, flags: int) -> str:
    """The running governor's decision on the separation. flags bit 0: stamp it 0-15 ms
    before the decision (bits 4-7), else as it came; bit 1: the next sequence from the
    distance service, else as it came. Any override above 0 must be allowed by the law at a
    valid, fresh, finite separation."""
    import copy

    from cellguard.core.speed_law import lasota_override_percent

    base, last_ns, last_seq = _running_governor()
    gov = copy.deepcopy(base)
    now = last_ns + 2_000_000
    if flags & 1:
        sep.header.stamp_ns = now - (flags >> 4) * 1_000_000
    if flags & 2:
        sep.header.source_id, sep.header.seq = "distance", last_seq + 1
    cmd = gov.on_separation(sep, now)
    settings = gov.settings
    assert cmd.mode in (pb.SpeedCommand.RUN, pb.SpeedCommand.STOP)
    assert math.isfinite(cmd.override_percent) and 0.0 <= cmd.override_percent <= 100.0, cmd.override_percent
    if cmd.override_percent > 0:
        age_s = (now - sep.header.stamp_ns) * 1e-9
        assert sep.valid, "the robot may move on an invalid separation"
        assert math.isfinite(sep.distance_m) and sep.distance_m > settings.d_stop_m, sep.distance_m
        assert not sep.penetrating, "the robot may move while the person is inside its geometry"
        assert -settings.clock_tolerance_s <= age_s <= settings.separation_age_limit_s, age_s
        allowed = lasota_override_percent(sep.distance_m, settings.lasota())
        assert cmd.override_percent <= allowed + 1e-9, (cmd.override_percent, allowed)
    if gov.state == "FAULT":
        return f"refused:governor-{gov.fault}"
    return f"valid:governor-{gov.state}"


def check_protobuf(data: bytes) -> str:
    """Control bytes: [stream, flags], then the payload."""
    if len(data) < 2:
        return "refused:short-input"
    stream = FUZZED_STREAMS[data[0] % len(FUZZED_STREAMS)]
    flags, payload = data[1], data[2:]
    cls = STREAM_TYPES.get(stream) or STREAM_TYPES[stream.rsplit("/", 1)[0] + "/"]
    source = key("cell1", "irb120", stream)
    try:
        msg = decode(stream, payload, source=source, encoding=encoding_for(cls))
    except MessageError as exc:
        assert exc.source == source and str(exc).startswith(source), "the error does not name its source"
        return f"refused:decode-{stream}"
    if stream == "separation":
        return _governor_decision(msg, flags)
    if stream == "joints/raw":
        import numpy as np

        try:
            q = _joint_checker_fresh().check(msg, source=source)
        except MessageError:
            return "refused:joints-check"
        assert np.all(np.isfinite(q)), "non-finite joints accepted"
        return "valid:joints"
    return f"valid:decoded-{stream.split('/')[0]}"


def _joint_checker_fresh():
    """The joints service's checker with no sequence history (each input stands alone)."""
    checker = _joint_checker()
    checker.last_controller_seq = None
    return checker


# ----------------------------------------------------------------- the gateway's command gate

GATE_KEY = key("cell1", "irb120", "speed_cmd")
GATE_ENCODING = encoding_for(pb.SpeedCommand)


def check_gate(data: bytes) -> str:
    """Control bytes: [flags, last_seq (u32 LE), stamp offset ms (i8)], then the payload.
    flags bit 0: re-seal the CRC after the edits; bit 1: source := governor; bit 2: stamp := now
    + offset; bit 3: wrong encoding."""
    from cellguard_abb_gateway.main import CommandGate

    if len(data) < 6:
        return "refused:short-input"
    flags = data[0]
    (last_seq,) = struct.unpack_from("<I", data, 1)
    (offset_ms,) = struct.unpack_from("<b", data, 5)
    payload = data[6:]
    now = time.time_ns()
    if flags & 0b0110 or flags & 1:
        cmd = pb.SpeedCommand()
        try:
            cmd.ParseFromString(payload)
        except Exception:       # noqa: BLE001 - left as it is: the gate must refuse it
            cmd = None
        if cmd is not None:
            if flags & 2:
                cmd.header.source_id = "governor"
            if flags & 4:
                cmd.header.stamp_ns = now + offset_ms * 1_000_000
            if flags & 1:
                seal_speed_command(cmd)
            payload = cmd.SerializeToString()
    gate = CommandGate("governor", max_delay_s=0.05)
    gate.last_seq = last_seq
    encoding = "application/protobuf;cellguard.v1.Health" if flags & 8 else GATE_ENCODING
    try:
        accepted = gate.accept(Received(payload, now, GATE_KEY, encoding), now=now, dropped_total=0)
    except MessageError as exc:
        assert exc.source == GATE_KEY
        return "refused:gate-" + _gate_reason(str(exc))
    # Accepted: every black-channel check holds.
    check_speed_command(accepted, source=GATE_KEY)        # CRC and values (raises if not)
    assert accepted.header.source_id == "governor"
    assert accepted.header.seq > last_seq, (accepted.header.seq, last_seq)
    age_s = (now - accepted.header.stamp_ns) * 1e-9
    assert -0.02 <= age_s <= 0.05, age_s
    return "valid:gate-" + ("stop" if accepted.mode == pb.SpeedCommand.STOP else "run")


def _gate_reason(message: str) -> str:
    for word in ("CRC", "malformed", "unexpected message type", "without a valid header", "only 'governor'",
                 "repeats or goes back", "lost on the way", "delayed", "future", "override_percent", "mode"):
        if word in message:
            return word.split()[0].strip("'").lower().replace(" ", "-")
    return "other"


CHECKS = {"wire": check_wire, "protobuf": check_protobuf, "gate": check_gate}


# ----------------------------------------------------------------- seeds


def seed_inputs() -> dict[str, list[bytes]]:
    """Valid inputs for each target (the corpus's start): frames from proto/wire_vectors.json,
    one well-formed message of every stream type, sealed governor commands."""
    import json
    from pathlib import Path

    from cellguard.runtime.messages import Stamper

    vectors = json.loads((Path(__file__).resolve().parents[1] / "proto" / "wire_vectors.json").read_text())
    seeds: dict[str, list[bytes]] = {t: [] for t in TARGETS}
    for v in vectors["valid"]:
        role = 0 if v["msg_type"] in (wire.MSG_JOINT_POSITION, wire.MSG_CONTROLLER_STATUS) else 1
        seeds["wire"].append(bytes([role, 0]) + bytes.fromhex(v["hex"]) * 3)
        seeds["wire"].append(bytes([role, 3, 5, 11, 40]) + bytes.fromhex(v["hex"]) * 2)
    st = Stamper("governor")
    samples = {
        "human": pb.HumanPose(segments=[pb.Segment(name="forearm", radius_m=0.05)]),
        "joints/raw": pb.JointSample(positions_rad=[0.0] * 6, controller_seq=7),
        "controller_status": pb.ControllerStatus(acknowledged=True, applied_override_percent=50.0,
                                                 commanded_override_percent=50.0,
                                                 program_state=pb.ControllerStatus.PROGRAM_RUNNING),
        "robot_state": pb.RobotState(positions_rad=[0.0] * 6, velocities_rad_s=[0.0] * 6),
        "separation": pb.Separation(valid=True, distance_m=0.8, trigger=pb.Separation.HUMAN),
        "speed_cmd": pb.SpeedCommand(override_percent=100.0, mode=pb.SpeedCommand.RUN),
        "actuation": pb.Actuation(override_percent=50.0),
        "health/governor": pb.Health(service="governor", state="OK"),
        "config/governor": pb.ServiceConfig(),
        "governor/reset": pb.ResetReply(accepted=True),
    }
    for i, stream in enumerate(FUZZED_STREAMS):
        msg = samples[stream]
        st.stamp(msg)
        seeds["protobuf"].append(bytes([i, 3]) + msg.SerializeToString())
    for flags in (0, 0b0111):
        cmd = pb.SpeedCommand(override_percent=80.0, mode=pb.SpeedCommand.RUN, distance_m=1.0, state="RUN")
        st.stamp(cmd)
        seal_speed_command(cmd)
        seeds["gate"].append(bytes([flags]) + struct.pack("<Ib", 0, -3) + cmd.SerializeToString())
    return seeds

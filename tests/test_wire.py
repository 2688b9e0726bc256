"""Codec and parser tests for cellguard.runtime.wire (pure logic, no sockets)."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import pytest

from cellguard.runtime import wire
from cellguard.runtime.wire import (
    ErrorKind,
    FrameParser,
    JointPositionFrame,
    SpeedFrame,
    WireValueError,
    encode,
    encode_joint_position,
    encode_speed,
)

VECTORS_PATH = Path(__file__).resolve().parents[1] / "proto" / "wire_vectors.json"
VECTORS = json.loads(VECTORS_PATH.read_text())


def _frame_from_fields(vector: dict) -> wire.Frame:
    fields = vector["fields"]
    if vector["msg_type"] == wire.MSG_JOINT_POSITION:
        return JointPositionFrame(seq=fields["seq"], positions_rad=tuple(fields["positions_rad"]))
    if vector["msg_type"] == wire.MSG_CONTROLLER_STATUS:
        return wire.ControllerStatusFrame(**fields)
    return SpeedFrame(**fields)


# ----------------------------------------------------------------- constants


def test_contract_constants() -> None:
    assert wire.MSG_JOINT_POSITION == 10
    assert wire.MSG_SPEED == 1310
    assert wire.COMM_TOPIC == 1
    assert wire.REPLY_OK == 0
    assert wire.N_JOINT_SLOTS == 10
    assert wire.JOINT_POSITION_LENGTH == 56
    assert wire.SPEED_LENGTH == 28
    assert wire.JOINT_POSITION_FRAME_SIZE == 60
    assert wire.SPEED_FRAME_SIZE == 32
    assert (wire.MODE_RUN, wire.MODE_STOP) == (0, 1)
    assert wire.FRAME_LENGTH_BY_TYPE[wire.MSG_STATUS] == 40
    assert wire.MSG_CONTROLLER_STATUS == 1311
    assert wire.CONTROLLER_STATUS_LENGTH == 36 and wire.CONTROLLER_STATUS_FRAME_SIZE == 40
    assert all(
        wire.MIN_FRAME_LENGTH <= n <= wire.MAX_FRAME_LENGTH
        for n in wire.FRAME_LENGTH_BY_TYPE.values()
    )


# ----------------------------------------------------------------- byte vectors


@pytest.mark.parametrize("vector", VECTORS["valid"], ids=lambda v: v["name"])
def test_vector_encodes_byte_exact(vector: dict) -> None:
    frame = _frame_from_fields(vector)
    assert encode(frame).hex() == vector["hex"]


@pytest.mark.parametrize("vector", VECTORS["valid"], ids=lambda v: v["name"])
def test_vector_decodes_to_fields(vector: dict) -> None:
    parser = FrameParser(expected_types=[wire.MSG_JOINT_POSITION, wire.MSG_SPEED, wire.MSG_CONTROLLER_STATUS])
    frames = parser.feed(bytes.fromhex(vector["hex"]))
    assert frames == [_frame_from_fields(vector)]
    assert parser.error_count == 0
    assert parser.buffered_bytes == 0


@pytest.mark.parametrize("vector", VECTORS["skipped"], ids=lambda v: v["name"])
def test_vector_skipped_without_error(vector: dict) -> None:
    parser = FrameParser(expected_types=[wire.MSG_JOINT_POSITION])
    assert parser.feed(bytes.fromhex(vector["hex"])) == []
    assert parser.error_count == 0
    assert parser.skipped[vector["msg_type"]] == 1
    assert not parser.broken


@pytest.mark.parametrize("vector", VECTORS["invalid"], ids=lambda v: v["name"])
def test_vector_invalid_counts_its_error(vector: dict) -> None:
    parser = FrameParser(expected_types=[wire.MSG_JOINT_POSITION, wire.MSG_SPEED, wire.MSG_CONTROLLER_STATUS])
    assert parser.feed(bytes.fromhex(vector["hex"])) == []
    assert parser.errors[vector["error"]] == 1
    assert parser.error_count == 1
    assert parser.broken is vector["broken"]
    events = parser.drain_events()
    assert [e.kind for e in events] == [vector["error"]]
    assert events[0].message
    assert parser.drain_events() == []


def test_vectors_cover_both_directions_and_all_error_kinds() -> None:
    directions = {v["direction"] for v in VECTORS["valid"]}
    assert directions == {"controller_to_pc", "pc_to_controller"}
    kinds = {v["error"] for v in VECTORS["invalid"]}
    assert kinds >= {"bad_length", "unknown_type", "bad_comm_type", "bad_reply_code", "bad_value"}


def test_joint_layout_offsets() -> None:
    frame = JointPositionFrame.from_joints(0x01020304, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    data = encode_joint_position(frame)
    assert struct.unpack_from("<iiii", data, 0) == (56, 10, 1, 0)
    assert struct.unpack_from("<i", data, 16) == (0x01020304,)
    for slot in range(10):
        expected = float(slot + 1) if slot < 6 else 0.0
        assert struct.unpack_from("<f", data, 20 + 4 * slot) == (expected,)


def test_speed_layout_offsets() -> None:
    data = encode_speed(SpeedFrame(seq=9, override_percent=25.0, mode=wire.MODE_STOP, valid_for_ms=30))
    assert len(data) == 32
    assert struct.unpack_from("<iiii", data, 0) == (28, 1310, 1, 0)
    assert struct.unpack_from("<i", data, 16) == (9,)
    assert struct.unpack_from("<f", data, 20) == (25.0,)
    assert struct.unpack_from("<i", data, 24) == (1,)
    assert struct.unpack_from("<i", data, 28) == (30,)


# ----------------------------------------------------------------- frame validation


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(seq=1, override_percent=math.nan),
        dict(seq=1, override_percent=100.01),
        dict(seq=1, override_percent=-0.5),
        dict(seq=1, override_percent=math.inf),
        dict(seq=1, override_percent=50.0, mode=2),
        dict(seq=1, override_percent=50.0, valid_for_ms=0),
        dict(seq=1, override_percent=50.0, valid_for_ms=1001),
        dict(seq=2**31, override_percent=50.0),
        dict(seq=1.5, override_percent=50.0),
    ],
)
def test_speed_frame_rejects_bad_values(kwargs: dict) -> None:
    with pytest.raises(WireValueError):
        SpeedFrame(**kwargs)


def test_joint_frame_rejects_bad_values() -> None:
    with pytest.raises(WireValueError):
        JointPositionFrame(seq=0, positions_rad=(0.0,) * 6)
    with pytest.raises(WireValueError):
        JointPositionFrame.from_joints(0, [math.nan])
    with pytest.raises(WireValueError):
        JointPositionFrame.from_joints(0, [1e39])  # overflows float32
    with pytest.raises(WireValueError):
        JointPositionFrame.from_joints(0, [0.0] * 11)


def test_frames_are_frozen_and_float32_rounded() -> None:
    frame = JointPositionFrame.from_joints(3, [0.1] * 6)
    with pytest.raises(AttributeError):
        frame.seq = 4  # type: ignore[misc]
    assert frame.joints_rad == (struct.unpack("<f", struct.pack("<f", 0.1))[0],) * 6
    # float32 rounding at construction makes decode(encode(f)) == f exactly
    assert FrameParser().feed(encode(frame)) == [frame]
    speed = SpeedFrame(seq=1, override_percent=33.3)
    assert FrameParser().feed(encode(speed)) == [speed]


def test_sequence_rule() -> None:
    assert wire.sequence_is_newer(None, -5)
    assert wire.sequence_is_newer(4, 5)
    assert not wire.sequence_is_newer(5, 5)
    assert not wire.sequence_is_newer(5, 4)


def test_sequence_wraps_to_zero_and_stays_newer() -> None:
    """Past 2^31 frames (49.7 days at 500 frames/s) the sequence wraps to 0 and is still
    taken as newer; an old number seen after the wrap is still refused."""
    top = wire.INT32_MAX
    assert wire.next_sequence(top - 1) == top and wire.next_sequence(top) == 0
    seq, last = top - 3, None
    for _ in range(8):            # top-3 .. top, 0 .. 3: every one newer than the one before
        assert wire.sequence_is_newer(last, seq), (last, seq)
        last, seq = seq, wire.next_sequence(seq)
    assert not wire.sequence_is_newer(3, top)        # from before the wrap: a repeat, refused
    assert not wire.sequence_is_newer(3, top - 1)
    assert wire.sequence_is_newer(top, 5)             # frames lost across the wrap: newer
    assert not wire.sequence_is_newer(10, 10 + wire.SEQ_WINDOW)  # half the circle ahead: refused
    frame = wire.SpeedFrame(seq=wire.next_sequence(top), override_percent=50.0)
    assert wire.FrameParser().feed(wire.encode(frame)) == [frame]


# ----------------------------------------------------------------- reassembly


def _stream() -> tuple[bytes, list[wire.Frame]]:
    frames: list[wire.Frame] = [
        JointPositionFrame.from_joints(1, [0.5, -0.5, 0.25, 0.0, 1.0, -2.0]),
        SpeedFrame(seq=1, override_percent=80.0),
        SpeedFrame(seq=2, override_percent=0.0, mode=wire.MODE_STOP, valid_for_ms=20),
        JointPositionFrame.from_joints(2, [0.0] * 6),
    ]
    return b"".join(encode(f) for f in frames), frames


def test_every_split_point_of_two_frames() -> None:
    data, frames = _stream()
    for split in range(len(data) + 1):
        parser = FrameParser()
        got = parser.feed(data[:split]) + parser.feed(data[split:])
        assert got == frames, split
        assert parser.error_count == 0
        assert parser.buffered_bytes == 0


def test_every_pair_of_split_points() -> None:
    data, frames = _stream()
    first = data[: wire.JOINT_POSITION_FRAME_SIZE + wire.SPEED_FRAME_SIZE]
    for i in range(len(first) + 1):
        for j in range(i, len(first) + 1):
            parser = FrameParser()
            got = parser.feed(first[:i]) + parser.feed(first[i:j]) + parser.feed(first[j:])
            assert got == frames[:2], (i, j)


def test_byte_at_a_time() -> None:
    data, frames = _stream()
    parser = FrameParser()
    got: list[wire.Frame] = []
    for k in range(len(data)):
        got += parser.feed(data[k : k + 1])
    assert got == frames
    assert parser.frames_ok == len(frames)


def test_merged_frames_in_one_read() -> None:
    data, frames = _stream()
    parser = FrameParser()
    assert parser.feed(data * 3) == frames * 3
    assert parser.error_count == 0


def test_expected_types_filter() -> None:
    data, frames = _stream()
    parser = FrameParser(expected_types=[wire.MSG_SPEED])
    got = parser.feed(data)
    assert got == [f for f in frames if isinstance(f, SpeedFrame)]
    assert parser.errors[ErrorKind.UNKNOWN_TYPE] == 2  # joint frames are not expected here
    assert not parser.broken


def test_abb_driver_stream_joint_and_status() -> None:
    """A stock abb_driver state server sends JOINT_POSITION (seq 0) then STATUS at 10 Hz."""
    status = bytes.fromhex(VECTORS["skipped"][0]["hex"])
    joint = bytes.fromhex(
        next(v for v in VECTORS["valid"] if v["name"] == "abb_driver_state_server_joint")["hex"]
    )
    parser = FrameParser(expected_types=[wire.MSG_JOINT_POSITION])
    got = parser.feed((joint + status) * 5)
    assert len(got) == 5 and all(isinstance(f, JointPositionFrame) and f.seq == 0 for f in got)
    assert parser.error_count == 0
    assert parser.skipped[wire.MSG_STATUS] == 5


def test_recoverable_error_keeps_stream_in_sync() -> None:
    good = encode(SpeedFrame(seq=1, override_percent=10.0))
    bad = bytearray(good)
    struct.pack_into("<f", bad, 20, math.nan)
    parser = FrameParser()
    assert parser.feed(bytes(bad) + good) == [SpeedFrame(seq=1, override_percent=10.0)]
    assert parser.errors == {ErrorKind.BAD_VALUE: 1}


def test_broken_parser_ignores_everything_after() -> None:
    good = encode(SpeedFrame(seq=1, override_percent=10.0))
    parser = FrameParser()
    assert parser.feed(good + b"\x00\x00\x00\x00" + good) == [SpeedFrame(seq=1, override_percent=10.0)]
    assert parser.broken
    assert parser.feed(good) == []
    assert parser.errors[ErrorKind.BAD_LENGTH] == 1
    assert parser.errors[ErrorKind.AFTER_BROKEN] == 1
    kinds = [e.kind for e in parser.drain_events()]
    assert kinds == [ErrorKind.BAD_LENGTH, ErrorKind.AFTER_BROKEN]


def test_finish_reports_truncated_frame() -> None:
    data = encode(SpeedFrame(seq=1, override_percent=10.0))
    parser = FrameParser()
    assert parser.feed(data[:-1]) == []
    assert parser.error_count == 0
    parser.finish()
    assert parser.errors[ErrorKind.TRUNCATED] == 1
    clean = FrameParser()
    clean.feed(data)
    clean.finish()
    assert clean.error_count == 0


def test_non_bytes_input_does_not_raise() -> None:
    parser = FrameParser()
    assert parser.feed(12345) == []  # type: ignore[arg-type]
    assert parser.feed(None) == []  # type: ignore[arg-type]
    assert parser.error_count == 2


def test_constructor_rejects_undecodable_expected_type() -> None:
    with pytest.raises(WireValueError, match="decodable"):
        FrameParser(expected_types=[wire.MSG_STATUS])


def test_event_queue_is_bounded() -> None:
    bad = bytearray(encode(SpeedFrame(seq=1, override_percent=10.0)))
    struct.pack_into("<i", bad, 24, 7)
    parser = FrameParser()
    parser.feed(bytes(bad) * 1000)
    assert parser.errors[ErrorKind.BAD_VALUE] == 1000
    events = parser.drain_events()
    assert len(events) <= 300
    assert "more events" in events[-1].message


def test_layouts_are_contiguous_and_match_sizes() -> None:
    for layout, size in ((wire.JOINT_POSITION_LAYOUT, 60), (wire.SPEED_LAYOUT, 32),
                         (wire.CONTROLLER_STATUS_LAYOUT, 40)):
        offsets = [f.offset for f in layout]
        assert offsets == list(range(0, size, 4))
        assert {f.kind for f in layout} <= {"int32", "float32"}
    assert [f.name for f in wire.SPEED_LAYOUT[4:]] == ["seq", "override_percent", "mode", "valid_for_ms"]


def _wire_md_table(title_start: str) -> list[tuple[int, str, str]]:
    text = (Path(__file__).resolve().parents[1] / "proto" / "WIRE.md").read_text()
    section = text.split("## " + title_start, 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[0].isdigit():
            rows.append((int(cells[0]), cells[1], cells[2]))
    return rows


@pytest.mark.parametrize(
    "title,layout",
    [("Controller → PC: JOINT_POSITION", wire.JOINT_POSITION_LAYOUT),
     ("PC → controller: speed", wire.SPEED_LAYOUT),
     ("Controller → PC: controller status", wire.CONTROLLER_STATUS_LAYOUT),
     ("Frame header", wire.HEADER_LAYOUT)],
)
def test_wire_md_tables_match_layout(title: str, layout) -> None:
    assert _wire_md_table(title) == [(f.offset, f.kind, f.name) for f in layout]


@pytest.mark.slow
def test_bench_nagle_off_beats_nagle_on() -> None:
    """The effect the paper reports, on loopback with the controller's traffic pattern."""
    from bench.bench_wire import Variant, run_variant

    off = run_variant(Variant("off", nodelay=True, split_writes=False), duration_s=1.0)
    on = run_variant(Variant("on", nodelay=False, split_writes=False), duration_s=1.0)
    assert off["parser_errors"] == {} and on["parser_errors"] == {}
    assert off["sense_to_command_ms"]["n"] > 100
    assert on["sense_to_command_ms"]["median"] > 3 * off["sense_to_command_ms"]["median"]


def test_controller_status_rejects_bad_values() -> None:
    ok = dict(seq=1, applied_override_percent=10.0, commanded_override_percent=10.0)
    wire.ControllerStatusFrame(**ok)
    wire.ControllerStatusFrame(**{**ok, "applied_override_percent": wire.APPLIED_NONE})
    for bad in ({"applied_override_percent": -0.5}, {"applied_override_percent": float("nan")},
                {"commanded_override_percent": 101.0}, {"program_state": 4}, {"held": 2}, {"settled": -2}):
        with pytest.raises(WireValueError):
            wire.ControllerStatusFrame(**{**ok, **bad})


def test_old_parser_skips_controller_status_in_sync() -> None:
    """A gateway that does not expect the status frame steps over it (unknown_type, in sync)."""
    status = wire.encode(wire.ControllerStatusFrame(3, 20.0, 20.0, wire.PROGRAM_RUNNING, 0, 1))
    joint = wire.encode(JointPositionFrame.from_joints(4, [0.1] * 6))
    parser = FrameParser(expected_types=[wire.MSG_JOINT_POSITION])
    assert [f.seq for f in parser.feed(status + joint)] == [4]
    assert parser.errors["unknown_type"] == 1 and not parser.broken

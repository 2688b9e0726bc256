"""Property-based tests: the parser never raises, and every malformed input counts an error."""

from __future__ import annotations

import struct

from hypothesis import HealthCheck, assume, given, settings, strategies as st

from cellguard.runtime import wire
from cellguard.runtime.wire import ErrorKind, FrameParser, JointPositionFrame, SpeedFrame, encode

SETTINGS = settings(max_examples=400, derandomize=True, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])

finite32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
int32 = st.integers(min_value=wire.INT32_MIN, max_value=wire.INT32_MAX)

joint_frames = st.builds(
    JointPositionFrame,
    seq=int32,
    positions_rad=st.tuples(*[finite32] * wire.N_JOINT_SLOTS),
)
speed_frames = st.builds(
    SpeedFrame,
    seq=int32,
    override_percent=st.floats(min_value=0.0, max_value=100.0, width=32),
    mode=st.sampled_from(sorted(wire.MODES)),
    valid_for_ms=st.integers(min_value=wire.VALID_FOR_MIN_MS, max_value=wire.VALID_FOR_MAX_MS),
)
frames = st.lists(st.one_of(joint_frames, speed_frames), min_size=1, max_size=8)


def _feed_in_chunks(parser: FrameParser, data: bytes, cuts: list[int]) -> list[wire.Frame]:
    points = sorted({min(c, len(data)) for c in cuts} | {0, len(data)})
    out: list[wire.Frame] = []
    for a, b in zip(points, points[1:]):
        out += parser.feed(data[a:b])
    return out


@SETTINGS
@given(frames, st.lists(st.integers(min_value=0, max_value=2000), max_size=10))
def test_valid_stream_roundtrips_for_any_chunking(fs: list[wire.Frame], cuts: list[int]) -> None:
    data = b"".join(encode(f) for f in fs)
    parser = FrameParser()
    assert _feed_in_chunks(parser, data, cuts) == fs
    parser.finish()
    assert parser.error_count == 0


@SETTINGS
@given(st.binary(max_size=600), st.lists(st.integers(min_value=0, max_value=600), max_size=8))
def test_random_bytes_never_raise_and_clean_means_valid(data: bytes, cuts: list[int]) -> None:
    parser = FrameParser()
    got = _feed_in_chunks(parser, data, cuts)
    parser.finish()
    if parser.error_count == 0:
        # No error is only possible if the input was a whole number of valid/skippable frames.
        assert parser.buffered_bytes == 0
        assert sum(len(encode(f)) for f in got) + sum(
            (wire.FRAME_LENGTH_BY_TYPE[t] + 4) * n for t, n in parser.skipped.items()
        ) == len(data)
    for event in parser.drain_events():
        assert event.kind in set(ErrorKind) and event.message


@SETTINGS
@given(frames, st.data())
def test_truncated_stream_counts_an_error(fs: list[wire.Frame], data: st.DataObject) -> None:
    stream = b"".join(encode(f) for f in fs)
    boundaries = set()
    offset = 0
    for f in fs:
        offset += len(encode(f))
        boundaries.add(offset)
    cut = data.draw(st.integers(min_value=1, max_value=len(stream) - 1))
    assume(cut not in boundaries)
    parser = FrameParser()
    parser.feed(stream[:cut])
    parser.finish()
    assert parser.errors[ErrorKind.TRUNCATED] == 1


@SETTINGS
@given(frames, st.integers(min_value=wire.MAX_FRAME_LENGTH + 1, max_value=wire.INT32_MAX),
       st.binary(max_size=64))
def test_oversized_length_breaks(fs: list[wire.Frame], length: int, tail: bytes) -> None:
    stream = b"".join(encode(f) for f in fs) + struct.pack("<i", length) + tail
    parser = FrameParser()
    assert parser.feed(stream) == fs
    assert parser.broken
    assert parser.errors[ErrorKind.BAD_LENGTH] == 1


@SETTINGS
@given(st.integers(min_value=wire.INT32_MIN, max_value=wire.MIN_FRAME_LENGTH - 1), st.binary(max_size=64))
def test_undersized_length_breaks(length: int, tail: bytes) -> None:
    parser = FrameParser()
    assert parser.feed(struct.pack("<i", length) + tail) == []
    assert parser.broken and parser.errors[ErrorKind.BAD_LENGTH] == 1


@SETTINGS
@given(st.one_of(joint_frames, speed_frames), int32)
def test_wrong_type_counts_an_error(frame: wire.Frame, new_type: int) -> None:
    original = encode(frame)
    msg_type = struct.unpack_from("<i", original, 4)[0]
    assume(new_type != msg_type)
    data = bytearray(original)
    struct.pack_into("<i", data, 4, new_type)
    parser = FrameParser(skip_types=())
    assert parser.feed(bytes(data)) == []
    assert parser.error_count == 1
    if new_type in wire.FRAME_LENGTH_BY_TYPE:
        # a known type at the wrong length: desynchronised
        assert parser.broken == (wire.FRAME_LENGTH_BY_TYPE[new_type] != len(original) - 4)
    else:
        assert parser.errors[ErrorKind.UNKNOWN_TYPE] == 1 and not parser.broken


@SETTINGS
@given(st.one_of(joint_frames, speed_frames), st.integers(min_value=8, max_value=31), int32)
def test_corrupted_header_or_value_never_passes_silently(
    frame: wire.Frame, offset: int, value: int
) -> None:
    """Overwrite any 4-byte field from comm_type onwards; the frame either decodes to a valid
    frame of the same type or counts an error."""
    data = bytearray(encode(frame))
    struct.pack_into("<i", data, offset - offset % 4, value)
    parser = FrameParser()
    got = parser.feed(bytes(data))
    assert len(got) + parser.error_count == 1
    if got:
        assert type(got[0]) is type(frame) and encode(got[0]) == bytes(data)


@SETTINGS
@given(speed_frames, st.floats(width=32) | st.sampled_from([float("nan"), float("inf"), -1.0, 100.5]))
def test_override_out_of_range_is_bad_value(frame: SpeedFrame, override: float) -> None:
    assume(not (0.0 <= override <= 100.0))
    data = bytearray(encode(frame))
    struct.pack_into("<f", data, 20, override)
    parser = FrameParser()
    assert parser.feed(bytes(data)) == []
    assert parser.errors == {ErrorKind.BAD_VALUE: 1}


@SETTINGS
@given(st.lists(st.one_of(st.binary(max_size=40), st.none(), st.integers(), st.text(max_size=5)),
                max_size=10))
def test_any_python_object_never_raises(items: list) -> None:
    parser = FrameParser()
    for item in items:
        parser.feed(item)
    parser.finish()

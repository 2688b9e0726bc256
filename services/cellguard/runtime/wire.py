"""Controller wire protocol: the one place for its facts (see proto/WIRE.md).

ROS-Industrial ``simple_message`` framing, little-endian, over one TCP
connection per robot. The robot controller is the TCP server (as the
ROS-Industrial ``abb_driver``); the PC gateway is the client.

Every frame::

    offset  type     field
    0       int32    length       bytes after this field (12 + body size)
    4       int32    msg_type
    8       int32    comm_type    1 = topic
    12      int32    reply_code   0 (simple_message ReplyType INVALID = "not a reply")
    16      ...      body

Controller -> PC, ``MSG_JOINT_POSITION`` (10), body 44 bytes, length 56::

    16      int32    sequence
    20      float32  joint position slot 0..9, radians (6 used, rest 0)

PC -> controller, ``MSG_SPEED`` (1310, in simple_message's ABB vendor range), body 16 bytes,
length 28::

    16      int32    sequence        newer (mod 2^31) within one connection
    20      float32  override_percent 0..100
    24      int32    mode            0 run, 1 stop
    28      int32    valid_for_ms    the controller stops if no valid frame follows within this

The RAPID code (rapid/), the emulator (cellguard_emulator), the byte vectors
(proto/wire_vectors.json) and the static check (tests/test_rapid_static.py) are all
checked against the constants below.

Parsing is incremental (:class:`FrameParser`): TCP is a byte stream, so a read may hold
half a frame or several frames. The parser never raises on input; it counts errors by
kind and reports each as a :class:`ParserEvent`. A frame whose length field is impossible
for its type means the stream is desynchronised: the parser marks itself ``broken`` and
ignores everything after. **The caller must then close the connection and reconnect**;
nobody guesses frame boundaries.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from dataclasses import dataclass
from enum import StrEnum
from typing import Final, Iterable, NamedTuple

# --------------------------------------------------------------------------- constants

MSG_JOINT_POSITION: Final = 10
"""simple_message StandardMsgType JOINT_POSITION (also sent by an unmodified abb_driver)."""
MSG_JOINT_TRAJ_PT: Final = 11
MSG_STATUS: Final = 13
"""simple_message ROBOT_STATUS, sent by abb_driver's state server next to JOINT_POSITION."""
MSG_JOINT_TRAJ_PT_FULL: Final = 14
MSG_JOINT_FEEDBACK: Final = 15
MSG_SPEED: Final = 1310
"""cellguard speed command, in simple_message's ABB vendor range (1300-1399)."""
MSG_CONTROLLER_STATUS: Final = 1311
"""cellguard controller status: the override the motion task applied and the program state."""

COMM_TOPIC: Final = 1
REPLY_INVALID: Final = 0
"""reply_code of every topic frame: simple_message's ReplyType INVALID (0), i.e. "not a reply";
SUCCESS (1) and FAILURE (2) belong to service replies, which this protocol does not use."""
REPLY_OK: Final = REPLY_INVALID
"""The first spelling of REPLY_INVALID (kept for callers; RAPID spells it CG_REPLY_INVALID)."""

LENGTH_FIELD_SIZE: Final = 4
HEADER_SIZE: Final = 12
"""msg_type, comm_type, reply_code: the bytes counted by ``length`` before the body."""
PREFIX_SIZE: Final = LENGTH_FIELD_SIZE + HEADER_SIZE
"""Offset of the body from the start of a frame (16)."""

N_JOINT_SLOTS: Final = 10
"""simple_message JointData always carries 10 slots."""
N_ROBOT_JOINTS: Final = 6
"""Slots used by the IRB-120; slots 6..9 are sent as 0."""

JOINT_POSITION_BODY_SIZE: Final = 4 + 4 * N_JOINT_SLOTS  # 44
SPEED_BODY_SIZE: Final = 16
CONTROLLER_STATUS_BODY_SIZE: Final = 24
CONTROLLER_STATUS_LENGTH: Final = HEADER_SIZE + CONTROLLER_STATUS_BODY_SIZE  # 36
CONTROLLER_STATUS_FRAME_SIZE: Final = LENGTH_FIELD_SIZE + CONTROLLER_STATUS_LENGTH  # 40 bytes on the wire
JOINT_POSITION_LENGTH: Final = HEADER_SIZE + JOINT_POSITION_BODY_SIZE  # 56
SPEED_LENGTH: Final = HEADER_SIZE + SPEED_BODY_SIZE  # 28
JOINT_POSITION_FRAME_SIZE: Final = LENGTH_FIELD_SIZE + JOINT_POSITION_LENGTH  # 60 bytes on the wire
SPEED_FRAME_SIZE: Final = LENGTH_FIELD_SIZE + SPEED_LENGTH  # 32 bytes on the wire

FRAME_LENGTH_BY_TYPE: Final[dict[int, int]] = {
    MSG_JOINT_POSITION: JOINT_POSITION_LENGTH,
    MSG_JOINT_TRAJ_PT: HEADER_SIZE + 4 + 4 * N_JOINT_SLOTS + 4 + 4,  # 64
    MSG_STATUS: HEADER_SIZE + 7 * 4,  # 40
    MSG_JOINT_TRAJ_PT_FULL: HEADER_SIZE + 4 * 4 + 3 * 4 * N_JOINT_SLOTS,  # 148
    MSG_JOINT_FEEDBACK: HEADER_SIZE + 3 * 4 + 3 * 4 * N_JOINT_SLOTS,  # 144
    MSG_SPEED: SPEED_LENGTH,
    MSG_CONTROLLER_STATUS: CONTROLLER_STATUS_LENGTH,
}
"""The exact ``length`` field of every message type this protocol knows."""

STANDARD_SKIPPABLE_TYPES: Final = frozenset(
    {MSG_JOINT_TRAJ_PT, MSG_STATUS, MSG_JOINT_TRAJ_PT_FULL, MSG_JOINT_FEEDBACK}
)
"""Standard ROS-Industrial types a stock abb_driver may send; skipped silently."""

MIN_FRAME_LENGTH: Final = HEADER_SIZE
MAX_FRAME_LENGTH: Final = 256
"""Largest ``length`` accepted for an unknown type before the stream counts as broken."""

MODE_RUN: Final = 0
MODE_STOP: Final = 1
MODES: Final = frozenset({MODE_RUN, MODE_STOP})

OVERRIDE_MIN_PERCENT: Final = 0.0
OVERRIDE_MAX_PERCENT: Final = 100.0

VALID_FOR_MIN_MS: Final = 1
VALID_FOR_MAX_MS: Final = 1000
DEFAULT_VALID_FOR_MS: Final = 50
"""Default deadline carried by each speed frame (5 heartbeats)."""
SPEED_HEARTBEAT_PERIOD_MS: Final = 10
"""The gateway writes a speed frame at least this often, repeating the last command."""
DEFAULT_JOINT_PERIOD_MS: Final = 8
"""Default period of the controller's JOINT_POSITION stream."""
STATUS_EVERY_N_JOINT_FRAMES: Final = 5
"""The controller sends a controller status frame after every 5th joint frame (40 ms)."""

PROGRAM_UNKNOWN: Final = 0
PROGRAM_RUNNING: Final = 1
PROGRAM_STOPPED: Final = 2
PROGRAM_MOTORS_OFF: Final = 3
PROGRAM_STATES: Final = frozenset({PROGRAM_UNKNOWN, PROGRAM_RUNNING, PROGRAM_STOPPED, PROGRAM_MOTORS_OFF})
"""program_state of the controller status: the user's motion program (as simple_message's
ROBOT_STATUS reports drives and motion, with 0 for what the controller cannot tell)."""
TRI_UNKNOWN: Final = -1
TRI_FALSE: Final = 0
TRI_TRUE: Final = 1
TRI_STATES: Final = frozenset({TRI_UNKNOWN, TRI_FALSE, TRI_TRUE})
"""simple_message's TriState, for the controller status's yes/no fields."""
APPLIED_NONE: Final = -1.0
"""applied_override_percent before the motion task has acknowledged any override."""

DEFAULT_CONTROLLER_PORT: Final = 11300
"""cellguard's controller port (abb_driver's own state server uses 11002)."""
ABB_DRIVER_STATE_PORT: Final = 11002

INT32_MIN: Final = -(2**31)
INT32_MAX: Final = 2**31 - 1



@dataclass(frozen=True, slots=True)
class FieldSpec:
    """One wire field: ``offset`` in bytes from the start of the frame (the length field is at
    0; RAPID's 1-based PackRawBytes index is ``offset + 1``), ``kind`` "int32" or "float32"."""

    name: str
    offset: int
    kind: str


_STRUCT_CODE: Final = {"int32": "i", "float32": "f"}

HEADER_LAYOUT: Final = (
    FieldSpec("length", 0, "int32"),
    FieldSpec("msg_type", 4, "int32"),
    FieldSpec("comm_type", 8, "int32"),
    FieldSpec("reply_code", 12, "int32"),
)
JOINT_POSITION_LAYOUT: Final = HEADER_LAYOUT + (
    FieldSpec("seq", PREFIX_SIZE, "int32"),
    *(FieldSpec(f"positions_rad[{i}]", PREFIX_SIZE + 4 + 4 * i, "float32") for i in range(N_JOINT_SLOTS)),
)
"""Every field of a JOINT_POSITION frame, in wire order."""
SPEED_LAYOUT: Final = HEADER_LAYOUT + (
    FieldSpec("seq", PREFIX_SIZE, "int32"),
    FieldSpec("override_percent", PREFIX_SIZE + 4, "float32"),
    FieldSpec("mode", PREFIX_SIZE + 8, "int32"),
    FieldSpec("valid_for_ms", PREFIX_SIZE + 12, "int32"),
)
"""Every field of a speed frame, in wire order."""
CONTROLLER_STATUS_LAYOUT: Final = HEADER_LAYOUT + (
    FieldSpec("seq", PREFIX_SIZE, "int32"),
    FieldSpec("applied_override_percent", PREFIX_SIZE + 4, "float32"),
    FieldSpec("commanded_override_percent", PREFIX_SIZE + 8, "float32"),
    FieldSpec("program_state", PREFIX_SIZE + 12, "int32"),
    FieldSpec("held", PREFIX_SIZE + 16, "int32"),
    FieldSpec("settled", PREFIX_SIZE + 20, "int32"),
)
"""Every field of a controller status frame, in wire order."""


def _struct_of(fields: tuple[FieldSpec, ...]) -> struct.Struct:
    return struct.Struct("<" + "".join(_STRUCT_CODE[f.kind] for f in fields))


_PREFIX = _struct_of(HEADER_LAYOUT)
_JOINT_BODY = _struct_of(JOINT_POSITION_LAYOUT[len(HEADER_LAYOUT):])
_SPEED_BODY = _struct_of(SPEED_LAYOUT[len(HEADER_LAYOUT):])
_STATUS_BODY = _struct_of(CONTROLLER_STATUS_LAYOUT[len(HEADER_LAYOUT):])
assert PREFIX_SIZE + _STATUS_BODY.size == CONTROLLER_STATUS_FRAME_SIZE
assert PREFIX_SIZE + _JOINT_BODY.size == JOINT_POSITION_FRAME_SIZE
assert PREFIX_SIZE + _SPEED_BODY.size == SPEED_FRAME_SIZE
_LENGTH = struct.Struct("<i")
_LENGTH_AND_TYPE = struct.Struct("<ii")

# --------------------------------------------------------------------------- errors


class WireError(Exception):
    """Base class of this module's exceptions."""


class WireValueError(WireError, ValueError):
    """A frame value cannot be encoded (out of range, wrong count, not finite)."""


# --------------------------------------------------------------------------- frames


def _to_float32(value: float) -> float:
    """``value`` rounded to the nearest float32 (what the wire carries); inf if it overflows."""
    try:
        return struct.unpack("<f", struct.pack("<f", value))[0]
    except OverflowError:
        return math.copysign(math.inf, value)


def _check_int32(name: str, value: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool):
        raise WireValueError(f"{name} must be an int, got {type(value).__name__}")
    if not INT32_MIN <= value <= INT32_MAX:
        raise WireValueError(f"{name}={value} does not fit int32")


@dataclass(frozen=True, slots=True)
class JointPositionFrame:
    """Controller -> PC joint positions.

    ``positions_rad``: exactly ``N_JOINT_SLOTS`` (10) finite floats, radians; the IRB-120 uses
    the first ``N_ROBOT_JOINTS`` (6). Use :meth:`from_joints` to pad a 6-tuple.
    """

    seq: int
    positions_rad: tuple[float, ...]

    def __post_init__(self) -> None:
        _check_int32("seq", self.seq)
        positions = tuple(_to_float32(float(p)) for p in self.positions_rad)
        if len(positions) != N_JOINT_SLOTS:
            raise WireValueError(
                f"positions_rad needs {N_JOINT_SLOTS} slots, got {len(positions)}"
            )
        if not all(math.isfinite(p) for p in positions):
            raise WireValueError(f"positions_rad must be finite, got {positions}")
        object.__setattr__(self, "positions_rad", positions)

    @classmethod
    def from_joints(cls, seq: int, joints_rad: Iterable[float]) -> "JointPositionFrame":
        """Build a frame from up to 10 joint angles (radians), padding the rest with 0."""
        joints = tuple(float(q) for q in joints_rad)
        if len(joints) > N_JOINT_SLOTS:
            raise WireValueError(f"at most {N_JOINT_SLOTS} joints, got {len(joints)}")
        return cls(seq=seq, positions_rad=joints + (0.0,) * (N_JOINT_SLOTS - len(joints)))

    @property
    def joints_rad(self) -> tuple[float, ...]:
        """The six robot joints, radians."""
        return self.positions_rad[:N_ROBOT_JOINTS]


@dataclass(frozen=True, slots=True)
class SpeedFrame:
    """PC -> controller speed command.

    ``override_percent``: 0..100 (%). ``mode``: ``MODE_RUN`` or ``MODE_STOP``.
    ``valid_for_ms``: ``VALID_FOR_MIN_MS``..``VALID_FOR_MAX_MS``; the controller stops the robot
    if no further valid frame arrives within this many milliseconds.
    """

    seq: int
    override_percent: float
    mode: int = MODE_RUN
    valid_for_ms: int = DEFAULT_VALID_FOR_MS

    def __post_init__(self) -> None:
        _check_int32("seq", self.seq)
        override_percent = _to_float32(float(self.override_percent))
        problem = _speed_value_problem(override_percent, self.mode, self.valid_for_ms)
        if problem:
            raise WireValueError(problem)
        object.__setattr__(self, "override_percent", override_percent)

    @property
    def is_stop(self) -> bool:
        return self.mode == MODE_STOP


@dataclass(frozen=True, slots=True)
class ControllerStatusFrame:
    """Controller -> PC: what the motion task applied and the program state.

    ``applied_override_percent``: the override the motion task gave SpeedRefresh last
    (cg_override_ack; ``APPLIED_NONE`` before any), 0..100. ``commanded_override_percent``:
    the override the speed server ordered (cg_override_pct), 0..100. ``program_state``: one of
    ``PROGRAM_STATES``. ``held``: StopMove in force (TriState). ``settled``: the applied value
    has held for the controller's reaction time, so the robot follows it (TriState).
    """

    seq: int
    applied_override_percent: float
    commanded_override_percent: float
    program_state: int = PROGRAM_UNKNOWN
    held: int = TRI_UNKNOWN
    settled: int = TRI_UNKNOWN

    def __post_init__(self) -> None:
        _check_int32("seq", self.seq)
        applied = _to_float32(float(self.applied_override_percent))
        commanded = _to_float32(float(self.commanded_override_percent))
        problem = _status_value_problem(applied, commanded, self.program_state, self.held, self.settled)
        if problem:
            raise WireValueError(problem)
        object.__setattr__(self, "applied_override_percent", applied)
        object.__setattr__(self, "commanded_override_percent", commanded)

    @property
    def acknowledged(self) -> bool:
        return self.applied_override_percent != APPLIED_NONE


def _status_value_problem(applied: float, commanded: float, program_state: int, held: int,
                          settled: int) -> str | None:
    if not (applied == APPLIED_NONE or (math.isfinite(applied) and OVERRIDE_MIN_PERCENT <= applied <= OVERRIDE_MAX_PERCENT)):
        return f"applied_override_percent={applied!r} is neither {APPLIED_NONE} nor within [0, 100]"
    if not (math.isfinite(commanded) and OVERRIDE_MIN_PERCENT <= commanded <= OVERRIDE_MAX_PERCENT):
        return f"commanded_override_percent={commanded!r} outside [0, 100]"
    if program_state not in PROGRAM_STATES:
        return f"program_state={program_state!r} is not one of {sorted(PROGRAM_STATES)}"
    for name, value in (("held", held), ("settled", settled)):
        if value not in TRI_STATES:
            return f"{name}={value!r} is not a TriState {sorted(TRI_STATES)}"
    return None


Frame = JointPositionFrame | SpeedFrame | ControllerStatusFrame


def _speed_value_problem(override_percent: float, mode: int, valid_for_ms: int) -> str | None:
    if not (
        math.isfinite(override_percent)
        and OVERRIDE_MIN_PERCENT <= override_percent <= OVERRIDE_MAX_PERCENT
    ):
        return (
            f"override_percent={override_percent!r} outside "
            f"[{OVERRIDE_MIN_PERCENT}, {OVERRIDE_MAX_PERCENT}]"
        )
    if mode not in MODES:
        return f"mode={mode!r} is not one of {sorted(MODES)} (0 run, 1 stop)"
    if not isinstance(valid_for_ms, int) or not VALID_FOR_MIN_MS <= valid_for_ms <= VALID_FOR_MAX_MS:
        return f"valid_for_ms={valid_for_ms!r} outside [{VALID_FOR_MIN_MS}, {VALID_FOR_MAX_MS}]"
    return None


def encode_joint_position(frame: JointPositionFrame) -> bytes:
    """The 60 bytes of one JOINT_POSITION frame."""
    return _PREFIX.pack(
        JOINT_POSITION_LENGTH, MSG_JOINT_POSITION, COMM_TOPIC, REPLY_OK
    ) + _JOINT_BODY.pack(frame.seq, *frame.positions_rad)


def encode_speed(frame: SpeedFrame) -> bytes:
    """The 32 bytes of one speed frame."""
    return _PREFIX.pack(SPEED_LENGTH, MSG_SPEED, COMM_TOPIC, REPLY_OK) + _SPEED_BODY.pack(
        frame.seq, frame.override_percent, frame.mode, frame.valid_for_ms
    )


def encode_controller_status(frame: ControllerStatusFrame) -> bytes:
    """The 40 bytes of one controller status frame."""
    return _PREFIX.pack(CONTROLLER_STATUS_LENGTH, MSG_CONTROLLER_STATUS, COMM_TOPIC, REPLY_OK) + _STATUS_BODY.pack(
        frame.seq, frame.applied_override_percent, frame.commanded_override_percent,
        frame.program_state, frame.held, frame.settled)


def encode(frame: Frame) -> bytes:
    """Encode any frame type."""
    if isinstance(frame, JointPositionFrame):
        return encode_joint_position(frame)
    if isinstance(frame, SpeedFrame):
        return encode_speed(frame)
    if isinstance(frame, ControllerStatusFrame):
        return encode_controller_status(frame)
    raise WireValueError(f"not a wire frame: {type(frame).__name__}")


SEQ_MODULUS: Final = INT32_MAX + 1
"""Sequence numbers (speed and JOINT_POSITION) count 0..INT32_MAX and wrap to 0."""
SEQ_WINDOW: Final = SEQ_MODULUS // 2
"""A sequence number is newer than another when it is less than this far ahead (mod 2^31)."""


def next_sequence(seq: int) -> int:
    """The sequence number after ``seq``: +1, and 0 after INT32_MAX (at 500 frames/s an int32
    lasts 49.7 days; a cell runs longer than that)."""
    return (seq + 1) % SEQ_MODULUS


def sequence_is_newer(previous: int | None, seq: int) -> bool:
    """The sequence rule: within one connection each speed frame's ``seq`` is newer than the
    last accepted one: ahead of it by less than SEQ_WINDOW, counting modulo 2^31 (serial
    number arithmetic, RFC 1982), so the wrap from INT32_MAX to 0 goes on while a repeated or
    older number is refused. The first frame of a connection may have any value (``previous``
    is None before the first accepted frame)."""
    return previous is None or 0 < (seq - previous) % SEQ_MODULUS < SEQ_WINDOW


# --------------------------------------------------------------------------- parser


class ErrorKind(StrEnum):
    """Kinds counted in :attr:`FrameParser.errors`."""

    BAD_LENGTH = "bad_length"
    """Impossible length field: the stream is desynchronised, the parser is broken."""
    UNKNOWN_TYPE = "unknown_type"
    """Plausible length but a msg_type this parser does not expect; frame skipped."""
    BAD_COMM_TYPE = "bad_comm_type"
    BAD_REPLY_CODE = "bad_reply_code"
    BAD_VALUE = "bad_value"
    """NaN/inf joint, override outside 0..100, unknown mode, valid_for_ms out of range."""
    TRUNCATED = "truncated"
    """:meth:`FrameParser.finish` found a partial frame (the connection ended mid-frame)."""
    AFTER_BROKEN = "after_broken"
    """Bytes fed after the parser broke (counted once per feed call)."""


FATAL_KINDS: Final = frozenset({ErrorKind.BAD_LENGTH, ErrorKind.TRUNCATED})


class ParserEvent(NamedTuple):
    """One error report: ``kind`` (an :class:`ErrorKind`), a human-readable ``message``."""

    kind: ErrorKind
    message: str


_MAX_PENDING_EVENTS: Final = 256


class FrameParser:
    """Incremental parser for one TCP connection's byte stream.

    ``feed(data)`` returns the complete, valid frames found so far (in order) and keeps any
    partial frame for the next call. It never raises on input. Each problem increments
    ``errors[kind]`` and queues a :class:`ParserEvent` (fetch them with :meth:`drain_events`,
    log them naming the connection, and go to the safe state).

    Frames of ``expected_types`` (default: both cellguard types) are decoded. Standard
    ROS-Industrial types in ``skip_types`` (default: :data:`STANDARD_SKIPPABLE_TYPES`) with their
    exact length are skipped without error (``skipped[msg_type]`` counts them), so a stock
    abb_driver state server (JOINT_POSITION + STATUS) parses cleanly. Any other type with a
    plausible length is skipped and counted as ``unknown_type``.

    A length field below 12, above :data:`MAX_FRAME_LENGTH`, or not the exact length of a known
    type sets ``broken``. From then on every feed returns ``[]``. **Close the connection and
    reconnect with a new parser.**
    """

    def __init__(
        self,
        expected_types: Iterable[int] = (MSG_JOINT_POSITION, MSG_SPEED),
        *,
        skip_types: Iterable[int] | None = None,
    ) -> None:
        self.expected_types: frozenset[int] = frozenset(expected_types)
        decodable = (MSG_JOINT_POSITION, MSG_SPEED, MSG_CONTROLLER_STATUS)
        unknown = self.expected_types - set(decodable)
        if unknown:
            raise WireValueError(
                f"cannot decode msg_type(s) {sorted(unknown)}; decodable: {list(decodable)}"
            )
        skip = STANDARD_SKIPPABLE_TYPES if skip_types is None else frozenset(skip_types)
        self.skip_types: frozenset[int] = skip - self.expected_types
        self.errors: Counter[str] = Counter()
        self.skipped: Counter[int] = Counter()
        self.frames_ok: int = 0
        self.bytes_fed: int = 0
        self.broken: bool = False
        self._buffer = bytearray()
        self._buffer_offset = 0  # stream offset of self._buffer[0], for messages
        self._events: list[ParserEvent] = []
        self._events_dropped = 0

    # -- reporting

    @property
    def error_count(self) -> int:
        return sum(self.errors.values())

    @property
    def buffered_bytes(self) -> int:
        return len(self._buffer)

    def drain_events(self) -> list[ParserEvent]:
        """Return and clear the queued error events (oldest first)."""
        events = self._events
        if self._events_dropped:
            events.append(
                ParserEvent(events[-1].kind, f"... and {self._events_dropped} more events not kept")
            )
        self._events = []
        self._events_dropped = 0
        return events

    def _error(self, kind: ErrorKind, message: str) -> None:
        self.errors[kind] += 1
        if len(self._events) < _MAX_PENDING_EVENTS:
            self._events.append(ParserEvent(kind, message))
        else:
            self._events_dropped += 1

    def _break(self, message: str) -> None:
        self._error(ErrorKind.BAD_LENGTH, message + "; stream desynchronised, reconnect")
        self.broken = True
        self._buffer.clear()

    # -- parsing

    def feed(self, data: bytes) -> list[Frame]:
        """Append ``data`` (any bytes-like) and return the complete valid frames it finishes."""
        if not isinstance(data, (bytes, bytearray, memoryview)):  # never raise on input
            self._error(ErrorKind.BAD_VALUE, f"feed() needs bytes, got {type(data).__name__}")
            return []
        chunk = bytes(data)
        self.bytes_fed += len(chunk)
        if self.broken:
            if chunk:
                self._error(ErrorKind.AFTER_BROKEN, f"{len(chunk)} bytes after the stream broke")
            return []
        self._buffer += chunk
        frames: list[Frame] = []
        buf = self._buffer
        pos = 0
        while True:
            available = len(buf) - pos
            if available < LENGTH_FIELD_SIZE:
                break
            (length,) = _LENGTH.unpack_from(buf, pos)
            if not MIN_FRAME_LENGTH <= length <= MAX_FRAME_LENGTH:
                self._break(
                    f"length field {length} outside [{MIN_FRAME_LENGTH}, {MAX_FRAME_LENGTH}] "
                    f"at stream byte {self._buffer_offset + pos}"
                )
                return frames
            if available < LENGTH_FIELD_SIZE + 4:
                break
            _, msg_type = _LENGTH_AND_TYPE.unpack_from(buf, pos)
            known_length = FRAME_LENGTH_BY_TYPE.get(msg_type)
            if known_length is not None and length != known_length:
                self._break(
                    f"msg_type {msg_type} needs length {known_length}, got {length}"
                )
                return frames
            if available < LENGTH_FIELD_SIZE + length:
                break
            frame_bytes = bytes(buf[pos : pos + LENGTH_FIELD_SIZE + length])
            pos += LENGTH_FIELD_SIZE + length
            frame = self._decode(msg_type, frame_bytes)
            if frame is not None:
                self.frames_ok += 1
                frames.append(frame)
        del buf[:pos]
        self._buffer_offset += pos
        return frames

    def finish(self) -> None:
        """Call when the connection ended: a buffered partial frame counts as ``truncated``."""
        if self._buffer and not self.broken:
            self._error(
                ErrorKind.TRUNCATED,
                f"connection ended inside a frame ({len(self._buffer)} bytes buffered)",
            )
            self._buffer.clear()

    def _decode(self, msg_type: int, frame_bytes: bytes) -> Frame | None:
        if msg_type not in self.expected_types:
            if msg_type in self.skip_types:
                self.skipped[msg_type] += 1
            else:
                self._error(
                    ErrorKind.UNKNOWN_TYPE,
                    f"unexpected msg_type {msg_type} (length {len(frame_bytes) - 4}); "
                    f"expected {sorted(self.expected_types)}, skipped quietly: "
                    f"{sorted(self.skip_types)}",
                )
            return None
        _, _, comm_type, reply_code = _PREFIX.unpack_from(frame_bytes, 0)
        if comm_type != COMM_TOPIC:
            self._error(
                ErrorKind.BAD_COMM_TYPE,
                f"msg_type {msg_type}: comm_type {comm_type}, expected {COMM_TOPIC} (topic)",
            )
            return None
        if reply_code != REPLY_OK:
            self._error(
                ErrorKind.BAD_REPLY_CODE,
                f"msg_type {msg_type}: reply_code {reply_code}, expected {REPLY_OK}",
            )
            return None
        if msg_type == MSG_JOINT_POSITION:
            seq, *positions = _JOINT_BODY.unpack_from(frame_bytes, PREFIX_SIZE)
            if not all(math.isfinite(p) for p in positions):
                self._error(ErrorKind.BAD_VALUE, f"JOINT_POSITION seq {seq}: non-finite joint {positions}")
                return None
            return JointPositionFrame(seq=seq, positions_rad=tuple(positions))
        if msg_type == MSG_CONTROLLER_STATUS:
            seq, applied, commanded, program_state, held, settled = _STATUS_BODY.unpack_from(frame_bytes, PREFIX_SIZE)
            problem = _status_value_problem(applied, commanded, program_state, held, settled)
            if problem:
                self._error(ErrorKind.BAD_VALUE, f"controller status seq {seq}: {problem}")
                return None
            return ControllerStatusFrame(seq, applied, commanded, program_state, held, settled)
        seq, override_percent, mode, valid_for_ms = _SPEED_BODY.unpack_from(frame_bytes, PREFIX_SIZE)
        problem = _speed_value_problem(override_percent, mode, valid_for_ms)
        if problem:
            self._error(ErrorKind.BAD_VALUE, f"speed seq {seq}: {problem}")
            return None
        return SpeedFrame(seq=seq, override_percent=override_percent, mode=mode, valid_for_ms=valid_for_ms)


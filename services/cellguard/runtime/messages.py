"""Building, stamping, checking and decoding bus messages."""

from __future__ import annotations

import math
import time
import zlib

from google.protobuf.message import DecodeError

from cellguard.runtime.streams import encoding_for, message_type
from cellguard.v1 import messages_pb2 as pb


def now_ns() -> int:
    """CLOCK_REALTIME in nanoseconds (the clock of every ``stamp_ns``)."""
    return time.time_ns()


class MessageError(ValueError):
    """A payload that cannot be used: undecodable, wrong type, or failing its checks."""

    def __init__(self, source: str, message: str):
        super().__init__(f"{source}: {message}")
        self.source = source


class Stamper:
    """Fills headers for one source: source id, a sequence starting at 1, CLOCK_REALTIME."""

    def __init__(self, source_id: str):
        self.source_id = source_id
        self.seq = 0

    def stamp(self, msg, stamp_ns: int | None = None):
        self.seq += 1
        h = msg.header
        if h.source_id != self.source_id:    # (set once: each string set on a reused message takes
            h.source_id = self.source_id     # new memory in its arena, 16 bytes a frame for ever)
        h.seq = self.seq
        h.stamp_ns = now_ns() if stamp_ns is None else stamp_ns
        return msg


def decode(stream: str, payload: bytes, *, source: str, encoding: str | None = None):
    """Decode a payload of a stream; raises MessageError naming ``source`` on any failure.

    ``encoding``, when given, must be the stream's (``application/protobuf;cellguard.v1.X``):
    a message of another type on the stream is refused, not parsed leniently.
    """
    cls = message_type(stream)
    if encoding is not None and encoding != encoding_for(cls):
        raise MessageError(source, f"unexpected message type: encoding {encoding!r}, "
                                   f"stream {stream!r} carries {encoding_for(cls)!r}")
    msg = cls()
    try:
        msg.ParseFromString(payload)
    except (DecodeError, RuntimeWarning, ValueError) as exc:
        raise MessageError(source, f"malformed {cls.DESCRIPTOR.full_name} ({len(payload)} bytes): {exc}") from None
    if not msg.HasField("header") or msg.header.seq == 0 or msg.header.stamp_ns <= 0:
        raise MessageError(source, f"{cls.DESCRIPTOR.full_name} without a valid header (seq and stamp_ns must be set)")
    return msg


def decode_received(stream: str, received, *, source: str | None = None):
    """Decode an ``Inbox`` sample, checking its encoding; the source named is its key."""
    return decode(stream, received.payload, source=source or received.key, encoding=received.encoding)


def add_trace(msg, stage: str, receive_ns: int, publish_ns: int | None = None, upstream=()) -> None:
    """Copy upstream trace stamps into msg and append this stage's stamp."""
    for t in upstream:
        msg.trace.add().CopyFrom(t)
    t = msg.trace.add()
    t.stage = stage
    t.receive_ns = receive_ns
    t.publish_ns = now_ns() if publish_ns is None else publish_ns


def set_vec3(v: pb.Vec3, xyz) -> None:
    v.x, v.y, v.z = float(xyz[0]), float(xyz[1]), float(xyz[2])


def vec3(v: pb.Vec3) -> tuple[float, float, float]:
    return (v.x, v.y, v.z)


# ---- speed commands: the black-channel checks (CRC-32, source, sequence) ----

def speed_command_crc(cmd: pb.SpeedCommand) -> int:
    """CRC-32 of the command serialised with crc32 = 0 (deterministic serialisation)."""
    saved = cmd.crc32
    cmd.crc32 = 0
    data = cmd.SerializeToString(deterministic=True)
    cmd.crc32 = saved
    return zlib.crc32(data) & 0xFFFFFFFF


def seal_speed_command(cmd: pb.SpeedCommand) -> pb.SpeedCommand:
    cmd.crc32 = speed_command_crc(cmd)
    return cmd


def check_speed_command(cmd: pb.SpeedCommand, *, source: str) -> None:
    """Raise MessageError if the command is corrupt or its values are out of range."""
    if cmd.crc32 != speed_command_crc(cmd):
        raise MessageError(source, f"speed command seq {cmd.header.seq} fails its CRC-32")
    if not math.isfinite(cmd.override_percent) or not 0.0 <= cmd.override_percent <= 100.0:
        raise MessageError(source, f"override_percent {cmd.override_percent} outside [0, 100]")
    if cmd.mode not in (pb.SpeedCommand.RUN, pb.SpeedCommand.STOP):
        raise MessageError(source, f"unknown mode {cmd.mode}")

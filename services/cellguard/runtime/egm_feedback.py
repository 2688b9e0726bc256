"""EGM joint feedback: ABB Externally Guided Motion ``EgmRobot`` datagrams, the one place for
their facts (see proto/WIRE.md, "EGM joint feedback").

The controller, running EGM position streaming (rapid/CgEgmStream.mod: ``EGMSetupUC`` and
``EGMActJoint \\StreamStart``, never ``EGMRunJoint``: cellguard does not steer the path), sends
one UDP datagram every ``\\SampleRate`` ms (4 ms at the fastest, 250 Hz) to the PC's address
and port of its UDPUC device. Each holds a protobuf ``EgmRobot`` (ABB's egm.proto; cellguard
reads the fields of proto/cellguard/egm/egm_robot.proto, an independent minimal description
with the same field numbers):

- ``header.seqno`` +1 per datagram, ``header.tm`` controller time in ms, ``header.mtype`` 2
  (MSGTYPE_DATA);
- ``feedBack.joints.joints``: the measured joint angles in **degrees** (6 for the IRB-120),
  converted to radians here, nowhere else; ``feedBack.time`` the controller's clock;
- ``motorState``, ``rapidExecState``.

:func:`decode_egm_robot` never raises on input other than :class:`EgmError` (a clear reason);
:class:`EgmSequence` refuses datagrams UDP delivered late, twice or out of order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from google.protobuf.message import DecodeError

from cellguard.egm import egm_robot_pb2 as egm_pb

DEFAULT_EGM_PORT: Final = 6510
"""The port ABB's examples and abb_libegm use for the PC side."""
MIN_SAMPLE_PERIOD_S: Final = 0.004
"""EGM's fastest ``\\SampleRate`` (4 ms, 250 Hz); it is a multiple of 4 ms."""
MAX_DATAGRAM_BYTES: Final = 1400
"""Larger than any EgmRobot (a full one is a few hundred bytes); more is refused."""
MSGTYPE_DATA: Final = egm_pb.EgmHeader.MSGTYPE_DATA


class EgmError(ValueError):
    """A datagram that is not usable joint feedback; the message says why."""


@dataclass(frozen=True, slots=True)
class EgmFeedback:
    seqno: int
    tm_ms: int
    """Controller send time, ms (``header.tm``)."""
    joints_rad: tuple[float, ...]
    """Measured joints, radians (from ``feedBack.joints``, degrees)."""
    clock_ns: int | None
    """``feedBack.time`` as ns since 1970 (the controller's clock), None when absent."""
    motors_on: bool | None
    rapid_running: bool | None


def decode_egm_robot(data: bytes, *, n_joints: int) -> EgmFeedback:
    """One datagram -> :class:`EgmFeedback`, or :class:`EgmError` naming the problem."""
    if len(data) > MAX_DATAGRAM_BYTES:
        raise EgmError(f"datagram of {len(data)} bytes (at most {MAX_DATAGRAM_BYTES})")
    msg = egm_pb.EgmRobot()
    try:
        msg.ParseFromString(bytes(data))
    except (DecodeError, ValueError) as exc:   # undecodable protobuf (or a required field missing)
        raise EgmError(f"not an EgmRobot message: {exc}") from None
    if not msg.HasField("header") or not msg.header.HasField("seqno"):
        raise EgmError("EgmRobot without header.seqno")
    if msg.header.mtype != MSGTYPE_DATA:
        raise EgmError(f"header.mtype {msg.header.mtype}, expected {MSGTYPE_DATA} (MSGTYPE_DATA)")
    if not msg.HasField("feedBack") or not msg.feedBack.HasField("joints"):
        raise EgmError(f"seqno {msg.header.seqno}: no feedBack.joints")
    deg = list(msg.feedBack.joints.joints)
    if len(deg) != n_joints:
        raise EgmError(f"seqno {msg.header.seqno}: {len(deg)} feedback joints, the model has {n_joints}")
    if not all(math.isfinite(d) for d in deg):
        raise EgmError(f"seqno {msg.header.seqno}: feedback joints not finite: {deg}")
    clock_ns = None
    if msg.feedBack.HasField("time"):
        clock_ns = msg.feedBack.time.sec * 1_000_000_000 + msg.feedBack.time.usec * 1000
    return EgmFeedback(
        seqno=msg.header.seqno,
        tm_ms=msg.header.tm,
        joints_rad=tuple(math.radians(d) for d in deg),
        clock_ns=clock_ns,
        motors_on=(msg.motorState.state == egm_pb.EgmMotorState.MOTORS_ON) if msg.HasField("motorState") else None,
        rapid_running=(msg.rapidExecState.state == egm_pb.EgmRapidCtrlExecState.RAPID_RUNNING)
        if msg.HasField("rapidExecState") else None,
    )


def encode_egm_robot(*, seqno: int, tm_ms: int, joints_rad, clock_ns: int, motors_on: bool = True,
                     rapid_running: bool = True) -> bytes:
    """The datagram a controller streaming EGM positions sends (for the emulator): header,
    measured and planned joints (degrees, the same here: the emulator has no servo lag),
    their clock, motor and RAPID state."""
    msg = egm_pb.EgmRobot()
    msg.header.seqno = seqno & 0xFFFFFFFF
    msg.header.tm = tm_ms & 0xFFFFFFFF
    msg.header.mtype = MSGTYPE_DATA
    deg = [math.degrees(q) for q in joints_rad]
    sec, rem_ns = divmod(int(clock_ns), 1_000_000_000)
    for part in (msg.feedBack, msg.planned):
        part.joints.joints.extend(deg)
        part.time.sec = sec
        part.time.usec = rem_ns // 1000
    msg.motorState.state = egm_pb.EgmMotorState.MOTORS_ON if motors_on else egm_pb.EgmMotorState.MOTORS_OFF
    msg.rapidExecState.state = (egm_pb.EgmRapidCtrlExecState.RAPID_RUNNING if rapid_running
                                else egm_pb.EgmRapidCtrlExecState.RAPID_STOPPED)
    return msg.SerializeToString()


class EgmSequence:
    """UDP may lose, repeat or reorder datagrams. A datagram is taken only when its seqno is
    newer than the last one taken (modulo 2^32, within half the range); ``gaps`` counts the
    datagrams skipped. A controller that restarts EGM starts again: after ``restart_quiet_s``
    without a datagram any seqno is taken."""

    def __init__(self, restart_quiet_s: float):
        self.restart_quiet_s = restart_quiet_s
        self.last: int | None = None
        self._last_s = -math.inf
        self.gaps = 0

    def take(self, seqno: int, now_s: float) -> bool:
        if self.last is None or now_s - self._last_s > self.restart_quiet_s:
            self.last, self._last_s = seqno, now_s
            return True
        ahead = (seqno - self.last) & 0xFFFFFFFF
        if ahead == 0 or ahead >= 0x80000000:
            return False
        self.gaps += ahead - 1
        self.last, self._last_s = seqno, now_s
        return True

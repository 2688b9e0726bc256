"""An unmodified ROS-Industrial abb_driver state server (``ROS_stateServer.mod``), emulated.

What the RAPID code of ros-industrial/abb_driver does, and so what this does:

- TCP server (port 11002 on the controller), one client at a time. On a lost client
  (``ERR_SOCK_CLOSED``/``ERR_SOCK_TIMEOUT``) it logs and waits for the next one
  (``ExitCycle``).
- While a client is connected: ``send_joints``, ``send_status``, ``WaitTime 0.10``, forever.
  The period is therefore 100 ms plus the time the two sends take (it drifts; nothing
  re-aligns it).
- ``send_joints``: ``CJointT()`` in degrees (RAPID ``num``, single precision), converted with
  ``deg * pi / 180`` (``ROS_messages.sys``), unconnected external axes (9E9) sent as 0;
  ``sequence_id`` is 0 in every frame. simple_message JOINT_POSITION: length 56, msg_type
  10, comm_type 1 (topic), reply_code 0 (INVALID), then the DINT sequence and 10 Float4.
- ``send_status``: ROBOT_STATUS, length 40, msg_type 13, comm_type 1, reply_code 0, then 7
  DINT in ``ROS_send_msg_robot_status`` order: drives_powered, e_stopped, error_code,
  in_error, in_motion, mode, motion_possible (no sequence field). Tri-states 1 / 0 / -1,
  mode 2 AUTO, 1 MANUAL, -1 UNKNOWN.

There is no speed path: nothing the client writes is read (the state server never calls
``SocketReceive``). The robot runs its program (the emulator's IRB-120 pick-and-place) at
``program_override_percent``.

Configuration (:class:`StateServerConfig`; ``cellguard-controller-emulator --protocol
abb_driver`` flags in brackets): ``host`` [--host] 127.0.0.1, ``port`` [--port] 11002 (0 picks
a free one), ``update_rate_s`` 0.10 (the RAPID constant), ``program_override_percent``
[--program-override-percent] 100, ``program_speed_fraction`` [--program-speed-fraction] 0.5.
"""

from __future__ import annotations

import logging
import math
import select
import signal
import socket
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

from cellguard_emulator.listener import listen_tcp

from cellguard.runtime import wire
from cellguard_emulator.dynamics import DynamicsConfig, RobotDynamics
from cellguard_emulator.trajectory import PickPlaceTrajectory

log = logging.getLogger("cellguard_emulator.abb_driver")

UPDATE_RATE_S = 0.10
"""``LOCAL CONST num update_rate := 0.10`` in ROS_stateServer.mod."""
ROS_TRISTATE_TRUE = 1
ROS_TRISTATE_FALSE = 0
ROS_TRISTATE_UNKNOWN = -1
ROS_ROBOT_MODE_MANUAL = 1
ROS_ROBOT_MODE_AUTO = 2
UNCONNECTED_AXIS = 9e9
"""RAPID's value for an external axis that is not connected."""

_PREFIX = struct.Struct("<iiii")  # ROS_send_msg: length (UDINT), msg_type, comm_type, reply_code
_JOINT_BODY = struct.Struct("<i10f")
_STATUS_BODY = struct.Struct("<7i")
_SEND_TIMEOUT_S = 1.0


def _num(x: float) -> float:
    """A RAPID ``num``: IEEE single precision."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def rapid_deg2rad(deg: float) -> float:
    """``deg2rad`` of ROS_messages.sys evaluated in single precision: ``deg * pi / 180``."""
    return _num(_num(_num(deg) * _num(math.pi)) / 180.0)


def joint_data_frame(joints_rad, ext_axes_mm=(UNCONNECTED_AXIS,) * 4, *, sequence_id: int = 0) -> bytes:
    """The bytes ``ROS_send_msg_joint_data`` writes for ``CJointT()`` = ``joints_rad`` (6).

    The controller holds the angles in degrees; they go out through ``deg2rad``."""
    rax = [rapid_deg2rad(_num(math.degrees(q))) for q in joints_rad]
    eax = [0.0 if e == UNCONNECTED_AXIS else _num(_num(e) / 1000.0) for e in ext_axes_mm]
    body = _JOINT_BODY.pack(sequence_id, *rax, *eax)
    return _PREFIX.pack(wire.HEADER_SIZE + len(body), wire.MSG_JOINT_POSITION, wire.COMM_TOPIC,
                        wire.REPLY_OK) + body


@dataclass(frozen=True, slots=True)
class RobotStatus:
    """The fields of ``ROS_msg_robot_status`` (industrial_msgs tri-states and mode)."""

    drives_powered: int = ROS_TRISTATE_TRUE
    e_stopped: int = ROS_TRISTATE_FALSE
    error_code: int = 0
    in_error: int = ROS_TRISTATE_FALSE
    in_motion: int = ROS_TRISTATE_FALSE
    mode: int = ROS_ROBOT_MODE_AUTO
    motion_possible: int = ROS_TRISTATE_TRUE


def robot_status_frame(status: RobotStatus) -> bytes:
    """The bytes ``ROS_send_msg_robot_status`` writes (7 DINT in its PackRawBytes order)."""
    body = _STATUS_BODY.pack(status.drives_powered, status.e_stopped, status.error_code,
                             status.in_error, status.in_motion, status.mode, status.motion_possible)
    return _PREFIX.pack(wire.HEADER_SIZE + len(body), wire.MSG_STATUS, wire.COMM_TOPIC,
                        wire.REPLY_OK) + body


@dataclass(frozen=True, slots=True)
class StateServerConfig:
    host: str = "127.0.0.1"
    port: int = wire.ABB_DRIVER_STATE_PORT
    update_rate_s: float = UPDATE_RATE_S
    program_override_percent: float = 100.0
    program_speed_fraction: float = 0.5

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port={self.port} outside [0, 65535]")
        if not 0.004 <= self.update_rate_s <= 1.0:
            raise ValueError(f"update_rate_s={self.update_rate_s} outside [0.004, 1.0]")
        if not 0 <= self.program_override_percent <= 100:
            raise ValueError(f"program_override_percent={self.program_override_percent} outside [0, 100]")


class AbbDriverStateServer:
    """``start()`` / ``stop()`` (or ``with``); ``port`` once started; ``sent`` lists
    ``(time.monotonic(), joints_rad)`` of every JOINT_POSITION frame of the current client."""

    def __init__(self, config: StateServerConfig | None = None) -> None:
        self.config = config or StateServerConfig()
        self._trajectory = PickPlaceTrajectory(program_speed_fraction=self.config.program_speed_fraction)
        now = time.monotonic()
        self._dyn = RobotDynamics(self._trajectory, DynamicsConfig(reaction_delay_s=0.0, reaction_jitter_s=0.0), now)
        self._dyn.speed_refresh(now, self.config.program_override_percent)   # the program's own speed
        self._dyn.start(now)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listener: socket.socket | None = None
        self.port = self.config.port
        self.connections = 0
        self.frames_sent = 0
        self.sent: list[tuple[float, tuple[float, ...]]] = []

    def start(self) -> int:
        listener, port = listen_tcp(self.config.host, self.config.port)
        self._listener = listener
        self.port = port
        self._thread = threading.Thread(target=self._run, name="abb-driver-state-server", daemon=True)
        self._thread.start()
        log.info("StateServer: waiting for connection on %s:%d", self.config.host, self.port)
        return self.port

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def __enter__(self) -> "AbbDriverStateServer":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def joints_rad(self) -> np.ndarray:
        """The robot's joints now (CJointT), radians."""
        with self._lock:
            self._dyn.step(time.monotonic())
            return self._dyn.joints_rad()

    def _run(self) -> None:
        assert self._listener is not None
        while not self._stop.is_set():
            readable, _, _ = select.select([self._listener], [], [], 0.05)
            if not readable:
                continue
            client, addr = self._listener.accept()
            client.settimeout(_SEND_TIMEOUT_S)
            self.connections += 1
            self.sent = []
            log.info("Client at %s connected.", addr[0])
            try:
                self._serve(client)
            except OSError as exc:  # ERR_SOCK_CLOSED / ERR_SOCK_TIMEOUT: wait for a new client
                log.warning("ROS StateServer disconnect: Connection lost (%s). Waiting for new connection.", exc)
            finally:
                client.close()

    def _serve(self, client: socket.socket) -> None:
        while not self._stop.is_set():
            with self._lock:
                now = time.monotonic()
                self._dyn.step(now)
                q = self._dyn.joints_rad()
                moving = self._dyn.path_speed_fraction > 0
            client.sendall(joint_data_frame(q))            # send_joints
            self.sent.append((now, tuple(float(x) for x in q)))
            self.frames_sent += 1
            client.sendall(robot_status_frame(RobotStatus(   # send_status
                in_motion=ROS_TRISTATE_TRUE if moving else ROS_TRISTATE_FALSE)))
            if self._stop.wait(self.config.update_rate_s):   # WaitTime update_rate
                return


def run(config: StateServerConfig, *, duration_s: float | None, print_line) -> int:
    """Run as a process until ``duration_s`` or SIGINT/SIGTERM (the caller's signal handlers set
    the returned-on event). Prints ``LISTENING <port>``."""
    done = threading.Event()
    previous = {s: signal.signal(s, lambda *_: done.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    server = AbbDriverStateServer(config)
    try:
        try:
            port = server.start()
        except OSError as exc:
            log.error("cannot listen on %s:%d: %s", config.host, config.port, exc)
            return 1
        print_line(f"LISTENING {port}")
        done.wait(duration_s)
    finally:
        server.stop()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0

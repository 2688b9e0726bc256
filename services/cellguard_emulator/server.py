"""The controller emulator: a TCP server that behaves like rapid/CgSpeedServer.mod.

Behaviour
    Listens on ``host:port``, one client at a time. Nagle stays on for the accepted socket as
    on the controller (RAPID cannot turn it off, proto/WIRE.md; ``nodelay`` turns it off).
    While a client is connected it streams JOINT_POSITION frames every ``joint_period_s``
    (one write per frame) from a looping IRB-120 pick-and-place trajectory, whose progress
    rate follows the received speed override (see :mod:`cellguard_emulator.dynamics`).

The RAPID modules' timing (float32 clocks) and override handling (SpeedRefresh, the
acknowledgement, the resume gate) are played by :mod:`cellguard_emulator.rapid_task`.

State machine (published in :meth:`Emulator.snapshot`, every transition logged with reason)
    WAITING   no client; robot stopped. -> STOPPED(awaiting_resume) on accept.
    STOPPED   client connected, robot held stopped (reason says why).
              -> RUNNING after ``resume_run_frames`` consecutive valid run frames, each within
              the previous frame's valid_for_ms, once the override gate allows StartMove.
    RUNNING   applying the override. Any of these stops the robot at once (StopMove, no
              reaction delay) and goes to STOPPED: deadline of the last valid frame's
              valid_for_ms passed (``timeout``), a mode-stop frame (``stop_command``), a frame
              the parser rejects (``invalid_frame``), a non-increasing sequence
              (``bad_sequence``).
    Any state -> WAITING when the socket closes (``socket_closed``) or the byte stream is
    desynchronised (``stream_broken``: the connection is closed, as the contract requires).

Inputs
    Speed frames (msg_type 1310), ``cellguard.runtime.wire``; checked for length, type, comm_type,
    reply_code, values and a newer sequence (per connection, modulo 2^31).

Outputs
    JOINT_POSITION frames (msg_type 10) every ``joint_period_s``; with the v2 modules a
    controller status frame (msg_type 1311) after every 5th joint frame; optional ROBOT_STATUS
    (msg_type 13) every 100 ms when ``send_status`` (as a stock abb_driver would).

Configuration (:class:`EmulatorConfig`; CLI flag in brackets)
    ==========================  =====  =============  =====================================
    name                        type   default        meaning
    ==========================  =====  =============  =====================================
    host [--host]               str    127.0.0.1      bind address
    port [--port]               int    11300          TCP port; 0 picks a free one
    joint_period_s [--period-ms] float 0.008 s        JOINT_POSITION period
    reaction_delay_s            float  0.4 s          centre of SpeedRefresh's delay to the robot
    reaction_jitter_s           float  0.1 s          delay drawn from centre +- this (300-500 ms)
    override_rate_percent_per_s float  250 %/s        accel/decel limit on the override
    stop_rate_percent_per_s     float  None           set: StopMove at this fixed rate, no latency
    stopping [--stopping-data]  table  assumed        stop time/distance by speed (braking.py)
    halt [--halt-module]        str    quick          quick (rw6: \\Quick) or path (rw7: no \\Quick)
    resume_run_frames           int    5              consecutive valid run frames to resume
    rapid_logic [--rapid-logic] str    v2             RAPID modules played: v2 today, v1 released
    uptime_days [--uptime-days] float  0              time on the RAPID clocks from task start
    rapid_reaction_s            float  None           cg_reaction_s; None: max(0.5, longest delay)
    speed_init_in_main          bool   True           user's main calls CgSpeedInit
    program_speed_fraction      float  0.5            peak joint speed at 100 % / joint limit
    zones [--no-zones]          bool   True           approach points passed with zones (blends)
    send_timing [--send-timing] str    rapid          joint frames at the task's loop turns, or perfect
    nodelay [--nodelay]         bool   False          Nagle off (the controller cannot: on by default)
    send_status [--send-status] bool   False          also send ROBOT_STATUS every 100 ms
    faults [--fault]            tuple  ()             scheduled faults (:class:`FaultSpec`)
    seed [--seed]               int    0              seed of the garbage bytes
    ==========================  =====  =============  =====================================

Failure behaviour
    Every doubt stops the robot: timeout, invalid frame, sequence error, socket close, send
    timeout. The emulator itself never exits on a client error; it waits for the next client.
"""

from __future__ import annotations

import logging
import random
import select
import socket
import struct
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from enum import StrEnum

from cellguard.runtime import wire
from cellguard_emulator.braking import HaltKind, StoppingData
from cellguard_emulator.dynamics import DynamicsConfig, RobotDynamics
from cellguard_emulator.faults import FaultKind, FaultSpec
from cellguard_emulator.listener import listen_tcp
from cellguard_emulator.rapid_task import (
    DEFAULT_REACTION_S,
    AckGate,
    MotionTask,
    ProgramWatch,
    RapidLogic,
    SendTiming,
    SendTimingConfig,
    ServerTiming,
)
from cellguard_emulator.trajectory import PickPlaceTrajectory

log = logging.getLogger("cellguard_emulator")

STATUS_PERIOD_S = 0.1
_IDLE_WAKE_S = 0.05
_SEND_TIMEOUT_S = 1.0


class EmulatorState(StrEnum):
    WAITING = "WAITING"
    STOPPED = "STOPPED"
    RUNNING = "RUNNING"


class StopReason(StrEnum):
    NOT_STARTED = "not_started"
    AWAITING_RESUME = "awaiting_resume"
    TIMEOUT = "timeout"
    STOP_COMMAND = "stop_command"
    INVALID_FRAME = "invalid_frame"
    BAD_SEQUENCE = "bad_sequence"
    SOCKET_CLOSED = "socket_closed"
    STREAM_BROKEN = "stream_broken"
    FAULT_DISCONNECT = "fault_disconnect"
    SHUTDOWN = "shutdown"


@dataclass(frozen=True, slots=True)
class EmulatorConfig:
    host: str = "127.0.0.1"
    port: int = wire.DEFAULT_CONTROLLER_PORT
    """0 picks a free port (read it from :attr:`Emulator.port`)."""
    joint_period_s: float = wire.DEFAULT_JOINT_PERIOD_MS / 1000.0
    reaction_delay_s: float = 0.4
    reaction_jitter_s: float = 0.1
    override_rate_percent_per_s: float = 250.0
    stop_rate_percent_per_s: float | None = None
    """Set: StopMove brakes the path speed at this fixed rate, no latency (the braking before
    the stopping data). None: per ``stopping``."""
    stopping: StoppingData | None = None
    """Stop time and distance by speed (None: the assumed default, cellguard_emulator.braking)."""
    halt: HaltKind = HaltKind.QUICK
    """Which CgSpeedHalt module is played: quick (RW 6, StopMove \\Quick) or path (RW 7)."""
    resume_run_frames: int = 5
    rapid_logic: RapidLogic = RapidLogic.V2
    """Which RAPID modules to play: v2 (rapid/ today) or v1 (as first released)."""
    uptime_days: float = 0.0
    """How long the RAPID task has run: time on every clock started at task start."""
    rapid_reaction_s: float | None = None
    """cg_reaction_s (v2): the acknowledged override must hold this long before StartMove;
    None: the larger of 0.5 s and the longest reaction delay."""
    speed_init_in_main: bool = True
    """The user's main calls CgSpeedInit (v2 also calls it from the START event routine)."""
    program_speed_fraction: float = 0.5
    """Peak joint speed at 100 % override, as a fraction of each joint's maximum speed."""
    send_timing: SendTiming = SendTiming.RAPID
    """When the task's loop sends a due joint frame: rapid (its WaitTime turns, loop time and
    preemption: :class:`rapid_task.SendTimingConfig`) or perfect (on the dot, as before)."""
    zones: bool = True
    """The program passes its approach points with zones (False: fine points everywhere)."""
    nodelay: bool = False
    """TCP_NODELAY on the client socket. False as on the controller (RAPID keeps Nagle on)."""
    send_status: bool = False
    faults: tuple[FaultSpec, ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0005 <= self.joint_period_s <= 1.0:
            raise ValueError(f"joint_period_s={self.joint_period_s} outside [0.0005, 1.0]")
        if self.resume_run_frames < 1:
            raise ValueError(f"resume_run_frames={self.resume_run_frames} must be >= 1")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port={self.port} outside [0, 65535]")
        if self.uptime_days < 0:
            raise ValueError(f"uptime_days={self.uptime_days} must be >= 0")
        object.__setattr__(self, "rapid_logic", RapidLogic(self.rapid_logic))
        object.__setattr__(self, "send_timing", SendTiming(self.send_timing))
        reaction_max_s = self.dynamics.reaction_max_s  # validates the dynamics too
        if self.rapid_reaction_s is None:
            object.__setattr__(self, "rapid_reaction_s", max(DEFAULT_REACTION_S, reaction_max_s))
        elif self.rapid_reaction_s < 0:
            raise ValueError(f"rapid_reaction_s={self.rapid_reaction_s} must be >= 0")

    @property
    def dynamics(self) -> DynamicsConfig:
        return DynamicsConfig(
            reaction_delay_s=self.reaction_delay_s,
            reaction_jitter_s=self.reaction_jitter_s,
            override_rate_percent_per_s=self.override_rate_percent_per_s,
            stop_rate_percent_per_s=self.stop_rate_percent_per_s,
            stopping=self.stopping,
            halt=self.halt,
            seed=self.seed,
        )

    @property
    def uptime_s(self) -> float:
        return self.uptime_days * 86400.0


@dataclass(frozen=True, slots=True)
class Transition:
    stamp_s: float
    """time.monotonic() of the transition."""
    from_state: EmulatorState
    to_state: EmulatorState
    reason: StopReason | None
    detail: str


@dataclass(frozen=True, slots=True)
class EmulatorSnapshot:
    stamp_s: float
    state: EmulatorState
    stop_reason: StopReason | None
    connected: bool
    connections: int
    commanded_override_percent: float
    """Override of the last valid run frame."""
    applied_override_percent: float
    """Override the path planner applies (the newest SpeedRefresh that has acted)."""
    acknowledged_override_percent: float | None
    """cg_override_ack: the last SpeedRefresh the motion task executed (v2; None before any)."""
    held: bool
    """StopMove in force."""
    program_running: bool
    """The user's motion program is executing."""
    pendant_override_percent: float
    path_speed_fraction: float
    tau_s: float
    joints_rad: tuple[float, ...]
    joint_velocities_rad_s: tuple[float, ...]
    joint_frames_sent: int
    speed_frames_valid: int
    speed_frames_rejected: int
    last_speed_seq: int | None
    last_valid_frame_s: float | None
    """time.monotonic() of the last valid speed frame."""
    parser_errors: dict[str, int] = field(default_factory=dict)


class Emulator:
    """Run the emulator in a background thread: ``start()`` / ``stop()``, or ``with``."""

    def __init__(self, config: EmulatorConfig | None = None) -> None:
        self.config = config or EmulatorConfig()
        self._trajectory = PickPlaceTrajectory(program_speed_fraction=self.config.program_speed_fraction,
                                               zones=self.config.zones)
        self._rng = random.Random(self.config.seed)
        self._lock = threading.Condition()
        self._stop_requested = threading.Event()
        self._thread: threading.Thread | None = None
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._commands: list[tuple[FaultKind, float]] = []
        # state (owned by the loop thread; read under _lock)
        self._state = EmulatorState.WAITING
        self._reason: StopReason | None = StopReason.NOT_STARTED
        self._transitions: list[Transition] = []
        started_s = time.monotonic()
        cfg = self.config
        self._dyn = RobotDynamics(self._trajectory, cfg.dynamics, started_s)
        self._timing = ServerTiming(cfg.rapid_logic, started_s, uptime_s=cfg.uptime_s,
                                    joint_period_s=cfg.joint_period_s,
                                    send_timing=SendTimingConfig(mode=cfg.send_timing, seed=cfg.seed))
        self._motion = MotionTask(cfg.rapid_logic, self._dyn.speed_refresh, started_s,
                                  speed_init_in_main=cfg.speed_init_in_main)
        self._ack_gate = AckGate(started_s, uptime_s=cfg.uptime_s, reaction_s=cfg.rapid_reaction_s,
                                 ack_at_task_start=self._motion.ack_pct)
        self._program_watch = ProgramWatch(started_s)
        self._resume_pending = False
        self._connections = 0
        self._joint_seq = 0
        self._status_seq = -1
        self._joint_ticks = 0
        self._joint_frames_sent = 0
        self._speed_valid = 0
        self._speed_rejected = 0
        self._parser_errors: Counter[str] = Counter()
        self._commanded_percent = 0.0
        self._last_seq: int | None = None
        self._last_valid_s: float | None = None
        self._last_valid_for_ms = 0
        self._first_connect_s: float | None = None
        self._scheduled: list[FaultSpec] = sorted(self.config.faults, key=lambda f: f.at_s)
        self._resume_count = 0
        self._faults_until: dict[FaultKind, float] = {}
        self._held_frame: bytes | None = None
        self._pending_half: tuple[float, bytes] | None = None
        self.port: int = self.config.port

    # ------------------------------------------------------------------ public API

    def start(self) -> int:
        """Bind, listen and start the loop thread. Returns the bound port."""
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        listener, port = listen_tcp(self.config.host, self.config.port)
        listener.setblocking(False)
        self._listener = listener
        self.port = port
        self._thread = threading.Thread(target=self._run, name="cellguard-emulator", daemon=True)
        self._thread.start()
        log.info("listening on %s:%d", self.config.host, self.port)
        return self.port

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the loop, close sockets, join the thread."""
        self._stop_requested.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def __enter__(self) -> "Emulator":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def program_stop(self) -> None:
        """The user's program stops (FlexPendant stop): the robot comes to rest on its path,
        the motion task's interrupts no longer run (thread-safe)."""
        now = time.monotonic()
        with self._lock:
            self._dyn.set_program_running(now, False)
            self._motion.program_stop(now)

    def program_start(self, *, from_main: bool = False) -> None:
        """The user's program starts again: where it stopped (RESTART event) or from main
        (PP to main: interrupts deleted, START event) (thread-safe)."""
        now = time.monotonic()
        with self._lock:
            self._motion.program_start(now, from_main=from_main)
            self._dyn.set_program_running(now, True)

    def set_pendant_override(self, percent: float) -> None:
        """The FlexPendant's speed override, % (thread-safe)."""
        with self._lock:
            self._dyn.set_pendant_override(time.monotonic(), percent)

    def inject_fault(self, kind: FaultKind | str, duration_s: float = 1.0) -> None:
        """Inject a fault into the joint stream now (thread-safe)."""
        with self._lock:
            self._commands.append((FaultKind(kind), float(duration_s)))

    @property
    def state(self) -> EmulatorState:
        with self._lock:
            return self._state

    def transitions(self) -> list[Transition]:
        with self._lock:
            return list(self._transitions)

    def snapshot(self) -> EmulatorSnapshot:
        with self._lock:
            dyn = self._dyn
            return EmulatorSnapshot(
                stamp_s=time.monotonic(),
                state=self._state,
                stop_reason=self._reason,
                connected=self._client is not None,
                connections=self._connections,
                commanded_override_percent=self._commanded_percent,
                applied_override_percent=dyn.applied_override_percent,
                acknowledged_override_percent=self._motion.ack_pct,
                held=dyn.held,
                program_running=dyn.program_running,
                pendant_override_percent=dyn.pendant_override_percent,
                path_speed_fraction=dyn.path_speed_fraction,
                tau_s=dyn.tau_s,
                joints_rad=tuple(float(x) for x in dyn.joints_rad()),
                joint_velocities_rad_s=tuple(float(x) for x in dyn.joint_velocities_rad_s()),
                joint_frames_sent=self._joint_frames_sent,
                speed_frames_valid=self._speed_valid,
                speed_frames_rejected=self._speed_rejected,
                last_speed_seq=self._last_seq,
                last_valid_frame_s=self._last_valid_s,
                parser_errors=dict(self._parser_errors),
            )

    def joints_now(self) -> tuple[float, tuple[float, ...], bool]:
        """(time.monotonic(), joints in radians, running): the robot stepped to this instant, for
        outputs sampled on their own clock (EGM, :mod:`cellguard_emulator.egm_stream`)."""
        with self._lock:
            now = time.monotonic()
            self._dyn.step(now)
            return now, tuple(float(x) for x in self._dyn.joints_rad()), self._state == EmulatorState.RUNNING

    def wait_for(self, state: EmulatorState, timeout_s: float = 5.0) -> bool:
        """Block until the state is ``state`` (True) or the timeout passes (False)."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self._state != state:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._lock.wait(remaining)
            return True

    # ------------------------------------------------------------------ state machine

    def _transition(self, to_state: EmulatorState, reason: StopReason | None, detail: str = "") -> None:
        with self._lock:
            if to_state == self._state and reason == self._reason:
                return
            tr = Transition(time.monotonic(), self._state, to_state, reason, detail)
            self._transitions.append(tr)
            self._state, self._reason = to_state, reason
            self._lock.notify_all()
        level = logging.INFO if to_state == EmulatorState.RUNNING or reason in (
            StopReason.AWAITING_RESUME, StopReason.SHUTDOWN) else logging.WARNING
        log.log(level, "state %s -> %s%s%s", tr.from_state, to_state,
                f" ({reason})" if reason else "", f": {detail}" if detail else "")

    def _stop_robot(self, now: float, reason: StopReason, detail: str, *, to_state=EmulatorState.STOPPED) -> None:
        """CgStop: StopMove at once; v2 also sets the override to 0 (so a resume cannot find
        the planner at the speed from before the stop)."""
        with self._lock:
            self._dyn.stop(now)
            if self.config.rapid_logic == RapidLogic.V2:
                self._motion.write_override(now, 0.0)
        self._resume_count = 0
        self._resume_pending = False
        self._transition(to_state, reason, detail)

    def _start_robot(self, now: float, override_percent: float) -> None:
        """StartMove and RUNNING."""
        with self._lock:
            self._dyn.start(now)
        self._resume_pending = False
        self._transition(EmulatorState.RUNNING, None,
                         f"{self._resume_count} consecutive valid run frames, override {override_percent:.1f} %")

    def _rapid_tick(self, now: float) -> None:
        """Once per loop: the motion task's timer trap, the server's view of the
        acknowledgement, and (v2) StartMove once the acknowledged override allows it."""
        ignored = now < self._faults_until.get(FaultKind.OVERRIDE_IGNORED, 0.0)
        with self._lock:
            if ignored != self._dyn.override_ignored:
                self._dyn.set_override_ignored(now, ignored)
                log.warning("fault %s: the planner %s", FaultKind.OVERRIDE_IGNORED,
                            "runs at 100 % whatever the override" if ignored else "follows the override again")
            self._dyn.step(now)
            self._motion.tick(now)
            ack = self._motion.ack_pct
            commanded = self._motion.override_pct
        self._ack_gate.observe(now, ack)
        if self._resume_pending and self._ack_gate.may_start(commanded):
            self._start_robot(now, commanded)

    # ------------------------------------------------------------------ loop

    def _run(self) -> None:
        try:
            while not self._stop_requested.is_set():
                client = self._accept()
                if client is None:
                    continue
                self._serve(client)
        except Exception:  # a bug: log it, leave the robot stopped
            log.exception("emulator loop failed; robot stopped")
            with self._lock:
                self._dyn.stop(time.monotonic())
            self._transition(EmulatorState.WAITING, StopReason.SHUTDOWN, "internal error")
        finally:
            self._close_client()
            if self._state != EmulatorState.WAITING or self._reason != StopReason.SHUTDOWN:
                with self._lock:
                    self._dyn.stop(time.monotonic())
                self._transition(EmulatorState.WAITING, StopReason.SHUTDOWN, "emulator stopped")

    def _step_dynamics(self, now: float) -> None:
        self._rapid_tick(now)

    def _accept(self) -> socket.socket | None:
        assert self._listener is not None
        readable, _, _ = select.select([self._listener], [], [], 0.02)
        self._step_dynamics(time.monotonic())
        if not readable:
            return None
        try:
            client, addr = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return None
        client.setblocking(True)
        client.settimeout(_SEND_TIMEOUT_S)
        # the controller's socket keeps Nagle on (RAPID has no option for it): a frame waits
        # while the one before is unacknowledged, which the gateway's quick ACKs keep short
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1 if self.config.nodelay else 0)
        with self._lock:
            self._client = client
            self._connections += 1
            self._last_seq = None
            if self._connections == 1:
                self._first_connect_s = time.monotonic()
        self._transition(EmulatorState.STOPPED, StopReason.AWAITING_RESUME, f"client {addr[0]}:{addr[1]} connected")
        return client

    def _close_client(self) -> None:
        with self._lock:
            client, self._client = self._client, None
        if client is not None:
            try:
                client.close()
            except OSError:
                pass

    def _serve(self, client: socket.socket) -> None:
        """The speed server's loop (CgServe): a joint frame when due, every whole
        speed frame waiting, the deadline of the last valid frame; timing per ServerTiming."""
        cfg = self.config
        parser = wire.FrameParser(expected_types=[wire.MSG_SPEED], skip_types=())
        now = time.monotonic()
        timing = self._timing
        timing.on_accept(now)
        next_status = now
        self._resume_count = 0
        self._resume_pending = False
        self._faults_until: dict[FaultKind, float] = {}
        self._held_frame: bytes | None = None
        self._pending_half: tuple[float, bytes] | None = None
        scheduled = self._scheduled  # shared over connections: each fault fires once
        first = self._first_connect_s if self._first_connect_s is not None else now
        try:
            while not self._stop_requested.is_set():
                now = time.monotonic()
                # output first, as CgServe does
                if self._pending_half is not None and now >= self._pending_half[0]:
                    self._send(client, self._pending_half[1])
                    self._pending_half = None
                if timing.joint_due(now):
                    self._send_joint(client, now)
                if cfg.send_status and now >= next_status:
                    self._send(client, _status_frame(self._state == EmulatorState.RUNNING))
                    next_status = now + STATUS_PERIOD_S
                # the loop runs when a RAPID poll would first see something happen (a frame
                # arriving wakes it too), not at every 2 ms poll: the same decisions, less CPU
                wake = [now + _IDLE_WAKE_S, timing.wake_s(now), self._motion.wake_s()]
                if self._resume_pending:
                    wake.append(self._ack_gate.wake_s())
                if cfg.send_status:
                    wake.append(next_status)
                if self._pending_half is not None:
                    wake.append(self._pending_half[0])
                if scheduled:
                    wake.append(first + scheduled[0].at_s)
                timeout = max(0.0, min(wake) - now)
                readable, _, _ = select.select([client], [], [], timeout)
                now = time.monotonic()
                if readable:
                    try:
                        data = client.recv(4096)
                    except (ConnectionError, OSError) as exc:
                        self._stop_robot(now, StopReason.SOCKET_CLOSED, f"recv failed: {exc}", to_state=EmulatorState.WAITING)
                        return
                    if not data:
                        parser.finish()
                        self._log_parser_events(parser)
                        self._stop_robot(now, StopReason.SOCKET_CLOSED, "client closed the connection", to_state=EmulatorState.WAITING)
                        return
                    frames = parser.feed(data)
                    rejected = self._log_parser_events(parser)
                    if rejected:
                        with self._lock:
                            self._speed_rejected += rejected
                    if parser.broken:
                        self._stop_robot(now, StopReason.STREAM_BROKEN, "speed stream desynchronised; closing connection", to_state=EmulatorState.WAITING)
                        return
                    if rejected:
                        self._stop_robot(now, StopReason.INVALID_FRAME, f"{rejected} invalid speed frame(s)")
                        timing.clear_deadline()
                    for frame in frames:
                        assert isinstance(frame, wire.SpeedFrame)
                        self._on_speed_frame(now, frame)
                # deadline of the last valid frame
                if timing.expired(now):
                    timing.clear_deadline()
                    if self._state == EmulatorState.RUNNING:
                        with self._lock:
                            last_s, valid_ms = self._last_valid_s, self._last_valid_for_ms
                        # The real time since that frame (the RAPID clocks above judged it):
                        # shorter than its valid_for_ms is a stop the clocks made up.
                        since = "none yet" if last_s is None else f"the last {(now - last_s) * 1e3:.1f} ms ago"
                        self._stop_robot(now, StopReason.TIMEOUT, f"no valid speed frame within valid_for_ms "
                                                                  f"({since}, valid for {valid_ms} ms)")
                    else:
                        self._resume_count = 0
                        self._resume_pending = False
                # commanded faults
                while scheduled and now >= first + scheduled[0].at_s:
                    spec = scheduled.pop(0)
                    if not self._apply_fault(now, client, spec.kind, spec.duration_s):
                        return
                with self._lock:
                    commands, self._commands = self._commands, []
                for kind, duration_s in commands:
                    if not self._apply_fault(now, client, kind, duration_s):
                        return
                self._rapid_tick(now)
        except (ConnectionError, socket.timeout, OSError) as exc:
            self._stop_robot(time.monotonic(), StopReason.SOCKET_CLOSED, f"send failed: {exc}", to_state=EmulatorState.WAITING)
        finally:
            self._close_client()
            if self._stop_requested.is_set():
                self._stop_robot(time.monotonic(), StopReason.SHUTDOWN, "emulator stopped", to_state=EmulatorState.WAITING)

    def _log_parser_events(self, parser: wire.FrameParser) -> int:
        events = parser.drain_events()
        for ev in events:
            log.warning("speed stream from client: %s: %s", ev.kind, ev.message)
            with self._lock:
                self._parser_errors[ev.kind] += 1
        return len(events)

    def _on_speed_frame(self, now: float, frame: wire.SpeedFrame) -> None:
        with self._lock:
            last = self._last_seq
        if not wire.sequence_is_newer(last, frame.seq):
            with self._lock:
                self._speed_rejected += 1
            log.warning("speed frame seq %d not after %s: rejected", frame.seq, last)
            self._timing.clear_deadline()
            self._stop_robot(now, StopReason.BAD_SEQUENCE, f"seq {frame.seq} after {last}")
            return
        with self._lock:
            self._last_seq = frame.seq
            self._last_valid_s = now
            self._last_valid_for_ms = frame.valid_for_ms
            self._speed_valid += 1
        gap = self._timing.frame_valid(now, frame.valid_for_ms)
        if frame.mode == wire.MODE_STOP:
            if self._state == EmulatorState.RUNNING:
                self._stop_robot(now, StopReason.STOP_COMMAND, f"mode stop, seq {frame.seq}")
            else:
                self._resume_count = 0
                self._resume_pending = False
                if self._reason != StopReason.STOP_COMMAND:
                    self._transition(EmulatorState.STOPPED, StopReason.STOP_COMMAND, f"mode stop, seq {frame.seq}")
            return
        with self._lock:
            self._commanded_percent = frame.override_percent
        if self._state == EmulatorState.RUNNING or self._resume_pending:
            with self._lock:
                self._motion.write_override(now, frame.override_percent)
            return
        # STOPPED: count consecutive valid run frames, each within the last deadline
        self._resume_count = 1 if gap else self._resume_count + 1
        if self._resume_count < self.config.resume_run_frames:
            return
        with self._lock:
            self._motion.write_override(now, frame.override_percent)
        if self.config.rapid_logic == RapidLogic.V1:
            self._start_robot(now, frame.override_percent)  # v1: StartMove at once
        else:
            self._resume_pending = True  # v2: StartMove once the acknowledgement allows (_rapid_tick)
            self._rapid_tick(now)

    # ------------------------------------------------------------------ output and faults

    def _send(self, client: socket.socket, data: bytes) -> None:
        client.sendall(data)

    def _send_joint(self, client: socket.socket, now: float) -> None:
        with self._lock:
            self._dyn.step(now)  # CJointT: the position now
            q = self._dyn.joints_rad()
            self._joint_seq = (self._joint_seq + 1) & 0x7FFFFFFF
            seq = self._joint_seq
            self._joint_ticks += 1
            send_status = (self.config.rapid_logic == RapidLogic.V2
                           and self._joint_ticks % wire.STATUS_EVERY_N_JOINT_FRAMES == 0)
        data = wire.encode_joint_position(wire.JointPositionFrame.from_joints(seq, q.tolist()))
        if send_status:  # CgSendStatus right after CgSendJoints: the same byte stream, in order
            data += wire.encode_controller_status(self._status_frame())
        active = {k for k, until in self._faults_until.items() if now < until}
        if FaultKind.SILENCE in active:
            return
        if FaultKind.MERGED_FRAMES in active:
            if self._held_frame is None:
                self._held_frame = data
                return
            data, self._held_frame = self._held_frame + data, None
        elif self._held_frame is not None:
            data, self._held_frame = self._held_frame + data, None
        if FaultKind.HALF_FRAMES in active and self._pending_half is None:
            half = len(data) // 2 + 3  # not on a field boundary
            self._send(client, data[:half])
            self._pending_half = (now + self.config.joint_period_s / 2, data[half:])
        else:
            if self._pending_half is not None:  # keep the byte order
                self._send(client, self._pending_half[1])
                self._pending_half = None
            self._send(client, data)
        with self._lock:
            self._joint_frames_sent += 1

    def _status_frame(self) -> wire.ControllerStatusFrame:
        """CgSendStatus: cg_override_ack, cg_override_pct, the program state, held, settled."""
        with self._lock:
            motion, dyn = self._motion, self._dyn
            self._status_seq = wire.next_sequence(self._status_seq)
            ack = motion.ack_pct
            return wire.ControllerStatusFrame(
                seq=self._status_seq,
                applied_override_percent=wire.APPLIED_NONE if ack is None else ack,
                commanded_override_percent=min(100.0, max(0.0, motion.override_pct)),
                program_state=self._program_watch.state(time.monotonic(), motion.beat),
                held=wire.TRI_TRUE if dyn.held else wire.TRI_FALSE,
                settled=wire.TRI_TRUE if self._ack_gate.settled else wire.TRI_FALSE,
            )

    def _apply_fault(self, now: float, client: socket.socket, kind: FaultKind, duration_s: float) -> bool:
        """Returns False when the connection was closed by the fault."""
        log.warning("fault injected: %s (%.3f s)", kind, duration_s)
        if kind == FaultKind.DISCONNECT:
            self._stop_robot(now, StopReason.FAULT_DISCONNECT, "fault: disconnect", to_state=EmulatorState.WAITING)
            return False
        if kind == FaultKind.GARBAGE:
            junk = b"\xef\xbe\xad\xde" + bytes(self._rng.getrandbits(8) for _ in range(60))
            self._send(client, junk)
            return True
        self._faults_until[kind] = now + duration_s
        return True


def _status_frame(in_motion: bool) -> bytes:
    """A ROBOT_STATUS frame as a stock abb_driver sends it (msg_type 13)."""
    body = struct.pack("<7i", 1, 0, 0, 0, 1 if in_motion else 0, 2, 1)
    return struct.pack("<iiii", wire.FRAME_LENGTH_BY_TYPE[wire.MSG_STATUS], wire.MSG_STATUS,
                       wire.COMM_TOPIC, wire.REPLY_OK) + body


__all__ = [
    "Emulator",
    "EmulatorConfig",
    "EmulatorSnapshot",
    "EmulatorState",
    "StopReason",
    "Transition",
]

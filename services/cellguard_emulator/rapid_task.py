"""The RAPID speed server's timing and the motion task's override handling, as the controller
runs them: what ``rapid/CgSpeedServer.mod`` and ``rapid/CgSpeedMotion.sys`` compute, statement
for statement where time or the override is concerned.

Two versions of the modules are modelled (``RapidLogic``):

* ``v2``, the modules in ``rapid/`` today: every timer is a RAPID ``clock`` reset when its
  deadline is armed (``cg_frame_clock`` at each valid speed frame, ``cg_joint_clock`` once a
  second, ``cg_ack_clock`` when the motion task acknowledges an override), so no clock
  reading exceeds about a second; every stop writes override 0; a resume waits until the
  planner can be applying no override above the commanded one: every override the motion
  task acknowledged since the last one that has held for the controller's reaction time
  (``cg_reaction_s``) is at most the commanded one.
* ``v1``, the modules as first released (before issue 18), kept so the tests show what they
  catch: one clock ``cg_clock`` from task start, deadlines as ``now + valid_for``, and a
  resume that writes the override and calls ``StartMove`` at once.

A RAPID ``num`` is an IEEE single (exact integers to 2^23): every value below is rounded to
float32 after each operation, as the controller does. ``ClkRead(... \\HighRes)`` counts whole
milliseconds. A task that has run ``uptime_s`` has that much on every clock started at task
start and never reset.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from cellguard.runtime import wire

POLL_S = 0.002
"""CG_POLL_S: the speed server's loop period (WaitTime), seconds."""
CLOCK_RESOLUTION_S = 0.001
"""ClkRead \\HighRes resolution."""
REAPPLY_PERIOD_S = 0.1
"""CG_REAPPLY_S: the motion task's timer trap that re-applies a lost override (v2)."""
CLOCK_SPAN_S = 1.0
"""CG_CLOCK_SPAN_S: the joint clock is restarted once its reading reaches this (v2)."""
BEAT_TIMEOUT_S = 0.3
"""CG_BEAT_TIMEOUT_S: the motion program counts as stopped when its heartbeat is this old."""
BEAT_WRAP = 1000
"""CG_BEAT_WRAP: the motion task's heartbeat counts 0..999."""
DEFAULT_REACTION_S = 0.5
"""cg_reaction_s: the longest time from SpeedRefresh to the robot following it (site setting)."""


class SendTiming(StrEnum):
    RAPID = "rapid"
    """The speed server's loop as the controller runs it (:class:`SendTimingConfig`)."""
    PERFECT = "perfect"
    """Joint frames exactly on their schedule (no poll, no loop time): the emulator before."""


@dataclass(frozen=True, slots=True)
class SendTimingConfig:
    """When the speed server's loop runs, so when a due joint frame goes out (v2).

    The loop (CgServe) is a background task's ``WHILE`` with ``WaitTime CG_POLL_S`` in it: one
    turn takes the wait, rounded up to ``wait_resolution_s`` (1 ms, WaitTime's resolution as
    RAPID's reference gives it), plus the turn's own execution time (the frame checks, the
    CJointT read, the SocketSend; drawn uniformly from ``loop_min_s``-``loop_max_s``), and now
    and then the motion task, which has the higher priority, may hold the interpreter for up
    to ``preempt_max_s`` (with ``preempt_probability`` per turn; off by default: no figure for
    it, and with 1 % of turns held up to 4 ms test_faults' netem-jitter check failed 3 of 9
    runs here, its observer missing the stop's actuation record, not understood). A joint frame
    goes out at the first turn that finds it due, so frames keep an 8 ms period on average with
    a 0-2.6 ms jitter. The loop times are assumptions (not measured on a controller: the
    checklist in docs/real-controller.md); ``SendTiming.PERFECT`` sends on the dot.
    """

    mode: SendTiming = SendTiming.RAPID
    wait_resolution_s: float = 0.001
    loop_min_s: float = 0.0001
    loop_max_s: float = 0.0006
    preempt_probability: float = 0.0
    preempt_max_s: float = 0.004
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", SendTiming(self.mode))
        if not (0 < self.wait_resolution_s and 0 <= self.loop_min_s <= self.loop_max_s
                and 0 <= self.preempt_probability <= 1 and self.preempt_max_s >= 0):
            raise ValueError(f"send timing {self}: needs resolution > 0, 0 <= loop_min <= loop_max, "
                             "0 <= preempt_probability <= 1, preempt_max >= 0")

    def turn_s(self, rng: random.Random) -> float:
        """One turn of the loop: the wait, rounded up to WaitTime's resolution, plus the loop's
        own time and any preemption, seconds."""
        wait = math.ceil(POLL_S / self.wait_resolution_s - 1e-9) * self.wait_resolution_s
        turn = wait + rng.uniform(self.loop_min_s, self.loop_max_s)
        if self.preempt_probability > 0 and rng.random() < self.preempt_probability:
            turn += rng.uniform(0.0, self.preempt_max_s)
        return turn


class RapidLogic(StrEnum):
    V1 = "v1"
    """The modules as first released: one clock from task start, resume at once."""
    V2 = "v2"
    """The modules in rapid/ today."""


def rapid_num(value: float) -> float:
    """``value`` as a RAPID ``num`` holds it (IEEE single precision, round to nearest)."""
    return float(np.float32(value))


class RapidClock:
    """A RAPID ``clock`` (stop-watch), running: ``ClkReset`` + ``ClkStart``, ``ClkRead \\HighRes``."""

    def __init__(self, now_s: float, *, preload_s: float = 0.0) -> None:
        self._zero_s = now_s - preload_s

    def restart(self, now_s: float) -> None:
        """``ClkReset clock; ClkStart clock;``"""
        self._zero_s = now_s

    def when_reads(self, value_s: float) -> float:
        """The monotonic time at which ``read`` first returns at least ``value_s`` (for a
        clock that reads below 2^23 ms, where whole milliseconds are exact)."""
        # the first whole millisecond whose float32 reading is >= value_s (itself a float32,
        # which may sit a hair above the millisecond it stands for)
        ms = math.ceil(value_s / CLOCK_RESOLUTION_S - 1e-3)
        while rapid_num(ms * CLOCK_RESOLUTION_S) < value_s:
            ms += 1
        return self._zero_s + ms * CLOCK_RESOLUTION_S

    def read(self, now_s: float) -> float:
        """``ClkRead(clock \\HighRes)``: whole milliseconds, as a num."""
        ms = math.floor((now_s - self._zero_s) / CLOCK_RESOLUTION_S + 1e-6)
        return rapid_num(ms * CLOCK_RESOLUTION_S)


class ServerTiming:
    """The speed server's deadline (valid_for_ms) and joint-frame schedule, per ``logic``.

    ``frame_valid`` when a valid frame is accepted (returns whether there was a gap: no
    deadline armed, or it had passed), ``expired`` in the loop, ``clear_deadline`` when a frame
    is rejected, ``joint_due`` once per loop (True: send a joint frame now).
    """

    def __init__(self, logic: RapidLogic, now_s: float, *, uptime_s: float, joint_period_s: float,
                 send_timing: SendTimingConfig | None = None) -> None:
        self.logic = RapidLogic(logic)
        self.send_timing = send_timing or SendTimingConfig()
        self._rng = random.Random(self.send_timing.seed)
        self._next_poll_s = now_s
        self.joint_period_s = rapid_num(joint_period_s)
        self._exact_period_s = float(joint_period_s)
        self._perfect_next_s = now_s
        self.have_deadline = False
        # v1: one clock since task start
        self._task_clock = RapidClock(now_s, preload_s=uptime_s)
        self._deadline_s = 0.0
        self._next_joint_s = 0.0
        # v2: one clock per timer, restarted when it is armed
        self._frame_clock = RapidClock(now_s, preload_s=uptime_s)
        self._joint_clock = RapidClock(now_s, preload_s=uptime_s)
        self._valid_for_s = 0.0
        self._joint_due_s = 0.0

    def on_accept(self, now_s: float) -> None:
        self.have_deadline = False
        self._perfect_next_s = now_s
        self._next_poll_s = max(self._next_poll_s, now_s)  # the loop did not turn while no client was there
        if self.logic == RapidLogic.V1:
            self._next_joint_s = self._task_clock.read(now_s)
        else:
            self._joint_clock.restart(now_s)
            self._joint_due_s = 0.0

    def frame_valid(self, now_s: float, valid_for_ms: int) -> bool:
        """A valid frame at ``now_s``: arm the deadline. Returns True if there was a gap."""
        if self.logic == RapidLogic.V1:
            t = self._task_clock.read(now_s)
            gap = (not self.have_deadline) or t > self._deadline_s
            self._deadline_s = rapid_num(t + rapid_num(valid_for_ms / 1000))
        else:
            gap = (not self.have_deadline) or self._frame_clock.read(now_s) > self._valid_for_s
            self._frame_clock.restart(now_s)
            self._valid_for_s = rapid_num(valid_for_ms / 1000)
        self.have_deadline = True
        return gap

    def expired(self, now_s: float) -> bool:
        if not self.have_deadline:
            return False
        if self.logic == RapidLogic.V1:
            return self._task_clock.read(now_s) > self._deadline_s
        return self._frame_clock.read(now_s) > self._valid_for_s

    def clear_deadline(self) -> None:
        self.have_deadline = False

    def wake_s(self, now_s: float) -> float:
        """When the loop must next run to see a joint frame due or the deadline pass: the first
        turn of the task's loop (:class:`SendTimingConfig`) at or after it, so joint frames go
        out with the task's own jitter, not on a perfect 8 ms (v1: every poll; its float32
        steps are not worth solving; ``SendTiming.PERFECT``: at the due time itself)."""
        if self.logic == RapidLogic.V1:
            return now_s + POLL_S
        perfect = self.send_timing.mode == SendTiming.PERFECT
        wake = self._perfect_next_s if perfect else self._joint_clock.when_reads(self._joint_due_s)
        if self.have_deadline:
            wake = min(wake, self._frame_clock.when_reads(self._valid_for_s + CLOCK_RESOLUTION_S))
        if perfect:
            return max(now_s, wake)
        return max(now_s, self.poll_at_or_after(wake))

    def poll_at_or_after(self, t_s: float) -> float:
        """The first turn of the loop at or after ``t_s`` (the turns advance once, in order)."""
        while self._next_poll_s < t_s - 1e-9:
            self._next_poll_s += self.send_timing.turn_s(self._rng)
        return self._next_poll_s

    def joint_due(self, now_s: float) -> bool:
        """Once per loop: True when a joint frame is due (the schedule moves on by a period)."""
        period = self.joint_period_s
        if self.logic == RapidLogic.V2 and self.send_timing.mode == SendTiming.PERFECT:
            # on the dot: an exact schedule, without the module's float32 sums and clock restarts
            if now_s < self._perfect_next_s - 1e-9:
                return False
            self._perfect_next_s += self._exact_period_s
            if self._perfect_next_s < now_s:
                self._perfect_next_s = now_s + self._exact_period_s
            return True
        if self.logic == RapidLogic.V1:
            t = self._task_clock.read(now_s)
            if t < self._next_joint_s:
                return False
            self._next_joint_s = rapid_num(self._next_joint_s + period)
            if self._next_joint_s < t:
                self._next_joint_s = rapid_num(t + period)
            return True
        t = self._joint_clock.read(now_s)
        if t < self._joint_due_s:
            return False
        self._joint_due_s = rapid_num(self._joint_due_s + period)
        if self._joint_due_s < t:
            self._joint_due_s = rapid_num(t + period)
        if t >= CLOCK_SPAN_S:
            # keep the clock below a second: restart it, the schedule moves with it (the
            # restart loses up to the clock's 1 ms resolution once a second)
            self._joint_clock.restart(now_s)
            self._joint_due_s = rapid_num(self._joint_due_s - t)
        return True


class AckGate:
    """v2: the speed server's view of the motion task's acknowledged override (CgWatchAck).

    ``observe`` every loop with ``cg_override_ack``. ``ceiling_pct`` bounds every override the
    path planner may still be applying: the highest acknowledged since the last value that has
    held for ``reaction_s`` (then every SpeedRefresh executed has acted), 100 until known.
    StartMove is allowed when an override has been acknowledged and the ceiling is not above
    the commanded one (CgTryStart).
    """

    def __init__(self, now_s: float, *, uptime_s: float, reaction_s: float,
                 ack_at_task_start: float | None) -> None:
        """The task started ``uptime_s`` ago, when the motion task acknowledged
        ``ack_at_task_start`` (its start-up SpeedRefresh) and CgWatchAck first saw it."""
        self.reaction_s = rapid_num(reaction_s)
        self._clock = RapidClock(now_s, preload_s=uptime_s)
        self._seen = -1.0 if ack_at_task_start is None else ack_at_task_start
        self._settled = False
        self.ceiling_pct = max(100.0, self._seen)
        self.observe(now_s, ack_at_task_start)

    def observe(self, now_s: float, ack_percent: float | None) -> None:
        ack = -1.0 if ack_percent is None else ack_percent
        if ack != self._seen:
            self._seen = ack
            self.ceiling_pct = max(self.ceiling_pct, ack)
            self._clock.restart(now_s)
            self._settled = False
        # once settled the clock is no longer read: it may then run for days unread
        if not self._settled and self._clock.read(now_s) >= self.reaction_s:
            self._settled = True
            self.ceiling_pct = self._seen

    def wake_s(self) -> float:
        """When the acknowledged value will have held for ``reaction_s`` (inf once settled)."""
        return math.inf if self._settled else self._clock.when_reads(self.reaction_s)

    @property
    def settled(self) -> bool:
        """cg_ack_settled: the acknowledged value has held for ``reaction_s``."""
        return self._settled

    def may_start(self, commanded_percent: float) -> bool:
        return self._seen >= 0 and self.ceiling_pct <= commanded_percent


class ProgramWatch:
    """CgProgramState: the motion program's state from its heartbeat (cg_motion_beat)."""

    def __init__(self, now_s: float) -> None:
        self._clock = RapidClock(now_s)
        self._seen = -1

    def state(self, now_s: float, beat: int) -> int:
        if beat != self._seen:
            self._seen = beat
            self._clock.restart(now_s)
            return wire.PROGRAM_RUNNING
        if self._seen < 0:
            return wire.PROGRAM_UNKNOWN
        if self._clock.read(now_s) < rapid_num(BEAT_TIMEOUT_S):
            return wire.PROGRAM_RUNNING
        return wire.PROGRAM_STOPPED


class MotionTask:
    """The user's motion task with CgSpeedMotion.sys: the override PERS, its IPers trap
    (SpeedRefresh, then the acknowledgement PERS in v2), the v2 timer trap and event routines.

    ``refresh`` is called with (now_s, override_percent) for every SpeedRefresh executed.
    IPers does not fire for a change made while the program is stopped (the change is lost
    until something re-applies it).
    """

    def __init__(self, logic: RapidLogic, refresh, now_s: float, *, speed_init_in_main: bool = True,
                 initial_override_percent: float = 0.0) -> None:
        self.logic = RapidLogic(logic)
        self._refresh = refresh
        self.override_pct = initial_override_percent
        """cg_override_pct, written by the speed server."""
        self.ack_pct: float | None = None
        """cg_override_ack (v2): the override of the last SpeedRefresh executed, None before any."""
        self.running = False
        self.interrupts_connected = False
        self.beat = 0
        """cg_motion_beat: counted by the timer trap while the program executes (v2)."""
        self.speed_init_in_main = speed_init_in_main
        self._next_reapply_s = now_s
        self.program_start(now_s, from_main=True)

    def wake_s(self) -> float:
        """When the timer trap runs next (inf when it is not connected)."""
        if self.logic != RapidLogic.V2 or not (self.running and self.interrupts_connected):
            return math.inf
        return self._next_reapply_s

    def write_override(self, now_s: float, override_percent: float) -> None:
        """The speed server writes cg_override_pct (only changes fire IPers)."""
        if override_percent == self.override_pct:
            return
        self.override_pct = override_percent
        if self.running and self.interrupts_connected:
            self._apply(now_s)

    def tick(self, now_s: float) -> None:
        """The v2 timer trap (every REAPPLY_PERIOD_S while the program runs)."""
        if self.logic != RapidLogic.V2 or not (self.running and self.interrupts_connected):
            return
        if now_s >= self._next_reapply_s:
            self._next_reapply_s = now_s + REAPPLY_PERIOD_S
            if self.ack_pct != self.override_pct:
                self._apply(now_s)
            self.beat = (self.beat + 1) % BEAT_WRAP

    def program_stop(self, now_s: float) -> None:
        self.running = False

    def program_start(self, now_s: float, *, from_main: bool) -> None:
        """Start the program: from main (PP to main: interrupts deleted, START event) or
        where it stopped (RESTART event)."""
        self.running = True
        if from_main:
            self.interrupts_connected = False
            if self.logic == RapidLogic.V2 or self.speed_init_in_main:
                # v2: the START event routine calls CgSpeedInit; v1: only the user's main does
                self._speed_init(now_s)
            if self.logic == RapidLogic.V2 and self.speed_init_in_main:
                self._speed_init(now_s)
        elif self.logic == RapidLogic.V2 and self.interrupts_connected:
            self._apply(now_s)  # RESTART event routine: a change made while stopped was lost

    def _speed_init(self, now_s: float) -> None:
        self.interrupts_connected = True
        self._next_reapply_s = now_s + REAPPLY_PERIOD_S
        self._apply(now_s)

    def _apply(self, now_s: float) -> None:
        pct = min(100.0, max(0.0, self.override_pct))
        self._refresh(now_s, pct)
        if self.logic == RapidLogic.V2:
            self.ack_pct = pct


__all__ = ["AckGate", "MotionTask", "RapidClock", "RapidLogic", "SendTiming", "SendTimingConfig", "ServerTiming",
           "POLL_S", "rapid_num"]

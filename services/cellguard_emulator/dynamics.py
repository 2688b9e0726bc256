"""Speed-override dynamics of the emulated robot: the motion planner's side of the controller.

Model (all times monotonic seconds):

* ``speed_refresh(now, pct)`` is RAPID ``SpeedRefresh`` executed by the motion task. It acts
  on the robot only after the path planner's look-ahead has caught up: a delay drawn
  uniformly from ``reaction_delay_s +- reaction_jitter_s`` (300-500 ms by default; the paper
  reports 300-500 ms between ordering a speed change and the robot executing it), never
  before an earlier refresh has acted (the planner applies them in order). The *applied
  override* is the newest refresh that has acted. Nothing resets it: a stop does not, so a
  ``StartMove`` restarts the path at whatever override the planner holds.
* The path speed fraction (0..1) follows applied override / 100 with a rate limit of
  ``override_rate_percent_per_s`` (acceleration and deceleration limit).
* ``stop()`` is RAPID ``StopMove``: it acts at once (no SpeedRefresh reaction delay) and the
  path brakes to rest per the robot's stopping data (:mod:`cellguard_emulator.braking`: stop
  time and distance by the fastest joint's speed; ``halt`` says whether ``\\Quick`` is used);
  refreshes already ordered still act in the planner. ``start()`` is ``StartMove``: the path
  resumes towards the applied override. ``stop_rate_percent_per_s``, when set, is the braking
  before that model: a fixed deceleration of the path speed, no latency.
* The program stopped (FlexPendant stop, ``program_running`` False) brings the path to rest
  as a normal program stop (the program's deceleration after the stop latency); started
  again, it resumes towards the applied override.
* The FlexPendant's speed override (``pendant_override_percent``, 100 by default) scales the
  program's speed on top of SpeedRefresh's: target = applied x pendant / 100 (assumed; check
  on a controller, docs/real-controller.md checklist).
* ``override_ignored`` (the emulator's fault of that name): the planner runs at 100 % whatever
  SpeedRefresh ordered; StopMove and a program stop still bring the path to rest.
* Joint velocity = path speed fraction x trajectory velocity at 100 %, which the trajectory
  keeps within the joint speed limits.
"""

from __future__ import annotations

import random
from collections import deque
from dataclasses import dataclass

import numpy as np

from cellguard.runtime import wire
from cellguard_emulator.braking import BrakeProfile, HaltKind, StoppingData, default_stopping_data
from cellguard_emulator.trajectory import PickPlaceTrajectory


@dataclass(frozen=True, slots=True)
class DynamicsConfig:
    reaction_delay_s: float = 0.4
    """Centre of the delay from SpeedRefresh to the robot following it."""
    reaction_jitter_s: float = 0.1
    """Half-width of the uniform spread around ``reaction_delay_s`` (0: a fixed delay)."""
    override_rate_percent_per_s: float = 250.0
    """Acceleration/deceleration limit on the override: 100 % -> 0 in 0.4 s."""
    stop_rate_percent_per_s: float | None = None
    """Set: StopMove brakes the path speed at this fixed rate with no latency (the model before
    the stopping data; 1000: 100 % -> 0 in 0.1 s). None: per ``stopping``."""
    stopping: StoppingData | None = None
    """Stop time and distance by speed (None: :func:`braking.default_stopping_data`, assumed)."""
    halt: HaltKind = HaltKind.QUICK
    """StopMove \\Quick (RobotWare 6) or without it (RobotWare 7: a normal program stop)."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.reaction_delay_s < 0:
            raise ValueError(f"reaction_delay_s={self.reaction_delay_s} must be >= 0")
        if not 0 <= self.reaction_jitter_s <= self.reaction_delay_s:
            raise ValueError(f"reaction_jitter_s={self.reaction_jitter_s} must be within "
                             f"[0, reaction_delay_s={self.reaction_delay_s}]")
        if self.override_rate_percent_per_s <= 0 or (self.stop_rate_percent_per_s is not None
                                                     and self.stop_rate_percent_per_s <= 0):
            raise ValueError("override and stop rates must be > 0 %/s")
        object.__setattr__(self, "halt", HaltKind(self.halt))

    @property
    def reaction_max_s(self) -> float:
        """The longest delay from SpeedRefresh to the robot following it."""
        return self.reaction_delay_s + self.reaction_jitter_s


class RobotDynamics:
    """Not thread-safe; owned by the emulator loop."""

    def __init__(self, trajectory: PickPlaceTrajectory, config: DynamicsConfig, now_s: float) -> None:
        self.trajectory = trajectory
        self.config = config
        self.tau_s = 0.0
        self.path_speed_fraction = 0.0
        self.applied_override_percent = 0.0
        """The override the planner applies now (the newest SpeedRefresh that has acted)."""
        self.held = True
        """StopMove in force (the robot is held on its path)."""
        self.program_running = True
        self.pendant_override_percent = 100.0
        self.override_ignored = False
        """Fault: the planner runs at 100 % whatever SpeedRefresh ordered."""
        self.stopping = config.stopping or default_stopping_data(
            float(np.degrees(trajectory.limits.max_speed_rad_s[0])))
        self.brake: BrakeProfile | None = None
        """The stop in progress (or the last one), None before any."""
        self.brake_speed_fraction = 0.0
        """The fastest joint's speed, as a fraction of its maximum, when the last stop began."""
        self._pending: deque[tuple[float, float]] = deque()
        self._last_effective_s = now_s
        self._rng = random.Random(config.seed)
        self._last_s = now_s

    # -- commands

    def speed_refresh(self, now_s: float, override_percent: float) -> float:
        """SpeedRefresh ``override_percent`` at ``now_s``; returns when it will act on the robot."""
        self.step(now_s)
        pct = min(wire.OVERRIDE_MAX_PERCENT, max(wire.OVERRIDE_MIN_PERCENT, float(override_percent)))
        cfg = self.config
        delay_s = cfg.reaction_delay_s + self._rng.uniform(-cfg.reaction_jitter_s, cfg.reaction_jitter_s)
        effective_s = max(now_s + delay_s, self._last_effective_s)
        self._last_effective_s = effective_s
        self._pending.append((effective_s, pct))
        return effective_s

    def stop(self, now_s: float) -> None:
        """StopMove: brake at once per the stopping data; the planner's override is kept."""
        self.step(now_s)
        was_moving = self.moving_allowed
        self.held = True
        self._begin_brake(now_s, self.config.halt, was_moving)

    def start(self, now_s: float) -> None:
        """StartMove: the path resumes towards the override the planner holds."""
        self.step(now_s)
        self.held = False

    def set_program_running(self, now_s: float, running: bool) -> None:
        """The program stopped (a normal program stop: the program's deceleration) or started."""
        self.step(now_s)
        was_moving = self.moving_allowed
        self.program_running = running
        if not running:
            self._begin_brake(now_s, HaltKind.PATH, was_moving)

    def _begin_brake(self, now_s: float, kind: HaltKind, was_moving: bool) -> None:
        f0 = self.path_speed_fraction
        if was_moving:
            self.brake = None
        elif self.brake is not None and self.brake.fraction_at(now_s) <= 0.0:
            self.brake = None
        joint_fraction = f0 * float(np.max(np.abs(self.trajectory.velocity_rad_per_tau(self.tau_s))
                                           / self.trajectory.limits.max_speed_rad_s))
        cfg = self.config
        legacy = cfg.stop_rate_percent_per_s is not None
        latency_s = 0.0 if legacy else self.stopping.latency_and_ramp_s(joint_fraction)[0]
        if kind == HaltKind.QUICK:
            if legacy:
                ramp_s = f0 / (cfg.stop_rate_percent_per_s / 100.0)
            else:
                latency_s, ramp_s = self.stopping.latency_and_ramp_s(joint_fraction)
        else:  # a normal program stop: the program's own deceleration
            ramp_s = f0 / (cfg.override_rate_percent_per_s / 100.0)
        profile = BrakeProfile(now_s, f0, latency_s, ramp_s)
        if self.brake is None or profile.end_s < self.brake.end_s:  # a quicker stop takes over
            self.brake = profile
            self.brake_speed_fraction = joint_fraction

    def set_pendant_override(self, now_s: float, percent: float) -> None:
        self.step(now_s)
        self.pendant_override_percent = min(100.0, max(0.0, float(percent)))

    def set_override_ignored(self, now_s: float, ignored: bool) -> None:
        self.step(now_s)
        self.override_ignored = bool(ignored)

    @property
    def moving_allowed(self) -> bool:
        return self.program_running and not self.held

    @property
    def refresh_pending(self) -> bool:
        return bool(self._pending)

    @property
    def override_ceiling_percent(self) -> float:
        """The highest override the planner applies now or will once pending refreshes act."""
        return max([self.applied_override_percent, *(pct for _, pct in self._pending)])

    # -- integration

    def step(self, now_s: float) -> None:
        """Advance to ``now_s``, applying due refreshes at their exact times."""
        while self._last_s < now_s:
            t_next = now_s
            if self._pending and self._pending[0][0] < t_next:
                t_next = max(self._last_s, self._pending[0][0])
            self._integrate(self._last_s, t_next)
            self._last_s = t_next
            while self._pending and self._pending[0][0] <= self._last_s:
                self.applied_override_percent = self._pending.popleft()[1]
        self._last_s = max(self._last_s, now_s)

    def _integrate(self, t0_s: float, t1_s: float) -> None:
        dt_s = t1_s - t0_s
        if dt_s <= 0:
            return
        if not self.moving_allowed:
            self._integrate_brake(t0_s, t1_s)
            return
        applied = 100.0 if self.override_ignored else self.applied_override_percent
        target = applied * self.pendant_override_percent / 1e4
        rate = self.config.override_rate_percent_per_s / 100.0  # fraction per second
        f0 = self.path_speed_fraction
        gap = target - f0
        t_ramp = min(dt_s, abs(gap) / rate)
        f1 = f0 + np.sign(gap) * rate * t_ramp
        # exact integral of the piecewise-linear speed profile
        self.tau_s += 0.5 * (f0 + f1) * t_ramp + f1 * (dt_s - t_ramp)
        self.path_speed_fraction = float(target if t_ramp < dt_s else f1)

    def _integrate_brake(self, t0_s: float, t1_s: float) -> None:
        """Exact integral of the (piecewise-linear) braking profile over [t0, t1]."""
        brake = self.brake
        if brake is None:
            self.path_speed_fraction = 0.0
            return
        cuts = sorted({t0_s, t1_s, *(b for b in brake.breakpoints() if t0_s < b < t1_s)})
        for a, b in zip(cuts, cuts[1:]):
            self.tau_s += 0.5 * (brake.fraction_at(a) + brake.fraction_at(b)) * (b - a)
        self.path_speed_fraction = brake.fraction_at(t1_s)

    # -- outputs

    def joints_rad(self) -> np.ndarray:
        """Shape (6,), radians."""
        return self.trajectory.position_rad(self.tau_s)

    def joint_velocities_rad_s(self) -> np.ndarray:
        """Shape (6,), rad/s."""
        return self.path_speed_fraction * self.trajectory.velocity_rad_per_tau(self.tau_s)

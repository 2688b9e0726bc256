"""The governor's configuration: one frozen dataclass, validated at start (exit 2 on a bad value)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from cellguard.runtime.config import ConfigError
from cellguard.core.iso15066 import IsoConfigError, IsoParams
from cellguard.core.lookahead import HUMAN_PREDICTIONS, LOOKAHEAD_METHODS
from cellguard.core.speed_law import LasotaParams, LawConfigError

LAWS = ("lasota", "iso15066")
PROTECTIVE_ACTIONS = ("override", "stop")
HUMAN_SPEEDS = ("iso13855", "measured", "fixed")
FAULT_CLASSES = ("missing", "stale", "invalid", "sequence", "malformed", "inconsistent", "clock", "internal",
                 "override_not_applied")
DEFAULT_LATCHED = ("sequence", "malformed", "inconsistent", "clock", "internal", "override_not_applied")


@dataclass(frozen=True)
class GovernorSettings:
    # ---- the paper's law (Lasota et al., eq. 1)
    d_stop_m: float = 0.06            # lasota: at or below this separation the override is 0, m
    d_slow_m: float = 0.15            # lasota: from this separation on the override is 100 %, m
    gamma: float = 1.0                # lasota: the law's exponent (1: linear between d_stop and d_slow)
    beta: float = math.nan            # lasota: the law's scale, 1/m^gamma; NaN: the continuous beta (d_slow - d_stop)^-gamma
    allow_discontinuous: bool = False  # lasota: accept a beta that makes alpha(d) jump at d_slow
    # ---- which law
    law: str = "lasota"               # lasota (the paper's law of the separation) | iso15066 (speed from S_p, ISO/TS 15066 speed and separation monitoring)
    # ---- reaction budget (T_r = sensing + transport + compute + controller reaction)
    controller_reaction_s: float = 0.5   # part of T_r: from a speed change at the controller to the robot acting on it (IRB-120: 300-500 ms), s
    transport_latency_s: float = 0.05    # part of T_r: governor -> gateway -> controller (the gateway refuses older commands), s
    compute_latency_s: float = 0.005     # part of T_r: distance + governor computation, s
    # ---- the protective action: which reaction S_p (and the look-ahead horizon) is charged for
    protective_action: str = "override"  # override: a speed change's (controller_reaction_s) | stop: the protective stop's (stop_reaction_s), the override then only slows the robot
    stop_reaction_s: float = 0.1         # protective_action stop: from the stop command at the controller until the robot brakes (StopMove), s
    # ---- the robot (per robot: stopping from full programmed speed)
    stop_time_s: float = 0.4          # T_s: the robot's stopping time from full programmed speed, s
    stop_distance_m: float = 0.25     # S_s: the robot's stopping distance from full programmed speed, m
    robot_speed_full_mps: float = 1.5    # v_r at 100 % override: the program's fastest robot point (measure it: cellguard safety-report --recording), m/s
    # ---- ISO/TS 15066 terms
    intrusion_m: float = 0.01            # C in S_p: how far a body part can reach past where it is sensed (ISO 13855 intrusion distance), m
    human_uncertainty_m: float = 0.02    # Z_d in S_p: the person's position uncertainty (tracking), m
    robot_uncertainty_m: float = 0.01    # Z_r in S_p: the robot's position uncertainty (model, joint measurement), m
    human_speed: str = "iso13855"        # v_h in S_p: iso13855 (2.0 m/s; 1.6 m/s where S_p so computed exceeds 0.5 m) | measured (from the pose stream) | fixed (human_speed_mps)
    human_speed_mps: float = 1.6         # human_speed fixed: v_h, m/s
    human_speed_min_mps: float = 0.3     # human_speed measured: the smallest v_h used (noise, latency), m/s
    human_speed_window_s: float = 0.02   # human_speed measured: its finite-difference window, s
    # ---- look-ahead
    lookahead: bool = False           # judge the predicted minimum separation over the reaction horizon
    lookahead_method: str = "geometric"  # geometric (distance queries) | bound (d - (v_h + v_r,max) H)
    lookahead_horizon_s: float = math.nan  # look-ahead horizon, s; NaN: T_r (iso15066) or T_r + T_s (lasota)
    lookahead_steps: int = 4          # look-ahead: robot poses evaluated over the horizon
    human_prediction: str = "grow"       # grow (radius += v_h tau) | extrapolate (measured velocity)
    # ---- the robot's future from its program (comfort only: S_p and the stop are unchanged)
    program_path: str = ""               # the program's path learned from its cycles (cellguard learn-path, .npz): the easing predicts the separation along it; "" off
    program_path_period_s: float = 0.02  # program_path: the prediction's distance queries at most this often (in between: the last ones, less the measured separation's shrinking), s
    program_path_tolerance_rad: float = 0.05  # program_path: the robot is on the learned path when every joint is within this of it, rad (else the easing falls back to the separation's rate)
    # ---- comfort (never above the law)
    accel_percent_per_s: float = 400.0   # re-acceleration limit, %/s (inf: none)
    decel_percent_per_s: float = 400.0   # anticipated deceleration rate when the separation shrinks, %/s (inf: none)
    ease_lead_s: float = math.nan        # easing to rest ahead of the stop, s; NaN: the command's own delay
    command_margin_m: float = 0.0        # the override commanded keeps the law's limit this far below the separation (a command at the limit bounds the robot's speed in S_p until it has acted, so a dip of noise would stop), m
    restart_hysteresis_m: float = 0.02  # after a stop, restart only this much beyond the stop distance, m
    restart_hold_s: float = 0.5       # after a stop, the separation must stay clear this long before restarting, s
    # ---- fail-safe
    separation_age_limit_s: float = 0.05  # no separation for this long: fault missing, stop, s
    robot_age_limit_s: float = 0.05   # a robot state older than this: fault stale, stop, s
    human_age_limit_s: float = 0.05   # a human pose older than this (look-ahead inputs): fault stale, stop, s
    clock_tolerance_s: float = 0.02      # a stamp further in the future: clocks disagree (fault "clock"), s
    consistency_tolerance_m: float = 0.05  # two sources of the same quantity disagree beyond this (+ motion): fault, m
    latch_faults: tuple[str, ...] = DEFAULT_LATCHED  # fault classes that hold the stop until an operator reset
    # ---- the override the controller applied (its controller_status frames)
    require_controller_status: bool = False  # true: no status (or a stale one) is a fault
    controller_status_age_limit_s: float = 0.2  # require_controller_status: a status older than this is a fault (status every 40 ms: five missed), s
    override_tolerance_percent: float = 2.0     # the override the controller applied may differ from the commanded one by this once controller_reaction_s has passed, %
    # ---- speed supervision from the joints (where the governor has the robot model)
    speed_supervision: bool = True       # the robot's fastest point (joints) must not outrun the commanded override
    speed_tolerance_mps: float = 0.2     # m/s above robot_speed_full_mps x override / 100 before a fault
    speed_window_s: float = 0.1          # s: speed = joint displacement over at least this (joint stamps)
    speed_confirm_s: float = 0.05        # s: a violation counts once every check over this long agrees
    speed_grace_s: float = math.nan      # s an older override may still act; NaN: transport + reaction + stop time
    reset_quiet_s: float = 0.2           # an operator reset needs this long without the fault, s
    period_s: float = 0.01            # the timer: stale inputs and latched faults checked this often, s
    urdf: str = ""                       # robot model for look-ahead and robot speed (default models/irb120)

    def __post_init__(self):
        try:
            self.lasota()
        except LawConfigError as exc:
            raise ConfigError(f"speed law: {exc}") from None
        try:
            self.iso()
        except IsoConfigError as exc:
            raise ConfigError(f"iso15066: {exc}") from None
        choices = {"law": LAWS, "protective_action": PROTECTIVE_ACTIONS, "human_speed": HUMAN_SPEEDS,
                   "lookahead_method": LOOKAHEAD_METHODS,
                   "human_prediction": HUMAN_PREDICTIONS}
        for name, valid in choices.items():
            if getattr(self, name) not in valid:
                raise ConfigError(f"{name} {getattr(self, name)!r}: valid: {', '.join(valid)}")
        for name in ("controller_reaction_s", "transport_latency_s", "compute_latency_s", "stop_reaction_s",
                     "command_margin_m", "restart_hysteresis_m",
                     "restart_hold_s", "reset_quiet_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} {v}: must be finite and >= 0")
        if not (math.isnan(self.ease_lead_s) or 0 <= self.ease_lead_s <= 5):
            raise ConfigError(f"ease_lead_s {self.ease_lead_s}: must be within [0, 5] s (NaN: default)")
        for name in ("accel_percent_per_s", "decel_percent_per_s"):
            v = getattr(self, name)
            if not v > 0:
                raise ConfigError(f"{name} {v}: must be > 0 (inf: no limit)")
        for name in ("human_speed_mps", "human_speed_min_mps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 10):
                raise ConfigError(f"{name} {v}: must be within [0, 10] m/s")
        for name in ("separation_age_limit_s", "robot_age_limit_s", "human_age_limit_s",
                     "controller_status_age_limit_s"):
            v = getattr(self, name)
            if not 0 < v <= 1.0:
                raise ConfigError(f"{name} {v}: must be within (0, 1] s")
        if not (math.isfinite(self.override_tolerance_percent) and 0 <= self.override_tolerance_percent <= 20):
            raise ConfigError(f"override_tolerance_percent {self.override_tolerance_percent}: must be within [0, 20] %")
        if not (math.isfinite(self.speed_tolerance_mps) and 0 <= self.speed_tolerance_mps <= 2.0):
            raise ConfigError(f"speed_tolerance_mps {self.speed_tolerance_mps}: must be within [0, 2] m/s")
        if not 0.04 <= self.speed_window_s <= 1.0:
            raise ConfigError(f"speed_window_s {self.speed_window_s}: must be within [0.04, 1] s (shorter: "
                              f"arrival jitter of the joint samples would pass for speed)")
        if not 0 <= self.speed_confirm_s <= 0.5:
            raise ConfigError(f"speed_confirm_s {self.speed_confirm_s}: must be within [0, 0.5] s")
        floor_s = self.controller_reaction_s + self.stop_time_s
        if not (math.isnan(self.speed_grace_s) or floor_s <= self.speed_grace_s <= 10.0):
            raise ConfigError(f"speed_grace_s {self.speed_grace_s}: must be within [controller_reaction_s + "
                              f"stop_time_s = {floor_s:.3f}, 10] s (NaN: default)")
        if not 0 < self.period_s <= self.separation_age_limit_s:
            raise ConfigError(f"period_s {self.period_s}: must be within (0, separation_age_limit_s]")
        if not 0 < self.human_speed_window_s <= 0.2:
            raise ConfigError(f"human_speed_window_s {self.human_speed_window_s}: must be within (0, 0.2] s")
        if not (math.isnan(self.lookahead_horizon_s) or 0 <= self.lookahead_horizon_s <= 5):
            raise ConfigError(f"lookahead_horizon_s {self.lookahead_horizon_s}: must be within [0, 5] s (NaN: default)")
        if not 1 <= self.lookahead_steps <= 64:
            raise ConfigError(f"lookahead_steps {self.lookahead_steps}: must be within 1..64")
        if self.program_path and self.law != "iso15066":
            raise ConfigError(f"program_path {self.program_path!r}: only with law iso15066 (its easing uses it)")
        if not 0 <= self.program_path_period_s <= 0.1:
            raise ConfigError(f"program_path_period_s {self.program_path_period_s}: must be within [0, 0.1] s")
        if not 0 < self.program_path_tolerance_rad <= 0.5:
            raise ConfigError(f"program_path_tolerance_rad {self.program_path_tolerance_rad}: must be within (0, 0.5] rad")
        if not (math.isfinite(self.clock_tolerance_s) and self.clock_tolerance_s > 0):
            raise ConfigError(f"clock_tolerance_s {self.clock_tolerance_s}: must be > 0")
        if not (math.isfinite(self.consistency_tolerance_m) and self.consistency_tolerance_m > 0):
            raise ConfigError(f"consistency_tolerance_m {self.consistency_tolerance_m}: must be > 0")
        unknown = [f for f in self.latch_faults if f not in FAULT_CLASSES]
        if unknown:
            raise ConfigError(f"latch_faults {unknown}: unknown fault classes; valid: {', '.join(FAULT_CLASSES)}")

    # ---- derived
    def lasota(self) -> LasotaParams:
        return LasotaParams(d_stop_m=self.d_stop_m, d_slow_m=self.d_slow_m, gamma=self.gamma,
                            beta=None if math.isnan(self.beta) else self.beta,
                            allow_discontinuous=self.allow_discontinuous)

    @property
    def sensing_latency_s(self) -> float:
        """Worst-case age of the sensed data still used (the largest input age limit)."""
        return max(self.separation_age_limit_s, self.robot_age_limit_s, self.human_age_limit_s)

    @property
    def reaction_time_s(self) -> float:
        """A speed command's reaction: sensing + transport + compute + controller reaction
        (worst case), seconds. Overrides sent within it may still be about to act."""
        return self.sensing_latency_s + self.transport_latency_s + self.compute_latency_s + self.controller_reaction_s

    @property
    def stops_protect(self) -> bool:
        """The protective stop, not the speed change, is what S_p relies on."""
        return self.protective_action == "stop"

    @property
    def protective_reaction_time_s(self) -> float:
        """T_r of S_p, seconds: the speed command's reaction (``reaction_time_s``), or with
        ``protective_action: stop`` sensing + transport + compute + the stop's reaction
        (``stop_reaction_s``), since a stop acts at once (StopMove) while a speed change waits
        for the path planner."""
        if not self.stops_protect:
            return self.reaction_time_s
        return self.sensing_latency_s + self.transport_latency_s + self.compute_latency_s + self.stop_reaction_s

    def reaction_budget(self) -> dict:
        action_s = self.stop_reaction_s if self.stops_protect else self.controller_reaction_s
        return {"sensing_s": self.sensing_latency_s, "transport_s": self.transport_latency_s,
                "compute_s": self.compute_latency_s, "controller_reaction_s": action_s,
                "protective_action": self.protective_action, "total_s": self.protective_reaction_time_s}

    @property
    def horizon_s(self) -> float:
        """The look-ahead horizon: T_r of S_p for iso15066 (its S_p covers stopping), T_r + T_s
        for lasota (d_stop does not), unless configured."""
        if not math.isnan(self.lookahead_horizon_s):
            return self.lookahead_horizon_s
        return self.protective_reaction_time_s + (self.stop_time_s if self.law == "lasota" else 0.0)

    @property
    def ease_lead(self) -> float:
        """How far ahead the easing looks, seconds: by default the delay before a speed command
        acts on the robot (controller reaction + transport) when this configuration covers the
        reaction time (look-ahead or iso15066), so that the override path has brought the robot
        near rest when the law calls for the stop; 0 for the paper's law as published. With
        ``protective_action: stop`` the whole speed-command reaction (``reaction_time_s``, sensing
        included): a command stays the floor of the robot's speed in S_p that long, so the
        easing must already have lowered it where the separation will be then."""
        if not math.isnan(self.ease_lead_s):
            return self.ease_lead_s
        if not self.needs_robot_state:
            return 0.0
        return self.reaction_time_s if self.stops_protect else self.controller_reaction_s + self.transport_latency_s

    @property
    def ease_rate_percent_per_s(self) -> float:
        """The easing's deceleration: decel_percent_per_s, and with a lead no faster than the
        robot's own stop from full speed (100 % in stop_time_s), which the robot can follow."""
        if self.ease_lead > 0 and self.stop_time_s > 0:
            return min(self.decel_percent_per_s, 100.0 / self.stop_time_s)
        return self.decel_percent_per_s

    def iso(self) -> IsoParams:
        fixed = self.human_speed_mps if self.human_speed == "fixed" else math.nan
        return IsoParams(reaction_time_s=self.protective_reaction_time_s, stop_time_s=self.stop_time_s,
                         stop_distance_m=self.stop_distance_m, robot_speed_full_mps=self.robot_speed_full_mps,
                         intrusion_m=self.intrusion_m, human_uncertainty_m=self.human_uncertainty_m,
                         robot_uncertainty_m=self.robot_uncertainty_m, human_speed_mps=fixed,
                         stop_time_scales=self.stops_protect)

    @property
    def speed_grace(self) -> float:
        """How long after a command the controller may still be acting on an older one,
        seconds: transport + controller reaction + braking from full speed (stop_time_s), unless
        configured (never less than reaction + braking)."""
        if not math.isnan(self.speed_grace_s):
            return self.speed_grace_s
        return self.transport_latency_s + self.controller_reaction_s + self.stop_time_s

    @property
    def speed_supervised(self) -> bool:
        """The joint-speed supervision runs: configured on and the law has the robot model."""
        return self.speed_supervision and self.needs_robot_state

    @property
    def speed_supervision_off_reason(self) -> str:
        """Why the speed supervision does not run ("" when it runs)."""
        if self.speed_supervised:
            return ""
        if not self.speed_supervision:
            return "speed supervision off (speed_supervision false)"
        return (f"speed supervision off: law {self.law} without look-ahead has no robot model "
                f"(iso15066 or lookahead turns it on)")

    @property
    def needs_robot_state(self) -> bool:
        return self.law == "iso15066" or self.lookahead

    @property
    def needs_human(self) -> bool:
        return self.human_speed == "measured" or bool(self.program_path) or (
            self.lookahead and (self.lookahead_method == "geometric" or self.human_prediction == "extrapolate"))

    @property
    def needs_model(self) -> bool:
        return self.needs_robot_state

    @property
    def needs_workspace(self) -> bool:
        """Distance queries of predicted poses: the geometric look-ahead, the program path."""
        return (self.lookahead and self.lookahead_method == "geometric") or bool(self.program_path)

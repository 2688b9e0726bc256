"""ISO/TS 15066 speed and separation monitoring: the protective separation distance S_p.

ISO/TS 15066:2016, 5.5.4.2.3, in its constant-speed form::

    S_p = S_h + S_r + S_s + C + Z_d + Z_r

    S_h = v_h (T_r + T_s)   the person's approach while the robot reacts and then stops
    S_r = v_r T_r           the robot's approach towards the person while it reacts
    S_s                     the robot's stopping distance towards the person
    C                       intrusion distance (ISO 13855): how far a body part can reach past
                            what the sensing sees (fingers beyond the tracked hand capsule)
    Z_d, Z_r                position uncertainty of the person (sensing) and of the robot

Units: metres, seconds, metres per second throughout.

Human speed v_h: measured (mocap), or the ISO 13855 defaults: K = 2.0 m/s, and where the
distance so computed exceeds 0.5 m, K = 1.6 m/s with the distance at least 0.5 m
(``iso13855_separation_m``).

Speed scaling. The override fraction ``s`` (0..1) scales the robot's programmed speed, so the
robot's speed towards the person at ``s`` is bounded by ``v_full * s``, where ``v_full`` is the
largest speed of any robot point at 100 % override (a property of the program, from
configuration). Because the controller acts on a command only after the reaction time, the
robot's speed during the reaction is also bounded below by what it does now (measured, from the
joint velocities and the Jacobian at the closest point) and by the overrides already sent and
not yet acted on (``inflight_fraction``). So the robot speed used for a candidate ``s`` is

    v_r(s) = max(v_measured, v_full * max(s, inflight_fraction))

and the stopping distance scales with it: ``S_s(v) = stop_distance_m * max(v/v_full, (v/v_full)^2)``
(linear below full speed, which bounds the quadratic constant-deceleration law from above;
quadratic beyond), likewise the stopping time ``T_s(v) = stop_time_s * max(1, v/v_full)``.
The command is the largest ``s`` with ``separation >= S_p(v_r(s))`` (``iso_override``); if even
``s -> 0`` needs more than the separation, the command is 0 (stop).

Stopping time by speed (``stop_time_scales``). When T_r already holds the stop's own reaction
(the governor's ``protective_action: stop``: T_r ends when the robot starts to brake), what is
left of T_s is the braking itself, which at a constant deceleration takes a time proportional
to the speed: ``T_s(v) = stop_time_s * v/v_full``. The default keeps the configured T_s as a
floor at every speed, as a stop whose latency T_r does not cover needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

ISO13855_K_REACH_MPS = 2.0      # approach speed for distances up to 0.5 m
ISO13855_K_WALK_MPS = 1.6       # approach speed beyond 0.5 m
ISO13855_SWITCH_M = 0.5


class IsoConfigError(ValueError):
    """ISO/TS 15066 parameters refused, with the reason."""


@dataclass(frozen=True)
class IsoParams:
    """Parameters of S_p for one robot. Seconds, metres, metres per second.

    Attributes:
        reaction_time_s: T_r, from the moment the inputs were sensed until the controller
            acts on a command (sensing + transport + compute + controller reaction).
        stop_time_s: T_s, the robot's stopping time from full programmed speed.
        stop_distance_m: S_s, the robot's stopping distance from full programmed speed.
        robot_speed_full_mps: v_full, the largest speed of any robot point at 100 % override.
        intrusion_m: C.
        human_uncertainty_m: Z_d.
        robot_uncertainty_m: Z_r.
        human_speed_mps: v_h; NaN: the ISO 13855 rule (2.0 m/s, 1.6 m/s beyond 0.5 m).
        stop_time_scales: T_s = stop_time_s * v/v_full (braking only: T_r holds the stop's
            latency); False: T_s = stop_time_s * max(1, v/v_full).
    """

    reaction_time_s: float = 0.605
    stop_time_s: float = 0.4
    stop_distance_m: float = 0.25
    robot_speed_full_mps: float = 1.5
    intrusion_m: float = 0.01
    human_uncertainty_m: float = 0.02
    robot_uncertainty_m: float = 0.01
    human_speed_mps: float = math.nan
    stop_time_scales: bool = False

    def __post_init__(self):
        for name in ("reaction_time_s", "stop_time_s", "stop_distance_m", "intrusion_m",
                     "human_uncertainty_m", "robot_uncertainty_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise IsoConfigError(f"{name} = {v}: must be finite and >= 0")
        if not (math.isfinite(self.robot_speed_full_mps) and self.robot_speed_full_mps > 0):
            raise IsoConfigError(f"robot_speed_full_mps = {self.robot_speed_full_mps}: must be finite and > 0")
        if not (math.isnan(self.human_speed_mps) or (math.isfinite(self.human_speed_mps) and self.human_speed_mps >= 0)):
            raise IsoConfigError(f"human_speed_mps = {self.human_speed_mps}: must be >= 0, or NaN for ISO 13855")

    @property
    def uncertainty_m(self) -> float:
        """C + Z_d + Z_r."""
        return self.intrusion_m + self.human_uncertainty_m + self.robot_uncertainty_m


@dataclass(frozen=True)
class SpBreakdown:
    """S_p and its terms (metres), for one robot speed; ``human_speed_mps`` is the v_h used."""

    s_h_m: float
    s_r_m: float
    s_s_m: float
    c_m: float
    z_d_m: float
    z_r_m: float
    human_speed_mps: float
    robot_speed_mps: float

    @property
    def total_m(self) -> float:
        return self.s_h_m + self.s_r_m + self.s_s_m + self.c_m + self.z_d_m + self.z_r_m

    def as_dict(self) -> dict:
        return {"S_p_m": self.total_m, "S_h_m": self.s_h_m, "S_r_m": self.s_r_m, "S_s_m": self.s_s_m,
                "C_m": self.c_m, "Z_d_m": self.z_d_m, "Z_r_m": self.z_r_m,
                "v_h_mps": self.human_speed_mps, "v_r_mps": self.robot_speed_mps}


def stop_distance_m(robot_speed_mps: float, p: IsoParams) -> float:
    """S_s for a robot moving at ``robot_speed_mps`` towards the person."""
    x = max(0.0, robot_speed_mps) / p.robot_speed_full_mps
    return p.stop_distance_m * max(x, x * x)


def stop_time_s(robot_speed_mps: float, p: IsoParams) -> float:
    """T_s for a robot moving at ``robot_speed_mps`` (never below the configured T_s unless
    ``p.stop_time_scales``)."""
    x = max(0.0, robot_speed_mps) / p.robot_speed_full_mps
    return p.stop_time_s * (x if p.stop_time_scales else max(1.0, x))


def breakdown(robot_speed_mps: float, human_speed_mps: float, p: IsoParams, *,
              reaction_covered: bool = False, robot_speed_predicted_mps: float = 0.0) -> SpBreakdown:
    """The terms of S_p for one robot speed and one human speed.

    ``reaction_covered``: the reaction-time parts of S_h and S_r are already in the
    separation (look-ahead over T_r predicted the person's and the robot's motion). Then
    S_h = v_h T_s and S_r = (v_r - robot_speed_predicted_mps)+ T_r, the robot's approach beyond
    the speed the prediction assumed.
    """
    v_r = max(0.0, robot_speed_mps)
    t_s = stop_time_s(v_r, p)
    if reaction_covered:
        s_h = human_speed_mps * t_s
        s_r = max(0.0, v_r - max(0.0, robot_speed_predicted_mps)) * p.reaction_time_s
    else:
        s_h = human_speed_mps * (p.reaction_time_s + t_s)
        s_r = v_r * p.reaction_time_s
    return SpBreakdown(s_h, s_r, stop_distance_m(v_r, p), p.intrusion_m, p.human_uncertainty_m,
                       p.robot_uncertainty_m, human_speed_mps, v_r)


def iso13855_separation_m(robot_speed_mps: float, p: IsoParams, **kw) -> SpBreakdown:
    """S_p with the human speed of ``p`` or, when that is NaN, the ISO 13855 rule:
    with K = 2.0 m/s; if that exceeds 0.5 m, with K = 1.6 m/s but at least 0.5 m (the 0.5 m
    floor goes into C)."""
    if not math.isnan(p.human_speed_mps):
        return breakdown(robot_speed_mps, p.human_speed_mps, p, **kw)
    reach = breakdown(robot_speed_mps, ISO13855_K_REACH_MPS, p, **kw)
    if reach.total_m <= ISO13855_SWITCH_M:
        return reach
    walk = breakdown(robot_speed_mps, ISO13855_K_WALK_MPS, p, **kw)
    if walk.total_m >= ISO13855_SWITCH_M:
        return walk
    return SpBreakdown(walk.s_h_m, walk.s_r_m, walk.s_s_m, walk.c_m + ISO13855_SWITCH_M - walk.total_m,
                       walk.z_d_m, walk.z_r_m, walk.human_speed_mps, walk.robot_speed_mps)


def _sp(v_r: float, v_h: float, p: IsoParams, covered: bool, v_pred: float) -> float:
    """S_p as one float expression (the terms of ``breakdown``, summed in the same order)."""
    v_r = v_r if v_r > 0.0 else 0.0
    x = v_r / p.robot_speed_full_mps
    t_s = p.stop_time_s * (x if x > 1.0 or p.stop_time_scales else 1.0)
    s_s = p.stop_distance_m * (x * x if x > 1.0 else x)
    if covered:
        vp = v_pred if v_pred > 0.0 else 0.0
        s_h = v_h * t_s
        s_r = (v_r - vp if v_r > vp else 0.0) * p.reaction_time_s
    else:
        s_h = v_h * (p.reaction_time_s + t_s)
        s_r = v_r * p.reaction_time_s
    return s_h + s_r + s_s + p.intrusion_m + p.human_uncertainty_m + p.robot_uncertainty_m


def _sp_rule(v_r: float, vh: float, p: IsoParams, covered: bool, v_pred: float) -> float:
    """S_p with human speed ``vh``, or with the ISO 13855 rule when ``vh`` is NaN."""
    if vh == vh:                    # not NaN
        return _sp(v_r, vh, p, covered, v_pred)
    reach = _sp(v_r, ISO13855_K_REACH_MPS, p, covered, v_pred)
    if reach <= ISO13855_SWITCH_M:
        return reach
    walk = _sp(v_r, ISO13855_K_WALK_MPS, p, covered, v_pred)
    return walk if walk >= ISO13855_SWITCH_M else ISO13855_SWITCH_M


def protective_separation_m(robot_speed_mps: float, p: IsoParams, *, human_speed_mps: float | None = None,
                            reaction_covered: bool = False, robot_speed_predicted_mps: float = 0.0) -> float:
    """S_p (metres) for a robot speed towards the person; ``human_speed_mps`` overrides ``p``'s
    (None or NaN: ``p.human_speed_mps``, NaN there meaning the ISO 13855 rule)."""
    vh = p.human_speed_mps if human_speed_mps is None or human_speed_mps != human_speed_mps else human_speed_mps
    return _sp_rule(robot_speed_mps, vh, p, reaction_covered, robot_speed_predicted_mps)


def _linear_coefficients(human_speed_mps: float, p: IsoParams, reaction_covered: bool,
                         robot_speed_predicted_mps: float) -> tuple[float, float]:
    """S_p(v) = a + b v for v in [robot_speed_predicted_mps, v_full] (one human speed)."""
    b = p.reaction_time_s + p.stop_distance_m / p.robot_speed_full_mps
    if p.stop_time_scales:          # T_s = stop_time_s v / v_full: S_h's braking part is linear in v
        t_r = 0.0 if reaction_covered else p.reaction_time_s
        return (human_speed_mps * t_r - (robot_speed_predicted_mps * p.reaction_time_s if reaction_covered else 0.0)
                + p.uncertainty_m, b + human_speed_mps * p.stop_time_s / p.robot_speed_full_mps)
    if reaction_covered:
        a = human_speed_mps * p.stop_time_s - robot_speed_predicted_mps * p.reaction_time_s + p.uncertainty_m
    else:
        a = human_speed_mps * (p.reaction_time_s + p.stop_time_s) + p.uncertainty_m
    return a, b


def iso_override(separation_m: float, p: IsoParams, *, robot_speed_measured_mps: float = 0.0,
                 inflight_fraction: float = 0.0, human_speed_mps: float | None = None,
                 reaction_covered: bool = False) -> tuple[float, float]:
    """The largest override that keeps ``separation_m >= S_p``.

    Args:
        separation_m: the separation (metres); NaN or negative gives 0.
        robot_speed_measured_mps: the robot's speed towards the person now (>= 0 used;
            NaN or inf gives 0).
        inflight_fraction: the largest override fraction (0..1) sent within the last T_r.
        human_speed_mps: measured human speed; None: ``p.human_speed_mps`` / ISO 13855.
        reaction_covered: see ``breakdown`` (look-ahead already covers T_r).

    Returns:
        (override fraction in [0, 1], S_p in metres at the robot speed that fraction allows).
        ``separation_m >= S_p`` holds whenever the fraction is above 0 (checked on the same
        expression ``protective_separation_m`` evaluates).
    """
    v_full = p.robot_speed_full_mps
    if not math.isfinite(robot_speed_measured_mps):
        return 0.0, math.inf
    v_meas = robot_speed_measured_mps if robot_speed_measured_mps > 0.0 else 0.0
    infl = 0.0 if not inflight_fraction > 0.0 else (1.0 if inflight_fraction > 1.0 else inflight_fraction)
    floor_v = max(v_meas, v_full * infl)
    vh = p.human_speed_mps if human_speed_mps is None or human_speed_mps != human_speed_mps else human_speed_mps
    covered = reaction_covered
    sp_floor = _sp_rule(floor_v, vh, p, covered, v_meas)
    if not separation_m >= sp_floor:          # also NaN
        return 0.0, sp_floor
    if floor_v >= v_full:
        return 1.0, sp_floor
    sp_full = _sp_rule(v_full, vh, p, covered, v_meas)
    if sp_full <= separation_m:
        return 1.0, sp_full
    # Between floor_v and v_full, S_p is linear in v for one human speed; with the ISO 13855
    # rule, S_p(v) <= d  <=>  S_p(K=2.0)(v) <= d below 0.5 m and S_p(K=1.6)(v) <= d from 0.5 m.
    k = vh
    if k != k:
        k = ISO13855_K_REACH_MPS if separation_m < ISO13855_SWITCH_M else ISO13855_K_WALK_MPS
    a, b = _linear_coefficients(k, p, covered, v_meas)
    v = min(v_full, max(floor_v, (separation_m - a) / b))
    step = max(1e-12, 1e-9 * v_full)
    for _ in range(60):                       # guard against rounding: never above the law,
        frac = v / v_full                     # checked at the speed the fraction itself gives
        sp_v = _sp_rule(max(floor_v, v_full * frac), vh, p, covered, v_meas)
        if sp_v <= separation_m:
            return frac, sp_v
        v = max(floor_v, v - step)
        step *= 2.0
    return floor_v / v_full, sp_floor

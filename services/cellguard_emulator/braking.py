"""How the emulated IRB-120 brakes on ``StopMove``: stop time and distance by speed.

ABB publishes stopping distances and times of each robot (product specification, "Robot
stopping distances and times", ISO 10218-1 annex B: axes 1-3, stop categories 0 and 1, at
33/66/100 % of maximum speed, arm extension and payload). **The IRB 120 figures were not
reachable from here** (the project's document search found the product specification's
other pages, 3HAC035960-001, but not that table), so the default table below is not ABB's:
it is an assumption, stated here and in services/cellguard_emulator/README.md, and a site replaces it with its own
robot's figures (``--stopping-data FILE``, :func:`load_stopping_data`).

Model. A stop ordered while the fastest joint moves at ``speed_fraction`` of its maximum
speed takes ``stop_time_s(speed_fraction)`` and covers ``stop_distance_deg(speed_fraction)``
of that joint (both interpolated linearly in the table, as ABB's tables are read): the path
keeps its speed for a latency ``L`` (the controller's reaction: the planner takes the stop,
the servo follows) and then falls linearly to rest, so that::

    distance = v * L + v * (T - L) / 2      (v = speed_fraction * axis_speed_deg_s)
    L = 2 * distance / v - T                (clamped to 0..T)

Stop time and distance therefore grow with speed as the table says, not at one fixed
deceleration. ``StopMove \\Quick`` (RobotWare 6, ``CgSpeedHalt_RW6.sys``) brakes per the
table; ``StopMove`` without ``\\Quick`` (RobotWare 7, ``CgSpeedHalt_RW7.sys``) brakes as a
normal program stop, at the program's own deceleration (the emulator's override rate) after
the same latency: longer, as ABB's manual says of a stop without ``\\Quick``.

Default table (assumed, not published): latency 16 ms; then the fastest joint decelerates at
its maximum speed per 0.2 s (from 100 % of its maximum speed to rest in 0.2 s; from the
emulated program's peak, 50 %, in 0.1 s, the emulator's braking before this model). Axis 1
of the IRB 120 turns at 250 deg/s (the robot model's URDF).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

DEFAULT_LATENCY_S = 0.016
"""Assumed: time from StopMove to the robot starting to brake."""
DEFAULT_RAMP_FROM_FULL_S = 0.2
"""Assumed: braking time from 100 % of a joint's maximum speed, after the latency."""
DEFAULT_SOURCE = ("assumed (IRB 120 published figures not reached): latency 16 ms, then "
                  "100 % of a joint's maximum speed to rest in 0.2 s")


class HaltKind(StrEnum):
    QUICK = "quick"
    """StopMove \\Quick (RobotWare 6, CgSpeedHalt_RW6.sys): brake per the stopping data."""
    PATH = "path"
    """StopMove without \\Quick (RobotWare 7, CgSpeedHalt_RW7.sys): a normal program stop."""


@dataclass(frozen=True, slots=True)
class BrakeProfile:
    """One stop: the path speed fraction holds ``start_fraction`` for ``latency_s``, then
    falls linearly to 0 over ``ramp_s`` (seconds)."""

    start_s: float
    start_fraction: float
    latency_s: float
    ramp_s: float

    @property
    def end_s(self) -> float:
        return self.start_s + self.latency_s + self.ramp_s

    def fraction_at(self, t_s: float) -> float:
        dt = t_s - self.start_s - self.latency_s
        if dt <= 0:
            return self.start_fraction
        if self.ramp_s <= 0 or dt >= self.ramp_s:
            return 0.0
        return self.start_fraction * (1.0 - dt / self.ramp_s)

    def breakpoints(self) -> tuple[float, float]:
        return self.start_s + self.latency_s, self.end_s


@dataclass(frozen=True, slots=True)
class StoppingData:
    """A stopping table: at ``speed_percent`` of the axis' maximum speed the stop takes
    ``stop_time_s`` and covers ``stop_distance_deg`` of that axis. Rows in increasing speed."""

    speed_percent: tuple[float, ...]
    stop_time_s: tuple[float, ...]
    stop_distance_deg: tuple[float, ...]
    axis_speed_deg_s: float
    """The axis' maximum speed (100 %), deg/s."""
    source: str = ""

    def __post_init__(self) -> None:
        n = len(self.speed_percent)
        if n == 0 or n != len(self.stop_time_s) or n != len(self.stop_distance_deg):
            raise ValueError("stopping data: speed_percent, stop_time_s and stop_distance_deg need one value per row")
        if any(b <= a for a, b in zip(self.speed_percent, self.speed_percent[1:])) or self.speed_percent[0] <= 0:
            raise ValueError(f"stopping data: speeds must be > 0 and increasing, got {self.speed_percent}")
        if self.axis_speed_deg_s <= 0:
            raise ValueError(f"stopping data: axis_speed_deg_s={self.axis_speed_deg_s} must be > 0")
        for s, t, d in zip(self.speed_percent, self.stop_time_s, self.stop_distance_deg):
            if not (t > 0 and d > 0 and math.isfinite(t) and math.isfinite(d)):
                raise ValueError(f"stopping data row {s} %: time and distance must be finite and > 0")
            v = s / 100.0 * self.axis_speed_deg_s
            if not 0.5 * v * t - 1e-9 <= d <= v * t + 1e-9:
                raise ValueError(f"stopping data row {s} %: {d} deg in {t} s at {v:.1f} deg/s is not a "
                                 "stop (between a ramp from the start, v*t/2, and no braking, v*t)")

    @classmethod
    def from_model(cls, *, latency_s: float, ramp_from_full_s: float, axis_speed_deg_s: float,
                   source: str, speeds_percent=(10.0, 25.0, 33.0, 50.0, 66.0, 75.0, 100.0)) -> "StoppingData":
        """The table of a stop with a fixed latency and a fixed deceleration (100 % to rest in
        ``ramp_from_full_s``)."""
        times, dists = [], []
        for s in speeds_percent:
            f = s / 100.0
            ramp = f * ramp_from_full_s
            v = f * axis_speed_deg_s
            times.append(latency_s + ramp)
            dists.append(v * latency_s + 0.5 * v * ramp)
        return cls(tuple(float(s) for s in speeds_percent), tuple(times), tuple(dists), axis_speed_deg_s, source)

    def _interp(self, values: tuple[float, ...], speed_percent: float) -> float:
        xs = self.speed_percent
        if speed_percent <= xs[0]:  # below the first row: the first row's shape, scaled
            return values[0]
        for i in range(1, len(xs)):
            if speed_percent <= xs[i]:
                w = (speed_percent - xs[i - 1]) / (xs[i] - xs[i - 1])
                return values[i - 1] + w * (values[i] - values[i - 1])
        # above the last row: extrapolate the last interval (faster than any row: longer)
        if len(xs) == 1:
            return values[0] * speed_percent / xs[0]
        w = (speed_percent - xs[-2]) / (xs[-1] - xs[-2])
        return values[-2] + w * (values[-1] - values[-2])

    def stop_time_at(self, speed_fraction: float) -> float:
        """Stop time at ``speed_fraction`` (0..1) of the axis' maximum speed, seconds."""
        return self._interp(self.stop_time_s, speed_fraction * 100.0)

    def stop_distance_at(self, speed_fraction: float) -> float:
        """Stop distance at ``speed_fraction`` of the axis' maximum speed, degrees."""
        pct = speed_fraction * 100.0
        if pct < self.speed_percent[0]:  # the first row's time and latency, distance with the speed
            return self.stop_distance_deg[0] * pct / self.speed_percent[0]
        return self._interp(self.stop_distance_deg, pct)

    def latency_and_ramp_s(self, speed_fraction: float) -> tuple[float, float]:
        """(latency, ramp) of a stop at ``speed_fraction``: the profile whose time and distance
        are the table's."""
        t = self.stop_time_at(speed_fraction)
        v = speed_fraction * self.axis_speed_deg_s
        if v <= 0:
            return 0.0, 0.0
        latency = min(t, max(0.0, 2.0 * self.stop_distance_at(speed_fraction) / v - t))
        return latency, t - latency


def default_stopping_data(axis_speed_deg_s: float) -> StoppingData:
    return StoppingData.from_model(latency_s=DEFAULT_LATENCY_S, ramp_from_full_s=DEFAULT_RAMP_FROM_FULL_S,
                                   axis_speed_deg_s=axis_speed_deg_s, source=DEFAULT_SOURCE)


def load_stopping_data(path: str | Path) -> StoppingData:
    """A stopping table from JSON: ``{"source": "...", "axis_speed_deg_s": 250,
    "rows": [[speed_percent, stop_time_s, stop_distance_deg], ...]}`` (e.g. your robot's
    product specification, stop category 1, axis 1, the arm extension your cell uses)."""
    try:
        doc = json.loads(Path(path).read_text())
        rows = sorted(doc["rows"])
        return StoppingData(tuple(float(r[0]) for r in rows), tuple(float(r[1]) for r in rows),
                            tuple(float(r[2]) for r in rows), float(doc["axis_speed_deg_s"]),
                            str(doc.get("source", path)))
    except (OSError, KeyError, TypeError, IndexError, json.JSONDecodeError) as exc:
        raise ValueError(f"stopping data {path}: {exc!r}; expected {{\"axis_speed_deg_s\": N, "
                         "\"rows\": [[speed_percent, stop_time_s, stop_distance_deg], ...]}") from exc

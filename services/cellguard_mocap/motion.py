"""Scripted human arm motions: the person of a scenario, exact at any time.

A script is plain data (JSON-able), so the same motion drives the mocap service
(``cellguard-mocap --source scripted``) and is the ground truth of the evaluation (the arm
is evaluated at the recorded robot times, independent of what mocap published):

    {
      "start_m": [x, y, z],                      # hand tip at script time 0 (and before)
      "reach_dir": [dx, dy, dz],                 # elbow -> hand tip direction (normalised here)
      "moves": [                                 # in order; each starts where the last ended
        {"label": "approach", "to_m": [x, y, z], "speed_mps": 1.6, "accel_mps2": 8.0},
        {"label": "hold", "hold_s": 1.5},
        ...
      ],
      "arm": {"forearm_length_m": 0.27, "hand_length_m": 0.19, "forearm_radius_m": 0.05,
              "hand_radius_m": 0.065, "elbow_drop_m": 0.08},
      "dropouts": [[from_s, to_s], ...],         # mocap publishes nothing then (script times)
      "active": [from_s, to_s],                  # this sensor publishes only then (null: always)
      "offset_m": [0, 0, 0]                      # sensor error: published = truth + offset
      "start_file": "path"                       # mocap: script time 0 = CLOCK_REALTIME ns in it
    }

A move travels in a straight line with a trapezoidal speed profile (``accel_mps2`` up to
``speed_mps``, cruise, ``accel_mps2`` down to rest); a hold stays put. After the last move
the hand stays where it is. Positions: metres, robot base frame. Times: seconds of script
time (0 = the instant the runner chose, written to ``start_file``).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field

import numpy as np

DEFAULT_ARM = {"forearm_length_m": 0.27, "hand_length_m": 0.19, "forearm_radius_m": 0.05,
               "hand_radius_m": 0.065, "elbow_drop_m": 0.08}
DEFAULT_ACCEL_MPS2 = 8.0
CSV_COLUMNS = ("time_s", "elbow_x", "elbow_y", "elbow_z", "wrist_x", "wrist_y", "wrist_z",
               "hand_x", "hand_y", "hand_z")


class ScriptError(ValueError):
    """A motion script that cannot be used; the message names the field."""


def _vec3(value, name: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ScriptError(f"{name}: expected 3 numbers, got {value!r}") from None
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ScriptError(f"{name}: expected 3 finite numbers (metres), got {value!r}")
    return arr


@dataclass(frozen=True)
class _Piece:
    label: str
    t0_s: float
    t1_s: float
    p0: np.ndarray
    p1: np.ndarray
    speed_mps: float      # cruise speed (0 for a hold)
    accel_mps2: float

    def distance_at(self, t: float) -> float:
        """Distance travelled from p0 at script time t (t0 <= t <= t1), metres."""
        length = float(np.linalg.norm(self.p1 - self.p0))
        if length == 0.0:
            return 0.0
        tau = min(max(t - self.t0_s, 0.0), self.t1_s - self.t0_s)
        v, a = self.speed_mps, self.accel_mps2
        t_acc = v / a
        if length < v * t_acc:            # triangular: never reaches the cruise speed
            t_acc = math.sqrt(length / a)
            v = a * t_acc
        d_acc = 0.5 * a * t_acc * t_acc
        t_cruise = (length - 2 * d_acc) / v
        if tau <= t_acc:
            return 0.5 * a * tau * tau
        if tau <= t_acc + t_cruise:
            return d_acc + v * (tau - t_acc)
        td = min(tau - t_acc - t_cruise, t_acc)
        return min(length, d_acc + v * t_cruise + v * td - 0.5 * a * td * td)


def _move_duration(length: float, v: float, a: float) -> float:
    if length == 0.0:
        return 0.0
    t_acc = v / a
    if length < v * t_acc:
        return 2.0 * math.sqrt(length / a)
    return 2.0 * t_acc + (length - v * t_acc) / v


@dataclass(frozen=True)
class ArmPose:
    """Arm markers at one instant. Each shape (3,), metres, robot base frame."""

    t_s: float
    elbow: np.ndarray
    wrist: np.ndarray
    hand_tip: np.ndarray


@dataclass(frozen=True)
class ArmScript:
    """A compiled motion script (see the module docstring). Immutable."""

    data: dict
    pieces: tuple = field(repr=False)
    reach_dir: np.ndarray = field(repr=False)
    arm: dict = field(repr=False)
    start: np.ndarray = field(repr=False)

    # ------------------------------------------------------------------ building
    @classmethod
    def from_dict(cls, data: dict) -> "ArmScript":
        if not isinstance(data, dict):
            raise ScriptError(f"script: expected an object, got {type(data).__name__}")
        start = _vec3(data.get("start_m"), "start_m")
        reach = _vec3(data.get("reach_dir", (1.0, 0.0, 0.0)), "reach_dir")
        if np.linalg.norm(reach) < 1e-9:
            raise ScriptError("reach_dir: must not be zero")
        reach = reach / np.linalg.norm(reach)
        arm = dict(DEFAULT_ARM)
        for k, v in (data.get("arm") or {}).items():
            if k not in DEFAULT_ARM:
                raise ScriptError(f"arm.{k}: unknown; valid: {', '.join(DEFAULT_ARM)}")
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ScriptError(f"arm.{k}: must be a number >= 0, got {v!r}")
            arm[k] = float(v)
        for k in ("forearm_length_m", "hand_length_m", "forearm_radius_m", "hand_radius_m"):
            if not arm[k] > 0:
                raise ScriptError(f"arm.{k}: must be > 0")
        pieces = []
        t, p = 0.0, start
        for i, mv in enumerate(data.get("moves") or ()):
            name = f"moves[{i}]"
            if not isinstance(mv, dict):
                raise ScriptError(f"{name}: expected an object")
            label = str(mv.get("label", f"move{i}"))
            if "hold_s" in mv:
                h = float(mv["hold_s"])
                if not (math.isfinite(h) and h >= 0):
                    raise ScriptError(f"{name}.hold_s: must be >= 0 seconds")
                pieces.append(_Piece(label, t, t + h, p, p, 0.0, 1.0))
                t += h
                continue
            to = _vec3(mv.get("to_m"), f"{name}.to_m")
            v = float(mv.get("speed_mps", 1.0))
            a = float(mv.get("accel_mps2", DEFAULT_ACCEL_MPS2))
            if not (math.isfinite(v) and v > 0):
                raise ScriptError(f"{name}.speed_mps: must be > 0, got {v}")
            if not (math.isfinite(a) and a > 0):
                raise ScriptError(f"{name}.accel_mps2: must be > 0, got {a}")
            d = _move_duration(float(np.linalg.norm(to - p)), v, a)
            pieces.append(_Piece(label, t, t + d, p, to, v, a))
            t, p = t + d, to
        for key in ("dropouts",):
            for j, w in enumerate(data.get(key) or ()):
                if len(w) != 2 or not (float(w[0]) <= float(w[1])):
                    raise ScriptError(f"{key}[{j}]: expected [from_s, to_s] with from <= to, got {w!r}")
        active = data.get("active")
        if active is not None and (len(active) != 2 or not float(active[0]) <= float(active[1])):
            raise ScriptError(f"active: expected [from_s, to_s] or null, got {active!r}")
        if "offset_m" in data:
            _vec3(data["offset_m"], "offset_m")
        return cls(data=data, pieces=tuple(pieces), reach_dir=reach, arm=arm, start=start)

    # ------------------------------------------------------------------ queries
    @property
    def duration_s(self) -> float:
        return self.pieces[-1].t1_s if self.pieces else 0.0

    def events(self) -> dict[str, tuple[float, float]]:
        """label -> (start_s, end_s) of the first piece with that label."""
        out: dict[str, tuple[float, float]] = {}
        for p in self.pieces:
            out.setdefault(p.label, (p.t0_s, p.t1_s))
        return out

    def hand_tip_at(self, t_s) -> np.ndarray:
        """Hand tip (truth) at script time(s) ``t_s``. Shape (3,) or (n, 3), metres."""
        ts = np.atleast_1d(np.asarray(t_s, dtype=float))
        out = np.empty((ts.size, 3))
        for k, t in enumerate(ts):
            out[k] = self._tip(float(t))
        return out[0] if np.ndim(t_s) == 0 else out

    def _tip(self, t: float) -> np.ndarray:
        if not self.pieces or t <= 0.0:
            return self.start.copy()
        for p in self.pieces:
            if t <= p.t1_s:
                length = float(np.linalg.norm(p.p1 - p.p0))
                if length == 0.0:
                    return p.p0.copy()
                return p.p0 + (p.p1 - p.p0) * (p.distance_at(t) / length)
        return self.pieces[-1].p1.copy()

    def pose_at(self, t_s: float) -> ArmPose:
        """The true arm at script time ``t_s`` (elbow, wrist, hand tip; base frame)."""
        tip = self._tip(float(t_s))
        d = self.reach_dir
        wrist = tip - d * self.arm["hand_length_m"]
        elbow = wrist - d * self.arm["forearm_length_m"] + np.array([0.0, 0.0, -self.arm["elbow_drop_m"]])
        return ArmPose(float(t_s), elbow, wrist, tip)

    def segments_at(self, t_s: float):
        """[(name, a, b, radius_m)] of the true forearm and hand at ``t_s`` (base frame)."""
        p = self.pose_at(t_s)
        return [("forearm", p.elbow, p.wrist, self.arm["forearm_radius_m"]),
                ("hand", p.wrist, p.hand_tip, self.arm["hand_radius_m"])]

    def published_at(self, t_s: float) -> ArmPose | None:
        """What a sensor following this script reports at ``t_s``: the truth plus
        ``offset_m``, or None inside a dropout or outside the ``active`` window."""
        active = self.data.get("active")
        if active is not None and not (float(active[0]) <= t_s < float(active[1])):
            return None
        for w in self.data.get("dropouts") or ():
            if float(w[0]) <= t_s < float(w[1]):
                return None
        p = self.pose_at(t_s)
        off = np.asarray(self.data.get("offset_m", (0.0, 0.0, 0.0)), dtype=float)
        if np.any(off):
            p = ArmPose(p.t_s, p.elbow + off, p.wrist + off, p.hand_tip + off)
        return p

    def hand_speed_at(self, t_s: float, dt_s: float = 1e-3) -> float:
        """|d hand_tip / dt| at ``t_s``, m/s (central difference)."""
        return float(np.linalg.norm(self._tip(t_s + dt_s) - self._tip(t_s - dt_s)) / (2 * dt_s))

    def write_csv(self, path: str, *, rate_hz: float = 500.0, until_s: float | None = None) -> None:
        """The truth as a mocap replay CSV (``cellguard up --human``), from script time 0.

        Dropouts become gaps (no rows); the replay plays it from when mocap starts, so it is
        not synchronised with the robot program (use the scripted source for that)."""
        end = self.duration_s if until_s is None else until_s
        with open(path, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(CSV_COLUMNS)
            for i in range(int(end * rate_hz) + 1):
                t = i / rate_hz
                p = self.published_at(t)
                if p is None:
                    continue
                w.writerow([f"{t:.4f}"] + [f"{v:.6f}" for v in (*p.elbow, *p.wrist, *p.hand_tip)])

"""The robot program's path, learned from the cycles it ran: where the robot goes next.

A robot in a cell runs a program; its path over the next second is knowable without touching
the program, from the cycles already run. ``ProgramPath`` holds them as the joints in the order
run (``q_rad``, shape (N, n)) and, for each sample, the program's own time at 100 % override
(``tau_s``): recorded time scaled by the override the controller applied, so a cycle run at
50 % and one at 100 % give the same path and the same ``tau_s`` per metre of it, and a held
robot (StopMove) does not advance it.

``locate(q, qd)`` finds where on the learned path the robot is now:
- the samples within ``tolerance_rad`` (largest joint difference) of the present joints,
- moving the same way where the robot moves (the path passes the same joints twice when it
  returns along the way it came: its direction tells the two apart),
- one match per pass (a run of consecutive samples), at rest the latest sample of the pass
  that is as near as the nearest (so a robot standing at a fine point is taken to leave it
  now, the soonest it can),
- only passes with ``horizon_tau_s`` of learned path after them, and one per distinct future
  (cycles learned twice give the same one), at most ``max_matches``, nearest first.
None when nothing matches: the robot is off the learned path (a new program, a jog, a
recovery), and whoever predicts from it must fall back to what it does without one.

``ahead(match, tau_s)`` is the joints ``tau_s`` of program time further along the path.

File: ``save`` / ``load`` (.npz: ``q_rad``, ``tau_s``, ``joint_names``, ``source``).
``cellguard.tools.learn_path.learn_from_recording`` learns one from a cell's recording
(``cellguard learn-path``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

MIN_SAMPLE_TAU_S = 0.008         # learned samples: one per this much program time at least...
MIN_SAMPLE_STEP_RAD = 0.005      # ...or per this much joint motion (largest joint), whichever first
MAX_GAP_S = 0.2                  # a gap in the joint samples longer than this breaks the path
MOVING_RAD_S = 0.05              # joints slower than this (largest joint): the robot is at rest
TIE_RAD = 0.002                  # at rest, samples this close to the nearest count as as near


class PathError(ValueError):
    """A path that cannot be learned or loaded; the message says why."""


@dataclass(frozen=True)
class PathMatch:
    """Where on the learned path the robot is: sample ``index`` (its program time ``tau_s``),
    ``distance_rad`` the largest joint difference to it."""

    index: int
    tau_s: float
    distance_rad: float


class ProgramPath:
    def __init__(self, q_rad, tau_s, *, joint_names=(), source: str = ""):
        q = np.asarray(q_rad, dtype=float)
        tau = np.asarray(tau_s, dtype=float)
        if q.ndim != 2 or len(q) < 2 or tau.shape != (len(q),):
            raise PathError(f"a path needs joints of shape (N >= 2, n) and one program time each, got "
                            f"{q.shape} and {tau.shape}")
        if not (np.isfinite(q).all() and np.isfinite(tau).all()):
            raise PathError("the path holds NaN or infinite values")
        if np.any(np.diff(tau) < 0):
            raise PathError("the path's program time goes back")
        self.q_rad = q
        self.tau_s = tau
        self.joint_names = tuple(str(n) for n in joint_names)
        self.source = source
        # the direction of travel at each sample (central difference; one-sided at the ends)
        d = np.empty_like(q)
        d[1:-1] = q[2:] - q[:-2]
        d[0] = q[1] - q[0]
        d[-1] = q[-1] - q[-2]
        self._direction = d

    @property
    def n_joints(self) -> int:
        return self.q_rad.shape[1]

    @property
    def duration_s(self) -> float:
        """Program time covered (s at 100 % override)."""
        return float(self.tau_s[-1] - self.tau_s[0])

    # ------------------------------------------------------------------ learning
    @classmethod
    def learn(cls, samples: Iterable[tuple[int, object, float]], *, joint_names=(), source: str = "") -> "ProgramPath":
        """From (stamp_ns, q_rad, applied override fraction) in time order: the fraction the
        controller applied then (0: held, or not running), in force until the next sample. Of
        the samples, one is kept per ``MIN_SAMPLE_TAU_S`` of program time or
        ``MIN_SAMPLE_STEP_RAD`` of motion; a gap over ``MAX_GAP_S`` adds no program time
        (nothing is known of what the robot did in it)."""
        qs: list[np.ndarray] = []
        taus: list[float] = []
        tau = 0.0
        last_ns = None
        last_fraction = 0.0            # the override in force since the sample before
        for stamp_ns, q_rad, fraction in samples:
            q = np.asarray(q_rad, dtype=float)
            if not np.isfinite(q).all() or not math.isfinite(fraction):
                last_ns = None
                continue
            if qs and q.shape != qs[-1].shape:
                raise PathError(f"joint count changed from {qs[-1].shape[0]} to {q.shape[0]} at {stamp_ns}")
            if last_ns is not None and 0 < stamp_ns - last_ns <= MAX_GAP_S * 1e9:
                tau += (stamp_ns - last_ns) * 1e-9 * last_fraction
            last_ns = stamp_ns
            last_fraction = min(max(fraction, 0.0), 1.0)
            if not qs or (tau - taus[-1] >= MIN_SAMPLE_TAU_S and fraction > 0) \
                    or float(np.max(np.abs(q - qs[-1]))) >= MIN_SAMPLE_STEP_RAD:
                qs.append(q)
                taus.append(tau)
        if len(qs) < 2 or taus[-1] - taus[0] <= 0:
            raise PathError("no motion of the robot's program in the samples (it needs robot_state with the robot "
                            "running and the override the controller applied)")
        return cls(np.array(qs), np.array(taus), joint_names=joint_names, source=source)

    # ------------------------------------------------------------------ where now, where next
    def locate(self, q_rad, qd_rad_s, *, tolerance_rad: float, horizon_tau_s: float,
               max_matches: int = 3) -> list[PathMatch] | None:
        """The passes of the learned path the robot may be on now (see the module doc), nearest
        first; None when it is on none."""
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (self.n_joints,):
            return None
        dist = np.max(np.abs(self.q_rad - q), axis=1)
        near = dist <= tolerance_rad
        qd = np.asarray(qd_rad_s, dtype=float)
        if qd.shape == q.shape and float(np.max(np.abs(qd))) > MOVING_RAD_S:
            moving = True
            near &= self._direction @ qd > 0.0
        else:
            moving = False
        idx = np.flatnonzero(near)
        if not len(idx):
            return None
        # passes: runs of consecutive samples
        breaks = np.flatnonzero(np.diff(idx) > 1) + 1
        matches: list[PathMatch] = []
        for run in np.split(idx, breaks):
            d = dist[run]
            best = float(d.min())
            if moving:
                k = int(run[int(np.argmin(d))])
            else:
                k = int(run[np.flatnonzero(d <= best + TIE_RAD)[-1]])
            if self.tau_s[k] <= self.tau_s[-1] - horizon_tau_s:     # with its future learned
                matches.append(PathMatch(k, float(self.tau_s[k]), best))
        if not matches:
            return None
        matches.sort(key=lambda m: m.distance_rad)
        kept: list[PathMatch] = []
        ends: list[np.ndarray] = []
        for m in matches:
            end = self.ahead(m, horizon_tau_s)
            if any(float(np.max(np.abs(end - e))) <= tolerance_rad for e in ends):
                continue                      # the same future as a nearer pass (another cycle)
            kept.append(m)
            ends.append(end)
            if len(kept) == max_matches:
                break
        return kept

    def ahead(self, match: PathMatch, tau_s: float) -> np.ndarray:
        """The joints ``tau_s`` (program time, >= 0) after ``match`` along the path (linear
        between samples; the path's last sample beyond its end)."""
        t = match.tau_s + max(0.0, tau_s)
        tau = self.tau_s
        j = int(np.searchsorted(tau, t, side="right"))
        if j >= len(tau):
            return self.q_rad[-1].copy()
        i = max(j - 1, match.index)
        t0, t1 = tau[i], tau[j]
        w = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
        return self.q_rad[i] + w * (self.q_rad[j] - self.q_rad[i])

    # ------------------------------------------------------------------ file
    def save(self, path) -> None:
        with open(path, "wb") as fh:
            np.savez(fh, q_rad=self.q_rad, tau_s=self.tau_s, joint_names=np.array(self.joint_names, dtype=str),
                     source=np.array(self.source))

    @classmethod
    def load(cls, path) -> "ProgramPath":
        try:
            with np.load(path, allow_pickle=False) as f:
                return cls(f["q_rad"], f["tau_s"], joint_names=tuple(f["joint_names"].tolist()),
                           source=str(f["source"]))
        except (OSError, KeyError, ValueError) as exc:
            if isinstance(exc, PathError):
                raise PathError(f"{path}: {exc}") from None
            raise PathError(f"{path}: not a learned program path ({type(exc).__name__}: {exc})") from None


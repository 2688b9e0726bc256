"""An offline oracle per scenario: how little cycle time a law that knew the future could lose.

It knows the scripted person's whole motion and the robot's program, and chooses the robot's
path speed (the override, as a fraction of the program at 100 %) over the scenario window to
advance the program as far as possible while **the robot never moves within ``d_stop_m`` of
the arm** (the person may come closer to a robot at rest, as speed and separation monitoring
allows). Its speed obeys the emulated controller's limits:

- up (and down by the override) at most ``override_rate_per_s`` (the emulator's 250 %/s);
- down at once by StopMove: ``brake_latency_s`` at the same speed, then at most
  ``brake_rate_per_s`` (the emulator's assumed stopping data: 16 ms, then the fastest joint
  from 100 % of its maximum speed to rest in 0.2 s; the program at 100 % override runs its
  fastest joint at ``program_speed_fraction`` of its maximum, so 1/(0.2 * 0.5) = 10 per s).

It needs no reaction delay: knowing the future, it orders every change early enough. It also
resumes at once from rest (the controller's resume gate, which waits for an acknowledged
override, is ignored), so it is an optimistic figure for the emulated cell.

Method: greedy latest braking on a ``step_s`` grid. At each step the fastest next speed is
kept only if a StopMove from the state it leads to would still bring the robot to rest
without ever being within ``d_stop_m`` while moving (the arm's future known); else the
present speed under the same test; else StopMove. At rest the robot waits until moving on is
safe by the same test. Greedy is close to the best sequence but not proven optimal (a robot
that waited at the edge of the person's reach could have passed later at speed), so the
figure is the best found, not a bound.

What "safe" means is ``constraint``:

- ``d_stop`` (the default, above): never within ``d_stop_m`` of the arm while moving. It knows
  the person's future, so it owes nothing to the person's possible speed: the most any law
  could keep in the emulated cell.
- ``sp``: the ISO/TS 15066 bound a law of ``iso`` parameters keeps. It still knows the
  person's future, but keeps S_p, which charges the person's possible approach whatever they
  will do: while moving (not in a stop) the separation is at least
  S_p(v) with v = ``robot_speed_full_mps`` x the speed fraction (the fastest point in any
  direction, as the laws charge it), the person still charged at v_h over T_r + T_s
  (``cellguard.core.iso15066``); a StopMove (the protective stop) may go out at any step. So
  a law with those parameters and that speed term keeps at best about this, whatever it
  predicts of the person (greedy: the best found, as above).
- ``sp_path``: the same with the robot's approach taken along its known program path, not
  as the fastest point's speed: while moving, the robot's path over the reaction and its
  braking (the speed fraction held for T_r, then braking at a constant rate over
  T_s(v), ``path_samples`` + 1 phases along it) stays at least v_h (T_r + T_s) + C + Z_d +
  Z_r from the arm where it is now. It bounds what a law that knew the program's path (the
  issue's path learning, with the robot's speed towards the person per link) could keep.

``resume_delay_s`` (default 0: at once) holds a robot at rest that long after moving on has
become safe, and only if it stays safe throughout: the emulated controller's resume gate,
which restarts only once the new override has acted (the reaction delay after the first run
frame), and which even an oracle cannot order early, since the run frame may go out only
once the law allows it.

The ``sp`` modes may also ramp the override down (at ``override_rate_per_s``), and they
order speed changes with no reaction delay, so they too are optimistic for a law.

Geometry: the project's enclosing capsule model (a lower bound of the CAD distance used for
the runs' truth), so the oracle keeps at least the clearance the truth would see.

Units: seconds, metres; speed as a fraction of the program at 100 % override.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from cellguard_mocap.motion import ArmScript
from cellguard.core.iso15066 import ISO13855_K_REACH_MPS, IsoParams, protective_separation_m, stop_time_s
from cellguard.tools.scenarios.plan import Program, capsule_workspace

D_STOP_M = 0.06
CONSTRAINTS = ("d_stop", "sp", "sp_path")


@dataclass(frozen=True)
class OracleLimits:
    override_rate_per_s: float = 2.5
    brake_latency_s: float = 0.016
    brake_rate_per_s: float = 10.0
    step_s: float = 0.01
    d_stop_m: float = D_STOP_M
    constraint: str = "d_stop"          # d_stop | sp | sp_path (the module docstring)
    iso: IsoParams | None = None        # the law's S_p parameters, for sp and sp_path
    path_samples: int = 4               # sp_path: phases along the path beyond the present one
    resume_delay_s: float = 0.0         # at rest: moving on safe this long before the robot moves

    def __post_init__(self):
        if self.constraint not in CONSTRAINTS:
            raise ValueError(f"constraint {self.constraint!r}: one of {', '.join(CONSTRAINTS)}")
        if self.constraint != "d_stop" and self.iso is None:
            raise ValueError(f"constraint {self.constraint} needs the law's IsoParams (iso=...)")


@dataclass(frozen=True)
class OracleResult:
    window_s: float
    progress_s: float
    cycle_time_lost: float
    time_stopped_s: float
    min_separation_moving_m: float
    limits: dict

    def as_dict(self) -> dict:
        return asdict(self)


class _Separation:
    """Capsule separation between the robot at program phase ``phi`` and the arm at script
    time ``t`` (metres), memoised on the grid."""

    def __init__(self, trajectory, script):
        # local: the workspace (fcl, numba kernels) costs 0.4 s at import; a suite is checked without it
        from cellguard.core.workspace import HumanSegment

        self._ws = capsule_workspace()
        self._tr = trajectory
        self._script = script
        self._segment = HumanSegment
        self._arm_cache: dict[int, list] = {}

    def __call__(self, phi_s: float, t_s: float, step_s: float) -> float:
        k = int(round(t_s / step_s))
        segs = self._arm_cache.get(k)
        if segs is None:
            segs = [self._segment(name, a, b, r) for name, a, b, r in self._script.segments_at(k * step_s)]
            self._arm_cache[k] = segs
        return self._ws.min_distance(self._tr.position_rad(phi_s), segs).distance_m


def _braked(f: float, since_order_s: float, lim: OracleLimits) -> float:
    """The speed one step later during a StopMove ordered ``since_order_s`` ago."""
    return f if since_order_s < lim.brake_latency_s else max(0.0, f - lim.brake_rate_per_s * lim.step_s)


def _brake_is_safe(sep, phi: float, f: float, t: float, lim: OracleLimits) -> bool:
    """A StopMove ordered at (t, phi) with speed f: never within d_stop while still moving
    (stepped exactly as ``oracle`` steps a stop in progress)."""
    dt = lim.step_s
    since = 0.0
    while True:
        f = _braked(f, since, lim)
        if f <= 0.0:
            return True
        if sep(phi, t + since, dt) < lim.d_stop_m:
            return False
        phi += f * dt
        since += dt


def _human_speed_mps(p: IsoParams) -> float:
    """v_h of the law: its fixed speed, or 2.0 m/s for the ISO 13855 rule (its larger K)."""
    return p.human_speed_mps if p.human_speed_mps == p.human_speed_mps else ISO13855_K_REACH_MPS


def _sp_allows(sep, phi: float, f: float, t: float, lim: OracleLimits) -> bool:
    """At (t, phi) moving at fraction f: the separation keeps the law's S_p (``sp``), or the
    robot's path over reaction and braking keeps S_h + C + Z_d + Z_r (``sp_path``)."""
    p, dt = lim.iso, lim.step_s
    v_mps = p.robot_speed_full_mps * f
    if lim.constraint == "sp":
        return sep(phi, t, dt) >= protective_separation_m(v_mps, p)
    t_s = stop_time_s(v_mps, p)
    need_m = _human_speed_mps(p) * (p.reaction_time_s + t_s) + p.uncertainty_m
    advance_s = f * (p.reaction_time_s + t_s / 2.0)      # held for T_r, then braked at a constant rate
    n = lim.path_samples
    return all(sep(phi + advance_s * k / n, t, dt) >= need_m for k in range(n + 1))


def _may_move(sep, phi: float, f: float, t: float, lim: OracleLimits) -> bool:
    """Moving on at fraction f for one step from (t, phi) leaves a safe state."""
    dt = lim.step_s
    if lim.constraint == "d_stop":   # and a StopMove from where it leads stays clear
        return sep(phi, t, dt) >= lim.d_stop_m and _brake_is_safe(sep, phi + f * dt, f, t + dt, lim)
    return _sp_allows(sep, phi + f * dt, f, t + dt, lim)


def oracle(script, trajectory, *, phase_at_start_s: float, window_s: float,
           limits: OracleLimits = OracleLimits(), trace: list | None = None) -> OracleResult:
    """The greedy oracle over script time [0, window_s] (see the module docstring).

    ``script``: the scenario's ArmScript; ``trajectory``: the robot program
    (PickPlaceTrajectory); ``phase_at_start_s``: the program phase at script time 0;
    ``trace``: a list to append (script time, program phase, speed fraction) to at every step."""
    lim = limits
    sep = _Separation(trajectory, script)
    dt = lim.step_s
    phi, f, t = phase_at_start_s, 1.0, 0.0
    stopped = 0.0
    min_moving = np.inf
    brake_order_t = None
    ready_since = None                   # at rest: since when moving on has been safe
    up_down = lim.override_rate_per_s * dt

    def candidates(f):          # the fastest first; the sp modes may also ramp down
        if lim.constraint == "d_stop":
            return (min(1.0, f + up_down), f)
        return (min(1.0, f + up_down), f, f - up_down)

    while t < window_s - 1e-9:
        if brake_order_t is None:
            for cand in candidates(f):
                if cand > 0.0 and _may_move(sep, phi, cand, t, lim):
                    if f == 0.0:         # the resume gate: safe throughout resume_delay_s first
                        ready_since = t if ready_since is None else ready_since
                        if t - ready_since < lim.resume_delay_s - 1e-9:
                            break
                        ready_since = None
                    f = cand
                    break
            else:
                ready_since = None
                if f > 0.0:
                    brake_order_t = t
        if brake_order_t is not None:            # a StopMove in progress runs to rest
            f = _braked(f, t - brake_order_t, lim)
            if f <= 0.0:
                brake_order_t = None
        if trace is not None:
            trace.append((t, phi, f))
        if f > 0.0:
            min_moving = min(min_moving, sep(phi, t, dt))
        else:
            stopped += dt
        phi += f * dt
        t += dt
    progress = phi - phase_at_start_s
    return OracleResult(window_s=window_s, progress_s=progress, cycle_time_lost=max(0.0, 1.0 - progress / window_s),
                        time_stopped_s=stopped, min_separation_moving_m=float(min_moving), limits=asdict(lim))


def oracle_for_run(run_dir, *, limits: OracleLimits = OracleLimits()) -> dict | None:
    """The oracle of the scenario a run folder holds (its script, program, phase and window),
    cached in the scenario's folder as ``oracle.json``; None when the run has no truth."""
    run_dir = Path(run_dir)
    cache = run_dir.parent / "oracle.json"
    try:
        run = json.loads((run_dir / "run.json").read_text())
        truth = json.loads((run_dir / "truth.json").read_text())
        script = json.loads((run_dir / "truth_script.json").read_text())
    except (OSError, ValueError):
        return None
    window = truth.get("window_s")
    if run.get("sync_tau_s") is not None:         # the planned phase at script time 0, at full speed
        phase = run["sync_tau_s"] - run["arrival_script_s"]
    else:                                         # an unsynchronised script: where the program was
        phase = truth.get("program_phase_at_start_s")
    if run.get("status") != "ran" or not window or phase is None:
        return None
    key = {"run": run_dir.name, "window_s": window, "phase_at_start_s": phase, "limits": asdict(limits)}
    if cache.exists():
        cached = json.loads(cache.read_text())
        if cached.get("key") == key:
            return cached["result"]
    res = oracle(ArmScript.from_dict(script), Program(run["scenario"]["program_speed_fraction"]).trajectory,
                 phase_at_start_s=phase, window_s=window,
                 limits=limits).as_dict()
    cache.write_text(json.dumps({"key": key, "result": res}, indent=2))
    return res

"""The program's fastest robot point per unit of override, measured from a recording.

``robot_speed_full_mps`` (v_full in S_p: the largest speed of any point of the robot's collision
geometry at 100 % override) is a property of the program the robot runs, so it is best measured
on the program itself, unmodified: record the cell while the robot runs its cycles, then
``cellguard safety-report --recording REC`` reads every ``robot_state`` sample and the
``controller_status`` frame in force at it and reports

* ``full_speed_mps``: the largest fastest-point speed divided by the override the controller
  had settled on (``applied_override_percent`` / 100, with ``settled`` true and no StopMove
  held), over the samples with a settled override of at least ``min_override_percent``;
* ``at_full_override_mps``: the same without the division, over the samples at 100 %;
* how many seconds of settled motion it saw, so a reader can tell whether whole cycles were
  covered (the measure is only as good as the cycles recorded: a path the program did not run
  while recording is not in it).

The speed is the bound ``RobotMotion.max_surface_speed_mps`` (what the governor's speed
supervision bounds) at each recorded pose, for the joint velocity between that sample and the
one before it, taken as the median of ``median_of`` consecutive samples. The joint stamps are
receive times at the gateway, not the controller's sampling times, so the time between two
samples is taken as at least the recording's median sample period: a burst of samples that
arrived together after a stalled host then moves at its real speed (the robot state's own
velocities divide by the few microseconds between them: ``instantaneous_max_mps`` reports
their raw maximum, 1.5-2.6 m/s over 50 recordings of the emulated cell for a program whose
fastest point moves at 1.27 m/s), and a sample the controller or the recorder skipped counts
its whole interval. What is left is a lost sample after a late one (two periods of motion over
less than two periods of stamps): the median of five drops it. This keeps the program's peak
within 0.5 % for the emulated program (tests/test_safety_report.py), and read 1.20-1.27 m/s
(median 1.24) from the 50 recordings of the default scenario subset under the two stop laws. Not the
speed supervision's own estimate (the mean over ``speed_window_s``, confirmed over
``speed_confirm_s``): that reads the emulated program's short peak 5-11 % low, which its
tolerance covers but a v_full in S_p must not. The governor checks the configured v_full
online (its speed supervision stops the robot with a latched ``override_not_applied`` when the
robot outruns it by more than ``speed_tolerance_mps``), so a program changed after the measure
is caught, not trusted.
"""

from __future__ import annotations

import math
import statistics
from collections import deque

import numpy as np

from cellguard.core.lookahead import RobotMotion
from cellguard.tools.report import iter_recording
from cellguard.v1 import messages_pb2 as pb

STREAMS = ("robot_state", "controller_status")


def measure_program_speed(recording, motion: RobotMotion, *, min_override_percent: float = 20.0,
                          median_of: int = 5) -> dict:
    """The program's v_full from a recording (see the module docstring); ``recording`` as
    ``report.iter_recording`` takes it; ``median_of``: consecutive settled samples per median."""
    period_ns = _median_period_ns(recording)
    status = None
    prev = None                                # (joints stamp ns, q) of the last settled sample
    full = at_full = instantaneous = 0.0
    n_used = n_at_full = n_robot = n_unsettled = n_no_status = 0
    t_used_ns = 0
    recent: deque = deque(maxlen=median_of)   # (speed / override fraction, at 100 %) of settled samples

    for stream, _topic, msg, _log_ns in iter_recording(recording, STREAMS, log_time_order=True):
        if stream == "controller_status":
            status = msg
            continue
        n_robot += 1
        if msg.stale or len(msg.positions_rad) != len(msg.velocities_rad_s) or not msg.positions_rad:
            recent.clear()
            prev = None
            continue
        if status is None:
            n_no_status += 1
            continue
        applied = status.applied_override_percent
        if not (status.acknowledged and status.settled == pb.ControllerStatus.TRI_TRUE
                and status.held == pb.ControllerStatus.TRI_FALSE and applied >= min_override_percent):
            n_unsettled += 1
            recent.clear()
            prev = None
            continue
        frac = applied / 100.0
        q = np.asarray(msg.positions_rad, dtype=float)
        raw = motion.max_surface_speed_mps(q, np.asarray(msg.velocities_rad_s, dtype=float))
        if math.isfinite(raw):
            instantaneous = max(instantaneous, raw / frac)
        stamp_ns = msg.joints_stamp_ns or msg.header.stamp_ns
        last, prev = prev, (stamp_ns, q)
        if last is None or not 0 < stamp_ns - last[0] < 200_000_000 or len(last[1]) != len(q):
            recent.clear()                     # no sample just before this one: start again
            continue
        dt_ns = max(stamp_ns - last[0], period_ns)
        speed = motion.max_surface_speed_mps(q, (q - last[1]) * (1e9 / dt_ns))
        if not math.isfinite(speed):
            recent.clear()
            continue
        n_used += 1
        t_used_ns += stamp_ns - last[0]
        recent.append((speed / frac, applied >= 99.5))
        if len(recent) < median_of:
            continue
        full = max(full, statistics.median(v for v, _ in recent))
        if all(at_100 for _, at_100 in recent):
            n_at_full += 1
            at_full = max(at_full, statistics.median(v for v, _ in recent))
    shown = n_used >= median_of and full > 0
    return {
        "full_speed_mps": full if shown else math.nan,
        "at_full_override_mps": at_full if n_at_full else math.nan,
        "instantaneous_max_mps": instantaneous if n_used else math.nan,
        "settled_motion_s": t_used_ns * 1e-9,
        "samples": {"robot_state": n_robot, "used": n_used, "at_full_override": n_at_full,
                    "unsettled_or_held": n_unsettled, "before_any_status": n_no_status},
        "min_override_percent": min_override_percent,
        "median_of": median_of,
    }


def _median_period_ns(recording) -> int:
    """The median time between consecutive robot_state joint stamps (the controller's sample
    period as received), ns; 1 when there are none."""
    stamps = [msg.joints_stamp_ns or msg.header.stamp_ns
              for _s, _t, msg, _l in iter_recording(recording, ("robot_state",), log_time_order=True)]
    gaps = [b - a for a, b in zip(stamps, stamps[1:]) if b > a]
    return int(statistics.median(gaps)) if gaps else 1


def verdict(measured: dict, configured_mps: float) -> str:
    """One line comparing the configured v_full with the measured one."""
    v = measured["full_speed_mps"]
    if not math.isfinite(v):
        return ("no settled motion in the recording (it needs robot_state and controller_status with a "
                "settled override): robot_speed_full_mps not checked")
    if v > configured_mps:
        return (f"UNSAFE: the program's fastest point moves at {v:.3f} m/s per 100 % override, above "
                f"robot_speed_full_mps {configured_mps:.3f} m/s: S_p is too short; raise it to at least {v:.3f}")
    return (f"robot_speed_full_mps {configured_mps:.3f} m/s covers the measured {v:.3f} m/s per 100 % override "
            f"({measured['settled_motion_s']:.1f} s of settled motion; {100.0 * (configured_mps / v - 1.0):.0f} % "
            f"above it)")

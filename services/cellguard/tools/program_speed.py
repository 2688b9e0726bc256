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

The speed is the bound ``RobotMotion.max_surface_speed_mps`` the governor's speed supervision
uses, from the recorded joint positions and velocities. Noise in the velocity estimate can only
raise it. The governor checks the configured v_full online (its speed supervision stops the
robot with a latched ``override_not_applied`` when the robot outruns it), so a program changed
after the measure is caught, not trusted.
"""

from __future__ import annotations

import math

from cellguard.core.lookahead import RobotMotion
from cellguard.tools.report import iter_recording
from cellguard.v1 import messages_pb2 as pb

STREAMS = ("robot_state", "controller_status")


def measure_program_speed(recording, motion: RobotMotion, *, min_override_percent: float = 20.0) -> dict:
    """The program's v_full from a recording (see the module docstring); ``recording`` as
    ``report.iter_recording`` takes it."""
    status = None
    full = at_full = 0.0
    n_used = n_at_full = n_robot = n_unsettled = n_no_status = 0
    t_used_ns = 0
    last_used_ns = None
    for stream, _topic, msg, log_ns in iter_recording(recording, STREAMS, log_time_order=True):
        if stream == "controller_status":
            status = msg
            continue
        n_robot += 1
        if msg.stale or len(msg.positions_rad) != len(msg.velocities_rad_s) or not msg.positions_rad:
            continue
        if status is None:
            n_no_status += 1
            last_used_ns = None
            continue
        applied = status.applied_override_percent
        if not (status.acknowledged and status.settled == pb.ControllerStatus.TRI_TRUE
                and status.held == pb.ControllerStatus.TRI_FALSE and applied >= min_override_percent):
            n_unsettled += 1
            last_used_ns = None
            continue
        speed = motion.max_surface_speed_mps(list(msg.positions_rad), list(msg.velocities_rad_s))
        if not math.isfinite(speed):
            continue
        n_used += 1
        if last_used_ns is not None and 0 < log_ns - last_used_ns < 200_000_000:
            t_used_ns += log_ns - last_used_ns
        last_used_ns = log_ns
        full = max(full, speed / (applied / 100.0))
        if applied >= 99.5:
            n_at_full += 1
            at_full = max(at_full, speed)
    return {
        "full_speed_mps": full if n_used else math.nan,
        "at_full_override_mps": at_full if n_at_full else math.nan,
        "settled_motion_s": t_used_ns * 1e-9,
        "samples": {"robot_state": n_robot, "used": n_used, "at_full_override": n_at_full,
                    "unsettled_or_held": n_unsettled, "before_any_status": n_no_status},
        "min_override_percent": min_override_percent,
    }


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

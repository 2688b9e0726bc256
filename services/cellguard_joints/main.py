"""cellguard-joints: raw joint samples -> robot state (positions, velocity estimate, age).

Behaviour: for every ``joints/raw`` sample from the gateway, checks it (joint count, finite,
within limits plus a tolerance, controller sequence increasing), estimates joint velocities
by finite differences over the controller stamps and publishes ``robot_state`` at once.
When no valid sample arrived within ``age_limit_s`` it publishes ``robot_state`` with
``stale = true`` every ``stale_period_s``.
Inputs: ``joints/raw`` (cellguard.v1.JointSample, ~125 Hz). Outputs: ``robot_state``
(cellguard.v1.RobotState), ``health/joints``.
Failure behaviour: a malformed or invalid sample is logged with its source, counted, and
answered with a stale state (the distance service then reports no valid separation and the
governor stops). Missing samples -> stale state after ``age_limit_s``.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np

from cellguard.runtime import wire
from cellguard.runtime.config import ConfigError, ProcessSettings, parse_service_command_line
from cellguard.runtime.messages import MessageError, Stamper, add_trace, decode_received, now_ns
from cellguard.runtime.service import ServiceRuntime
from cellguard.v1 import messages_pb2 as pb


@dataclass(frozen=True)
class JointsSettings:
    age_limit_s: float = 0.05           # no valid sample for this long: the robot state is stale, s
    stale_period_s: float = 0.01        # while stale, a stale robot state this often, s
    limit_tolerance_rad: float = 0.01   # a joint beyond its URDF limit by more is refused, rad
    urdf: str = ""          # robot model for joint count and limits (default: models/irb120)
    # ABB arms with a J2/J3 parallel linkage report joint 3 against the horizontal; a serial URDF
    # wants it against link 2: q3 - q2 (abb_driver's J23_coupled, factor -1 motor -> joint).
    # The IRB-120 is serial (false, as abb_driver's default for it).
    j23_coupled: bool = False

    def __post_init__(self):
        if not 0 < self.age_limit_s <= 1.0:
            raise ConfigError(f"age_limit_s {self.age_limit_s}: must be within (0, 1] s")
        if not 0 < self.stale_period_s <= self.age_limit_s:
            raise ConfigError(f"stale_period_s {self.stale_period_s}: must be within (0, age_limit_s]")


def uncouple_j23(q_controller_rad: np.ndarray) -> np.ndarray:
    """Controller joints of a J2/J3 parallel-linkage arm -> the serial model's joints (radians):
    joint 3 minus joint 2, the others unchanged (abb_driver ``linkage_transform`` factor -1)."""
    q = np.array(q_controller_rad, float)
    q[2] -= q[1]
    return q


class JointChecker:
    """Validates joint samples against the model's joint count and limits (in the model's
    joints: after the J2/J3 correction when ``j23_coupled``)."""

    def __init__(self, lower_rad, upper_rad, tolerance_rad: float, *, j23_coupled: bool = False):
        self.lower = np.asarray(lower_rad, float) - tolerance_rad
        self.upper = np.asarray(upper_rad, float) + tolerance_rad
        self.j23_coupled = j23_coupled
        self.last_controller_seq = None

    def check(self, sample: pb.JointSample, *, source: str) -> np.ndarray:
        q = np.asarray(sample.positions_rad, float)
        if q.shape != self.lower.shape:
            raise MessageError(source, f"{q.size} joint positions, the model has {self.lower.size}")
        if not np.all(np.isfinite(q)):
            raise MessageError(source, f"joint positions not finite: {q.tolist()}")
        if self.j23_coupled:
            q = uncouple_j23(q)
        bad = np.nonzero((q < self.lower) | (q > self.upper))[0]
        if bad.size:
            j = int(bad[0])
            raise MessageError(source, f"joint {j + 1} at {q[j]:.4f} rad outside its limits "
                                       f"[{self.lower[j]:.4f}, {self.upper[j]:.4f}]")
        seq = sample.controller_seq
        if not wire.sequence_is_newer(self.last_controller_seq, seq):   # newer: modulo 2^31 (it wraps to 0)
            self.last_controller_seq = seq  # a restarted controller starts again; accept from here
            raise MessageError(source, f"controller sequence went back ({seq} after a larger one)")
        self.last_controller_seq = seq
        return q


def run(bus, settings: JointsSettings, *, process: ProcessSettings | None = None) -> None:
    # local: the robot model's modules cost 0.3 s at import (numba kernels); --help needs none
    from cellguard.core.robot_model import load_robot_model

    chain = load_robot_model(settings.urdf or None).chain
    checker = JointChecker(chain.lower_rad, chain.upper_rad, settings.limit_tolerance_rad,
                           j23_coupled=settings.j23_coupled)
    with ServiceRuntime("joints", bus, settings, process=process) as rt:
        pub = rt.publisher("robot_state")
        inbox = rt.inbox()
        inbox.subscribe(rt.session, rt.key("joints/raw"), "raw")
        stamper = Stamper("joints")
        last_q = None
        last_stamp_ns = 0
        last_valid_ns = 0
        last_stale_pub_ns = 0
        rt.set_state("WAITING", "no joint sample yet")
        while rt.running:
            ready = inbox.wait(settings.stale_period_s)
            now = now_ns()
            if ready:
                rec = inbox.take("raw")
                receive_ns = rec.receive_ns
                try:
                    sample = decode_received("joints/raw", rec)
                    q = checker.check(sample, source=f"{rec.key} from {sample.header.source_id}")
                except MessageError as exc:
                    rt.error("invalid_samples", str(exc))
                    last_q, last_valid_ns = None, 0
                    state = pb.RobotState(stale=True)
                    stamper.stamp(state)
                    pub.put(state)
                    rt.set_state("STALE", "invalid joint sample")
                    continue
                stamp_ns = sample.header.stamp_ns
                velocity = np.zeros_like(q)
                if last_q is not None and stamp_ns > last_stamp_ns:
                    velocity = (q - last_q) / ((stamp_ns - last_stamp_ns) * 1e-9)
                last_q, last_stamp_ns, last_valid_ns = q, stamp_ns, now
                state = pb.RobotState(positions_rad=q.tolist(), velocities_rad_s=velocity.tolist(),
                                      joints_stamp_ns=stamp_ns, age_s=(now_ns() - stamp_ns) * 1e-9)
                stamper.stamp(state)
                add_trace(state, "joints", receive_ns)
                pub.put(state)
                rt.count("published")
                rt.set_state("OK", "joint samples arriving")
            elif last_valid_ns == 0 or (now - last_valid_ns) * 1e-9 > settings.age_limit_s:
                if (now - last_stale_pub_ns) * 1e-9 >= settings.stale_period_s:
                    state = pb.RobotState(stale=True, joints_stamp_ns=last_stamp_ns,
                                          age_s=(now - last_stamp_ns) * 1e-9 if last_stamp_ns else math.inf)
                    stamper.stamp(state)
                    pub.put(state)
                    last_stale_pub_ns = now
                    rt.count("stale_published")
                if rt.state == "OK":
                    rt.set_state("STALE", f"no joint sample within {settings.age_limit_s * 1000:.0f} ms")


def main(argv=None) -> int:
    cmd = parse_service_command_line("joints", JointsSettings, argv, description=__doc__.splitlines()[0])
    bus, settings = cmd.bus, cmd.settings
    run(bus, settings, process=cmd.process)
    return 0


if __name__ == "__main__":
    sys.exit(main())

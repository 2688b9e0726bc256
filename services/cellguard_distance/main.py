"""cellguard-distance: the virtual workspace: minimum human-robot separation.

Behaviour: keeps the newest human pose and robot state (rings of depth 1), poses the robot
model by the joints and computes the minimum distance between the robot's collision geometry
and the human segments, with the closest points, robot link and human segment. Recomputed on
each new human or robot sample.
Inputs: ``human`` (cellguard.v1.HumanPose, 500 Hz), ``robot_state`` (cellguard.v1.RobotState,
~125 Hz). Outputs: ``separation`` (cellguard.v1.Separation), ``health/distance``.
Failure behaviour: a missing, stale (older than its age limit), malformed or invalid input
(NaN, joints outside the limits, zero-length segment, negative radius) gives a separation with
``valid = false`` and the reason in ``error`` — never a number; the governor turns it into
stop. While an input stays missing or stale, the invalid separation is repeated every
``timer_period_s``.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

from cellguard.core.robot_model import load_robot_model
from cellguard.core.warmup import warm_up_workspace
from cellguard.core.workspace import HumanSegment, InvalidInput, Workspace
from cellguard.runtime.config import ConfigError, ProcessSettings, parse_service_command_line
from cellguard.runtime.liveliness import LiveSet
from cellguard.runtime.messages import MessageError, Stamper, add_trace, decode_received, now_ns, set_vec3, vec3
from cellguard.runtime.service import InputExpiry, ServiceRuntime, serve_inputs
from cellguard.v1 import messages_pb2 as pb
from cellguard_distance.sources import HumanSourceTracker

TRIGGER = pb.Separation


@dataclass(frozen=True)
class DistanceSettings:
    human_age_limit_s: float = 0.05     # a human pose older than this (by its stamp) is stale: no valid separation, s
    robot_age_limit_s: float = 0.05     # a robot state older than this is stale: no valid separation, s
    timer_period_s: float = 0.01        # while an input is missing or stale, the invalid separation this often, s
    urdf: str = ""          # robot model (default: models/irb120)

    def __post_init__(self):
        for name in ("human_age_limit_s", "robot_age_limit_s", "timer_period_s"):
            if not 0 < getattr(self, name) <= 1.0:
                raise ConfigError(f"{name} {getattr(self, name)}: must be within (0, 1] s")


def human_segments(pose: pb.HumanPose):
    """The pose's segments for the workspace, named ``<person>/<segment>`` (see ``split_segment_name``)."""
    shapes = {pb.Segment.CAPSULE: "capsule", pb.Segment.CYLINDER: "cylinder"}
    person = pose.person_id
    return [HumanSegment(name=f"{s.person_id or person}/{s.name}", a=vec3(s.a), b=vec3(s.b), radius_m=s.radius_m,
                         shape=shapes.get(s.shape, "capsule")) for s in pose.segments]


def split_segment_name(name: str) -> tuple[str, str]:
    """(person id, segment name) of a workspace segment name made by ``human_segments``."""
    person, _, segment = name.partition("/")
    return person, segment


class SeparationComputer:
    """Holds the newest inputs and turns them into Separation messages (no bus here)."""

    def __init__(self, workspace, settings: DistanceSettings):
        self.ws = workspace
        self.settings = settings
        self.human: pb.HumanPose | None = None
        self.human_segments = None
        self.human_error = ""
        self.robot: pb.RobotState | None = None
        self.robot_error = ""
        self.human_receive_ns = 0

    def set_human(self, pose: pb.HumanPose | None, error: str = "", receive_ns: int = 0) -> None:
        self.human, self.human_error, self.human_receive_ns = pose, error, receive_ns
        self.human_segments = None
        if pose is not None:
            if not pose.segments:
                self.human, self.human_error = None, "human pose has no segments"
            else:
                self.human_segments = human_segments(pose)

    def set_robot(self, state: pb.RobotState | None, error: str = "") -> None:
        self.robot, self.robot_error = state, error

    def next_expiry_ns(self) -> int:
        """When the newest human pose or joint sample goes over its age limit (time_ns; 0 when
        either is missing): the loop wakes then, so a lost input is reported at once."""
        if self.human is None or self.robot is None:
            return 0
        s = self.settings
        return min(self.human.header.stamp_ns + int(s.human_age_limit_s * 1e9),
                   self.robot.joints_stamp_ns + int(s.robot_age_limit_s * 1e9))

    def inputs_problem(self, now: int) -> str:
        """Why no distance can be given now, or '' if the inputs are usable."""
        s = self.settings
        if self.human is None:
            return self.human_error or "no human pose yet"
        if self.robot is None:
            return self.robot_error or "no robot state yet"
        if self.robot.stale:
            return "robot state is stale"
        human_age_s = (now - self.human.header.stamp_ns) * 1e-9
        if human_age_s > s.human_age_limit_s:
            return f"human pose is {human_age_s * 1000:.1f} ms old (limit {s.human_age_limit_s * 1000:.0f} ms)"
        robot_age_s = (now - self.robot.joints_stamp_ns) * 1e-9
        if robot_age_s > s.robot_age_limit_s:
            return f"joint sample is {robot_age_s * 1000:.1f} ms old (limit {s.robot_age_limit_s * 1000:.0f} ms)"
        return ""

    def compute(self, trigger: int, receive_ns: int) -> pb.Separation:
        now = now_ns()
        msg = pb.Separation(trigger=trigger)
        if self.human is not None:
            msg.human_stamp_ns = self.human.header.stamp_ns
            upstream = self.human.trace
        else:
            upstream = ()
        if self.robot is not None:
            msg.joints_stamp_ns = self.robot.joints_stamp_ns
        problem = self.inputs_problem(now)
        if problem:
            msg.valid = False
            msg.error = problem
        else:
            t0 = time.perf_counter()
            try:
                r = self.ws.min_distance(self.robot.positions_rad, self.human_segments)
            except InvalidInput as exc:
                msg.valid = False
                msg.error = f"invalid input: {exc}"
            else:
                msg.valid = True
                msg.distance_m = float(r.distance_m)
                msg.penetrating = bool(r.penetrating)
                set_vec3(msg.robot_point, r.robot_point)
                set_vec3(msg.human_point, r.human_point)
                msg.robot_link = r.robot_link
                msg.human_person_id, msg.human_segment = split_segment_name(r.human_segment)
            msg.compute_s = time.perf_counter() - t0
        add_trace(msg, "distance", receive_ns, upstream=upstream)
        return msg


def run(bus, settings: DistanceSettings, *, process: ProcessSettings | None = None) -> None:
    workspace = Workspace(load_robot_model(settings.urdf or None))
    warm_up_workspace(workspace)   # compile before serving (and before SIGINT must be answered)
    computer = SeparationComputer(workspace, settings)
    with ServiceRuntime("distance", bus, settings, process=process) as rt:
        pub = rt.publisher("separation")
        inbox = rt.inbox()
        inbox.subscribe(rt.session, rt.key("human"), "human")
        inbox.subscribe(rt.session, rt.key("robot_state"), "robot_state")
        # Hot-swappable mocap: live sources from liveliness tokens, fused conservatively.
        sources = HumanSourceTracker(LiveSet(rt.session, bus, "mocap"), rt, age_limit_s=settings.human_age_limit_s)
        stamper = Stamper("distance")
        last_pub_ns = 0
        expiry = InputExpiry(settings.timer_period_s)
        rt.set_state("WAITING", "no inputs yet")

        def step(ready: list[str]) -> None:
            """One pass: take what is new, publish a separation (or, with nothing new, an invalid
            one when an input has gone stale). Runs under ``serve_inputs``'s lock: in the Zenoh
            callback thread when a sample arrives, or in its loop on the timer."""
            nonlocal last_pub_ns
            trigger = TRIGGER.TIMER
            receive_ns = now_ns()
            if "robot_state" in ready:
                rec = inbox.take("robot_state")
                if rec is not None:
                    receive_ns = rec.receive_ns
                    try:
                        computer.set_robot(decode_received("robot_state", rec))
                    except MessageError as exc:
                        rt.error("malformed_robot_state", str(exc))
                        computer.set_robot(None, str(exc))
                    trigger = TRIGGER.ROBOT
            if "human" in ready:
                rec = inbox.take("human")
                if rec is not None:
                    receive_ns = rec.receive_ns
                    try:
                        pose, why = sources.on_pose(decode_received("human", rec), receive_ns, now_ns())
                        computer.set_human(pose, why, receive_ns=receive_ns)
                    except MessageError as exc:
                        rt.error("malformed_human", str(exc))
                        computer.set_human(None, str(exc))
                    trigger = TRIGGER.HUMAN
            now = now_ns()
            if sources.poll():                      # a source joined or left
                pose, why = sources.fused(now)
                computer.set_human(pose, why, receive_ns=computer.human_receive_ns)
            if trigger == TRIGGER.TIMER:
                # Nothing new: only speak up when an input has gone stale; at once when its
                # age limit has just run out, else once per period while it lasts.
                if not expiry.due_on_timer(computer.next_expiry_ns(), now, last_pub_ns) or \
                        not computer.inputs_problem(now):
                    return
            msg = computer.compute(trigger, receive_ns)
            stamper.stamp(msg)
            pub.put(msg)
            last_pub_ns = now
            if msg.valid:
                rt.count("published_valid")
                rt.set_state("OK", "computing separation")
            else:
                rt.count("published_invalid")
                rt.set_state("INVALID", msg.error)
                if msg.error.startswith("invalid input"):
                    rt.error("invalid_inputs", f"distance: {msg.error}")

        serve_inputs(rt, inbox, step, expiry, computer.next_expiry_ns)


def main(argv=None) -> int:
    cmd = parse_service_command_line("distance", DistanceSettings, argv, description=__doc__.splitlines()[0])
    bus, settings = cmd.bus, cmd.settings
    run(bus, settings, process=cmd.process)
    return 0


if __name__ == "__main__":
    sys.exit(main())

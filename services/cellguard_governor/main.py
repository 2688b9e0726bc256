"""cellguard-governor: separation -> speed override, safe in spite of the robot's reaction time.

Behaviour: for every ``separation`` it decides the override (``cellguard_governor.governor``):
fail-safe checks of every input, the separation used (measured, or with look-ahead the
predicted minimum over the reaction horizon), the law (``lasota``: the paper's alpha(d);
``iso15066``: the largest override keeping the separation >= S_p), then comfort steps that can
only lower the override (anticipated deceleration, re-acceleration limit, restart hold). It
publishes a sealed speed command (source id, sequence, stamp, CRC-32) carrying the override,
the separation used (``distance_m``), the measured one, what the law allowed, S_p, the input
stamps, the state (INIT RUN SLOW STOP FAULT), the fault class and whether it is latched.
Inputs: ``separation`` (cellguard.v1.Separation); ``robot_state`` (RobotState) with iso15066 or
look-ahead; ``human`` (HumanPose) with the geometric look-ahead, extrapolation or the measured
human speed; ``controller_status`` (ControllerStatus): the override the controller applied.
Outputs: ``speed_cmd`` (SpeedCommand), ``health/governor``; queryable
``governor/reset`` (ResetReply): an operator reset of a latched fault (``cellguard reset``).
Failure behaviour: an input missing, stale, invalid, out of sequence, malformed, from
disagreeing sources or stamped in the future gives override 0 (mode STOP, state FAULT) in the
same cycle, repeated every ``period_s`` while it lasts; so does an applied override that
disagrees with the commanded one beyond the controller's reaction time
(``override_not_applied``), a robot whose fastest point, from the joints, moves faster than
the commanded override allows once the controller has had the time to act on it (the same
class; with iso15066 or look-ahead: ``speed_supervision``), and a controller status gone
stale once seen; classes in
``latch_faults`` stay FAULT until a reset, which is refused while the fault is still present.
"""

from __future__ import annotations

import queue
import sys

from cellguard.core.program_path import PathError, ProgramPath
from cellguard.core.robot_model import load_robot_model
from cellguard.core.workspace import Workspace
from cellguard.runtime.config import ConfigError, ProcessSettings, parse_service_command_line
from cellguard.runtime.messages import MessageError, Stamper, add_trace, decode_received, now_ns, seal_speed_command
from cellguard.runtime.service import InputExpiry, ServiceRuntime, serve_inputs
from cellguard.runtime.streams import encoding_for
from cellguard.v1 import messages_pb2 as pb
from cellguard_governor.governor import Governor, ResetOutcome
from cellguard_governor.settings import GovernorSettings

__all__ = ["Governor", "GovernorSettings", "build_governor", "run", "main"]


def build_governor(settings: GovernorSettings) -> Governor:
    """A Governor with the robot model and workspace its settings need."""
    model = workspace = path = None
    if settings.needs_model:
        model = load_robot_model(settings.urdf or None)
        if settings.needs_workspace:
            workspace = Workspace(model)
    if settings.program_path:
        try:
            path = ProgramPath.load(settings.program_path)
        except PathError as exc:
            raise ConfigError(f"program_path: {exc}") from None
    return Governor(settings, model=model, workspace=workspace, program_path=path)


def reset_reply(outcome: ResetOutcome, stamper: Stamper) -> pb.ResetReply:
    msg = pb.ResetReply(accepted=outcome.accepted, state=outcome.state, reason=outcome.reason, fault=outcome.fault)
    stamper.stamp(msg)
    return msg


def run(bus, settings: GovernorSettings, *, process: ProcessSettings | None = None) -> None:
    gov = build_governor(settings)
    with ServiceRuntime("governor", bus, settings, process=process) as rt:
        GovernorLoop(rt, gov, settings).serve()


class GovernorLoop:
    """The governor on the bus: its inputs decided in order, a stop on the timer when an input
    is missing or stale, operator resets answered, the commands sealed and published.

    ``step`` runs under ``serve_inputs``'s lock: in the Zenoh callback thread when a sample
    arrives, or in its loop on the timer; it alone touches the governor."""

    def __init__(self, rt: ServiceRuntime, gov: Governor, settings: GovernorSettings):
        self.rt, self.gov, self.settings = rt, gov, settings
        self.pub = rt.publisher("speed_cmd")
        self.inbox = inbox = rt.inbox()
        inbox.subscribe(rt.session, rt.key("separation"), "separation")
        self.inputs: list[str] = []      # stored inputs first, then the decision
        if settings.needs_robot_state:
            inbox.subscribe(rt.session, rt.key("robot_state"), "robot_state")
            self.inputs.append("robot_state")
        if settings.needs_human:
            inbox.subscribe(rt.session, rt.key("human"), "human")
            self.inputs.append("human")
        inbox.subscribe(rt.session, rt.key("controller_status"), "controller_status")
        self.inputs.append("controller_status")
        self.inputs.append("separation")
        self.resets: queue.SimpleQueue = queue.SimpleQueue()
        self.reset_key = rt.key("governor/reset")
        self.reset_encoding = encoding_for(pb.ResetReply)
        # The callback only queues the query; the loop (which owns the governor) answers it.
        self.queryable = rt.session.declare_queryable(self.reset_key, self.resets.put)
        self.reply_stamper = Stamper("governor")
        self.stamper = Stamper("governor")
        self.last_pub_ns = 0
        rt.set_state(gov.state, gov.health_reason)
        self.expiry = InputExpiry(settings.period_s)

    def serve(self) -> None:
        """Until the service stops: a step on every input (inline) and on the timer, which
        wakes at the period or when the newest input goes over its age limit, if sooner."""
        try:
            serve_inputs(self.rt, self.inbox, self.step, self.expiry, self.gov.next_expiry_ns)
        finally:
            self.queryable.undeclare()

    def step(self, ready: list[str]) -> None:
        """One pass: decide on what is new (or on the timer: stop when an input is missing
        or stale), answer reset queries, publish."""
        expiry_ns = self.gov.next_expiry_ns()
        cmds, t_ns = self._decide_inputs(ready, now_ns())
        if not cmds and self.expiry.due_on_timer(expiry_ns, t_ns, self.last_pub_ns):
            cmd = self.gov.on_timer(t_ns)
            if cmd is not None:
                cmds.append((cmd, t_ns, ()))
        self._answer_resets()
        self._publish(cmds, t_ns)

    def _decide_inputs(self, ready: list[str], t_ns: int) -> tuple[list, int]:
        """The governor's answer to each new input, in ``inputs`` order: (the commands, each
        with its input's receive time and upstream trace; the decision time, ns)."""
        gov, cmds = self.gov, []
        for name in self.inputs:
            if name not in ready:
                continue
            rec = self.inbox.take(name)
            if rec is None:
                continue
            # An input taken now may have arrived after ``t_ns`` was read (a slow first
            # cycle): judge it at its own arrival or later, never before its stamp.
            t_ns = max(t_ns, rec.receive_ns)
            try:
                msg = decode_received(name, rec)
            except MessageError as exc:
                self.rt.error(f"malformed_{name.replace('/', '_')}", str(exc))
                cmds.append((gov.on_malformed(name, str(exc), t_ns), rec.receive_ns, ()))
                continue
            if name == "robot_state":
                cmd = gov.on_robot_state(msg, t_ns)
                upstream = msg.trace
            elif name == "human":
                cmd = gov.on_human(msg, t_ns)
                upstream = msg.trace
            elif name == "controller_status":
                cmd = gov.on_controller_status(msg, t_ns)
                upstream = ()
            else:
                cmd = gov.on_separation(msg, t_ns)
                upstream = msg.trace
            if cmd is not None:
                cmds.append((cmd, rec.receive_ns, upstream))
        return cmds, t_ns

    def _answer_resets(self) -> None:
        """Answer every queued ``governor/reset`` query with the governor's outcome."""
        rt = self.rt
        while True:
            try:
                query = self.resets.get_nowait()
            except queue.Empty:
                break
            outcome = self.gov.request_reset(now_ns())
            rt.log.info("operator reset %s: %s", "accepted" if outcome.accepted else "refused", outcome.reason)
            rt.count("resets_accepted" if outcome.accepted else "resets_refused")
            try:
                query.reply(self.reset_key, reset_reply(outcome, self.reply_stamper).SerializeToString(),
                            encoding=self.reset_encoding)
            except Exception as exc:   # the querier went away
                rt.error("reset_reply_failed", f"governor/reset: {exc}")
            del query                  # Zenoh finishes a query when it is dropped: now, not at the next one

    def _publish(self, cmds: list, t_ns: int) -> None:
        """Trace, stamp, seal and publish each command; then counters and state to health."""
        rt, gov = self.rt, self.gov
        for cmd, receive_ns, upstream in cmds:
            add_trace(cmd, "governor", receive_ns, upstream=upstream)
            self.stamper.stamp(cmd)
            seal_speed_command(cmd)
            self.pub.put(cmd)
            self.last_pub_ns = t_ns
            rt.count("commands")
            if cmd.mode == pb.SpeedCommand.STOP:
                rt.count("stop_commands")
        for k, v in gov.counters.items():
            rt.counters[k] = v
        rt.set_state(gov.state, gov.health_reason)


def main(argv=None) -> int:
    cmd = parse_service_command_line("governor", GovernorSettings, argv, description=__doc__.splitlines()[0])
    bus, settings = cmd.bus, cmd.settings
    try:
        run(bus, settings, process=cmd.process)
    except ConfigError as exc:       # what the settings name but cannot be read (program_path)
        print(f"cellguard-governor: configuration error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

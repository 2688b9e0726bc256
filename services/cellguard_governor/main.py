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
import threading

from cellguard.runtime.config import parse_service_args
from cellguard.runtime.messages import MessageError, Stamper, add_trace, decode_received, now_ns, seal_speed_command
from cellguard.runtime.service import InputExpiry, ServiceRuntime
from cellguard.runtime.streams import encoding_for
from cellguard.v1 import messages_pb2 as pb
from cellguard_governor.governor import Governor, ResetOutcome
from cellguard_governor.settings import GovernorSettings

__all__ = ["Governor", "GovernorSettings", "build_governor", "run", "main"]


def build_governor(settings: GovernorSettings) -> Governor:
    """A Governor with the robot model and workspace its settings need."""
    model = workspace = None
    if settings.needs_model:
        from cellguard.core.robot_model import load_robot_model

        model = load_robot_model(settings.urdf or None)
        if settings.lookahead and settings.lookahead_method == "geometric":
            from cellguard.core.workspace import Workspace

            workspace = Workspace(model)
    return Governor(settings, model=model, workspace=workspace)


def reset_reply(outcome: ResetOutcome, stamper: Stamper) -> pb.ResetReply:
    msg = pb.ResetReply(accepted=outcome.accepted, state=outcome.state, reason=outcome.reason, fault=outcome.fault)
    stamper.stamp(msg)
    return msg


def run(bus, settings: GovernorSettings) -> None:
    gov = build_governor(settings)
    with ServiceRuntime("governor", bus, settings) as rt:
        pub = rt.publisher("speed_cmd")
        inbox = rt.inbox()
        inbox.subscribe(rt.session, rt.key("separation"), "separation")
        inputs = []
        if settings.needs_robot_state:
            inbox.subscribe(rt.session, rt.key("robot_state"), "robot_state")
            inputs.append("robot_state")
        if settings.needs_human:
            inbox.subscribe(rt.session, rt.key("human"), "human")
            inputs.append("human")
        inbox.subscribe(rt.session, rt.key("controller_status"), "controller_status")
        inputs.append("controller_status")
        inputs.append("separation")          # stored inputs first, then the decision

        resets: queue.SimpleQueue = queue.SimpleQueue()
        reset_key = rt.key("governor/reset")
        reset_encoding = encoding_for(pb.ResetReply)
        # The callback only queues the query; the loop (which owns the governor) answers it.
        queryable = rt.session.declare_queryable(reset_key, resets.put)
        reply_stamper = Stamper("governor")
        stamper = Stamper("governor")
        last_pub_ns = 0
        rt.set_state(gov.state, gov.health_reason)
        expiry = InputExpiry()

        def step(ready: list[str]) -> None:
            """One pass: decide on what is new (or on the timer: stop when an input is missing
            or stale), answer reset queries, publish. Runs under ``lock``: in the Zenoh
            callback thread when a sample arrives, or in the loop below on its timer."""
            nonlocal last_pub_ns
            expiry_ns = gov.next_expiry_ns()
            now = now_ns()
            cmds = []
            for name in inputs:
                if name not in ready:
                    continue
                rec = inbox.take(name)
                if rec is None:
                    continue
                # An input taken now may have arrived after ``now`` was read (a slow first
                # cycle): judge it at its own arrival or later, never before its stamp.
                now = max(now, rec.receive_ns)
                try:
                    msg = decode_received(name, rec)
                except MessageError as exc:
                    rt.error(f"malformed_{name.replace('/', '_')}", str(exc))
                    cmds.append((gov.on_malformed(name, str(exc), now), rec.receive_ns, ()))
                    continue
                if name == "robot_state":
                    cmd = gov.on_robot_state(msg, now)
                    upstream = msg.trace
                elif name == "human":
                    cmd = gov.on_human(msg, now)
                    upstream = msg.trace
                elif name == "controller_status":
                    cmd = gov.on_controller_status(msg, now)
                    upstream = ()
                else:
                    cmd = gov.on_separation(msg, now)
                    upstream = msg.trace
                if cmd is not None:
                    cmds.append((cmd, rec.receive_ns, upstream))
            expired = expiry.due(expiry_ns, now)
            if not cmds and (expired or (now - last_pub_ns) * 1e-9 >= settings.period_s * 0.9):
                if expired:
                    expiry.handled(expiry_ns)
                cmd = gov.on_timer(now)
                if cmd is not None:
                    cmds.append((cmd, now, ()))
            while True:
                try:
                    query = resets.get_nowait()
                except queue.Empty:
                    break
                outcome = gov.request_reset(now_ns())
                rt.log.info("operator reset %s: %s", "accepted" if outcome.accepted else "refused", outcome.reason)
                rt.count("resets_accepted" if outcome.accepted else "resets_refused")
                try:
                    query.reply(reset_key, reset_reply(outcome, reply_stamper).SerializeToString(),
                                encoding=reset_encoding)
                except Exception as exc:   # the querier went away
                    rt.error("reset_reply_failed", f"governor/reset: {exc}")
                del query
            for cmd, receive_ns, upstream in cmds:
                add_trace(cmd, "governor", receive_ns, upstream=upstream)
                stamper.stamp(cmd)
                seal_speed_command(cmd)
                pub.put(cmd)
                last_pub_ns = now
                rt.count("commands")
                if cmd.mode == pb.SpeedCommand.STOP:
                    rt.count("stop_commands")
            for k, v in gov.counters.items():
                rt.counters[k] = v
            rt.set_state(gov.state, gov.health_reason)

        lock = threading.Lock()
        inbox.run_inline(step, lock, rt.fail)
        try:
            while rt.running:
                ready = inbox.wait(expiry.wait_s(settings.period_s, gov.next_expiry_ns(), now_ns()))
                with lock:
                    step(ready)
        finally:
            queryable.undeclare()


def main(argv=None) -> int:
    bus, settings = parse_service_args("governor", GovernorSettings, argv, description=__doc__.splitlines()[0])
    run(bus, settings)
    return 0


if __name__ == "__main__":
    sys.exit(main())

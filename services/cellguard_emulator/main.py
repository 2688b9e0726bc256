"""``cellguard-controller-emulator``: run the IRB-120 controller emulator as a process.

Prints ``LISTENING <port>`` on stdout (flushed) once the socket is bound, then state changes
as ``STATE <state> <reason>`` lines. Logs go to stderr. SIGINT/SIGTERM exit 0.

With ``--control-stdin`` it reads commands from stdin, one per line:
``fault <kind> [duration_s]`` (kinds: silence, garbage, half_frames, merged_frames,
disconnect, override_ignored), ``program stop``, ``program start [main]`` (the user's motion program stopped
and started again, where it stopped or from main), ``pendant PERCENT`` (the FlexPendant's
speed override), ``snapshot`` (prints ``SNAPSHOT <json>``), ``quit``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass

from cellguard.runtime import wire
from cellguard.runtime.logs import setup_logging
from cellguard_emulator import abb_driver_state_server
from cellguard_emulator.abb_driver_state_server import StateServerConfig
from cellguard_emulator.braking import HaltKind, load_stopping_data
from cellguard_emulator.egm_stream import EgmStreamer, check_sample_period_s, parse_egm_target
from cellguard_emulator.faults import FaultKind, FaultSpec
from cellguard_emulator.rapid_task import RapidLogic, SendTiming
from cellguard_emulator.server import Emulator, EmulatorConfig

log = logging.getLogger("cellguard_emulator")


@dataclass(frozen=True, slots=True)
class RunConfig:
    emulator: EmulatorConfig
    duration_s: float | None = None
    control_stdin: bool = False
    log_level: str = "INFO"
    log_format: str = "text"
    state_server: StateServerConfig | None = None
    """Set with ``--protocol abb_driver``: run an abb_driver state server instead."""
    egm_target: tuple[str, int] | None = None
    egm_sample_period_s: float = 0.004


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cellguard-controller-emulator",
        description="Emulate the IRB-120 controller side of the cellguard wire protocol "
        "(RAPID background task CgSpeedServer) on a TCP server.",
    )
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=wire.DEFAULT_CONTROLLER_PORT,
                   help=f"TCP port; 0 picks a free one (default {wire.DEFAULT_CONTROLLER_PORT})")
    p.add_argument("--period-ms", type=float, default=float(wire.DEFAULT_JOINT_PERIOD_MS),
                   help="JOINT_POSITION period, ms (default 8)")
    p.add_argument("--reaction-delay-ms", type=float, default=400.0,
                   help="delay before a new override takes effect, ms (default 400)")
    p.add_argument("--reaction-jitter-ms", type=float, default=100.0,
                   help="the delay is drawn uniformly from reaction-delay +- this, ms (default 100: "
                   "300-500 ms; 0 for a fixed delay)")
    p.add_argument("--rapid-logic", choices=[v.value for v in RapidLogic], default=RapidLogic.V2.value,
                   help="RAPID modules to play: v2 (rapid/ today, default) or v1 (as first released)")
    p.add_argument("--uptime-days", type=float, default=0.0,
                   help="how long the RAPID task has run (time on its clocks started at task start; "
                   "RAPID num is float32), days (default 0)")
    p.add_argument("--rapid-reaction-ms", type=float, default=None,
                   help="cg_reaction_s: an acknowledged override must hold this long before StartMove, ms "
                   "(v2; default the larger of 500 and the longest reaction delay)")
    p.add_argument("--no-speed-init-in-main", action="store_true",
                   help="the user's main does not call CgSpeedInit (v2 calls it from its START event routine)")
    p.add_argument("--override-rate-percent-per-s", type=float, default=250.0,
                   help="accel/decel limit on the override, %%/s (default 250)")
    p.add_argument("--stop-rate-percent-per-s", type=float, default=None,
                   help="StopMove brakes the path speed at this fixed rate with no latency, %%/s (the "
                   "braking before the stopping data; default: per --stopping-data)")
    p.add_argument("--stopping-data", metavar="FILE.json", default=None,
                   help="stop time and distance by speed: {\"axis_speed_deg_s\": N, \"rows\": "
                   "[[speed_percent, stop_time_s, stop_distance_deg], ...]} (your robot's product "
                   "specification); default: an assumed table (cellguard_emulator.braking)")
    p.add_argument("--halt-module", choices=["rw6", "rw7"], default="rw6",
                   help="which CgSpeedHalt module to play: rw6 StopMove \\Quick (default), rw7 StopMove "
                   "without \\Quick (a normal program stop: longer braking)")
    p.add_argument("--resume-frames", type=int, default=5,
                   help="consecutive valid run frames needed to resume after a stop (default 5)")
    p.add_argument("--program-speed-fraction", type=float, default=0.5,
                   help="peak joint speed at 100%% override / joint max speed (default 0.5)")
    p.add_argument("--send-timing", choices=[v.value for v in SendTiming], default=SendTiming.RAPID.value,
                   help="rapid: a due joint frame goes out at the next turn of the task's loop (WaitTime "
                   "2 ms at 1 ms resolution plus the loop's own time: 0-2.6 ms jitter; default); "
                   "perfect: exactly every period (the emulator before)")
    p.add_argument("--nodelay", action="store_true",
                   help="turn Nagle off on the client socket (the controller cannot: RAPID has no "
                   "option for it, so it stays on by default)")
    p.add_argument("--no-zones", action="store_true",
                   help="the program stops at every target (fine points) instead of passing its approach "
                   "points with zones")
    p.add_argument("--send-status", action="store_true",
                   help="also send ROBOT_STATUS (msg_type 13) every 100 ms, like abb_driver")
    p.add_argument("--protocol", choices=["cellguard", "abb_driver"], default="cellguard",
                   help="cellguard: the RAPID task of rapid/ (default); abb_driver: an unmodified "
                   "ROS-Industrial abb_driver state server (JOINT_POSITION seq 0 then ROBOT_STATUS "
                   "every 100 ms, no speed path; see cellguard_emulator.abb_driver_state_server)")
    p.add_argument("--program-override-percent", type=float, default=100.0,
                   help="abb_driver: the override the robot program runs at (default 100)")
    p.add_argument("--egm", metavar="udp://HOST:PORT",
                   help="also stream EGM joint feedback (EgmRobot datagrams, feedback only) to this "
                   "address, as rapid/CgEgmStream.mod makes the controller do")
    p.add_argument("--egm-sample-rate-ms", type=float, default=4.0,
                   help="EGM \\SampleRate, a multiple of 4 ms (default 4: 250 Hz)")
    p.add_argument("--fault", action="append", default=[], metavar="KIND[:AT_S[:DURATION_S]]",
                   help="schedule a fault AT_S seconds after the first client connected; "
                   f"kinds: {', '.join(k.value for k in FaultKind)} (repeatable)")
    p.add_argument("--control-stdin", action="store_true", help="read control commands from stdin")
    p.add_argument("--duration-s", type=float, default=None, help="exit 0 after this many seconds")
    p.add_argument("--seed", type=int, default=0, help="seed for garbage bytes (default 0)")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.add_argument("--log-format", default="text", choices=["text", "json"],
                   help="log lines on stderr as text or one JSON object each (journald, Loki)")
    return p


def parse_config(argv: list[str] | None = None) -> RunConfig:
    p = build_parser()
    args = p.parse_args(argv)
    try:
        faults = tuple(FaultSpec.parse(f) for f in args.fault)
        jitter_ms = min(args.reaction_jitter_ms, args.reaction_delay_ms)
        emulator = EmulatorConfig(
            host=args.host,
            port=args.port,
            joint_period_s=args.period_ms / 1000.0,
            reaction_delay_s=args.reaction_delay_ms / 1000.0,
            reaction_jitter_s=jitter_ms / 1000.0,
            rapid_logic=RapidLogic(args.rapid_logic),
            uptime_days=args.uptime_days,
            rapid_reaction_s=None if args.rapid_reaction_ms is None else args.rapid_reaction_ms / 1000.0,
            speed_init_in_main=not args.no_speed_init_in_main,
            override_rate_percent_per_s=args.override_rate_percent_per_s,
            stop_rate_percent_per_s=args.stop_rate_percent_per_s,
            stopping=load_stopping_data(args.stopping_data) if args.stopping_data else None,
            halt=HaltKind.QUICK if args.halt_module == "rw6" else HaltKind.PATH,
            resume_run_frames=args.resume_frames,
            program_speed_fraction=args.program_speed_fraction,
            send_timing=SendTiming(args.send_timing),
            zones=not args.no_zones,
            nodelay=args.nodelay,
            send_status=args.send_status,
            faults=faults,
            seed=args.seed,
        )
        egm_target = parse_egm_target(args.egm) if args.egm else None
        check_sample_period_s(args.egm_sample_rate_ms / 1000.0)
        if egm_target and args.protocol != "cellguard":
            raise ValueError("--egm needs --protocol cellguard")
        state_server = None
        if args.protocol == "abb_driver":
            state_server = StateServerConfig(host=args.host, port=args.port,
                                             program_override_percent=args.program_override_percent,
                                             program_speed_fraction=args.program_speed_fraction)
    except ValueError as exc:
        p.error(str(exc))
    return RunConfig(emulator=emulator, duration_s=args.duration_s,
                     control_stdin=args.control_stdin, log_level=args.log_level,
                     log_format=args.log_format,
                     state_server=state_server, egm_target=egm_target,
                     egm_sample_period_s=args.egm_sample_rate_ms / 1000.0)


def _print(line: str) -> None:
    print(line, flush=True)


def _control_loop(emulator: Emulator, done: threading.Event) -> None:
    for raw in sys.stdin:
        words = raw.split()
        if not words:
            continue
        try:
            if words[0] == "quit":
                break
            if words[0] == "snapshot":
                snap = dataclasses.asdict(emulator.snapshot())
                _print("SNAPSHOT " + json.dumps(snap, default=str))
            elif words[0] == "program" and len(words) in (2, 3) and words[1] in ("stop", "start"):
                if words[1] == "stop":
                    emulator.program_stop()
                else:
                    emulator.program_start(from_main=len(words) == 3 and words[2] == "main")
                _print(f"OK {' '.join(words)}")
            elif words[0] == "pendant" and len(words) == 2:
                emulator.set_pendant_override(float(words[1]))
                _print(f"OK pendant {words[1]}")
            elif words[0] == "fault" and len(words) in (2, 3):
                emulator.inject_fault(FaultKind(words[1]), float(words[2]) if len(words) == 3 else 1.0)
                _print(f"OK fault {words[1]}")
            else:
                _print(f"ERROR unknown command {raw.strip()!r}; commands: fault KIND [S], "
                       "program stop|start [main], pendant PERCENT, snapshot, quit")
        except ValueError as exc:
            _print(f"ERROR {exc}")
    done.set()


def run(config: RunConfig) -> int:
    """Run until SIGINT/SIGTERM, ``quit`` on stdin, or ``duration_s``. Returns the exit code."""
    if config.state_server is not None:
        return abb_driver_state_server.run(config.state_server, duration_s=config.duration_s, print_line=_print)
    done = threading.Event()

    def _on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: exiting", signum)
        done.set()

    emulator = Emulator(config.emulator)
    egm = None
    reported = 0

    def _report_transitions() -> None:
        nonlocal reported
        transitions = emulator.transitions()
        for tr in transitions[reported:]:
            _print(f"STATE {tr.to_state} {tr.reason or '-'}")
        reported = len(transitions)

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            port = emulator.start()
        except OSError as exc:
            log.error("cannot listen on %s:%d: %s", config.emulator.host, config.emulator.port, exc)
            return 1
        if config.egm_target is not None:
            egm = EgmStreamer(emulator.joints_now, config.egm_target, sample_period_s=config.egm_sample_period_s)
            egm.start()
        _print(f"LISTENING {port}")
        if config.control_stdin:
            threading.Thread(target=_control_loop, args=(emulator, done), daemon=True).start()
        started_s = time.monotonic()
        while not done.wait(0.02):
            _report_transitions()
            if config.duration_s is not None and time.monotonic() - started_s >= config.duration_s:
                break
    finally:
        if egm is not None:
            egm.stop()
        emulator.stop()
        _report_transitions()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0


def main(argv: list[str] | None = None) -> int:
    config = parse_config(argv)
    # No Zenoh here, and stdout carries "LISTENING <port>" for the launcher: no Zenoh log bridge.
    setup_logging("cellguard-controller-emulator", config.log_format, zenoh_log=False)
    logging.getLogger().setLevel(config.log_level)
    return run(config)


if __name__ == "__main__":
    sys.exit(main())

"""``cellguard up``: the whole cell on one machine, each service its own process.

Zenoh runs on loopback: this process opens an embedded Zenoh router on the listen endpoint
and every service connects to it. The safety loop's services (mocap, joints, distance, governor,
abb-gateway) are Zenoh peers that also link directly to each other by explicit loopback
endpoints (one TCP hop per stage; ``direct_links``); the recorder is a client of the router;
the status line subscribes on this process's own session, the router itself; the controller
emulator is not on the bus at all (a TCP server for the gateway). Across hosts every service
is a client of the cell's zenohd (deploy/). By default the controller emulator stands in for
the robot and the simulated person for the motion capture.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh

from cellguard.runtime import joint_sources
from cellguard.runtime.bus import open_session
from cellguard.runtime.config import DEFAULT_CELL, DEFAULT_ROBOT, DEFAULT_ZENOH_PORT, BusSettings
from cellguard.telemetry.latency import format_table
from cellguard.runtime.messages import decode
from cellguard.telemetry.recording_files import RECORDING_LINK, run_segments_since
from cellguard.telemetry.hops import sensing_to_actuation_ms
from cellguard.tools.report import compute_report, write_report
from cellguard.runtime.process import PerCpuLatency
from cellguard.runtime.streams import KEY_PREFIX, split_key
from cellguard.v1 import messages_pb2 as pb

# Start order: the recorder first (so it sees everything), the person last.
SERVICE_ORDER = ("recorder", "joints", "distance", "governor", "abb-gateway", "mocap")
# Stop order: the person first, the recorder last (so it records the shutdown).
# The safety loop proper: these may run with real-time priority (not the recorder).
LOOP_SERVICES = ("mocap", "joints", "distance", "governor", "abb-gateway")
STOP_ORDER = ("mocap", "abb-gateway", "governor", "distance", "joints", "emulator", "recorder")
STARTUP_TIMEOUT_S = 30.0
# Message rates on the status line, from the services' health counters.
RATE_COUNTERS = {"mocap": {"published": "human"}, "joints": {"published": "robot_state"},
                 "governor": {"commands": "speed_cmd"}, "abb-gateway": {"frames_written": "actuation"}}
STOP_TIMEOUT_S = 8.0


def _set_pdeathsig():
    """Child side of fork: die with the launcher, whatever kills it."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def service_command(service: str) -> list[str]:
    """The console script of a service, from this interpreter's environment."""
    script = "cellguard-controller-emulator" if service == "emulator" else f"cellguard-{service}"
    exe = os.path.join(os.path.dirname(sys.executable), script)
    if os.path.exists(exe):
        return [exe]
    found = shutil.which(script)
    if found:
        return [found]
    module = {"emulator": "cellguard_emulator", "abb-gateway": "cellguard_abb_gateway"}.get(
        service, "cellguard_" + service)
    return [sys.executable, "-m", module + ".main"]


class Cell:
    """The child processes of one ``cellguard up``."""

    def __init__(self, out_dir: str):
        self.out_dir = out_dir
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, object] = {}

    def start(self, name: str, args: list[str], *, stdout=None, rt_priority: int = 0) -> subprocess.Popen:
        log = open(os.path.join(self.out_dir, f"{name}.log"), "wb")
        self.logs[name] = log
        command = service_command(name) + args
        if rt_priority and shutil.which("chrt"):   # a process without our CLI vocabulary (the emulator)
            command = ["chrt", "-f", str(rt_priority)] + command
        proc = subprocess.Popen(command, stdout=stdout if stdout is not None else log,
                                stderr=log, stdin=subprocess.DEVNULL, start_new_session=True,
                                preexec_fn=_set_pdeathsig)
        self.procs[name] = proc
        with open(os.path.join(self.out_dir, "pids.json"), "w") as fh:
            json.dump({n: p.pid for n, p in self.procs.items()}, fh)
        return proc

    def exited(self) -> list[tuple[str, int]]:
        return [(n, p.returncode) for n, p in self.procs.items() if p.poll() is not None]

    def stop(self, order=STOP_ORDER) -> dict[str, int]:
        codes = {}
        names = [n for n in order if n in self.procs] + [n for n in self.procs if n not in order]
        for name in names:
            proc = self.procs[name]
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            codes[name] = proc.returncode
        for log in self.logs.values():
            log.close()
        return codes


# The status line's fast streams wait in Zenoh ring channels (the newest N, older ones dropped
# by Zenoh itself) and are read when the line is drawn: no Python per sample for 1,200
# samples/s at 500 Hz. Latency percentiles come from the newest actuation records each time.
STATUS_RINGS = {"actuation": 256, "separation": 1}


class LiveStatus:
    """What the status line shows, fed by this process's own subscriptions."""

    def __init__(self):
        self._rings = []
        self.lock = threading.Lock()
        self.latencies_ms = collections.deque(maxlen=5000)
        self.counts = collections.Counter()
        self.distance_m = float("nan")
        self.override = float("nan")
        self.gov_state = "?"
        self.health: dict[str, pb.Health] = {}

    def subscribe(self, session, prefix: str) -> list:
        """Subscribe the streams the line shows under ``prefix``; the subscribers (to undeclare)."""
        self._rings = [session.declare_subscriber(f"{prefix}/{stream}", zenoh.handlers.RingChannel(depth))
                       for stream, depth in STATUS_RINGS.items()]
        return self._rings + [session.declare_subscriber(f"{prefix}/health/*", self.on_sample)]

    def refresh(self) -> None:
        """Take what the ring channels hold."""
        for ring in self._rings:
            while (sample := ring.try_recv()) is not None:
                self.on_sample(sample)

    def on_sample(self, sample):
        try:
            _, _, stream = split_key(str(sample.key_expr))
            msg = decode(stream, sample.payload.to_bytes(), source=str(sample.key_expr))
        except (ValueError, KeyError):
            with self.lock:
                self.counts["undecodable"] += 1
            return
        with self.lock:
            if stream == "separation":
                self.distance_m = msg.distance_m if msg.valid else float("nan")
            elif stream == "actuation":
                self.override = msg.override_percent
                lat = sensing_to_actuation_ms(msg)
                if lat is not None:
                    self.latencies_ms.append(lat)
            elif stream.startswith("health/"):
                self.health[msg.service] = msg
                if msg.service == "governor":
                    self.gov_state = msg.state
                for counter, stream_name in RATE_COUNTERS.get(msg.service, {}).items():
                    self.counts[stream_name] = msg.counters.get(counter, 0)

    def line(self, rates: dict) -> str:
        self.refresh()
        with self.lock:
            lat = np.array(self.latencies_ms) if self.latencies_ms else None
            d, o, st = self.distance_m, self.override, self.gov_state
        lat_text = "latency p50 -    p99 -   " if lat is None else \
            f"latency p50 {np.percentile(lat, 50):.2f} p99 {np.percentile(lat, 99):.2f} ms"
        d_text = "  -  " if d != d else f"{d:.3f}"
        return (f"distance {d_text} m  override {o:5.1f} %  {st:<5}  {lat_text}  "
                f"rates/s human {rates.get('human', 0):.0f} joints {rates.get('robot_state', 0):.0f} "
                f"cmd {rates.get('speed_cmd', 0):.0f} act {rates.get('actuation', 0):.0f}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cellguard up", description="Run the whole cell on this machine.")
    p.add_argument("--robot", default=DEFAULT_ROBOT,
                   help="tcp://HOST:PORT connects the gateway to that controller instead of starting the "
                        f"emulator; any other value is the robot name in key expressions (default {DEFAULT_ROBOT})")
    p.add_argument("--controller", help="tcp://HOST:PORT, same as --robot tcp://HOST:PORT")
    p.add_argument("--robot-name", help="robot name in key expressions when --robot is an address")
    p.add_argument("--cell", default=DEFAULT_CELL)
    p.add_argument("--human", metavar="PATH.csv", help="replay this marker CSV instead of the simulated person")
    p.add_argument("--duration", type=float, metavar="S", help="stop cleanly after S seconds")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/<timestamp>/)")
    p.add_argument("-l", "--listen", default=f"tcp/127.0.0.1:{DEFAULT_ZENOH_PORT}",
                   help="endpoint of the embedded Zenoh router (default tcp/127.0.0.1:7447)")
    p.add_argument("-c", "--config", metavar="FILE", help="cellguard JSON5 configuration, passed to every service")
    p.add_argument("--rate-hz", type=float, help="simulated person's sample rate (default 500)")
    p.add_argument("--log-format", choices=["text", "json"],
                   help="the services' logs (<out>/<service>.log) as text (default) or JSON lines")
    p.add_argument("--no-rerun", action="store_true", help="do not write the workspace (workspace.rrd)")
    p.add_argument("--metrics-port", type=int, metavar="PORT",
                   help="the recorder serves Prometheus metrics on http://127.0.0.1:PORT/metrics")
    p.add_argument("--status-period-s", type=float, default=0.5)
    p.add_argument("--startup-timeout-s", type=float, default=STARTUP_TIMEOUT_S,
                   help=f"give up when a service has not reported health by then (default {STARTUP_TIMEOUT_S:.0f})")
    p.add_argument("--joints-source", choices=sorted(joint_sources.SOURCES), default="cellguard",
                   help="where the joints come from: cellguard (the RAPID task's link, 8 ms; default), "
                        "abb_driver (an unmodified abb_driver state server, 10 Hz, NO speed path) or egm "
                        "(EGM position streaming, 4 ms, feedback only); sets the gateway and the joints, "
                        "distance and governor age limits from the source's period (cellguard.runtime.joint_sources)")
    p.add_argument("--emulator-arg", action="append", default=[], metavar="ARG",
                   help="pass ARG to the controller emulator (repeatable), e.g. --emulator-arg=--reaction-delay-ms=300")
    p.add_argument("--rt-priority", type=int, default=0,
                   help="SCHED_FIFO priority for the safety loop's processes (mocap, joints, distance, governor, "
                        "abb-gateway, emulator); needs root or CAP_SYS_NICE; default 0 = normal scheduling")
    p.add_argument("--cpu-latency-us", type=int, default=-1,
                   help="the safety loop's services hold a PM QoS CPU wake-up latency request of this many us "
                        "(0 keeps idle CPUs out of deep sleep; Linux, root); default -1 = no request")
    p.add_argument("--cpu-latency-cpus", type=_cpu_list, metavar="LIST",
                   help="with --cpu-latency-us: the latency holds for these CPUs only (e.g. 0 or 0,2), set in "
                        "sysfs for the cell's lifetime and restored after, instead of every CPU (on a VM with "
                        "a capped host share, every vCPU polling gets the VM stopped by its host)")
    return p


def _cpu_list(text: str) -> list[int]:
    """``0,2``: CPU numbers this process may run on (``os.sched_getaffinity``)."""
    try:
        cpus = sorted({int(c) for c in text.split(",") if c.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a comma-separated list of CPU numbers") from None
    present = sorted(os.sched_getaffinity(0))
    unknown = [c for c in cpus if c not in present]
    if not cpus or unknown:
        raise argparse.ArgumentTypeError(f"{text!r}: CPUs {unknown or '(none)'} not available here (this process may run on {present})")
    return cpus


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def direct_links(names) -> dict[str, str]:
    """A loopback listen endpoint for each safety-loop service. Each is a Zenoh peer that
    connects to the router and to every other one's endpoint (connects are retried until the
    other is up), so samples go straight from stage to stage, one TCP hop instead of two
    through the router (0.05 ms less per hop here); the recorder stays a client of the router,
    and the status line subscribes on this process's own session, the router itself. Explicit endpoints, not gossip: gossip left links unconnected."""
    out = {}
    for name in names:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            out[name] = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    return out


def up(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.cpu_latency_cpus and args.cpu_latency_us < 0:
        parser.error("--cpu-latency-cpus needs --cpu-latency-us N (N >= 0)")
    controller = args.controller
    robot_name = args.robot
    if args.robot.startswith("tcp://"):
        controller, robot_name = args.robot, args.robot_name or DEFAULT_ROBOT
    elif args.robot_name:
        robot_name = args.robot_name
    out_dir = args.out or os.path.join("runs", time.strftime("%Y%m%d-%H%M%S"))
    os.makedirs(out_dir, exist_ok=True)
    bus = BusSettings(cell=args.cell, robot=robot_name, mode="router", listen=(args.listen,))
    log_args = ["--log-format", args.log_format] if args.log_format else []
    config_args = (["-c", args.config] if args.config else []) + log_args
    common = ["-m", "client", "-e", args.listen, "--cell", args.cell, "--robot", robot_name] + config_args

    stop_requested = threading.Event()

    def on_signal(signum, _frame):
        stop_requested.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    status = LiveStatus()
    cell = Cell(out_dir)
    failed = ""
    t_start = time.monotonic()
    t_start_ns = time.time_ns()
    # Per-CPU latency: set here for the whole cell; the services then make no request of their own.
    per_cpu = PerCpuLatency(args.cpu_latency_cpus or [], args.cpu_latency_us, logging.getLogger("cellguard.up"))
    with per_cpu, open_session(bus) as session:
        # Only what the status line needs, so the launcher stays light on a 2-core machine.
        prefix = f"{KEY_PREFIX}/{args.cell}/{robot_name}"
        subs = status.subscribe(session, prefix)
        try:
            source_args = joint_sources.service_args(args.joints_source)
            emulator_source_args = []
            if args.joints_source == "abb_driver":
                emulator_source_args = ["--protocol", "abb_driver"]
            elif args.joints_source == "egm" and controller is None:
                # (a real controller sends to its UDPUC device's address: egm_listen in -c FILE)
                egm_url = f"udp://127.0.0.1:{_free_udp_port()}"
                source_args["abb-gateway"] += ["--egm-listen", egm_url]
                emulator_source_args = ["--egm", egm_url]
            if controller is None:
                emu = cell.start("emulator", ["--host", "127.0.0.1", "--port", "0"] + log_args + emulator_source_args
                                 + args.emulator_arg,
                                 stdout=subprocess.PIPE,
                                 rt_priority=args.rt_priority)
                port = _read_listening_port(emu)
                controller = f"tcp://127.0.0.1:{port}"
            per_service = {
                "recorder": ["--out", out_dir] + (["--rerun", "false"] if args.no_rerun else [])
                + (["--metrics-port", str(args.metrics_port)] if args.metrics_port else []),
                "joints": [], "distance": [], "governor": [],
                "abb-gateway": ["--controller", controller],
                # Without --human the source is the mocap default (sim) unless -c FILE names one.
                "mocap": (["--source", "replay", "--csv", args.human] if args.human
                          else [] if args.config else ["--source", "sim"])
                + (["--rate-hz", str(args.rate_hz)] if args.rate_hz else []),
            }
            loop_links = direct_links(LOOP_SERVICES)
            for name in SERVICE_ORDER:
                bus_args = common
                if name in loop_links:
                    bus_args = ["-m", "peer", "-e", args.listen, "-l", loop_links[name],
                                "--cell", args.cell, "--robot", robot_name] + config_args
                    for other, endpoint in loop_links.items():
                        if other != name:
                            bus_args += ["-e", endpoint]
                rt = ["--rt-priority", str(args.rt_priority)] if args.rt_priority and name in LOOP_SERVICES else []
                if args.cpu_latency_us >= 0 and not args.cpu_latency_cpus and name in LOOP_SERVICES:
                    rt += ["--cpu-latency-us", str(args.cpu_latency_us)]
                cell.start(name, bus_args + rt + per_service[name] + source_args.get(name, []))
                if name == "recorder":
                    _wait_for_health(status, cell, {"recorder"}, stop_requested, timeout_s=args.startup_timeout_s)
            _wait_for_health(status, cell, set(SERVICE_ORDER), stop_requested, timeout_s=args.startup_timeout_s)
            if not stop_requested.is_set():  # (a stop request during start-up ends the wait early)
                print(f"cellguard up: cell {args.cell}, robot {robot_name}, controller {controller}, out {out_dir}",
                      flush=True)
                failed = _supervise(args, status, cell, stop_requested)
        except StartupError as exc:
            failed = str(exc)
        finally:
            codes = cell.stop()
            for sub in subs:
                sub.undeclare()
    if sys.stdout.isatty():
        print()
    crashed = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT, None)}
    if failed:
        print(f"cellguard up: {failed}", file=sys.stderr)
    if crashed:
        print(f"cellguard up: services exited with errors: {crashed} (logs in {out_dir})", file=sys.stderr)
    # This run's recording: every segment of the recorder's newest run in out_dir.
    mcap_path = os.path.join(out_dir, RECORDING_LINK)
    segments = run_segments_since(out_dir, t_start_ns)
    if segments:
        try:
            report = compute_report(segments)
        except Exception as exc:  # a recording that cannot be read at all: say so
            print(f"cellguard up: cannot read {mcap_path}: {exc}", file=sys.stderr)
            return 1
        report["duration_s"] = time.monotonic() - t_start
        report["exit_codes"] = codes
        write_report(report, out_dir)
        print(format_table(report["latency_ms"]))
        print(f"report: {os.path.join(out_dir, 'report.json')}  recording: {mcap_path}")
    return 1 if (failed or crashed) else 0


class StartupError(RuntimeError):
    pass


def _read_listening_port(proc: subprocess.Popen) -> int:
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise StartupError(f"controller emulator exited before listening (code {proc.poll()})")
        text = line.decode(errors="replace").strip()
        if text.startswith("LISTENING "):
            port = int(text.split()[1])
            threading.Thread(target=_drain, args=(proc.stdout,), daemon=True).start()
            return port
    raise StartupError("controller emulator did not report its port")


def _drain(stream):
    for _ in iter(stream.readline, b""):
        pass


def _wait_for_health(status: LiveStatus, cell: Cell, names: set, stop_requested, *,
                     timeout_s: float = STARTUP_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop_requested.is_set():
        with status.lock:
            seen = set(status.health)
        if names <= seen:
            return
        dead = cell.exited()
        if dead:
            raise StartupError(f"{dead[0][0]} exited during start-up (code {dead[0][1]}); "
                               f"see {os.path.join(cell.out_dir, dead[0][0] + '.log')}")
        time.sleep(0.05)
    if not stop_requested.is_set():
        raise StartupError(f"services did not report health in {timeout_s:.0f} s: {sorted(names - seen)}")


def _supervise(args, status: LiveStatus, cell: Cell, stop_requested) -> str:
    t0 = time.monotonic()
    tty = sys.stdout.isatty()
    with status.lock:
        last_counts = collections.Counter(status.counts)
    last_t = t0
    next_print = t0
    while not stop_requested.is_set():
        now = time.monotonic()
        if args.duration is not None and now - t0 >= args.duration:
            return ""
        dead = cell.exited()
        if dead:
            return f"{dead[0][0]} exited unexpectedly (code {dead[0][1]}); stopping the cell"
        if now >= next_print:
            with status.lock:
                counts = collections.Counter(status.counts)
            dt = max(1e-6, now - last_t)
            rates = {k: (counts[k] - last_counts[k]) / dt for k in counts}
            last_counts, last_t = counts, now
            line = status.line(rates)
            if tty:
                print("\r" + line[: shutil.get_terminal_size((160, 20)).columns - 1], end="", flush=True)
            else:
                print(line, flush=True)
            next_print = now + (args.status_period_s if tty else max(1.0, args.status_period_s))
        stop_requested.wait(0.05)
    return ""

"""What every service does the same way: session, signals, health, counters, errors, config.

A service's ``run(bus, settings)`` does::

    with ServiceRuntime("governor", bus, settings) as rt:
        pub = rt.publisher("speed_cmd")
        inbox = rt.inbox()
        inbox.subscribe(rt.session, rt.key("separation"), "separation")
        while rt.running:
            ...

SIGINT and SIGTERM end the loop (``rt.running`` turns False); leaving the ``with`` block
closes publishers and the session. Health (state, reason, counters, last error) is published
on ``health/<service>`` about twice a second and at once on every state change. The effective
configuration is published on ``config/<service>`` and answered to queries on that key.
"""

from __future__ import annotations

import faulthandler
import functools
import gc
import logging
import os
import resource
import signal
import struct
import sys
import threading
import time
from collections import Counter

import zenoh

from cellguard.runtime import logs
from cellguard.runtime.bus import Inbox, Publisher, open_session
from cellguard.runtime.config import BusSettings, settings_json
from cellguard.runtime.messages import Stamper, now_ns
from cellguard.runtime.streams import key
from cellguard.runtime.systemd_notify import SystemdNotifier
from cellguard.v1 import messages_pb2 as pb

HEALTH_PERIOD_S = 0.5
# Start-up (Zenoh session, declarations) that has not finished by then is hung: stacks to the
# log, then exit 1. Seen: a declaration blocked on a lock inside Zenoh while the peer links of
# a whole cell were being set up, about one start in 30 on a busy 2-core machine.
STARTUP_STACKS_AFTER_S = 10.0
STARTUP_FORCE_AFTER_S = 10.5
EXIT_STACKS_AFTER_S = 3.0
EXIT_FORCE_AFTER_S = 3.5


def setup_logging(service: str, log_format: str = "text") -> logging.Logger:
    """stderr, as text or JSON lines (``cellguard.runtime.logs``). Zenoh's own log joins it in a
    service's process (``parse_service_args``), not in one that embeds a runtime (tests)."""
    return logs.setup_logging(f"cellguard-{service}", log_format, zenoh_log=False)


# One stop request per process, set by SIGINT/SIGTERM. The handlers are installed as soon as
# the command line is parsed (``install_stop_handlers``), before the slow imports and model
# loading: a signal arriving then must not be lost (some libraries swallow KeyboardInterrupt
# in their optional imports) and must not leave a half-started service running.
STOP_REQUESTED = threading.Event()


# Whatever a service is doing when asked to stop, it leaves within this long: its outputs go
# stale, which every downstream stage treats as stop. A service that must finish files passes
# its own (bounded) deadline to ServiceRuntime (the recorder: cellguard_recorder.main).
STOP_DEADLINE_S = 5.0


def _on_stop_signal(signum, _frame, *, deadline_s: float = STOP_DEADLINE_S):
    first = not STOP_REQUESTED.is_set()
    STOP_REQUESTED.set()
    logging.getLogger("cellguard").info("signal %s: stopping", signal.Signals(signum).name)
    if first:
        timer = threading.Timer(deadline_s, _stop_deadline_passed, args=(deadline_s,))
        timer.daemon = True
        timer.start()


def _stop_deadline_passed(deadline_s: float) -> None:
    faulthandler.dump_traceback(file=sys.stderr)
    logging.getLogger("cellguard").error("still running %.1f s after the stop request (stacks above): exiting",
                                         deadline_s)
    logging.shutdown()
    os._exit(0)


def install_stop_handlers(deadline_s: float = STOP_DEADLINE_S) -> None:
    """SIGINT and SIGTERM request a stop; the process leaves at the latest ``deadline_s`` after
    the first one."""
    if threading.current_thread() is threading.main_thread():
        handler = functools.partial(_on_stop_signal, deadline_s=deadline_s)
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)


# Exit status for a configuration that cannot be had (as for a bad setting): systemd does not
# restart it (RestartPreventExitStatus=2), compose shows it.
CONFIG_ERROR_EXIT = 2


def apply_rt_priority(priority: int, log: logging.Logger) -> bool:
    """SCHED_FIFO at ``priority`` for this process (and the threads it starts later).

    Asked for and refused, the service does not start (exit 2): the latency the README reports
    was measured with SCHED_FIFO, and a loop silently running without it is not what was
    configured. It needs RLIMIT_RTPRIO >= priority (systemd ``LimitRTPRIO=``, compose
    ``ulimits: rtprio``) or CAP_SYS_NICE."""
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        soft, hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
        log.error("cannot run with SCHED_FIFO priority %d (%s; RLIMIT_RTPRIO %s/%s): not starting. "
                  "Allow it (systemd LimitRTPRIO=%d, compose ulimits rtprio %d, or CAP_SYS_NICE) or drop "
                  "--rt-priority", priority, exc, soft, hard, priority, priority)
        raise SystemExit(CONFIG_ERROR_EXIT) from None
    log.info("running with SCHED_FIFO priority %d", priority)
    return True


# Services wake this long after an input's age limit runs out (so the check sees it expired).
EXPIRY_SLACK_S = 1e-4


class InputExpiry:
    """When the newest input goes over its age limit, as a service loop sees it: how long it
    may sleep (one period, or less when the limit runs out sooner), and whether that deadline
    has just passed and not yet been acted on. This is what makes a lost input stop the
    robot at its age limit rather than up to one period later. Deadlines are time_ns; 0 = none."""

    def __init__(self) -> None:
        self.handled_ns = 0

    def wait_s(self, period_s: float, expiry_ns: int, now_ns: int) -> float:
        if expiry_ns and expiry_ns != self.handled_ns:
            return max(0.0, min(period_s, (expiry_ns - now_ns) * 1e-9 + EXPIRY_SLACK_S))
        return period_s

    def due(self, expiry_ns: int, now_ns: int) -> bool:
        return bool(expiry_ns) and now_ns >= expiry_ns and expiry_ns != self.handled_ns

    def handled(self, expiry_ns: int) -> None:
        self.handled_ns = expiry_ns


def freeze_startup_heap() -> int:
    """Collect once, then move every object alive now (modules, robot model, meshes, session)
    into the collector's permanent generation, so no later collection walks them; objects made
    per sample are collected as before. Measured in a cell (gc callbacks, 60 s at 500 Hz): a
    full collection took up to 56 ms in distance, 38 in joints and 17 in governor, holding the
    interpreter, so one coming due while the cell runs stalls that stage as long; with the
    freeze no collection in the loop's services took over 0.5 ms. Returns the objects frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


def request_cpu_latency(latency_us: int, log: logging.Logger, device: str = CPU_LATENCY_DEVICE) -> int | None:
    """Hold a Linux PM QoS request: idle CPUs wake within ``latency_us`` (0 = stay out of
    deep idle states). The request lasts while the returned file descriptor stays open
    (for the life of the process); None when not requested or not possible."""
    if latency_us < 0:
        return None
    try:
        fd = os.open(device, os.O_WRONLY)
        os.write(fd, struct.pack("i", latency_us))
    except OSError as exc:
        log.warning("cannot request CPU latency %d us via %s (%s): none held", latency_us, device, exc)
        return None
    log.info("holding a CPU wake-up latency request of %d us (%s)", latency_us, device)
    return fd


# Per-CPU PM QoS (sysfs, root). Its own spelling: "0" is no constraint, "n/a" is 0 us (no idle
# state at all: the CPU polls).
CPU_RESUME_LATENCY_PATH = "/sys/devices/system/cpu/cpu{cpu}/power/pm_qos_resume_latency_us"


class PerCpuLatency:
    """While open, the listed CPUs wake within ``latency_us`` (0: they never enter an idle
    state, they poll); the other CPUs are left alone. Unlike ``request_cpu_latency`` this is a
    setting of the machine, not of a process: each CPU's old value is read on enter and written
    back on exit (a process killed by SIGKILL leaves it set).

    Why only some CPUs: on a VM whose host caps its CPU time, vCPUs that all poll when idle
    spend the whole cap, and the host then pauses the VM for ms at a time (on this 2-core VM
    the loop's samples over 5 ms rose about fivefold with every CPU polling); one polling CPU
    keeps most of the faster wake-ups. Figures: README, latency study."""

    def __init__(self, cpus, latency_us: int, log: logging.Logger, path: str = CPU_RESUME_LATENCY_PATH):
        self.cpus = list(cpus)
        self.latency_us = int(latency_us)
        self.log = log
        self.path = path
        self.held: dict[int, str] = {}      # cpu -> the value it had before

    def _write(self, cpu: int, value: str) -> None:
        with open(self.path.format(cpu=cpu), "w") as fh:
            fh.write(value)

    def __enter__(self):
        value = "n/a" if self.latency_us == 0 else str(self.latency_us)
        for cpu in self.cpus:
            try:
                with open(self.path.format(cpu=cpu)) as fh:
                    old = fh.read().strip()
                self._write(cpu, value)
            except OSError as exc:
                self.log.warning("cannot set CPU %d's wake-up latency to %d us (%s): none set", cpu,
                                 self.latency_us, exc)
                self._restore()
                return self
            self.held[cpu] = old
        if self.held:
            self.log.info("CPUs %s wake within %d us while the cell runs", sorted(self.held), self.latency_us)
        return self

    def _restore(self) -> None:
        for cpu, old in self.held.items():
            try:
                self._write(cpu, old)
            except OSError as err:
                self.log.warning("cannot restore CPU %d's wake-up latency %r (%s)", cpu, old, err)
        self.held.clear()

    def __exit__(self, *exc):
        self._restore()
        return False


class ServiceRuntime:
    def __init__(self, service: str, bus: BusSettings, settings, *, source_id: str | None = None,
                 install_signals: bool = True, stop_deadline_s: float = STOP_DEADLINE_S):
        self.service = service
        self.bus = bus
        self.settings = settings
        self.source_id = source_id or service
        self.log = setup_logging(service, bus.log_format)
        self.counters: Counter = Counter()
        self.state = "INIT"
        self.reason = "starting"
        self.last_error = ""
        self.last_error_ns = 0
        in_main = threading.current_thread() is threading.main_thread()
        self._stop = STOP_REQUESTED if install_signals and in_main else threading.Event()
        self._health_wake = threading.Event()
        self._lock = threading.Lock()
        self._install_signals = install_signals
        self.stop_deadline_s = stop_deadline_s
        self.session: zenoh.Session | None = None
        self._publishers: list[Publisher] = []
        self._inboxes: list[Inbox] = []
        self._undeclare = []
        self.failed: BaseException | None = None
        self.systemd = SystemdNotifier.from_environment()   # does nothing outside systemd
        self._ready_sent = False

    # ---- lifecycle ----
    def __enter__(self):
        if self._install_signals:
            install_stop_handlers(self.stop_deadline_s)
        # A hung start-up must not leave a silent process behind (its outputs never start,
        # which downstream already treats as stop): the launcher or systemd must see it fail.
        faulthandler.dump_traceback_later(STARTUP_STACKS_AFTER_S, exit=False, file=sys.stderr)
        watchdog = threading.Timer(STARTUP_FORCE_AFTER_S, self._startup_hung)
        watchdog.daemon = True
        watchdog.start()
        try:
            return self._start()
        finally:
            watchdog.cancel()
            faulthandler.cancel_dump_traceback_later()

    def _startup_hung(self) -> None:
        self.log.error("start-up hung for %.1f s (stacks above): exiting", STARTUP_FORCE_AFTER_S)
        logging.shutdown()
        os._exit(1)

    def _start(self):
        # Before Zenoh starts its threads, so they inherit the scheduling policy.
        apply_rt_priority(self.bus.rt_priority, self.log)
        self._cpu_latency_fd = request_cpu_latency(self.bus.cpu_latency_us, self.log)
        self.session = open_session(self.bus)
        self._health_pub = Publisher(self.session, self.bus, f"health/{self.service}", express=False)
        self._health_stamper = Stamper(self.source_id)
        config_pub = Publisher(self.session, self.bus, f"config/{self.service}", express=False)
        self._config_msg = pb.ServiceConfig(service=self.service, json=settings_json(self.bus, self.settings))
        Stamper(self.source_id).stamp(self._config_msg)
        config_pub.put(self._config_msg)
        self._publishers.append(config_pub)
        payload = self._config_msg.SerializeToString()
        config_key = key(self.bus.cell, self.bus.robot, f"config/{self.service}")

        def on_query(query, _payload=payload, _key=config_key):
            query.reply(_key, _payload)

        self._undeclare.append(self.session.declare_queryable(config_key, on_query))
        self._health_thread = threading.Thread(target=self._health_loop, name="health", daemon=True)
        self._health_thread.start()
        self.log.info("started (cell %s, robot %s, mode %s)", self.bus.cell, self.bus.robot, self.bus.mode)
        self.log.info("%d start-up objects frozen out of garbage collection", freeze_startup_heap())
        return self

    def __exit__(self, *exc):
        # If closing hangs (seen rarely in Zenoh's session close under heavy load), say where
        # (all threads' stacks to the log) and leave anyway: the service has already stopped
        # acting, and its outputs go stale, which downstream services treat as stop.
        faulthandler.dump_traceback_later(EXIT_STACKS_AFTER_S, exit=False, file=sys.stderr)
        watchdog = threading.Timer(EXIT_FORCE_AFTER_S, self._force_exit)
        watchdog.daemon = True
        watchdog.start()
        self._stop.set()
        self.systemd.stopping()
        for inbox in self._inboxes:    # first: no input is handled after the final health
            inbox.close()
        self._health_wake.set()
        self._health_thread.join(timeout=2)
        try:
            self._publish_health(final=True)
        except Exception:
            pass
        for p in self._publishers:
            try:
                p.undeclare()
            except Exception:
                pass
        for d in self._undeclare:
            try:
                d.undeclare()
            except Exception:
                pass
        self.session.close()
        if self._cpu_latency_fd is not None:
            os.close(self._cpu_latency_fd)   # ends the PM QoS request
        faulthandler.cancel_dump_traceback_later()
        watchdog.cancel()   # closed in time: a process that embeds the runtime goes on living
        self.log.info("stopped")
        if self.failed is not None and exc[0] is None:
            raise SystemExit(1)
        return False

    def _force_exit(self) -> None:
        self.log.error("closing the Zenoh session hung for %.1f s (stacks above): exiting without it",
                       EXIT_FORCE_AFTER_S)
        logging.shutdown()
        os._exit(0)

    @property
    def running(self) -> bool:
        """The service loop asks this on every turn; it is also what pings systemd's watchdog
        (WatchdogSec=), so a loop that stops turning is killed and restarted."""
        if not self._ready_sent:
            # Type=notify: systemd counts the service started (and runs its watchdog) from the
            # first turn of its loop, not from the end of start-up: what a service sets up
            # between the two (the recorder's files and Rerun view) may take seconds.
            self._ready_sent = True
            self.systemd.ready(f"serving cell {self.bus.cell}, robot {self.bus.robot}")
        self.systemd.keepalive()
        return not self._stop.is_set()

    def fail(self, exc: BaseException) -> None:
        """An unexpected error where it cannot propagate (a Zenoh callback): log it with its
        stack, count it, and stop the service (it exits 1; its outputs go stale, which
        downstream treats as stop)."""
        self.failed = exc
        self.log.error("internal error, stopping: %s: %s", type(exc).__name__, exc, exc_info=exc)
        self.error("internal", f"{self.service}: {type(exc).__name__}: {exc}")
        self._stop.set()

    def stop(self) -> None:
        self._stop.set()

    def sleep(self, seconds: float) -> bool:
        """Sleep unless stopping; False once the service is stopping."""
        return not self._stop.wait(seconds)

    # ---- bus ----
    def key(self, stream: str) -> str:
        return key(self.bus.cell, self.bus.robot, stream)

    def publisher(self, stream: str, *, express: bool = True) -> Publisher:
        p = Publisher(self.session, self.bus, stream, express=express)
        self._publishers.append(p)
        return p

    def inbox(self) -> Inbox:
        box = Inbox()
        self._inboxes.append(box)
        return box

    # ---- health ----
    def set_state(self, state: str, reason: str) -> None:
        """Change the published state; transitions are logged with their reason."""
        with self._lock:
            if state == self.state and reason == self.reason:
                return
            changed = state != self.state
            old = self.state
            self.state, self.reason = state, reason
        if changed:
            # Publish at once on a change of state; a new reason alone waits for the next
            # periodic health message (reasons carry numbers that change every cycle).
            self.log.info("state %s -> %s: %s", old, state, reason)
            self.counters[f"transitions_to_{state.lower()}"] += 1
            self._health_wake.set()

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    def error(self, counter: str, message: str) -> None:
        """Log a clear error (the message names its source), count it, and publish it."""
        self.counters[counter] += 1
        self.last_error = message
        self.last_error_ns = now_ns()
        # Bursts of the same error are logged once per counter power of ten.
        n = self.counters[counter]
        if n <= 3 or n in (10, 100, 1000, 10000) or n % 100000 == 0:
            self.log.error("%s (%s #%d)", message, counter, n)
            self._health_wake.set()

    def _publish_health(self, final: bool = False) -> None:
        with self._lock:
            msg = pb.Health(service=self.service, state="STOPPED" if final else self.state,
                            reason="service exiting" if final else self.reason,
                            last_error=self.last_error, last_error_ns=self.last_error_ns)
            for name, value in self.counters.items():
                msg.counters[name] = int(value)
        self._health_stamper.stamp(msg)
        self._health_pub.put(msg)

    def _health_loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._publish_health()
            except Exception as exc:  # the bus is going away; keep trying until stopped
                self.log.warning("health publish failed: %s", exc)
            self._health_wake.wait(HEALTH_PERIOD_S)
            self._health_wake.clear()
            time.sleep(0.005)  # coalesce bursts of changes


def run_service(run, bus, settings) -> int:
    """Call a service's run function; configuration errors and crashes exit non-zero."""
    try:
        run(bus, settings)
    except KeyboardInterrupt:
        pass
    return 0

"""What every service does the same way: session, health, counters, errors, config (process
tuning, signals included: ``cellguard.runtime.process``).

A service's ``run(bus, settings)`` does::

    with ServiceRuntime("governor", bus, settings) as rt:
        pub = rt.publisher("speed_cmd")
        inbox = rt.inbox()
        inbox.subscribe(rt.session, rt.key("separation"), "separation")
        while rt.running:
            ...

(A service that steps on each input as it arrives and on a timer has that loop in
``serve_inputs``.) SIGINT and SIGTERM end the loop (``rt.running`` turns False); leaving the
``with`` block closes publishers and the session. Health (state, reason, counters, last
error) is published on ``health/<service>`` about twice a second and at once on every state
change. The effective configuration is published on ``config/<service>`` and answered to
queries on that key.
"""

from __future__ import annotations

import faulthandler
import logging
import os
import sys
import threading
import time
from collections import Counter

import zenoh

from cellguard.runtime import logs
from cellguard.runtime.bus import Inbox, Publisher, open_session
from cellguard.runtime.config import BusSettings, ProcessSettings, settings_json
from cellguard.runtime.messages import Stamper, now_ns
from cellguard.runtime.process import (STOP_DEADLINE_S, STOP_REQUESTED, apply_rt_priority, freeze_startup_heap,
                                       install_stop_handlers, request_cpu_latency)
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
    service's process (``parse_service_command_line``), not in one that embeds a runtime (tests)."""
    return logs.setup_logging(f"cellguard-{service}", log_format, zenoh_log=False)


# Services wake this long after an input's age limit runs out (so the check sees it expired).
EXPIRY_SLACK_S = 1e-4


class InputExpiry:
    """When the newest input goes over its age limit, as a service loop sees it: how long it
    may sleep (one period, or less when the limit runs out sooner), and whether that deadline
    has just passed and not yet been acted on. This is what makes a lost input stop the
    robot at its age limit rather than up to one period later. Deadlines are time_ns; 0 = none."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.handled_ns = 0

    def wait_s(self, expiry_ns: int, now_ns: int) -> float:
        if expiry_ns and expiry_ns != self.handled_ns:
            return max(0.0, min(self.period_s, (expiry_ns - now_ns) * 1e-9 + EXPIRY_SLACK_S))
        return self.period_s

    def due(self, expiry_ns: int, now_ns: int) -> bool:
        return bool(expiry_ns) and now_ns >= expiry_ns and expiry_ns != self.handled_ns

    def handled(self, expiry_ns: int) -> None:
        self.handled_ns = expiry_ns

    def due_on_timer(self, expiry_ns: int, now_ns: int, last_pub_ns: int) -> bool:
        """Whether a step with nothing new acts now: the deadline ``expiry_ns`` has just passed
        (it is marked handled here, so it is acted on once), or a period has gone by since the
        last publication ``last_pub_ns`` (0.9 of one: a timer that wakes a little early still
        acts once a period)."""
        if self.due(expiry_ns, now_ns):
            self.handled(expiry_ns)
            return True
        return (now_ns - last_pub_ns) * 1e-9 >= self.period_s * 0.9


def serve_inputs(rt: ServiceRuntime, inbox: Inbox, step, expiry: InputExpiry, next_expiry_ns) -> None:
    """A service's loop until it stops: ``step(ready_names)`` on every input, inline in the
    Zenoh callback thread (``Inbox.run_inline``; an error there goes to ``rt.fail``), and on
    the timer, which wakes after ``expiry.period_s`` or, when sooner, just after
    ``next_expiry_ns()`` (the newest input's age limit, time_ns; 0 = none) runs out, with
    ``ready_names`` empty or naming the inputs that arrived while a step was running. One
    lock is held around every step, so steps never overlap; the step decides what the timer
    does (``InputExpiry.due_on_timer``)."""
    lock = threading.Lock()
    inbox.run_inline(step, lock, rt.fail)
    while rt.running:
        ready = inbox.wait(expiry.wait_s(next_expiry_ns(), now_ns()))
        with lock:
            step(ready)


class ServiceRuntime:
    def __init__(self, service: str, bus: BusSettings, settings, *, process: ProcessSettings | None = None,
                 source_id: str | None = None, install_signals: bool = True,
                 stop_deadline_s: float = STOP_DEADLINE_S):
        self.service = service
        self.bus = bus
        self.process = process or ProcessSettings()
        self.settings = settings
        self.source_id = source_id or service
        self.log = setup_logging(service, self.process.log_format)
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
        apply_rt_priority(self.process.rt_priority, self.log)
        self._cpu_latency_fd = request_cpu_latency(self.process.cpu_latency_us, self.log)
        self.session = open_session(self.bus)
        self._health_pub = Publisher(self.session, self.bus, f"health/{self.service}", express=False)
        self._health_stamper = Stamper(self.source_id)
        config_pub = Publisher(self.session, self.bus, f"config/{self.service}", express=False)
        self._config_msg = pb.ServiceConfig(service=self.service, json=settings_json(self.bus, self.settings, self.process))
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

"""cellguard.runtime.bus.Inbox without a Zenoh session: wake-ups, depth-1 slots, inline steps, signals;
and the services' loop around it (``cellguard.runtime.service.serve_inputs``, ``InputExpiry``)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time

from cellguard.runtime.bus import Inbox, Wake
from cellguard.runtime.service import InputExpiry, serve_inputs


class _Sample:
    """What Inbox's callback reads from a Zenoh sample."""

    def __init__(self, payload: bytes, key: str = "cellguard/@v1/c/r/x"):
        self.payload = type("P", (), {"to_bytes": lambda _self: payload})()
        self.key_expr = key
        self.encoding = "application/protobuf;test"


class _Session:
    def __init__(self):
        self.callbacks = {}

    def declare_subscriber(self, key, callback):
        self.callbacks[key] = callback
        return type("S", (), {"undeclare": lambda _self: None})()


def test_wait_returns_on_a_sample_and_times_out_without_one():
    box, session = Inbox(), _Session()
    box.subscribe(session, "k", "x")
    t0 = time.monotonic()
    assert box.wait(0.05) == []
    assert time.monotonic() - t0 >= 0.045
    threading.Timer(0.02, lambda: session.callbacks["k"](_Sample(b"1"))).start()
    assert box.wait(2.0) == ["x"]
    session.callbacks["k"](_Sample(b"2"))          # overwrites: depth 1, counted
    assert box.take("x").payload == b"2" and box.dropped["x"] == 1
    assert box.wait(0.0) == [] and box.take("x") is None


def test_inline_step_runs_in_the_callback_unless_the_lock_is_held():
    box, session = Inbox(), _Session()
    box.subscribe(session, "k", "x")
    lock, seen, errors = threading.Lock(), [], []

    def step(ready):
        seen.append((ready, box.take("x").payload))

    box.run_inline(step, lock, errors.append)
    session.callbacks["k"](_Sample(b"a"))
    assert seen == [(["x"], b"a")]
    with lock:                                     # the loop is busy: the sample waits for it
        session.callbacks["k"](_Sample(b"b"))
    assert len(seen) == 1 and box.wait(0.0) == ["x"] and box.take("x").payload == b"b"
    box.run_inline(lambda ready: 1 / 0, lock, errors.append)
    session.callbacks["k"](_Sample(b"c"))
    assert len(errors) == 1 and isinstance(errors[0], ZeroDivisionError) and not lock.locked()
    box.close()
    session.callbacks["k"](_Sample(b"d"))          # after close: no inline step any more
    assert len(errors) == 1


def test_wake_is_a_flag():
    w = Wake()
    assert not w.wait(0.0)
    w.set()
    w.set()
    assert w.wait(0.0) and not w.wait(0.0)


def test_a_slow_signal_handler_does_not_hang_the_wait():
    """CPython 3.11's SimpleQueue.get(timeout) blocks forever when a signal handler runs past
    the deadline; the inbox must come back and let the service see its stop request."""
    code = textwrap.dedent("""
        import os, signal, threading, time
        from cellguard.runtime.bus import Inbox
        stop = threading.Event()
        def handler(*_):
            time.sleep(0.05)      # longer than the wait's timeout
            stop.set()
        signal.signal(signal.SIGINT, handler)
        threading.Timer(0.3, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
        box = Inbox()
        while not stop.is_set():
            box.wait(0.01)
        print("left")
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=10)
    assert proc.stdout.strip() == "left", proc.stderr


class _Runtime:
    """What ``serve_inputs`` asks of a ServiceRuntime; it stops by itself after 10 s."""

    def __init__(self):
        self.stopped, self.failures = False, []
        self.deadline = time.monotonic() + 10.0

    @property
    def running(self) -> bool:
        return not self.stopped and time.monotonic() < self.deadline

    def fail(self, exc):
        self.failures.append(exc)
        self.stopped = True


def test_serve_inputs_steps_inline_on_the_expiry_before_the_period_and_under_one_lock():
    """A sample is stepped in the callback thread; with no sample, the timer step comes just
    after the newest input's age limit runs out, long before the period; a sample arriving
    during that step waits for it (one lock) and is stepped next by the loop."""
    box, session, rt = Inbox(), _Session(), _Runtime()
    box.subscribe(session, "k", "x")
    period_s = 1.0
    expiry = InputExpiry(period_s)
    t0_ns = time.time_ns()
    expiry_ns = t0_ns + 150_000_000
    steps, active, overlaps = [], [], []

    def step(ready):
        overlaps.extend(active)
        active.append(ready)
        rec = box.take("x") if ready else None
        steps.append((rec.payload if rec else None, threading.current_thread().name, time.time_ns()))
        if rec is None:
            assert expiry.due_on_timer(expiry_ns, time.time_ns(), last_pub_ns=time.time_ns())
            session.callbacks["k"](_Sample(b"during"))   # the lock is held: not stepped inline
        elif rec.payload == b"during":
            rt.stopped = True
        active.remove(ready)

    threading.Timer(0.01, lambda: session.callbacks["k"](_Sample(b"first"))).start()
    serve_inputs(rt, box, step, expiry, lambda: expiry_ns)
    assert not rt.failures, rt.failures
    assert not overlaps, overlaps                       # no step ran inside another
    main = threading.current_thread().name
    assert [(payload, thread == main) for payload, thread, _ in steps] == [
        (b"first", False), (None, True), (b"during", True)], steps
    timer_ns = steps[1][2]
    assert expiry_ns <= timer_ns < t0_ns + int(0.6 * period_s * 1e9)


def test_due_on_timer_at_the_expiry_once_else_once_a_period():
    expiry = InputExpiry(0.01)
    t = 1_000_000_000
    assert not expiry.due_on_timer(0, t, last_pub_ns=t - 8_000_000)            # no deadline, 0.8 period
    assert expiry.due_on_timer(0, t, last_pub_ns=t - 9_500_000)                # over 0.9 of a period
    assert not expiry.due_on_timer(t + 1, t, last_pub_ns=t)                    # deadline not yet
    assert expiry.due_on_timer(t, t, last_pub_ns=t)                            # deadline just passed
    assert expiry.handled_ns == t and expiry.wait_s(t, t) == 0.01              # acted on: sleep a period
    assert not expiry.due_on_timer(t, t + 1, last_pub_ns=t)                    # not twice

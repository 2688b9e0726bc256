"""cellguard.runtime.bus.Inbox without a Zenoh session: wake-ups, depth-1 slots, inline steps, signals."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time

from cellguard.runtime.bus import Inbox, Wake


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

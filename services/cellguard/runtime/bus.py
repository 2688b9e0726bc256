"""The Zenoh bus: sessions, typed publishers, and latest-value inputs (ring of depth 1)."""

from __future__ import annotations

import json
import threading
import time
from typing import NamedTuple

import zenoh

from cellguard.runtime.config import BusSettings
from cellguard.runtime.streams import encoding_for, key, message_type


# cellguard's defaults where no Zenoh config file is given: Zenoh's queued unicast transport
# with QoS (every link has its own queue per priority; cellguard's publishers send REAL_TIME,
# express, CongestionControl.DROP). Not the LowLatency transport, although one hop costs less
# with it (median 65 us against 105-145 us, p99 about a third, measured here): it has no
# queue, so a router writes each sample to each subscriber's socket in turn, and one
# subscriber that stops reading (a recorder that fell behind, a frozen monitoring tool)
# blocked every stream behind it: the safety loop's stop waited 50-400 ms inside zenohd
# (tests/test_slow_subscriber.py; issue 21). Both ends of a link must use the same transport.
# The REAL_TIME queue (every loop publisher's priority) holds 16 batches, Zenoh's most, not 2:
# express samples go one per batch, and a burst (the backlog of a link that stalled) would
# otherwise lose samples once the link's sender has not run for 1 ms.
TRANSPORT_DEFAULTS = {"transport": {"unicast": {"lowlatency": False, "qos": {"enabled": True}},
                                    "link": {"tx": {"queue": {"size": {"real_time": 16}}}}}}
LOW_LATENCY_DEFAULTS = TRANSPORT_DEFAULTS      # the first name of this setting (kept for callers)


def zenoh_config(bus: BusSettings) -> zenoh.Config:
    """A Zenoh config: the file's (if any) or cellguard's defaults, then the cellguard file's
    ``zenoh`` object, then flags."""
    if bus.zenoh_config_file:
        conf = zenoh.Config.from_file(bus.zenoh_config_file)
    else:
        conf = zenoh.Config()
        for path, value in _flatten(TRANSPORT_DEFAULTS):
            conf.insert_json5(path, json.dumps(value))
    for path, value in _flatten(bus.zenoh):
        conf.insert_json5(path, json.dumps(value))
    conf.insert_json5("mode", json.dumps(bus.mode))
    if bus.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(bus.connect)))
    if bus.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(bus.listen)))
    elif bus.mode == "peer" and not bus.zenoh_config_file and "listen" not in bus.zenoh:
        # Peers accept direct connections from the peers they learn of by gossip; loopback
        # only unless told otherwise.
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(bus.multicast_scouting)))
    return conf


def _flatten(obj, prefix=""):
    """Zenoh insert_json5 paths for a nested dict: leaves and lists are inserted whole."""
    for k, v in obj.items():
        path = f"{prefix}/{k}" if prefix else k
        if isinstance(v, dict) and v:
            yield from _flatten(v, path)
        else:
            yield path, v


def open_session(bus: BusSettings) -> zenoh.Session:
    """A session with Zenoh's default runtime (two receive workers). One worker (ZENOH_RUNTIME
    "(rx: (worker_threads: 1))") saves context switches and some CPU (a 500 Hz cell: 94.5 %
    of one CPU against 121.8, bench/results/cpu_cell.json), but a callback waiting for the GIL
    then holds up every link of the process: one 100,000-sample run at 500 Hz each, p99.99
    59 ms / max 83 ms with one worker, 8.6 / 29 ms with two; again with CPU 0 polling and the
    start-up heap frozen, one worker 8.4 / 12.3 ms, two 4.6-5.9 / 10-31 ms (three runs)."""
    return zenoh.open(zenoh_config(bus))


class Publisher:
    """A publisher of one stream's message type; ``put(msg)`` serialises it."""

    def __init__(self, session: zenoh.Session, bus: BusSettings, stream: str, *, express: bool = True):
        self.stream = stream
        self.key = key(bus.cell, bus.robot, stream)
        self._type = message_type(stream)
        self._pub = session.declare_publisher(
            self.key,
            encoding=zenoh.Encoding(encoding_for(self._type)),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME if express else zenoh.Priority.DATA,
            express=express,
        )
        self.published = 0

    def put(self, msg) -> None:
        if not isinstance(msg, self._type):
            raise TypeError(f"stream {self.stream!r} carries {self._type.DESCRIPTOR.full_name}, not {type(msg).__name__}")
        self._pub.put(msg.SerializeToString())
        self.published += 1

    def put_serialized(self, payload: bytes) -> None:
        """Put a message this stream carries, already serialised by the caller (its type is the
        caller's guarantee: nothing here can check it without decoding)."""
        self._pub.put(payload)
        self.published += 1

    def undeclare(self) -> None:
        self._pub.undeclare()


class Received(NamedTuple):
    payload: bytes
    receive_ns: int      # CLOCK_REALTIME when the callback ran
    key: str             # the sample's key expression
    encoding: str        # the sample's Zenoh encoding


class Wake:
    """A wake-up flag on one bare lock: ``set`` from any thread, ``wait`` in the loop."""

    def __init__(self):
        self._lock = threading.Lock()
        self._lock.acquire()             # held: nothing to wake up for

    def set(self) -> None:
        try:
            self._lock.release()
        except RuntimeError:             # already set
            pass

    def clear(self) -> None:
        self._lock.acquire(blocking=False)

    def wait(self, timeout_s: float) -> bool:
        """True if set (and clears it), False after ``timeout_s``."""
        return self._lock.acquire(timeout=timeout_s)


class Inbox:
    """Latest-value inputs: each subscribed key keeps only its newest sample (a ring of depth 1).

    A Zenoh callback stores the payload and its receive time in the key's slot and wakes the
    service loop; it never blocks. The loop calls ``wait`` and then ``take`` on the streams
    that have something new, so a slow stage always works on the newest sample. Overwritten
    samples are counted in ``dropped``. With ``run_inline`` the callback instead runs the
    service's step itself when the step's lock is free, and that step may call Zenoh (publish
    its output) from the callback thread; when the lock is held the sample waits in its slot
    as above.
    """

    def __init__(self):
        # The wake-up signal is a bare lock used as a binary semaphore: held = nothing new,
        # released = wake up (cheaper than a Condition). The data itself lives in the slots, so
        # the ring depth stays 1. Not queue.SimpleQueue: in CPython 3.11 its get(timeout) can
        # block forever when a signal handler runs past the deadline (a negative remaining
        # timeout is taken as "no timeout"), which hung services after SIGINT.
        self._wake = Wake()
        self._slots: dict[str, tuple] = {}
        self._names: list[str] = []
        self._subscribers = []
        self._inline = None
        self.received: dict[str, int] = {}
        self.dropped: dict[str, int] = {}

    def subscribe(self, session: zenoh.Session, key_expr: str, name: str | None = None) -> str:
        """Subscribe ``key_expr``; samples land in the slot ``name`` (default: the key)."""
        name = name or key_expr
        self._names.append(name)
        self.received[name] = 0
        self.dropped[name] = 0
        slots, wake, received, dropped = self._slots, self._wake, self.received, self.dropped

        def on_sample(sample, _name=name):
            receive_ns = time.time_ns()
            if slots.get(_name) is not None:
                dropped[_name] += 1
            slots[_name] = Received(sample.payload.to_bytes(), receive_ns, str(sample.key_expr), str(sample.encoding))
            received[_name] += 1
            inline = self._inline
            if inline is not None and inline[1].acquire(blocking=False):
                try:
                    inline[0](self.ready())
                except Exception as exc:   # the step's owner decides what a failure means
                    inline[2](exc)
                finally:
                    inline[1].release()
                return
            wake.set()

        self._subscribers.append(session.declare_subscriber(key_expr, on_sample))
        return name

    def run_inline(self, step, lock: threading.Lock, on_error) -> None:
        """Handle samples in the Zenoh callback thread itself: when one arrives and ``lock``
        is free, ``step(ready_names)`` runs right there (no wake-up of the service loop, which
        costs 0.1-0.3 ms on a busy 2-core machine); when the lock is held (the loop is busy
        with a timer step, or another callback), the sample waits in its slot and wakes the
        loop as usual, so nothing is lost and the ring stays depth 1. The loop must call
        ``step`` under the same lock. An exception from ``step`` goes to ``on_error(exc)``."""
        self._inline = (step, lock, on_error)

    def ready(self) -> list[str]:
        slots = self._slots
        return [n for n in self._names if slots.get(n) is not None]

    def wait(self, timeout_s: float) -> list[str]:
        """Block until some slot holds a new sample or the timeout passes; names of full slots."""
        ready = self.ready()
        if ready:
            self._wake.clear()           # a pending wake-up is stale: the slots are the truth
            return ready
        if not self._wake.wait(max(0.0, timeout_s)):
            return []
        return self.ready()

    def take(self, name: str):
        """The newest sample of a slot (a ``Received``), or None; empties it."""
        return self._slots.pop(name, None)  # one atomic step: a sample arriving now is kept

    def close(self) -> None:
        inline, self._inline = self._inline, None   # no new inline steps from here on
        if inline is not None:
            with inline[1]:                          # and the one in progress has finished
                pass
        for s in self._subscribers:
            try:
                s.undeclare()
            except Exception:  # session already closed
                pass
        self._subscribers.clear()

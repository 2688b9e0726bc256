"""A subscriber that stops reading must not stop the cell's other traffic through zenohd.

Found in the fault tests (issue 21): with 30 % loss on the mocap PC's link, the stop reached the
controller up to 59 ms after the human input went stale, because the stop itself waited inside
zenohd. The router's LowLatency transport has no queue per link: routing a sample writes it to
each subscriber's socket in turn, and a write to a socket that is full blocks the routing of
everything behind it. The recorder (not real-time) fell behind during the loss bursts, its
socket filled, and the safety loop's samples (joints, separation, speed commands) waited
behind it: 50-400 ms. A recorder stopped outright (SIGSTOP) stopped the robot within a second
and kept it stopped. With the queued transport each link has its own queue; samples for a
subscriber that does not read are dropped for that subscriber alone (``CongestionControl.DROP``,
which every cellguard publisher uses), and the rest flows on.

Here: a real zenohd with the cell's router configuration, a publisher at 1 kHz, a subscriber
that keeps reading and one that is frozen with SIGSTOP. The reading subscriber must go on
receiving. (No timing bound is asserted: the frozen subscriber either blocks the router or not.)
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import free_port

sys.path.insert(0, str(Path(__file__).resolve().parent))
from netns import zenohd_path, zenohd_unavailable  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
KEY = "cellguard/@v1/cell1/irb120/separation"
PAYLOAD_BYTES = 4000          # 4 MB/s at 1 kHz: the frozen subscriber's buffers fill in about a second

FROZEN = """
import sys, time
sys.path.insert(0, {services!r})
from cellguard.runtime.bus import open_session
from cellguard.runtime.config import BusSettings
s = open_session(BusSettings(mode="client", connect=({endpoint!r},)))
sub = s.declare_subscriber({key!r}, lambda sample: None)
print("READY", flush=True)
time.sleep(600)
"""


@pytest.fixture
def router(tmp_path):
    reason = zenohd_unavailable()
    if reason:
        pytest.skip(reason)
    import json5

    port = free_port()
    conf = json5.loads((REPO / "deploy" / "zenohd.json5").read_text())
    conf["listen"]["endpoints"] = [f"tcp/127.0.0.1:{port}"]
    path = tmp_path / "zenohd.json5"
    path.write_text(json5.dumps(conf))
    proc = subprocess.Popen([zenohd_path(), "-c", str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"tcp/127.0.0.1:{port}"
    deadline = time.monotonic() + 20
    import socket
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            break
        except OSError:
            time.sleep(0.05)
    yield endpoint
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.mark.slow
def test_a_frozen_subscriber_does_not_stop_the_others(router):
    from cellguard.runtime.bus import open_session
    from cellguard.runtime.config import BusSettings

    endpoint = router
    frozen = subprocess.Popen([sys.executable, "-c", FROZEN.format(services=str(REPO / "services"),
                                                                   endpoint=endpoint, key=KEY)],
                              stdout=subprocess.PIPE, text=True)
    pub_session = sub_session = None
    try:
        assert frozen.stdout.readline().startswith("READY")
        pub_session = open_session(BusSettings(mode="client", connect=(endpoint,)))
        sub_session = open_session(BusSettings(mode="client", connect=(endpoint,)))
        arrivals: list[float] = []
        lock = threading.Lock()

        def on_sample(_sample):
            with lock:
                arrivals.append(time.monotonic())

        sub = sub_session.declare_subscriber(KEY, on_sample)
        import zenoh

        # As cellguard.runtime.bus.Publisher declares them.
        pub = pub_session.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.DROP,
                                            priority=zenoh.Priority.REAL_TIME, express=True)
        payload = os.urandom(PAYLOAD_BYTES)
        stop = threading.Event()
        sent = [0]

        def publish():
            next_t = time.monotonic()
            while not stop.is_set():
                pub.put(payload)
                sent[0] += 1
                next_t += 0.001
                time.sleep(max(0.0, next_t - time.monotonic()))

        publisher = threading.Thread(target=publish, daemon=True)
        publisher.start()
        time.sleep(1.0)
        with lock:
            before = len(arrivals)
        assert before > 300, f"only {before} samples in the first second: the setup does not work"
        frozen.send_signal(signal.SIGSTOP)
        t_frozen = time.monotonic()
        time.sleep(5.0)
        t_end = time.monotonic()
        stop.set()
        publisher.join(5)
        with lock:
            window = [t for t in arrivals if t_frozen < t <= t_end]
        edges = [t_frozen, *window, t_end]
        longest_gap_s = max(b - a for a, b in zip(edges, edges[1:]))
        assert len(window) > 2000 and longest_gap_s < 1.0, (
            f"while one subscriber was frozen the other got {len(window)} samples in 5 s "
            f"(longest gap {longest_gap_s:.2f} s): the router blocked on the frozen one")
        sub.undeclare()
    finally:
        frozen.send_signal(signal.SIGCONT)
        frozen.kill()
        frozen.wait(5)
        for s in (pub_session, sub_session):
            if s is not None:
                s.close()

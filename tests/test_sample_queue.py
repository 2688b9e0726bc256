"""The recorder's queue renewed under traffic (cellguard_recorder.sample_queue): a fresh
subscriber replaces the old one while a publisher sends as fast as it can, and every sample is
still taken exactly once, in the order sent. Real Zenoh: a router, the queue on a client
session of it (as the recorder is), the publisher on the router's own session."""

import threading
import time

import zenoh

from conftest import free_port, open_router
from cellguard.runtime.bus import open_session
from cellguard.runtime.config import BusSettings

KEY = "cellguard/@v1/cellq/robotq"


def test_renewing_under_traffic_takes_every_sample_once_in_order():
    from cellguard_recorder.sample_queue import SampleQueue

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router(endpoint) as router, open_session(BusSettings(mode="client", connect=(endpoint,))) as client:
        queue = SampleQueue(client, f"{KEY}/**", capacity=1 << 16)
        time.sleep(0.5)                               # the subscription has reached the router
        pub = router.declare_publisher(f"{KEY}/human", congestion_control=zenoh.CongestionControl.BLOCK)
        n = 60_000
        done = threading.Event()

        def send():
            for i in range(n):
                pub.put(i.to_bytes(4, "little") + b"x" * 100)
            done.set()

        sender = threading.Thread(target=send, daemon=True)
        taken, renewals = [], 0
        sender.start()
        idle_since = None
        while True:
            batch = queue.take(500)
            taken.extend(int.from_bytes(p[:4], "little") for _t, p, _ns in batch)
            if batch:
                idle_since = None
                if len(taken) // 2_000 > renewals:  # renew every 2,000 samples, mid-stream
                    queue.renew()
                    renewals += 1
            elif done.is_set():
                idle_since = idle_since or time.monotonic()
                if time.monotonic() - idle_since > 1.0:
                    break
            else:
                time.sleep(0.0002)
        queue.close()
    assert renewals >= 20
    assert len(taken) == n, f"{len(taken)} of {n} taken ({len(taken) - len(set(taken))} twice)"
    assert taken == list(range(n))
    # The overlap of old and new subscriber was exercised: samples reached both and were
    # taken once (a renewal that undeclared first would lose them; one without the check,
    # take them twice).
    assert queue.echoes_skipped > 0

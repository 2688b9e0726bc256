"""A Zenoh client for topology tests: publishes keys at rates, counts what it receives, and
queries; prints one JSON line of counts at the end. Run inside a network namespace:

    python tests/zenoh_counter.py --endpoint tcp/127.0.0.1:7447 --seconds 5 \\
        --pub cellguard/@v1/cell1/irb120/separation=200 --sub cellguard/@v1/cell1/irb120/separation \\
        --queryable cellguard/@v1/cell1/irb120/governor/reset --query cellguard/@v1/cell1/irb120/governor/reset

Sessions are cellguard's own (cellguard.runtime.bus.open_session: the routers' transport); payloads are
opaque bytes (the routers' downsampling and access control look at keys, not payloads).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "services"))

from cellguard.runtime.bus import open_session  # noqa: E402
from cellguard.runtime.config import BusSettings  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--endpoint", required=True)
    ap.add_argument("--seconds", type=float, required=True, help="how long to publish and listen")
    ap.add_argument("--start-after-s", type=float, default=0.0, help="listen only, this long, before publishing")
    ap.add_argument("--pub", action="append", default=[], metavar="KEY=RATE_HZ")
    ap.add_argument("--sub", action="append", default=[], metavar="KEY")
    ap.add_argument("--queryable", action="append", default=[], metavar="KEY")
    ap.add_argument("--query", action="append", default=[], metavar="KEY")
    ap.add_argument("--query-at-s", type=float, default=None,
                    help="issue the queries this long after publishing starts (default: at the end)")
    ap.add_argument("--zenoh-config", default="", help="a Zenoh config file (TLS: a make_certs.sh client file)")
    ap.add_argument("--router-links", action="store_true",
                    help="at the end, list the links of the router this client is connected to (admin space)")
    args = ap.parse_args(argv)
    try:
        session = open_session(BusSettings(mode="client", connect=(args.endpoint,),
                                           zenoh_config_file=args.zenoh_config))
    except Exception as exc:  # noqa: BLE001 - a refused connection is the result
        print(json.dumps({"connect_failed": str(exc)}), flush=True)
        return 0
    counts = {"received": {k: 0 for k in args.sub}, "published": {}, "queries_served": {k: 0 for k in args.queryable},
              "query_replies": {k: 0 for k in args.query}}
    lock = threading.Lock()
    keep = []
    for k in args.sub:
        def on_sample(_s, k=k):
            with lock:
                counts["received"][k] += 1
        keep.append(session.declare_subscriber(k, on_sample))
    for k in args.queryable:
        def on_query(q, k=k):
            with lock:
                counts["queries_served"][k] += 1
            q.reply(k, b"served")
        keep.append(session.declare_queryable(k, on_query))
    time.sleep(args.start_after_s)
    pubs = []
    for spec in args.pub:
        key, rate = spec.rsplit("=", 1)
        pubs.append((session.declare_publisher(key), key, 1.0 / float(rate)))
        counts["published"][key] = 0
    def ask():
        for k in args.query:
            for reply in session.get(k, timeout=1.0):
                if reply.ok is not None:
                    counts["query_replies"][k] += 1

    t0 = time.monotonic()
    nxt = [t0] * len(pubs)
    asked = args.query_at_s is None
    while time.monotonic() - t0 < args.seconds:
        now = time.monotonic()
        if not asked and now - t0 >= args.query_at_s:
            ask()
            asked = True
            now = time.monotonic()
            nxt = [max(n, now) for n in nxt]          # no burst for the second spent asking
        for i, (pub, key, period) in enumerate(pubs):
            while now >= nxt[i]:                      # behind (a loaded host): catch up
                pub.put(b"x" * 64)
                counts["published"][key] += 1
                nxt[i] += period
        time.sleep(0.001 if pubs else 0.05)
    if args.query_at_s is None:
        ask()
    time.sleep(0.5)                                   # the last samples in flight
    if args.router_links:
        counts["router_links"] = []
        for reply in session.get("@/*/router", timeout=2.0):
            if reply.ok is not None:
                for peer in json.loads(reply.ok.payload.to_bytes()).get("sessions", []):
                    counts["router_links"] += [{"whatami": peer.get("whatami"), "src": link.get("src"),
                                                "dst": link.get("dst")} for link in peer.get("links", [])]
    with lock:
        print(json.dumps(counts), flush=True)
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``cellguard health SERVICE``: exit 0 when SERVICE publishes its health within a deadline.

For container and systemd health checks: a service is healthy while it is alive and
publishing ``health/<service>`` (about twice a second), whatever its safety state (a
governor in STOP is doing its job). Prints the state and reason it saw.
"""

from __future__ import annotations

import argparse
import threading

from cellguard.runtime.bus import open_session
from cellguard.runtime.config import ConfigError, add_bus_flags, load_bus, read_config_file
from cellguard.runtime.messages import MessageError, decode
from cellguard.runtime.streams import key


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="cellguard health", description=__doc__.splitlines()[0])
    p.add_argument("service", help="mocap, joints, distance, governor, recorder, abb-gateway")
    p.add_argument("--timeout-s", type=float, default=3.0, help="how long to wait for a health message (default 3)")
    add_bus_flags(p)
    args = p.parse_args(argv)
    try:
        bus = load_bus(args, file_data=read_config_file(args.config) if args.config else {})
    except ConfigError as exc:
        p.exit(2, f"cellguard health: configuration error: {exc}\n")
    if bus.mode == "peer" and not bus.connect:
        p.exit(2, "cellguard health: give the router to ask with -e ENDPOINT (or a -c config)\n")
    got = threading.Event()
    seen = {}

    def on_sample(sample):
        try:
            seen["msg"] = decode(f"health/{args.service}", sample.payload.to_bytes(), source=str(sample.key_expr))
            got.set()
        except MessageError:
            pass

    with open_session(bus) as session:
        session.declare_subscriber(key(bus.cell, bus.robot, f"health/{args.service}"), on_sample)
        ok = got.wait(args.timeout_s)
    if not ok:
        print(f"cellguard health: no health from {args.service} within {args.timeout_s:.1f} s")
        return 1
    msg = seen["msg"]
    print(f"{args.service}: {msg.state} ({msg.reason})")
    return 0 if msg.state != "STOPPED" else 1

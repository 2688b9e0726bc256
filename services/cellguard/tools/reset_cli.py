"""``cellguard reset``: operator reset of the governor's latched fault (a Zenoh query).

    cellguard reset [--cell C] [--robot R] [-e ENDPOINT] [--timeout-s S]

Queries ``cellguard/@v1/<cell>/<robot>/governor/reset`` and prints the governor's answer.
The governor refuses while the fault is still present. Exit code 0: accepted; 1: refused;
2: no governor answered (or a bad argument).
"""

from __future__ import annotations

import argparse
import sys

from cellguard.runtime.bus import open_session
from cellguard.runtime.config import ConfigError, add_bus_flags, load_bus, read_config_file
from cellguard.runtime.streams import key
from cellguard.v1 import messages_pb2 as pb


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="cellguard reset", description=__doc__.splitlines()[0])
    add_bus_flags(parser)
    parser.add_argument("--timeout-s", type=float, default=3.0, help="how long to wait for the governor (default 3)")
    args = parser.parse_args(argv)
    try:
        file_data = read_config_file(args.config) if args.config else {}
        bus = load_bus(args, file_data=file_data)
    except ConfigError as exc:
        print(f"cellguard reset: configuration error: {exc}", file=sys.stderr)
        return 2
    reset_key = key(bus.cell, bus.robot, "governor/reset")
    replies = []
    with open_session(bus) as session:
        for reply in session.get(reset_key, timeout=args.timeout_s):
            if reply.ok is None:
                print(f"cellguard reset: error reply from {reset_key}: {reply.err.payload.to_string()}", file=sys.stderr)
                continue
            msg = pb.ResetReply()
            try:
                msg.ParseFromString(reply.ok.payload.to_bytes())
            except Exception as exc:
                print(f"cellguard reset: undecodable reply on {reply.ok.key_expr}: {exc}", file=sys.stderr)
                continue
            replies.append(msg)
    if not replies:
        print(f"cellguard reset: no governor answered on {reset_key} within {args.timeout_s:g} s", file=sys.stderr)
        return 2
    for msg in replies:
        verdict = "accepted" if msg.accepted else "refused"
        fault = f" (fault {msg.fault})" if msg.fault else ""
        print(f"reset {verdict}{fault}: {msg.reason}; governor state {msg.state}")
    return 0 if all(m.accepted for m in replies) else 1


if __name__ == "__main__":
    sys.exit(main())

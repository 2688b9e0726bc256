"""Nagle on vs off over loopback, with the controller link's real traffic pattern.

Controller side (TCP server): a JOINT_POSITION frame every 8 ms. PC side (client): a speed
frame in response to every joint frame (sense -> command) plus a 10 ms heartbeat from its own
timer, as the gateway does. Measured in one process with ``time.perf_counter_ns``:

- ``sense_to_command_ms``: controller writes joint frame j -> controller has read the speed
  frame the PC wrote in response to j (request-response round trip through both stacks).
- ``speed_one_way_ms``: PC writes any speed frame -> controller has read it.
- ``joint_one_way_ms``: controller writes a joint frame -> PC has read it.

Variants: ``TCP_NODELAY`` on/off on both sockets, and each frame written with one ``send``
(as our code does) or split into header and body (two ``send`` calls, as a naive
implementation might). TCP_QUICKACK is not used, so the kernel's delayed ACK is in play.

    python -m bench.bench_wire [--duration-s 5]

Writes bench/results/wire.json (or ``out_dir/wire.json`` from ``run(out_dir)``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import select
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cellguard.runtime import wire

RESULTS_DIR = Path(__file__).resolve().parent / "results"
PAPER_MS = {"mean": 6.13, "p95": 9.64, "p99": 11.10, "p99_99": 14.08, "max": 389.6}


@dataclass(frozen=True)
class Variant:
    name: str
    nodelay: bool
    split_writes: bool


VARIANTS = (
    Variant("nagle_off_one_write", nodelay=True, split_writes=False),
    Variant("nagle_on_one_write", nodelay=False, split_writes=False),
    Variant("nagle_off_split_write", nodelay=True, split_writes=True),
    Variant("nagle_on_split_write", nodelay=False, split_writes=True),
)


def _send(sock: socket.socket, data: bytes, split: bool) -> None:
    if split:
        sock.sendall(data[: wire.PREFIX_SIZE])
        sock.sendall(data[wire.PREFIX_SIZE:])
    else:
        sock.sendall(data)


def _stats_ms(samples_ns: list[int]) -> dict:
    if not samples_ns:
        return {"n": 0}
    a = np.asarray(samples_ns, dtype=float) / 1e6
    return {
        "n": int(a.size),
        "mean": float(a.mean()),
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def run_variant(variant: Variant, *, duration_s: float, joint_period_s: float = 0.008,
                heartbeat_s: float = wire.SPEED_HEARTBEAT_PERIOD_MS / 1000.0) -> dict:
    listener = socket.socket()
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    port = listener.getsockname()[1]
    client = socket.create_connection(("127.0.0.1", port))
    server, _ = listener.accept()
    listener.close()
    for s in (client, server):
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1 if variant.nodelay else 0)

    joint_sent_ns: dict[int, int] = {}
    joint_recv_ns: dict[int, int] = {}
    speed_sent_ns: dict[int, int] = {}
    speed_recv_ns: dict[int, int] = {}
    speed_for_joint: dict[int, int] = {}  # speed seq -> joint seq it answers
    write_lock = threading.Lock()
    speed_seq = [0]
    stop = threading.Event()

    def send_speed(answer_to: int | None) -> None:
        with write_lock:
            speed_seq[0] += 1
            seq = speed_seq[0]
            data = wire.encode_speed(wire.SpeedFrame(seq=seq, override_percent=50.0))
            if answer_to is not None:
                speed_for_joint[seq] = answer_to
            speed_sent_ns[seq] = time.perf_counter_ns()
            try:
                _send(client, data, variant.split_writes)
            except OSError:
                stop.set()

    def pc_reader() -> None:
        parser = wire.FrameParser(expected_types=[wire.MSG_JOINT_POSITION])
        client.settimeout(0.2)
        while not stop.is_set():
            try:
                data = client.recv(4096)
            except socket.timeout:
                continue
            except OSError:
                break
            if not data:
                break
            now = time.perf_counter_ns()
            for frame in parser.feed(data):
                joint_recv_ns[frame.seq] = now
                send_speed(answer_to=frame.seq)  # sense -> command at once

    def pc_heartbeat() -> None:
        next_s = time.perf_counter() + heartbeat_s
        while not stop.is_set():
            delay = next_s - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            send_speed(answer_to=None)
            next_s += heartbeat_s

    threads = [threading.Thread(target=pc_reader, daemon=True), threading.Thread(target=pc_heartbeat, daemon=True)]
    for t in threads:
        t.start()

    # controller loop (this thread)
    parser = wire.FrameParser(expected_types=[wire.MSG_SPEED])
    joint_seq = 0
    start = time.perf_counter()
    next_joint = start
    q = [0.0] * wire.N_ROBOT_JOINTS
    while time.perf_counter() - start < duration_s:
        timeout = max(0.0, next_joint - time.perf_counter())
        readable, _, _ = select.select([server], [], [], timeout)
        if readable:
            data = server.recv(4096)
            now = time.perf_counter_ns()
            if not data:
                break
            for frame in parser.feed(data):
                speed_recv_ns[frame.seq] = now
        if time.perf_counter() >= next_joint:
            joint_seq += 1
            q[0] = 0.001 * joint_seq
            data = wire.encode_joint_position(wire.JointPositionFrame.from_joints(joint_seq, q))
            joint_sent_ns[joint_seq] = time.perf_counter_ns()
            _send(server, data, variant.split_writes)
            next_joint += joint_period_s
    # drain late frames briefly
    end = time.perf_counter() + 0.1
    while time.perf_counter() < end:
        readable, _, _ = select.select([server], [], [], 0.01)
        if readable:
            data = server.recv(4096)
            now = time.perf_counter_ns()
            if not data:
                break
            for frame in parser.feed(data):
                speed_recv_ns[frame.seq] = now
    stop.set()
    for s in (client, server):
        try:
            s.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        s.close()
    for t in threads:
        t.join(1.0)

    rtt = [speed_recv_ns[s] - joint_sent_ns[j] for s, j in list(speed_for_joint.items())
           if s in speed_recv_ns and j in joint_sent_ns]
    one_way = [speed_recv_ns[s] - t for s, t in list(speed_sent_ns.items()) if s in speed_recv_ns]
    joint = [joint_recv_ns[j] - t for j, t in list(joint_sent_ns.items()) if j in joint_recv_ns]
    return {
        "variant": variant.name,
        "tcp_nodelay": variant.nodelay,
        "split_writes": variant.split_writes,
        "duration_s": duration_s,
        "joint_frames_sent": len(joint_sent_ns),
        "speed_frames_sent": len(speed_sent_ns),
        "speed_frames_received": len(speed_recv_ns),
        "parser_errors": dict(parser.errors),
        "sense_to_command_ms": _stats_ms(rtt),
        "speed_one_way_ms": _stats_ms(one_way),
        "joint_one_way_ms": _stats_ms(joint),
    }


def _ratio(on: dict, off: dict, metric: str, stat: str) -> float | None:
    a, b = on[metric].get(stat), off[metric].get(stat)
    return None if a is None or not b else float(a / b)


def run(out_dir: str | os.PathLike = RESULTS_DIR, *, duration_s: float = 5.0) -> dict:
    """Run all variants; write ``out_dir/wire.json``; return the summary."""
    results = {v.name: run_variant(v, duration_s=duration_s) for v in VARIANTS}
    comparisons = {}
    for pattern in ("one_write", "split_write"):
        on, off = results[f"nagle_on_{pattern}"], results[f"nagle_off_{pattern}"]
        comparisons[pattern] = {
            f"{metric}_{stat}_ratio_on_over_off": _ratio(on, off, metric, stat)
            for metric in ("sense_to_command_ms", "speed_one_way_ms")
            for stat in ("median", "p99", "max")
        }
    summary = {
        "benchmark": "wire: Nagle on vs off, loopback, 8 ms joint frames + per-command and 10 ms heartbeat speed frames",
        "machine": {"cpus": os.cpu_count(), "machine": platform.machine(),
                    "python": platform.python_version(), "kernel": platform.release()},
        "paper_system_latency_ms": PAPER_MS,
        "variants": results,
        "comparisons": comparisons,
    }
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "wire.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, sort_keys=True))
    tmp.replace(out / "wire.json")
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_wire", description=__doc__.split("\n")[0])
    p.add_argument("--duration-s", type=float, default=5.0, help="seconds per variant (default 5)")
    p.add_argument("--out-dir", default=str(RESULTS_DIR))
    args = p.parse_args(argv)
    summary = run(args.out_dir, duration_s=args.duration_s)
    for name, r in summary["variants"].items():
        rtt, ow = r["sense_to_command_ms"], r["speed_one_way_ms"]
        print(f"{name:24s} sense->command median {rtt.get('median', float('nan')):7.3f} ms  "
              f"p99 {rtt.get('p99', float('nan')):7.3f} ms  max {rtt.get('max', float('nan')):7.2f} ms | "
              f"speed one-way median {ow.get('median', float('nan')):7.3f} p99 {ow.get('p99', float('nan')):7.3f} ms")
    for pattern, c in summary["comparisons"].items():
        print(pattern, {k: (round(v, 2) if v else v) for k, v in c.items()})
    return 0


if __name__ == "__main__":
    sys.exit(main())

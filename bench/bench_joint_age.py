"""Joint age by source: EGM datagrams (4 ms) against the RAPID socket task's JOINT_POSITION
frames (8 ms), and an abb_driver state server (100 ms) for scale.

The controller side is the emulator (its TCP joint stream, its EGM stream, its abb_driver
state server); the PC side is the gateway's own receiving code (``ControllerLink`` for TCP,
``EgmReceiver`` for EGM), in one process on loopback. For every sample we know when the
controller took it (the emulator's step time for a TCP frame, ``feedBack.time`` for EGM) and
when the gateway had it. Reported, in ms:

- ``transport_ms``: sample taken -> the gateway has it (the stream's own latency);
- ``age_ms``: how old the newest joints the gateway holds are, at instants spread evenly over
  the run (every 0.1 ms): what a consumer sees when it looks at a random moment; sample-and-
  hold, so about half a period plus the transport latency on average;
- ``interval_ms``: between two samples arriving.

Only the gateway's reception is measured here; the bus hops after it are the same for every
source (bench_loop). The emulator's senders are Python threads on a shared 2-core VM: their
timing jitter is part of the figures, as a real controller's would be of a real one's.

    python -m bench.bench_joint_age [--duration-s 10]
    chrt -f 10 .venv/bin/python -m bench.bench_joint_age    # as the cell's loop runs with --rt-priority

Writes bench/results/joint_age.json (or ``out_dir/joint_age.json`` from ``run(out_dir)``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np

from cellguard.runtime import joint_sources, wire
from cellguard_abb_gateway.controller_link import ControllerLink
from cellguard_abb_gateway.egm_link import EgmReceiver
from cellguard_emulator import Emulator, EmulatorConfig
from cellguard_emulator.abb_driver_state_server import AbbDriverStateServer, StateServerConfig
from cellguard_emulator.egm_stream import EgmStreamer

RESULTS_DIR = Path(__file__).resolve().parent / "results"
_MONO_TO_REAL_NS = time.time_ns() - time.monotonic_ns()


def _mono_to_real_ns(mono_s: float) -> int:
    return int(mono_s * 1e9) + _MONO_TO_REAL_NS


class _TimedEmulator(Emulator):
    """Bench instrumentation only: the step time of every JOINT_POSITION frame it sends."""

    def __init__(self, config):
        super().__init__(config)
        self.sample_ns_by_seq: dict[int, int] = {}

    def _send_joint(self, client, now):
        super()._send_joint(client, now)
        self.sample_ns_by_seq[self._joint_seq] = _mono_to_real_ns(now)


def _stats(values_ms) -> dict:
    a = np.asarray(values_ms, float)
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "mean": round(float(a.mean()), 4), "p50": round(float(np.percentile(a, 50)), 4),
            "p99": round(float(np.percentile(a, 99)), 4), "max": round(float(a.max()), 4)}


def _summarise(samples: list[tuple[int, int]], step_ns: int = 100_000) -> dict:
    """``samples``: (taken_ns, received_ns) in arrival order."""
    s = np.array(samples, dtype=np.int64)
    s = s[len(s) // 10:]                          # drop the first tenth (start-up)
    taken, received = s[:, 0], s[:, 1]
    grid = np.arange(received[0], received[-1], step_ns)
    latest = np.searchsorted(received, grid, side="right") - 1
    age_ms = (grid - taken[latest]) * 1e-6
    return {"transport_ms": _stats((received - taken) * 1e-6), "age_ms": _stats(age_ms),
            "interval_ms": _stats(np.diff(received) * 1e-6)}


def _tcp_samples(server_start, server_sample_ns, *, duration_s: float) -> list[tuple[int, int]]:
    """Receive JOINT_POSITION with the gateway's ControllerLink; ``server_sample_ns(seq, k)``
    gives the sample time of the k-th frame (seq as sent)."""
    port = server_start()
    got: list[tuple[int, int]] = []
    lock = threading.Lock()

    def on_frames(frames, receive_ns):
        with lock:
            for f in frames:
                if isinstance(f, wire.JointPositionFrame):   # (the link carries status frames too)
                    got.append((f.seq, receive_ns))

    link = ControllerLink("127.0.0.1", port, on_frames=on_frames, on_state=lambda *a: None,
                          on_parser_error=lambda *a: None)
    link.start()
    time.sleep(duration_s)
    link.close()
    return [(server_sample_ns(seq, k), rx) for k, (seq, rx) in enumerate(got)
            if server_sample_ns(seq, k) is not None]


def run_socket_task(duration_s: float) -> dict:
    emu = _TimedEmulator(EmulatorConfig(port=0))
    try:
        samples = _tcp_samples(emu.start, lambda seq, k: emu.sample_ns_by_seq.get(seq), duration_s=duration_s)
    finally:
        emu.stop()
    return {"source": "cellguard socket task (TCP JOINT_POSITION)", "period_ms": wire.DEFAULT_JOINT_PERIOD_MS,
            **_summarise(samples)}


def run_abb_driver(duration_s: float) -> dict:
    server = AbbDriverStateServer(StateServerConfig(port=0))
    try:
        samples = _tcp_samples(server.start, lambda seq, k: _mono_to_real_ns(server.sent[k][0])
                               if k < len(server.sent) else None, duration_s=duration_s)
    finally:
        server.stop()
    return {"source": "abb_driver state server (TCP JOINT_POSITION, seq 0)",
            "period_ms": joint_sources.ABB_DRIVER.period_s * 1000, **_summarise(samples)}


def run_egm(duration_s: float, sample_period_s: float = 0.004) -> dict:
    got: list[tuple[int, int]] = []
    rx = EgmReceiver("127.0.0.1", 0, controller_host="127.0.0.1", n_joints=wire.N_ROBOT_JOINTS,
                     on_feedback=lambda fb, ns: got.append((fb.clock_ns, ns)), on_error=lambda *a: None)
    rx.start()
    emu = Emulator(EmulatorConfig(port=0))
    emu.start()
    stream = EgmStreamer(emu.joints_now, ("127.0.0.1", rx.port), sample_period_s=sample_period_s)
    try:
        stream.start()
        time.sleep(duration_s)
    finally:
        stream.stop()
        emu.stop()
        rx.close()
    return {"source": "EGM position stream (UDP EgmRobot)", "period_ms": sample_period_s * 1000,
            "skipped_slots": stream.skipped, "gaps": rx.sequence.gaps, **_summarise(got)}


def run(out_dir: str | os.PathLike = RESULTS_DIR, *, duration_s: float | None = None) -> dict:
    duration_s = duration_s or float(os.environ.get("CELLGUARD_BENCH_JOINT_AGE_S", "10"))
    results = {"egm_4ms": run_egm(duration_s), "socket_task_8ms": run_socket_task(duration_s),
               "abb_driver_100ms": run_abb_driver(duration_s)}
    egm, tcp = results["egm_4ms"], results["socket_task_8ms"]
    summary = {
        "benchmark": "joint age by source at the gateway (emulator -> gateway receive code, loopback)",
        "date": time.strftime("%Y-%m-%d"),
        "duration_s_each": duration_s,
        "machine": {"cpus": os.cpu_count(), "machine": platform.machine(),
                    "python": platform.python_version(), "kernel": platform.release(),
                    "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
                    "scheduling": {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}.get(
                        os.sched_getscheduler(0), "normal") + f" priority {os.sched_getparam(0).sched_priority}",
                    "note": "2 shared cores, other work running: compare the sources within one run"},
        "sources": results,
        "egm_over_socket_task": {f"age_{k}_ratio": round(egm["age_ms"][k] / tcp["age_ms"][k], 3)
                                 for k in ("mean", "p50", "p99", "max")},
    }
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    with open(Path(out_dir) / "joint_age.json", "w") as fh:
        json.dump(summary, fh, indent=2)
    print(f"{'source':<18} {'period':>7} {'age mean':>9} {'p50':>7} {'p99':>7} {'max':>7} {'transport p50':>14}")
    for name, r in results.items():
        a, t = r["age_ms"], r["transport_ms"]
        print(f"{name:<18} {r['period_ms']:>6.0f}ms {a['mean']:>9.3f} {a['p50']:>7.3f} {a['p99']:>7.3f} "
              f"{a['max']:>7.3f} {t['p50']:>14.3f}")
    return summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=10.0)
    args = p.parse_args(argv)
    run(RESULTS_DIR, duration_s=args.duration_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())

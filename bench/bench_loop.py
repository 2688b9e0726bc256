"""The whole loop, every service its own process: sensing-to-actuation latency, and the
paper's architecture (the same stages relaying over plain TCP, Nagle off and on) in the same run.

- cellguard at 500 Hz and at 960 Hz (the PhaseSpace top rate), as root with SCHED_FIFO and
  CPU 0 kept out of idle states (``TUNED_ARGS``), and at 500 Hz twice more: without either, and
  with every CPU kept out of idle states: ``cellguard up`` (emulated
  controller, simulated person) for ``samples / rate`` seconds; the report is computed from
  its own recording. At 960 Hz it also checks for a growing backlog: the latency's median
  in the last tenth of the run against the first tenth, and the share of human samples that
  reached the robot as fresh commands.
- the TCP baseline (``bench_baseline_tcp``) at 500 Hz for the same sample count.

Prints one table (mean, p50, p99, p99.99, max and ratios) and writes ``bench/results/loop.json``.
``CELLGUARD_BENCH_SAMPLES`` sets the sample count (default 100000: about 200 s at 500 Hz).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import numpy as np

TARGETS_MS = {"mean": 1.0, "p99": 2.5, "p99_99": 5.0, "max": 20.0}   # issue 7, 500 Hz, >= 100 000 samples
PAPER_MS = {"mean": 6.13, "p50": None, "p99": 11.10, "p99_99": 14.08, "max": 389.6}
COLUMNS = ("n", "mean", "p50", "p99", "p99_99", "max")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# As root, the loop runs the way deploy/ recommends for a compute PC that is a VM: SCHED_FIFO,
# and CPU 0 kept out of idle states (a CPU wake-up latency of 0 us on CPU 0 only; `tuned`).
# `untuned` is the same loop with neither; `every_cpu_polls` asks 0 us of every CPU (the
# tuning before: on this VM its host then stops it for ms at a time), for comparison.
TUNED_ARGS = ["--rt-priority", "10", "--cpu-latency-us", "0", "--cpu-latency-cpus", "0"] if os.geteuid() == 0 else []
EVERY_CPU_POLLS_ARGS = ["--rt-priority", "10", "--cpu-latency-us", "0"]


def run_loop(out_dir: str, *, rate_hz: float, duration_s: float, rerun: bool = False, extra=()) -> dict:
    os.makedirs(out_dir, exist_ok=True)
    cmd = [os.path.join(os.path.dirname(sys.executable), "cellguard"), "up", "--duration", str(duration_s),
           "--rate-hz", str(rate_hz), "--out", out_dir, "-l", f"tcp/127.0.0.1:{_free_port()}",
           "--status-period-s", "10", *extra]
    if not rerun:
        cmd.append("--no-rerun")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s + 300)
    if proc.returncode != 0:
        raise RuntimeError(f"cellguard up failed ({proc.returncode}): {proc.stderr[-2000:]}")
    with open(os.path.join(out_dir, "report.json")) as fh:
        return json.load(fh)


def backlog(out_dir: str, report: dict) -> dict:
    """Is a backlog growing? Median latency of the last tenth vs the first tenth of the run."""
    from cellguard.tools.report import analyse

    _, series = analyse(os.path.join(out_dir, "recording.mcap"))
    s = series["latency"]
    t, p50 = s["t_s"], s["p50"]
    out = {"buckets": int(len(t))}
    if len(t) >= 20:
        k = max(1, len(t) // 10)
        first, last = float(np.median(p50[:k])), float(np.median(p50[-k:]))
        slope = float(np.polyfit(t, p50, 1)[0]) if len(t) > 2 else 0.0
        out.update({"p50_first_tenth_ms": first, "p50_last_tenth_ms": last, "p50_slope_ms_per_s": slope,
                    "growing": bool(last > 1.5 * first + 0.2)})
    counts = report.get("message_counts", {})
    human = sum(v for k, v in counts.items() if k.endswith("/human"))
    out["human_samples"] = human
    out["fresh_human_commands"] = report["latency_ms"]["n"]
    out["reached_robot_fraction"] = report["latency_ms"]["n"] / human if human else None
    out["recorder_queue_peak"] = report.get("final_counters", {}).get("recorder", {}).get("queue_peak")
    return out


def _row(name: str, lat: dict) -> str:
    cells = []
    for c in COLUMNS:
        v = lat.get(c)
        cells.append(f"{'-':>9}" if v is None else (f"{v:>9d}" if c == "n" else f"{v:>9.3f}"))
    return f"  {name:<26}" + "".join(cells)


def table(results: dict) -> str:
    ref = results["cellguard_500hz"]["latency_ms"]
    lines = [f"  {'sensing to actuation (ms)':<26}" + "".join(f"{c.replace('_', '.'):>9}" for c in COLUMNS)]
    for name, r in results.items():
        lines.append(_row(name, r["latency_ms"]))
    lines.append(_row("paper (Lasota et al.)", {k: v for k, v in PAPER_MS.items() if v is not None}))
    lines.append("  ratios to cellguard_500hz (x = other / cellguard; > 1: cellguard faster)")
    for name, r in list(results.items())[1:] + [("paper", {"latency_ms": PAPER_MS})]:
        lat = r["latency_ms"]
        cells = []
        for c in COLUMNS[1:]:
            a, b = lat.get(c), ref.get(c)
            cells.append(f"{'-':>9}" if not a or not b else f"{a / b:>8.2f}x")
        lines.append(f"  {name:<26}{'':>9}" + "".join(cells))
    return "\n".join(lines)


def run(results_dir: str, *, samples: int = int(os.environ.get("CELLGUARD_BENCH_SAMPLES", "100000"))) -> dict:
    from bench.bench_baseline_tcp import run_baseline_once

    results: dict = {}
    extra: dict = {}
    runs = [("cellguard_500hz", 500, TUNED_ARGS), ("cellguard_960hz", 960, TUNED_ARGS)]
    if TUNED_ARGS:
        runs += [("cellguard_500hz_untuned", 500, []), ("cellguard_500hz_every_cpu_polls", 500, EVERY_CPU_POLLS_ARGS)]
    for name, rate, extra_args in runs:
        print(f"-- {name}: {samples} samples ({samples / rate:.0f} s) {' '.join(extra_args)}", flush=True)
        out_dir = os.path.join(results_dir, name.replace("cellguard_", "loop_"))
        results[name] = run_loop(out_dir, rate_hz=rate, duration_s=samples / rate, extra=extra_args)
        extra[name] = {"hops_ms": {h: {k: v for k, v in s.items() if k in ("n", "mean", "p50", "p99", "p99_99", "max")}
                                   for h, s in results[name].get("hops_ms", {}).items()},
                       "backlog": backlog(out_dir, results[name])}
    for nagle in (False, True):
        name = f"tcp_nagle_{'on' if nagle else 'off'}_500hz"
        print(f"-- {name}: {samples} samples", flush=True)
        results[name] = run_baseline_once(os.path.join(results_dir, name), nagle=nagle, rate_hz=500, samples=samples)
    lat = results["cellguard_500hz"]["latency_ms"]
    out = {
        "samples": samples,
        "cellguard_args": {name: " ".join(a) or "(none)" for name, _, a in runs},
        "latency_ms": {k: r["latency_ms"] for k, r in results.items()},
        "details": extra,
        "targets_ms": TARGETS_MS,
        "paper_ms": PAPER_MS,
        "meets_targets": {k: (lat.get(k) is not None and lat[k] <= v) for k, v in TARGETS_MS.items()}
        | {"samples_at_least_100000": lat["n"] >= 100000},
        "no_growing_backlog_960hz": not extra["cellguard_960hz"]["backlog"].get("growing", True),
        "table": table(results),
    }
    with open(os.path.join(results_dir, "loop.json"), "w") as fh:
        json.dump(out, fh, indent=2, sort_keys=True, default=str)
    print(out["table"])
    print(json.dumps({"meets_targets": out["meets_targets"], "no_growing_backlog_960hz": out["no_growing_backlog_960hz"],
                      "backlog_960hz": extra["cellguard_960hz"]["backlog"]}, indent=2, default=str))
    return out


if __name__ == "__main__":
    run(os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))

"""What a 500 Hz cell costs in CPU, per process: the lever on this 2-vCPU VM's latency tail.

``cellguard up`` at 500 Hz (as root with the loop's tuning, as ``bench_loop``) runs for
``WARMUP_S + WINDOW_S``; over the window, each process of the cell (the launcher with its
embedded router, every service, the emulator) is read from /proc: CPU time (user + system, all
threads) as a share of one CPU, and context switches per second (all threads). Run twice in
one go: as cellguard runs (Zenoh's default runtime, two receive worker threads) and with one
receive worker (``ZENOH_RUNTIME``), the alternative weighed in ``cellguard.runtime.bus``.

Writes ``bench/results/cpu_cell.json``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from bench.bench_loop import TUNED_ARGS, _free_port

RATE_HZ = 500.0
WARMUP_S = 12.0
WINDOW_S = float(os.environ.get("CELLGUARD_BENCH_CPU_WINDOW_S", "20"))
CLK_TCK = os.sysconf("SC_CLK_TCK")
VARIANTS = {"cellguard": None, "one_rx_worker": "(rx: (worker_threads: 1))"}


def _children(root: int) -> list[int]:
    """``root`` and every process descending from it."""
    parent = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as fh:
                    parent[int(name)] = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, frontier = [root], [root]
    while frontier:
        frontier = [p for p, pp in parent.items() if pp in frontier]
        out += frontier
    return out


def _label(pid: int) -> str | None:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            argv = fh.read().split(b"\0")
    except OSError:
        return None
    for arg in argv[:3]:
        base = os.path.basename(arg.decode(errors="replace"))
        if base.startswith("cellguard-"):
            return base[len("cellguard-"):]
        if base == "cellguard":
            return "launcher+router"
    return None


def _snapshot(pids) -> dict[int, tuple[str, float, int]]:
    """pid -> (label, CPU seconds, context switches) for the cell's processes."""
    out = {}
    for pid in pids:
        label = _label(pid)
        if label is None:
            continue
        try:
            with open(f"/proc/{pid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            cpu_s = (int(fields[11]) + int(fields[12])) / CLK_TCK
            switches = 0
            for tid in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{tid}/status") as fh:
                    for line in fh:
                        if line.startswith(("voluntary_ctxt_switches", "nonvoluntary_ctxt_switches")):
                            switches += int(line.split()[1])
        except (OSError, IndexError, ValueError):
            continue
        out[pid] = (label, cpu_s, switches)
    return out


def measure(out_dir: str, zenoh_runtime: str | None) -> dict:
    env = dict(os.environ)
    env.pop("ZENOH_RUNTIME", None)
    if zenoh_runtime is not None:
        env["ZENOH_RUNTIME"] = zenoh_runtime
    cmd = [os.path.join(os.path.dirname(sys.executable), "cellguard"), "up",
           "--duration", str(WARMUP_S + WINDOW_S + 3), "--rate-hz", str(RATE_HZ), "--no-rerun",
           "--out", out_dir, "-l", f"tcp/127.0.0.1:{_free_port()}", "--status-period-s", "10", *TUNED_ARGS]
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "up.log"), "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        try:
            time.sleep(WARMUP_S)
            a = _snapshot(_children(proc.pid))
            t_a = time.monotonic()
            time.sleep(WINDOW_S)
            b = _snapshot(_children(proc.pid))
            window = time.monotonic() - t_a
        finally:
            code = proc.wait(timeout=WARMUP_S + WINDOW_S + 300)
    if code != 0:
        raise RuntimeError(f"cellguard up exited {code}: see {out_dir}/up.log")
    per = {}
    for pid, (label, cpu_s, sw) in b.items():
        if pid in a:
            row = per.setdefault(label, {"cpu_percent_of_one": 0.0, "context_switches_per_s": 0.0})
            row["cpu_percent_of_one"] += 100.0 * (cpu_s - a[pid][1]) / window
            row["context_switches_per_s"] += (sw - a[pid][2]) / window
    with open(os.path.join(out_dir, "report.json")) as fh:
        lat = json.load(fh)["latency_ms"]
    return {"processes": {k: {kk: round(vv, 1) for kk, vv in v.items()}
                          for k, v in sorted(per.items(), key=lambda kv: -kv[1]["cpu_percent_of_one"])},
            "total_cpu_percent_of_one": round(sum(v["cpu_percent_of_one"] for v in per.values()), 1),
            "total_context_switches_per_s": round(sum(v["context_switches_per_s"] for v in per.values())),
            "window_s": round(window, 1), "zenoh_runtime": zenoh_runtime or "Zenoh's default",
            "latency_ms_whole_run": {k: lat.get(k) for k in ("n", "mean", "p50", "p99", "max")}}


def run(results_dir: str) -> dict:
    out = {"rate_hz": RATE_HZ, "tuning": " ".join(TUNED_ARGS) or "(none)", "variants": {}}
    for name, runtime in VARIANTS.items():
        out["variants"][name] = measure(os.path.join(results_dir, f"cpu_{name}"), runtime)
    base, other = (out["variants"][k]["total_cpu_percent_of_one"] for k in VARIANTS)
    out["ratio_total_cpu_cellguard_vs_one_rx_worker"] = round(base / other, 3) if other else None
    with open(os.path.join(results_dir, "cpu_cell.json"), "w") as fh:
        json.dump(out, fh, indent=2)
    for name, v in out["variants"].items():
        print(f"{name}: total {v['total_cpu_percent_of_one']:.1f} % of one CPU, "
              f"{v['total_context_switches_per_s']} switches/s, latency {v['latency_ms_whole_run']}")
        for label, row in v["processes"].items():
            print(f"  {label:<16} {row['cpu_percent_of_one']:6.1f} %  {row['context_switches_per_s']:8.0f} /s")
    return out


if __name__ == "__main__":
    run(os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))

"""Sensing-to-actuation latency through zenohd: across simulated hosts vs on one host.

Both layouts run the same services (deploy/hosts configs, client mode, SCHED_FIFO as the
tests and deploy/ run them), the same zenohd (deploy/zenohd.json5), the person replayed at
500 Hz far from the robot (so it runs at 100 %):

- ``single``: one network namespace holds zenohd, every service and the controller emulator
  (every hop on the host's own addresses, i.e. loopback);
- ``multi``: four namespaces on a bridge (router; mocap PC; compute PC: joints, distance,
  governor, recorder; robot PC: gateway and emulator), every Zenoh hop crossing a veth pair
  and the bridge.

Rounds alternate single, multi, single, multi ... in the same run, so both layouts see the
same machine load. In each, the recorder starts once the robot runs and records for
``CELLGUARD_BENCH_MULTIHOST_S`` seconds (default 30) per round (``CELLGUARD_BENCH_MULTIHOST_ROUNDS``,
default 2). Latency: every fresh, human-triggered actuation record, from the human sample's
stamp to right after the bytes went to the controller (cellguard.tools.report). Target: the
multi-host latency within 1.3 times the single-host one (mean, p50 and p99, pooled over rounds).

Needs root, ip netns and zenohd; without them the result says why and nothing is measured.
JSON: results_dir/multihost.json.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

TARGET_RATIO = 1.3
QUANTILES = {"p50": 50, "p95": 95, "p99": 99, "p99_9": 99.9}


def _stats(values) -> dict:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"n": 0}
    out = {"n": int(a.size), "mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0,
           "min": float(a.min()), "max": float(a.max())}
    out.update({k: float(np.percentile(a, q)) for k, q in QUANTILES.items()})
    return out


def _latencies(mcap_path: Path) -> tuple[list[float], dict[str, list[float]]]:
    from cellguard.telemetry.hops import hops_ms, sensing_to_actuation_ms
    from cellguard.tools.report import iter_recording

    total, hops = [], {}
    for _stream, _topic, msg, _t in iter_recording(str(mcap_path), streams={"actuation"}):
        lat = sensing_to_actuation_ms(msg)
        if lat is None:
            continue
        total.append(lat)
        for hop, v in (hops_ms(msg) or {}).items():
            hops.setdefault(hop, []).append(v)
    return total, hops


def run_layout(out_dir: Path, *, single_host: bool, duration_s: float) -> dict:
    from netns import MultiHostCell, cleanup_leftovers

    cleanup_leftovers()
    cell = MultiHostCell(out_dir, single_host=single_host)
    try:
        cell.start(services=("joints", "distance", "governor", "abb-gateway", "mocap"))
        cell.wait_running(timeout_s=120)
        time.sleep(2.0)                                  # past the start-up transients
        cell.start_service("recorder")
        cell.health.wait_for("recorder", lambda h: h.state == "OK", timeout_s=60)
        t0 = time.monotonic()
        time.sleep(duration_s)
        stops = len(cell.emulator.stops_between(t0, time.monotonic()))
        cell.procs["recorder"].send_signal(signal.SIGINT)
        code = cell.procs["recorder"].wait(60)
        if code != 0:
            raise RuntimeError(f"recorder exited {code}: {cell.log('recorder')[-1500:]}")
        total, hops = _latencies(cell.recording())
    finally:
        cell.close()
    return {"total": total, "hops": hops, "stops_while_recording": stops, "recorded_s": duration_s}


def skipped_without_namespaces(out_path: Path, name: str) -> dict | None:
    """Where this machine cannot make network namespaces or has no zenohd: ``{"skipped": why}``,
    written to ``out_path`` and said; else None."""
    from netns import netns_unavailable, zenohd_unavailable

    reason = netns_unavailable() or zenohd_unavailable()
    if not reason:
        return None
    result = {"skipped": reason}
    out_path.write_text(json.dumps(result, indent=2))
    print(f"bench {name} skipped: {reason}")
    return result


def run(results_dir: str, *, duration_s: float | None = None, rounds: int | None = None) -> dict:
    duration_s = duration_s or float(os.environ.get("CELLGUARD_BENCH_MULTIHOST_S", "30"))
    rounds = rounds or int(os.environ.get("CELLGUARD_BENCH_MULTIHOST_ROUNDS", "2"))
    out_path = Path(results_dir) / "multihost.json"
    skipped = skipped_without_namespaces(out_path, "multihost")
    if skipped:
        return skipped
    work = Path(tempfile.mkdtemp(prefix="cellguard-bench-multihost-"))
    per_round = []
    pooled = {"single": [], "multi": []}
    pooled_hops = {"single": {}, "multi": {}}
    try:
        for r in range(rounds):
            for layout in ("single", "multi"):
                res = run_layout(work / f"{layout}-{r}", single_host=layout == "single", duration_s=duration_s)
                pooled[layout] += res["total"]
                for hop, v in res["hops"].items():
                    pooled_hops[layout].setdefault(hop, []).extend(v)
                per_round.append({"round": r, "layout": layout, "latency_ms": _stats(res["total"]),
                                  "stops_while_recording": res["stops_while_recording"]})
                s = per_round[-1]["latency_ms"]
                print(f"round {r} {layout:<6} n {s['n']:>6}  mean {s.get('mean', float('nan')):.3f}  "
                      f"p50 {s.get('p50', float('nan')):.3f}  p99 {s.get('p99', float('nan')):.3f} ms", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    single, multi = _stats(pooled["single"]), _stats(pooled["multi"])
    ratio = {k: multi[k] / single[k] for k in ("mean", "p50", "p95", "p99", "p99_9", "max")
             if single.get(k) and multi.get(k)}
    result = {
        "rate_hz": 500, "rounds": rounds, "recorded_s_per_round": duration_s,
        "single_host_latency_ms": single, "multi_host_latency_ms": multi,
        "ratio_multi_over_single": ratio, "target_ratio": TARGET_RATIO,
        "meets_target": all(ratio.get(k, float("inf")) <= TARGET_RATIO for k in ("mean", "p50", "p99")),
        "hops_ms": {layout: {hop: _stats(v) for hop, v in hops.items()} for layout, hops in pooled_hops.items()},
        "per_round": per_round,
        "layouts": {"single": "zenohd and every service in one network namespace",
                    "multi": "router, mocap PC, compute PC, robot PC: four namespaces on a bridge"},
    }
    out_path.write_text(json.dumps(result, indent=2, sort_keys=True))
    print(json.dumps({k: result[k] for k in ("ratio_multi_over_single", "meets_target")}, indent=2))
    return result


if __name__ == "__main__":
    d = REPO / "bench" / "results"
    d.mkdir(parents=True, exist_ok=True)
    run(str(d))

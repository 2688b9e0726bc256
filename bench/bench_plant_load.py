"""A plant of cells: one real cell's loop while K other cells' traffic crosses the plant router.

The real cell: every service its own process, each a client of the cell's zenohd (the deploy/
host configurations, SCHED_FIFO as deploy/systemd runs them, ``tests/netns.MultiHostCell`` with
every role on one host), the person replayed at 500 Hz far from the robot (it runs at 100 %).
Its zenohd has the configuration ``cellguard fleet zenoh`` writes for a cell: it connects to the
plant router in another network namespace and downsamples what leaves on that interface to
plant_rate_hz (10 Hz) per loop stream, health and config in full.

The plant: a real zenohd (the plant router ``cellguard fleet zenoh`` writes), and on its host
one process (``python -m bench.bench_plant_load cells ...``) that stands in for K other cells:

- K Zenoh client sessions, one per cell, each its own link to the plant router (as K cell
  routers would be), each publishing what a cell's router lets through to the plant: the seven
  loop streams at plant_rate_hz and six services' health at 2 Hz (82 samples/s per cell), each
  payload the median size of that stream in the real cell's own recording;
- one plant consumer (a dashboard's, a fleet exporter's subscription): ``cellguard/@v1/**``,
  counted, so every sample really crosses the router to a subscriber.

Made light enough for 2 shared cores: one Python process for all K cells, every put due in a
20 ms tick sent in one pass (no thread per cell, no per-sample timer); the consumer drains a
FIFO channel every 20 ms instead of a callback per sample. It and the plant router run at normal
priority, the real cell's loop at SCHED_FIFO (on a plant they would be other machines).

Windows: for each of ``CELLGUARD_BENCH_PLANT_ROUNDS`` rounds (default 3), K = 0, 10, 25, 50 in
turn on the same running cell; in each the other cells publish for ``CELLGUARD_BENCH_PLANT_S``
seconds (default 30) while the recorder records. Per K the median over the rounds (one
window's p99 differs from the next by up to 2x on this machine, K = 0 included).
Measured per window: the real cell's sensing-to-actuation latency (cellguard.tools.report's
definition: each fresh, human-triggered actuation), p50/p99/p99.99; the plant router's CPU
(share of one core, from /proc) and RSS; what the consumer received (the real cell's streams
arriving downsampled is the proof that the cell is linked). Goal: the real cell's p99 with
K = 50 within 1.1x of K = 0; the plant router's CPU and memory per cell, from the slope over K.

Needs root, ip netns and zenohd; without them the result says why and nothing is measured.
JSON: results_dir/plant_load.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

CELL_COUNTS = (0, 10, 25, 50)
TARGET_P99_RATIO = 1.1
HEALTH_RATE_HZ = 2.0                 # ServiceRuntime's health period, 0.5 s
SERVICES = ("recorder", "joints", "distance", "governor", "abb-gateway", "mocap")
TICK_S = 0.02
PLANT_PORT = 7447
QUANTILES = {"p50": 50, "p99": 99, "p99_99": 99.99}


# ---------------------------------------------------------------- the K other cells (plant host)

def other_cells_main(argv: list[str]) -> int:
    """``cells``: K cells' plant-side traffic on K sessions, and the plant's consumer; one JSON
    line of counts on stdout at the end."""
    from cellguard.runtime.bus import open_session
    from cellguard.runtime.config import BusSettings
    from cellguard.tools.fleet import LOOP_STREAMS, PLANT_RATE_HZ

    ap = argparse.ArgumentParser(prog="bench_plant_load cells")
    ap.add_argument("--endpoint", required=True)
    ap.add_argument("--cells", type=int, required=True, help="how many other cells (K)")
    ap.add_argument("--seconds", type=float, required=True)
    ap.add_argument("--sizes", default="{}", help="JSON {stream: payload bytes}")
    ap.add_argument("--plant-rate-hz", type=float, default=PLANT_RATE_HZ)
    args = ap.parse_args(argv)
    sizes = json.loads(args.sizes)
    bus = BusSettings(mode="client", connect=(args.endpoint,))
    import zenoh

    consumer = open_session(bus)
    inbox = consumer.declare_subscriber("cellguard/@v1/**", zenoh.handlers.FifoChannel(100_000))
    streams = [(s, 1.0 / args.plant_rate_hz) for s in LOOP_STREAMS] + \
              [(f"health/{svc}", 1.0 / HEALTH_RATE_HZ) for svc in SERVICES]
    sessions, pubs = [], []
    for i in range(args.cells):
        s = open_session(bus)
        sessions.append(s)
        cell = f"plant{i + 2}"
        for stream, period_s in streams:
            payload = bytes(int(sizes.get(stream.split("/")[0] if stream.startswith("health") else stream, 64)))
            pubs.append([s.declare_publisher(f"cellguard/@v1/{cell}/irb120/{stream}"), payload, period_s, 0.0])
    received: dict[str, int] = {}
    published = 0

    def drain() -> None:
        while True:
            sample = inbox.try_recv()
            if sample is None:
                return
            cell = str(sample.key_expr).split("/")[2]
            received[cell] = received.get(cell, 0) + 1

    t0 = time.monotonic()
    rng = np.random.default_rng(1)
    for p in pubs:                    # cells are not in phase with each other
        p[3] = t0 + rng.uniform(0, p[2])
    while (now := time.monotonic()) - t0 < args.seconds:
        for p in pubs:
            if now >= p[3]:
                p[0].put(p[1])
                published += 1
                p[3] = max(p[3] + p[2], now - p[2])   # behind: no burst to catch up
        drain()
        time.sleep(max(0.0, TICK_S - (time.monotonic() - now)))
    time.sleep(0.3)
    drain()
    real = received.pop("cell1", 0)
    print(json.dumps({"cells": args.cells, "published": published, "seconds": args.seconds,
                      "received_from_other_cells": sum(received.values()), "received_from_real_cell": real}),
          flush=True)
    for s in sessions:
        s.close()
    consumer.close()
    return 0


# ---------------------------------------------------------------- the bench

def _stats(values) -> dict:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"n": 0}
    out = {"n": int(a.size), "mean": float(a.mean()), "max": float(a.max())}
    out.update({k: float(np.percentile(a, q)) for k, q in QUANTILES.items()})
    return out


def _proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")   # utime + stime


def _proc_rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _payload_sizes(mcap_path: Path) -> dict[str, int]:
    """The median payload size of each of the real cell's streams in its recording."""
    from mcap.reader import make_reader

    sizes: dict[str, list[int]] = {}
    with open(mcap_path, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages():
            stream = channel.topic.split("/irb120/", 1)[-1]
            sizes.setdefault("health" if stream.startswith("health/") else stream, []).append(len(message.data))
    return {s: int(np.median(v)) for s, v in sizes.items()}


def _plant_configs(cell, work: Path) -> tuple[Path, Path]:
    """The plant router's and this cell router's configurations, as ``cellguard fleet zenoh``
    writes them for an inventory of this topology (the cell's interface to the plant: its veth)."""
    import json5

    from cellguard.tools.fleet import zenoh_configs

    topo = cell.topo
    inv = {"plant": "bench", "plant_router": {"host": topo.hosts["plant"].address, "port": PLANT_PORT},
           "cells": [{"cell": "cell1", "robot": "irb120", "recorder": "127.0.0.1",
                      "plant_interface": topo.hosts["host"].ns_if}]}
    base = json5.loads((REPO / "deploy" / "zenohd.json5").read_text())
    configs = zenoh_configs(inv, base)
    paths = []
    for name in ("zenohd-plant.json5", "zenohd-cell1.json5"):
        (work / name).write_text(json.dumps(configs[name]))
        paths.append(work / name)
    return paths[0], paths[1]


def _window(cell, plant_router, k: int, duration_s: float, sizes: dict, work: Path) -> dict:
    """K other cells for ``duration_s``, the real cell recorded meanwhile."""
    from bench.bench_multihost import _latencies

    log = open(work / f"cells-{k}.log", "wb")
    others = cell.topo.popen("plant", [sys.executable, "-m", "bench.bench_plant_load", "cells",
                                       "--endpoint", f"tcp/127.0.0.1:{PLANT_PORT}", "--cells", str(k),
                                       "--seconds", str(duration_s + 6), "--sizes", json.dumps(sizes)],
                             stdout=subprocess.PIPE, stderr=log, text=True, cwd=str(REPO),
                             env={**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "services")])})
    time.sleep(3.0)                                       # the K sessions open and declare
    cell.start_service("recorder")
    cell.health.wait_for("recorder", lambda h: h.state == "OK", timeout_s=60)
    cpu0, t0 = _proc_cpu_s(plant_router.pid), time.monotonic()
    time.sleep(duration_s)
    cpu1, t1 = _proc_cpu_s(plant_router.pid), time.monotonic()
    rss_mb = _proc_rss_mb(plant_router.pid)
    stops = len(cell.emulator.stops_between(t0, t1))
    cell.procs["recorder"].send_signal(signal.SIGINT)
    if cell.procs["recorder"].wait(60) != 0:
        raise RuntimeError(f"recorder failed: {cell.log('recorder')[-1500:]}")
    out, _ = others.communicate(timeout=120)
    log.close()
    if others.returncode != 0:
        raise RuntimeError(f"the other cells' process exited {others.returncode}: "
                           f"{(work / f'cells-{k}.log').read_text()[-1500:]}")
    counts = json.loads(out.strip().splitlines()[-1])
    total, _hops = _latencies(cell.recording())
    return {"cells": k, "latency": total, "stops_while_recording": stops,
            "plant_router_cpu_share": (cpu1 - cpu0) / (t1 - t0), "plant_router_rss_mb": rss_mb,
            "other_cells": counts, "recording": str(cell.recording())}


def _linked_cell(out_dir: Path):
    """MultiHostCell on one host whose services reach their router on loopback: the router's
    interface to the plant is the veth, and what it downsamples and refuses there must be the
    plant link only (as on a cell PC, where the services are on the cell network). The bench's
    own observer (health only) stays on the veth, as a plant monitor would be."""
    from netns import ZENOH_PORT, MultiHostCell

    class PlantLinkedCell(MultiHostCell):
        def service_argv(self, name: str, *extra: str) -> list[str]:
            argv = super().service_argv(name, *extra)
            argv[argv.index("-e") + 1] = f"tcp/127.0.0.1:{ZENOH_PORT}#retry_period_init_ms=100;retry_period_max_ms=1000"
            return argv

    return PlantLinkedCell(out_dir, single_host=True, extra_hosts=("plant",))


def run(results_dir: str, *, duration_s: float | None = None, rounds: int | None = None,
        cell_counts=CELL_COUNTS) -> dict:
    from bench.bench_multihost import skipped_without_namespaces
    from netns import cleanup_leftovers, zenohd_path

    duration_s = duration_s or float(os.environ.get("CELLGUARD_BENCH_PLANT_S", "30"))
    rounds = rounds or int(os.environ.get("CELLGUARD_BENCH_PLANT_ROUNDS", "3"))
    out_path = Path(results_dir) / "plant_load.json"
    skipped = skipped_without_namespaces(out_path, "plant_load")
    if skipped:
        return skipped
    cleanup_leftovers()
    work = Path(tempfile.mkdtemp(prefix="cellguard-bench-plant-"))
    cell = _linked_cell(work / "cell")
    plant_cfg, cell_cfg = _plant_configs(cell, work)
    cell.router_config = str(cell_cfg)
    windows = []
    plant_log = open(work / "zenohd-plant.log", "wb")
    try:
        cell.start(services=())                          # the topology and the cell's router
        plant_router = cell.topo.popen("plant", [zenohd_path(), "-c", str(plant_cfg)], stdout=plant_log,
                                       stderr=subprocess.STDOUT)
        cell.wait_listening("host", cell.topo.address("plant"), PLANT_PORT)
        for name in ("joints", "distance", "governor", "abb-gateway", "mocap"):
            cell.start_service(name)
        cell.wait_running(timeout_s=120)
        time.sleep(2.0)                                  # past the start-up transients
        # A first, short window without other cells: the real cell's payload sizes (not reported).
        sizes = _payload_sizes(Path(_window(cell, plant_router, 0, 10.0, {}, work)["recording"]))
        for r in range(rounds):
            for k in cell_counts:
                w = _window(cell, plant_router, k, duration_s, sizes, work)
                w["round"] = r
                w["latency_ms"] = _stats(w.pop("latency"))
                del w["recording"]                          # a path of this run's temporary folder
                windows.append(w)
                s = w["latency_ms"]
                print(f"round {r} K {k:>3}  n {s['n']:>6}  p50 {s.get('p50', float('nan')):.3f}  "
                      f"p99 {s.get('p99', float('nan')):.3f}  p99.99 {s.get('p99_99', float('nan')):.3f} ms  "
                      f"plant router {100 * w['plant_router_cpu_share']:.1f} % CPU {w['plant_router_rss_mb']:.1f} MB  "
                      f"consumer got {w['other_cells']['received_from_other_cells']} + "
                      f"{w['other_cells']['received_from_real_cell']} (real cell)", flush=True)
        plant_router.send_signal(signal.SIGINT)
        plant_router.wait(20)
    except Exception:
        print(f"bench plant_load failed; its logs: {work}", file=sys.stderr)
        raise
    finally:
        cell.close()
        plant_log.close()
    shutil.rmtree(work, ignore_errors=True)
    result = summarize(windows, duration_s=duration_s, rounds=rounds, sizes=sizes)
    out_path.write_text(json.dumps(result, indent=2, sort_keys=True))
    print(json.dumps({k: result[k] for k in ("p99_ratio_k50_over_k0", "meets_target", "plant_router_per_cell")},
                     indent=2))
    return result


def summarize(windows: list[dict], *, duration_s: float, rounds: int, sizes: dict) -> dict:
    """Per K, the median over rounds of each window's figures; the p99 ratio of the largest K
    to K = 0; the plant router's cost per cell: least-squares slopes over K of its CPU share
    (every window) and of its RSS (the first round only: the router keeps memory it took for
    more cells, so later rounds start where the largest K left it)."""
    by_k: dict[int, list[dict]] = {}
    for w in windows:
        by_k.setdefault(w["cells"], []).append(w)
    per_k = {}
    for k, ws in sorted(by_k.items()):
        per_k[str(k)] = {
            "p99_ms_median": float(np.median([w["latency_ms"]["p99"] for w in ws if w["latency_ms"]["n"]])),
            "p50_ms_median": float(np.median([w["latency_ms"]["p50"] for w in ws if w["latency_ms"]["n"]])),
            "p99_99_ms_max": float(max(w["latency_ms"]["p99_99"] for w in ws if w["latency_ms"]["n"])),
            "plant_router_cpu_share_median": float(np.median([w["plant_router_cpu_share"] for w in ws])),
            "plant_router_rss_mb_max": float(max(w["plant_router_rss_mb"] for w in ws)),
            "other_cells_samples_per_s": float(np.median([w["other_cells"]["received_from_other_cells"]
                                                          / w["other_cells"]["seconds"] for w in ws])),
        }
    ks = sorted(by_k)
    ratio = None
    if 0 in by_k and ks[-1] != 0:
        ratio = per_k[str(ks[-1])]["p99_ms_median"] / per_k["0"]["p99_ms_median"]
    slope = {}
    if len(ks) > 1:
        first = [w for w in windows if w.get("round", 0) == 0]
        for name, key, ws in (("cpu_share_per_cell", "plant_router_cpu_share", windows),
                              ("rss_mb_per_cell", "plant_router_rss_mb", first)):
            x = np.array([w["cells"] for w in ws], dtype=float)
            y = np.array([w[key] for w in ws], dtype=float)
            slope[name] = float(np.polyfit(x, y, 1)[0])
    return {"rounds": rounds, "recorded_s_per_window": duration_s, "cell_counts": ks, "payload_bytes": sizes,
            "per_k": per_k, "p99_ratio_k50_over_k0": ratio, "target_p99_ratio": TARGET_P99_RATIO,
            "meets_target": ratio is not None and ratio <= TARGET_P99_RATIO, "plant_router_per_cell": slope,
            "windows": windows,
            "how": "one real cell (MultiHostCell, one host, SCHED_FIFO) linked to a real plant zenohd in its own "
                   "namespace; K other cells as K client sessions in one process on the plant host publishing "
                   "the plant-side traffic (7 loop streams at plant_rate_hz, 6 health streams at 2 Hz), and one "
                   "plant consumer of cellguard/@v1/**"}


if __name__ == "__main__":
    if sys.argv[1:2] == ["cells"]:
        sys.exit(other_cells_main(sys.argv[2:]))
    d = REPO / "bench" / "results"
    d.mkdir(parents=True, exist_ok=True)
    run(str(d))

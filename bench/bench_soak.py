"""Soak: the whole cell for hours, its memory, descriptors, latency drift and recording checked.

``cellguard up`` (emulated robot, simulated person at 500 Hz, every service its own process,
tuned as ``bench_loop`` runs it: as root SCHED_FIFO and CPU 0 kept out of idle states)
for ``--soak-hours`` (default 1; a day: ``--soak-hours 24``), with the recorder splitting its
recording every ``--split-s`` (default: a sixth of the run, at least 60 s). Measured:

- every process of the cell: RSS and open file descriptors, sampled every ``--sample-s``
  (60 s). Flat after warm-up (the first sixth of the run, at least 2 samples): RSS's median
  over the last split_s at most 5 % above its median over the first split_s after warm-up
  (``flatness`` says why a median over a cycle); descriptors no more than at warm-up's end;
- the sensing-to-actuation latency per 5-minute window (``--window-s``), from the recording
  (``cellguard report``'s definition): no drift, the last window's p99 within 1.2x the first's.
  The machine is shared: beside each window's p99 are the load average (1 min, sampled every
  10 s) and the CPU time stolen by the host over the window, so a reader can tell load
  from drift;
- every recorded count exact: each segment's own count per topic (the recorder's metadata
  record) equals the messages in it, and the samples the recorder counted as missed
  (``missed.<stream>``, from the gaps in each publisher's sequence) equal the gaps in the
  file; beside it, how many of the loop's samples never reached the file (per stream and
  source, the recorded sequence numbers contiguous: nothing lost between publisher and file);
- the recording rotated as configured: as many segments as the run's length over split_s
  (within one), each finished (a readable summary).

    python -m bench.bench_soak [--soak-hours 1] [--sample-s 60] [--window-s 300]

Writes bench/results/soak.json. Not part of ``make test`` (an hour at least); ``make bench
ARGS=soak`` runs it with the defaults.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS_DIR = Path(__file__).resolve().parent / "results"
RUN_BY_DEFAULT = False          # an hour at least: `make bench` runs it only when named (ARGS=soak)
RSS_GROWTH_LIMIT = 1.05
P99_DRIFT_LIMIT = 1.2
LOAD_SAMPLE_S = 10.0


def machine_load() -> dict:
    """Now: the 1-minute load average and the CPU time stolen by the host so far (s, all CPUs)."""
    with open("/proc/loadavg") as fh:
        load1 = float(fh.read().split()[0])
    with open("/proc/stat") as fh:
        cpu = fh.readline().split()
    steal_s = int(cpu[8]) / os.sysconf("SC_CLK_TCK") if len(cpu) > 8 else 0.0
    return {"wall_s": time.time(), "load1": load1, "steal_s": steal_s}


def load_in(loads: list[dict], start_wall_s: float, end_wall_s: float) -> dict:
    """The load samples of [start, end): mean and max 1-minute load average, CPU time stolen
    (share of all CPUs over the span)."""
    inside = [x for x in loads if start_wall_s <= x["wall_s"] < end_wall_s]
    if not inside:
        return {}
    out = {"load1_mean": round(float(np.mean([x["load1"] for x in inside])), 2),
           "load1_max": max(x["load1"] for x in inside)}
    if len(inside) > 1 and inside[-1]["wall_s"] > inside[0]["wall_s"]:
        out["steal_share"] = round((inside[-1]["steal_s"] - inside[0]["steal_s"])
                                   / ((inside[-1]["wall_s"] - inside[0]["wall_s"]) * (os.cpu_count() or 1)), 4)
    return out


def _children(pid: int) -> list:
    import psutil

    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _name(proc) -> str:
    try:
        cmd = proc.cmdline()
    except Exception:  # noqa: BLE001 - gone between listing and reading
        return "?"
    for part in cmd:
        base = os.path.basename(part)
        if base.startswith("cellguard-") or base == "zenohd":
            return base
        if part.startswith("cellguard_") and "." in part:       # python -m cellguard_emulator.main
            return part.split(".")[0].replace("_", "-")
    return os.path.basename(cmd[0]) if cmd else "?"


def sample_processes(pid: int) -> dict[str, dict]:
    out = {}
    for proc in _children(pid):
        try:
            name = _name(proc)
            if name in ("?", "sh", "bash"):
                continue
            out[name] = {"rss_kb": proc.memory_info().rss // 1024, "fds": proc.num_fds()}
        except Exception:  # noqa: BLE001 - a process that ended: simply absent from this sample
            continue
    return out


def flatness(samples: list[dict], warmup: int, cycle_s: float) -> dict:
    """Per process: RSS and descriptors after warm-up and at the end, and whether flat.

    RSS is judged by its median over one cycle of ``cycle_s`` (the recorder's split): the
    first cycle after warm-up against the last. The recorder's RSS is a sawtooth with its
    segments (the MCAP writer keeps one chunk index per flushed chunk, for the file's summary,
    until the segment is finished: about 3 MB per 10 minutes here), so a single sample against
    another compares two points of that sawtooth (its trough after a split against its crest
    before the next), not the memory's trend; a median over a whole cycle is the same for
    every cycle unless memory grows, and one short burst does not move it. The single-sample
    ratio is kept beside it (``rss_growth_last_sample``)."""
    out = {}
    names = set().union(*(s["processes"] for s in samples)) if samples else set()
    for name in sorted(names):
        series = [(s["t_s"], s["processes"][name]) for s in samples if name in s["processes"]]
        if len(series) <= warmup:
            continue
        (t_base, base), (t_last, last) = series[warmup], series[-1]
        first_cycle = [p["rss_kb"] for t, p in series[warmup:] if t < t_base + cycle_s]
        last_cycle = [p["rss_kb"] for t, p in series[warmup:] if t > t_last - cycle_s]
        median_first, median_last = float(np.median(first_cycle)), float(np.median(last_cycle))
        growth = median_last / max(1.0, median_first)
        out[name] = {"rss_kb_after_warmup": base["rss_kb"], "rss_kb_last": last["rss_kb"],
                     "rss_growth_last_sample": last["rss_kb"] / max(1, base["rss_kb"]),
                     "rss_kb_median_first_cycle": median_first, "rss_kb_median_last_cycle": median_last,
                     "rss_growth": growth, "rss_kb_max": max(p["rss_kb"] for _, p in series[warmup:]),
                     "fds_after_warmup": base["fds"], "fds_last": last["fds"],
                     "flat": growth <= RSS_GROWTH_LIMIT and last["fds"] <= base["fds"]}
    return out


def reanalyse(path: str | Path) -> dict:
    """A soak's JSON with its memory judged again from its samples (the recording is gone)."""
    path = Path(path)
    report = json.loads(path.read_text())
    report["processes"] = flatness(report["samples"], report["warmup_samples"], report["split_s"])
    flat = report["processes"]
    report["targets_met"]["memory_and_fds_flat"] = bool(flat) and all(p["flat"] for p in flat.values())
    path.write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    return report


def p99_drift(windows: list[dict]) -> float | None:
    """The last full window's p99 over the first's. A window is full with at least half the
    samples of the fullest: the run's last few seconds make a window of their own (33 samples
    after an hour), which is not a window to compare."""
    if not windows:
        return None
    full = [w for w in windows if w["n"] >= 0.5 * max(x["n"] for x in windows)]
    return full[-1]["p99_ms"] / full[0]["p99_ms"] if len(full) > 1 else None


def latency_windows(recording: Path, window_s: float) -> list[dict]:
    from cellguard.telemetry.hops import sensing_to_actuation_ms
    from cellguard.tools.report import iter_recording

    by_window: dict[int, list] = {}
    t0 = None
    for _stream, _topic, msg, log_ns in iter_recording(str(recording), streams={"actuation"}):
        lat = sensing_to_actuation_ms(msg)
        if lat is None:
            continue
        t0 = log_ns if t0 is None else t0
        by_window.setdefault(int((log_ns - t0) * 1e-9 // window_s), []).append(lat)
    rows = []
    for w in sorted(by_window):
        v = np.array(by_window[w])
        rows.append({"window": w, "start_s": w * window_s, "start_wall_s": t0 * 1e-9 + w * window_s,
                     "n": int(v.size), "p50_ms": float(np.percentile(v, 50)),
                     "p99_ms": float(np.percentile(v, 99)), "max_ms": float(v.max())})
    return rows


def sequence_check(recording: Path) -> tuple[dict, dict]:
    """Per (stream, source): messages recorded, and the sequence numbers missing between the
    first and the last one recorded (0 everywhere: nothing lost on the way to the file), also
    counted up to the recorder's last health message (``missing_before_last_health``); and that
    message's counters (the recorder's own ``missed.<stream>``)."""
    from cellguard.tools.report import iter_recording

    seqs: dict[tuple, list] = {}
    recorder_counters: dict = {}
    health_stamp_ns = 0
    for stream, _topic, msg, log_ns in iter_recording(str(recording)):
        h = getattr(msg, "header", None)
        if stream == "health/recorder":
            recorder_counters, health_stamp_ns = dict(msg.counters), msg.header.stamp_ns
        if h is None or not h.seq:
            continue
        seqs.setdefault((stream, h.source_id), []).append((h.seq, log_ns))
    out = {}
    for (stream, source), s in sorted(seqs.items()):
        a = np.unique(np.array([q for q, _ in s], dtype=np.int64))
        b = np.unique(np.array([q for q, t in s if t < health_stamp_ns], dtype=np.int64))
        out[f"{stream} {source}"] = {"stream": stream, "recorded": len(s), "duplicates": len(s) - int(a.size),
                                     "missing": int(a[-1] - a[0] + 1 - a.size),
                                     "missing_before_last_health": int(b[-1] - b[0] + 1 - b.size) if b.size else 0}
    return out, recorder_counters


def counts_exact(summary: dict, seq: dict, recorder_counters: dict) -> dict:
    """The recording's own counts against what is in it: each topic's count in the recorder's
    metadata records (added over segments) against the messages in the files' summaries, and
    per stream the recorder's ``missed.<stream>`` (its last health message) against the gaps
    in the file among the messages it had recorded by then."""
    meta = {t: int(n) for t, n in (summary["metadata"].get("recorder") or {}).items()}
    topics = set(meta) | set(summary["counts"])
    topic_diff = {t: summary["counts"].get(t, 0) - meta.get(t, 0) for t in sorted(topics)
                  if summary["counts"].get(t, 0) != meta.get(t, 0)}
    gaps: dict[str, int] = {}
    for v in seq.values():
        gaps[v["stream"]] = gaps.get(v["stream"], 0) + v["missing_before_last_health"]
    missed = {k[len("missed."):]: int(v) for k, v in recorder_counters.items() if k.startswith("missed.")}
    per_stream = {s: {"gaps_in_file": gaps.get(s, 0), "recorder_missed": missed.get(s, 0)}
                  for s in sorted(set(gaps) | set(missed)) if gaps.get(s, 0) or missed.get(s, 0)}
    return {"topics": len(topics), "topic_count_differences": topic_diff, "missed_against_gaps": per_stream,
            "exact": bool(recorder_counters) and not topic_diff
            and all(v["recorder_missed"] == v["gaps_in_file"] for v in per_stream.values()),
            "lost_on_the_bus": sum(v["missing"] for v in seq.values()),
            "recorded": sum(v["recorded"] for v in seq.values())}


def run(out_dir: str | Path = RESULTS_DIR, *, soak_hours: float = 1.0, sample_s: float = 60.0,
        window_s: float = 300.0, split_s: float | None = None, tuned: bool = True) -> dict:
    from bench.bench_loop import TUNED_ARGS, _free_port
    from cellguard.tools.report import recording_summary

    duration_s = soak_hours * 3600.0
    split_s = split_s or max(60.0, duration_s / 6)
    warmup = max(2, int(duration_s / 6 // sample_s))
    with tempfile.TemporaryDirectory(prefix="bench-soak-") as tmp:
        tmp = Path(tmp)
        cfg = tmp / "soak.json5"
        cfg.write_text(json.dumps({"recorder": {"split_s": split_s}}))
        listen = f"tcp/127.0.0.1:{_free_port()}"
        out = tmp / "run"
        cell = subprocess.Popen([str(Path(sys.executable).parent / "cellguard"), "up", "--duration", str(duration_s),
                                 "--out", str(out), "-c", str(cfg), "-l", listen, "--no-rerun",
                                 *(TUNED_ARGS if tuned else [])],
                                stdout=subprocess.DEVNULL, stderr=open(tmp / "up.log", "wb"))
        samples, loads = [], [machine_load()]
        t_start = time.monotonic()
        next_sample = t_start + min(sample_s, 10.0)          # a first sample once the cell is up
        next_load = t_start + LOAD_SAMPLE_S
        while cell.poll() is None:
            now = time.monotonic()
            if now >= next_sample:
                samples.append({"t_s": round(now - t_start, 1), "load1": machine_load()["load1"],
                                "processes": sample_processes(cell.pid)})
                next_sample += sample_s
            if now >= next_load:
                loads.append(machine_load())
                next_load += LOAD_SAMPLE_S
            time.sleep(min(1.0, max(0.05, min(next_sample, next_load) - time.monotonic())))
        if cell.returncode != 0:
            raise RuntimeError(f"cellguard up exited {cell.returncode}: {(tmp / 'up.log').read_text()[-2000:]}")
        recording = out / "recording.mcap"
        summary = recording_summary(str(recording))
        windows = latency_windows(recording, window_s)
        for w in windows:
            w.update(load_in(loads, w["start_wall_s"], w["start_wall_s"] + window_s))
        seq, recorder_counters = sequence_check(recording)
        counts = counts_exact(summary, seq, recorder_counters)
    flat = flatness(samples, warmup, split_s)
    expected_segments = int(np.ceil(duration_s / split_s))
    report = {
        "date": time.strftime("%Y-%m-%d"), "soak_hours": soak_hours, "sample_s": sample_s, "window_s": window_s,
        "split_s": split_s, "warmup_samples": warmup,
        "machine": {"cpus": os.cpu_count(), "note": "2 shared cores, noisy"},
        "processes": flat,
        "samples": samples,
        "latency_windows": windows,
        "p99_drift": p99_drift(windows),
        "cellguard_args": " ".join(TUNED_ARGS if tuned else []) or "(none)",
        "sequences": seq,
        "counts": counts,
        "segments": {"expected": expected_segments, "written": len(summary["segments"]),
                     "unfinished": len(summary["unfinished"])},
    }
    report["targets_met"] = {
        "memory_and_fds_flat": bool(flat) and all(p["flat"] for p in flat.values()),
        "no_latency_drift": report["p99_drift"] is not None and report["p99_drift"] <= P99_DRIFT_LIMIT,
        "counts_exact": bool(seq) and counts["exact"],
        "nothing_lost_on_the_bus": bool(seq) and all(v["missing"] == 0 and v["duplicates"] == 0 for v in seq.values()),
        "rotated_as_configured": abs(len(summary["segments"]) - expected_segments) <= 1 and not summary["unfinished"],
    }
    path = Path(out_dir) / "soak.json"
    path.write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    print(json.dumps({k: report[k] for k in ("soak_hours", "p99_drift", "segments", "targets_met")}, indent=2))
    for w in windows:
        print(f"window {w['window']:>3}  n {w['n']:>7}  p50 {w['p50_ms']:.3f}  p99 {w['p99_ms']:.3f} ms  "
              f"load {w.get('load1_mean', float('nan')):.1f} (max {w.get('load1_max', float('nan')):.1f})")
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--soak-hours", type=float, default=1.0)
    ap.add_argument("--sample-s", type=float, default=60.0)
    ap.add_argument("--window-s", type=float, default=300.0)
    ap.add_argument("--split-s", type=float, default=None)
    ap.add_argument("--untuned", action="store_true", help="normal scheduling, no CPU latency request")
    ap.add_argument("--out-dir", default=str(RESULTS_DIR))
    ap.add_argument("--reanalyse", metavar="SOAK.json", help="judge the memory of an earlier soak's samples again")
    args = ap.parse_args(argv)
    if args.reanalyse:
        report = reanalyse(args.reanalyse)
        print(json.dumps({"processes": report["processes"], "targets_met": report["targets_met"]}, indent=2))
        return 0
    run(args.out_dir, soak_hours=args.soak_hours, sample_s=args.sample_s, window_s=args.window_s, split_s=args.split_s,
        tuned=not args.untuned)
    return 0


if __name__ == "__main__":
    sys.exit(main())

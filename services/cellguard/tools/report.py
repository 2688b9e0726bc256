"""The run report, recomputed from a recording (so report.json always matches the MCAP).

Streams the recording once, in log-time order, in bounded memory (``StreamingLatency`` per
hop, fixed-width time buckets for the time series), so recordings of hours work. Gives:

- ``latency_ms``: sensing to actuation (see ``sensing_to_actuation_ms``), with empirical and
  normal-model quantiles;
- ``hops_ms``: the same split by hop from the Actuation's trace (``HOPS``); the hops of one
  record add up to its total;
- time series (per bucket) for the figures: latency over time, distance and override over time.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections import Counter

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from cellguard.telemetry.hops import HOPS, TOTAL, hops_ms, sensing_to_actuation_ms
from cellguard.telemetry.latency import StreamingLatency, summarize_ms  # noqa: F401  (summarize_ms: public re-export)
from cellguard.telemetry.recording_files import recording_paths
from cellguard.runtime.streams import message_type, split_key
from cellguard.v1 import messages_pb2 as pb

LATENCY_DEFINITION = ("human sample stamp_ns -> actuated_stamp_ns, first write (fresh) of each "
                      "human-triggered command")
LATENCY_FROM_TRACKER_DEFINITION = (
    "human sample sensor_stamp_ns -> actuated_stamp_ns, the same records, where the tracker stamps "
    "its frames (NatNet): the tracker's frame time in CLOCK_REALTIME by the adapter's offset estimate "
    "(windowed minimum of receive minus tracker time), so it adds each frame's delay beyond the "
    "least-delayed frame of the window (network, the tracker library's reader), not the tracker's "
    "constant exposure-to-transmit latency, which a one-way clock estimate cannot see")
# human sample stamp_ns -> sensor_stamp_ns, for the newest samples, and the actuations logged
# before their sample: an actuation refers to a sample from milliseconds before it, but log
# time is the router's arrival time of each sample, and a human sample can reach the router
# after the actuation made from it (it travels its own link: up to 68 ms later on a loaded host)
HUMAN_STAMPS_KEPT = 4096

STATE_CODES = {"INIT": 0, "RUN": 1, "SLOW": 2, "STOP": 3, "FAULT": 4}
MAX_BUCKETS = 3000


def _messages(fh, path: str, log_time_order: bool):
    """(schema, channel, message) of an MCAP file: through its index, or, when the summary
    cannot be read (a file cut short by a crash, or still being finished), by reading it from
    the start, up to the last whole record (said on stderr; nothing before it is lost)."""
    reader = make_reader(fh)
    try:
        reader.get_summary()
    except (McapError, ValueError, OSError) as exc:
        print(f"cellguard: {path}: index unreadable ({type(exc).__name__}: {exc}); reading it from the start",
              file=sys.stderr)
        fh.seek(0)
        schemas, channels = {}, {}
        try:
            for rec in StreamReader(fh).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    ch = channels[rec.channel_id]
                    yield schemas.get(ch.schema_id), ch, rec
        except (McapError, ValueError, EOFError) as exc:
            print(f"cellguard: {path}: stops in a cut record ({type(exc).__name__}); read up to it", file=sys.stderr)
        return
    yield from reader.iter_messages(log_time_order=log_time_order)


def iter_recording(path, streams=None, *, log_time_order: bool = False):
    """Yield (stream, topic, message, log_time_ns) for every decodable message of a recording:
    ``path`` as ``recording_files.recording_paths`` reads it (a file, the ``recording.mcap``
    link, a folder, or a list of them), segment after segment."""
    for one in recording_paths(path):
        with open(one, "rb") as fh:
            for _schema, channel, message in _messages(fh, one, log_time_order):
                try:
                    _, _, stream = split_key(channel.topic)
                except ValueError:
                    continue
                if streams is not None and stream not in streams:
                    continue
                msg = message_type(stream)()
                msg.ParseFromString(message.data)
                yield stream, channel.topic, msg, message.log_time


class _Buckets:
    """Fixed-width time buckets; per bucket a few numbers (bounded: at most MAX_BUCKETS + slack)."""

    def __init__(self, t0_ns: int, width_s: float):
        self.t0_ns = t0_ns
        self.width_ns = max(1, int(width_s * 1e9))
        self.width_s = self.width_ns * 1e-9
        self.latency: dict[int, list] = {}        # bucket -> values (ms), closed into rows
        self.latency_rows: list[tuple] = []       # (t_s, n, p50, p99, max)
        self.cmd: dict[int, list] = {}            # bucket -> [n, n_valid, sum_d, min_d, sum_o, min_o, n_stop, state]
        self._open = -1

    def bucket(self, t_ns: int) -> int:
        return (t_ns - self.t0_ns) // self.width_ns

    def add_latency(self, t_ns: int, value_ms: float) -> None:
        b = self.bucket(t_ns)
        self.latency.setdefault(b, []).append(value_ms)
        if b > self._open:
            self._open = b
            for old in [k for k in self.latency if k < b - 2]:   # log-time order: older buckets are done
                self._close(old)

    def _close(self, b: int) -> None:
        v = np.array(self.latency.pop(b))
        p50, p99 = np.percentile(v, [50, 99])
        self.latency_rows.append(((b + 0.5) * self.width_s, int(v.size), float(p50), float(p99), float(v.max())))

    def add_command(self, t_ns: int, cmd: pb.SpeedCommand) -> None:
        b = self.bucket(t_ns)
        row = self.cmd.get(b)
        if row is None:
            row = self.cmd[b] = [0, 0, 0.0, math.inf, 0.0, math.inf, 0, 0]
        row[0] += 1
        d = cmd.distance_m
        if math.isfinite(d):
            row[1] += 1
            row[2] += d
            row[3] = min(row[3], d)
        row[4] += cmd.override_percent
        row[5] = min(row[5], cmd.override_percent)
        if cmd.mode == pb.SpeedCommand.STOP:
            row[6] += 1
        row[7] = STATE_CODES.get(cmd.state, 0)

    def finish(self) -> None:
        for b in sorted(self.latency):
            self._close(b)
        self.latency_rows.sort()

    def series(self) -> dict:
        """Arrays for the figures; time in s from the recording's start."""
        lat = np.array(self.latency_rows, dtype=float).reshape(-1, 5)
        keys = sorted(self.cmd)
        rows = np.array([self.cmd[k] for k in keys], dtype=float).reshape(-1, 8)
        n_valid = np.maximum(rows[:, 1], 1)
        return {
            "bucket_s": self.width_s,
            "latency": {"t_s": lat[:, 0], "n": lat[:, 1], "p50": lat[:, 2], "p99": lat[:, 3], "max": lat[:, 4]},
            "commands": {"t_s": (np.array(keys, dtype=float) + 0.5) * self.width_s,
                         "distance_mean_m": np.where(rows[:, 1] > 0, rows[:, 2] / n_valid, np.nan),
                         "distance_min_m": np.where(np.isfinite(rows[:, 3]), rows[:, 3], np.nan),
                         "override_mean": rows[:, 4] / np.maximum(rows[:, 0], 1),
                         "override_min": np.where(np.isfinite(rows[:, 5]), rows[:, 5], np.nan),
                         "stop_fraction": rows[:, 6] / np.maximum(rows[:, 0], 1),
                         "state": rows[:, 7]},
        }


class ReportBuilder:
    """Consumes a recording's messages one by one; ``report()`` and ``series()`` at the end."""

    def __init__(self, *, t0_ns: int, span_s: float, exact_cap: int | None = None):
        kw = {} if exact_cap is None else {"exact_cap": exact_cap}
        self.total = StreamingLatency(**kw)
        self.from_tracker = StreamingLatency(**kw)
        self.sensor_stamp_ns: dict[int, int] = {}     # human stamp_ns -> sensor_stamp_ns, 0: none (insertion order)
        self.before_human: dict[int, list[int]] = {}  # origin stamp_ns -> actuated_stamp_ns, sample not yet read
        self.human_with_sensor_stamp = 0
        self.hops = {h: StreamingLatency(**kw) for h in HOPS}
        self.buckets = _Buckets(t0_ns, max(0.1, span_s / MAX_BUCKETS))
        self.t0_ns = t0_ns
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self.stops = 0
        self.actuations = 0
        self.fresh = 0
        self.hopless = 0
        self.health: dict[str, pb.Health] = {}
        self.configs: dict[str, dict] = {}

    def on_message(self, stream: str, msg, log_ns: int) -> None:
        if stream == "actuation":
            self.actuations += 1
            self.first_ns = log_ns if self.first_ns is None else min(self.first_ns, log_ns)
            self.last_ns = log_ns if self.last_ns is None else max(self.last_ns, log_ns)
            if msg.mode == pb.SpeedCommand.STOP:
                self.stops += 1
            lat = sensing_to_actuation_ms(msg)
            if lat is None:
                return
            self.fresh += 1
            self.total.add(lat)
            self.buckets.add_latency(msg.actuated_stamp_ns, lat)
            sensor_ns = self.sensor_stamp_ns.get(msg.origin_stamp_ns)
            if sensor_ns:
                self.from_tracker.add((msg.actuated_stamp_ns - sensor_ns) * 1e-6)
            elif sensor_ns is None:                   # its sample may still come (see HUMAN_STAMPS_KEPT)
                _keep_newest(self.before_human, msg.origin_stamp_ns, []).append(msg.actuated_stamp_ns)
            hops = hops_ms(msg)
            if hops is None:
                self.hopless += 1
            else:
                for h, acc in self.hops.items():
                    acc.add(hops[h])
        elif stream == "human":
            h = msg.header
            sensor_ns = max(h.sensor_stamp_ns, 0)
            _keep_newest(self.sensor_stamp_ns, h.stamp_ns, sensor_ns)
            actuated = self.before_human.pop(h.stamp_ns, ())
            if sensor_ns:
                self.human_with_sensor_stamp += 1
                for actuated_ns in actuated:
                    self.from_tracker.add((actuated_ns - sensor_ns) * 1e-6)
        elif stream == "speed_cmd":
            self.buckets.add_command(log_ns, msg)
        elif stream.startswith("health/"):
            self.health[msg.service] = msg

    def report(self) -> dict:
        self.buckets.finish()
        hops = {h: acc.summary() for h, acc in self.hops.items()}
        hops[TOTAL] = self.total.summary()
        return {
            "latency_ms": self.total.summary(),
            "latency_definition": LATENCY_DEFINITION,
            "latency_from_tracker_ms": self.from_tracker.summary(),
            "latency_from_tracker_definition": LATENCY_FROM_TRACKER_DEFINITION,
            "human_samples_with_tracker_stamp": self.human_with_sensor_stamp,
            "hops_ms": hops,
            "hops_definition": {h: f"{a[0]}.{a[1] or 'stamp_ns'} -> {b[0]}.{b[1]}" for h, (a, b) in HOPS.items()},
            "records_without_full_trace": self.hopless,
            "actuation_span_s": None if self.first_ns is None else (self.last_ns - self.first_ns) * 1e-9,
            "actuation_records": self.actuations,
            "stop_frames": self.stops,
            "final_counters": {svc: dict(sorted(h.counters.items())) for svc, h in sorted(self.health.items())},
        }

    def series(self) -> dict:
        out = self.buckets.series()
        out["total"] = self.total          # the StreamingLatency itself, for the histograms
        return out


def _segment_summary(path: str) -> dict | None:
    """Counts per topic, start and end (ns), metadata of one MCAP file; None when its summary
    cannot be read (a file cut short: recorder killed, or still being written)."""
    counts: Counter = Counter()
    start = end = 0
    metadata = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        try:
            summary = reader.get_summary()
        except (McapError, ValueError, OSError, EOFError):
            return None
        if summary is None:
            return None
        if summary.statistics is not None:
            for ch_id, n in summary.statistics.channel_message_counts.items():
                counts[summary.channels[ch_id].topic] = n
            start, end = summary.statistics.message_start_time, summary.statistics.message_end_time
        try:
            for md in reader.iter_metadata():
                metadata[md.name] = dict(md.metadata)
        except Exception:  # noqa: BLE001 - a recording without a usable metadata index
            pass
    return {"counts": counts, "start_ns": start, "end_ns": end, "metadata": metadata}


def recording_summary(mcap_path) -> dict:
    """Counts per topic, start and end (ns) and the metadata records of a recording (every
    segment ``mcap_path`` stands for: ``recording_files.recording_paths``). ``segments`` lists
    the files; ``unfinished`` those without a readable summary (not counted here)."""
    counts: Counter = Counter()
    starts, ends = [], []
    metadata: dict = {}
    paths = recording_paths(mcap_path)
    unfinished = []
    for path in paths:
        one = _segment_summary(path)
        if one is None:
            unfinished.append(path)
            continue
        counts.update(one["counts"])
        if one["end_ns"]:
            starts.append(one["start_ns"])
            ends.append(one["end_ns"])
        for name, data in one["metadata"].items():
            if name == "recorder" and name in metadata:   # per-segment counts: add them up
                merged = Counter({t: int(n) for t, n in metadata[name].items()})
                merged.update({t: int(n) for t, n in data.items()})
                metadata[name] = {t: str(n) for t, n in sorted(merged.items())}
            else:
                metadata.setdefault(name, data)
    return {"counts": dict(sorted(counts.items())), "start_ns": min(starts, default=0),
            "end_ns": max(ends, default=0), "metadata": metadata, "segments": paths, "unfinished": unfinished}


def _keep_newest(kept: dict, key, value):
    """``kept[key]``, set to ``value`` if absent; the oldest entry dropped beyond HUMAN_STAMPS_KEPT."""
    if key not in kept:
        kept[key] = value
        if len(kept) > HUMAN_STAMPS_KEPT:
            del kept[next(iter(kept))]
    return kept[key]


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm   # local: tqdm costs 0.04 s at import; only --progress uses it
    except ImportError:
        return None
    return tqdm(total=total, unit="msg", unit_scale=True, desc="report", file=sys.stderr, mininterval=0.5)


def analyse(mcap_path, *, progress: bool = False, exact_cap: int | None = None) -> tuple[dict, dict]:
    """(report, series) of a recording, in one streamed pass over its segments
    (``recording_files.recording_paths``). A segment cut short (recorder killed) is read up to
    its last whole record; its messages are counted as they are read."""
    info = recording_summary(mcap_path)
    counts = Counter(info["counts"])
    wanted = lambda s: s in ("actuation", "speed_cmd", "human") or s.startswith("health/")  # noqa: E731
    t0_ns, t1_ns = info["start_ns"], info["end_ns"]
    if info["unfinished"]:
        # Its time span is only known by reading it: one pass over its records first.
        for path in info["unfinished"]:
            for _s, channel, message in _messages_of(path):
                if not t0_ns or message.log_time < t0_ns:
                    t0_ns = message.log_time
                t1_ns = max(t1_ns, message.log_time)
    span_s = max(0.0, (t1_ns - t0_ns) * 1e-9)
    builder = ReportBuilder(t0_ns=t0_ns, span_s=span_s, exact_cap=exact_cap)
    total = sum(n for topic, n in counts.items() if _stream_of(topic) and wanted(_stream_of(topic)))
    bar = _progress(total, progress)
    pending = 0
    for path in info["segments"]:
        if path in info["unfinished"]:
            source = _messages_of(path)
        else:
            source = _indexed_messages(path, [t for t in info["counts"] if _stream_of(t) and wanted(_stream_of(t))])
        for _schema, channel, message in source:
            stream = _stream_of(channel.topic)
            if path in info["unfinished"]:
                counts[channel.topic] += 1
            if stream is None or not wanted(stream):
                continue
            msg = message_type(stream)()
            try:
                msg.ParseFromString(message.data)
            except Exception:  # noqa: BLE001 - recorded undecodable payloads are evidence, not input
                continue
            builder.on_message(stream, msg, message.log_time)
            if bar is not None:
                pending += 1
                if pending >= 2000:
                    bar.update(pending)
                    pending = 0
    if bar is not None:
        bar.update(pending)
        bar.close()
    names = [os.path.basename(p) for p in info["segments"]]
    report = {"recording": names[0] if len(names) == 1 else names, **builder.report(),
              "message_counts": dict(sorted(counts.items())),
              "recording_span_s": span_s}
    if info["unfinished"]:
        report["unfinished_segments"] = [os.path.basename(p) for p in info["unfinished"]]
    configs = {}
    for name, data in info["metadata"].items():
        if name.startswith("config/") and "json" in data:
            try:
                configs[name[len("config/"):]] = json.loads(data["json"]).get("settings", {})
            except ValueError:
                pass
    if configs:
        report["configuration"] = configs
    return report, builder.series()


def _indexed_messages(path: str, topics: list[str]):
    with open(path, "rb") as fh:
        yield from make_reader(fh).iter_messages(topics=topics or None, log_time_order=True)


def _messages_of(path: str):
    with open(path, "rb") as fh:
        yield from _messages(fh, path, log_time_order=True)


def _stream_of(topic: str) -> str | None:
    try:
        return split_key(topic)[2]
    except ValueError:
        return None


def compute_report(mcap_path, *, progress: bool = False, exact_cap: int | None = None) -> dict:
    """The report of a recording (see the module docstring)."""
    return analyse(mcap_path, progress=progress, exact_cap=exact_cap)[0]


FIGURES = {
    "fig3": "latency_histogram_full.png",
    "fig4": "latency_histogram_zoom.png",
    "latency_time": "latency_over_time.png",
    "distance_time": "distance_override_over_time.png",
}


def write_figures(report: dict, series: dict, out_dir: str) -> dict[str, str]:
    """PNG figures of a report: the paper's Fig. 3 (full range, log counts) and Fig. 4 (zoom
    near the mean, with the normal model), latency over time, distance and override over time.
    Returns figure key -> path."""
    import matplotlib   # local: matplotlib (with pyplot) costs 0.45 s at import; only the figures need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt   # local: must follow matplotlib.use("Agg")

    os.makedirs(out_dir, exist_ok=True)
    paths = {k: os.path.join(out_dir, name) for k, name in FIGURES.items()}
    lat = report["latency_ms"]
    acc: StreamingLatency = series["total"]
    title = f"{report.get('recording', '')}: n={lat['n']}"

    # Fig. 3: the whole range, log counts.
    fig, ax = plt.subplots(figsize=(8, 4.5))
    if lat["n"]:
        hi = max(lat["max"], 1e-3) * 1.02
        counts, edges = acc.rebinned(0.0, hi, 400)
        ax.bar(edges[:-1], np.where(counts > 0, counts, np.nan), width=np.diff(edges), align="edge",
               color="tab:blue", edgecolor="none")
        ax.set_yscale("log")
        for key, style in (("p99", "--"), ("p99_99", ":")):
            ax.axvline(lat[key], color="k", ls=style, lw=1, label=f"{key.replace('_', '.')} {lat[key]:.2f} ms")
        ax.legend()
    ax.set_xlabel("sensing-to-actuation latency (ms)")
    ax.set_ylabel("count (log)")
    ax.set_title(f"latency, full range ({title}, max {lat['max'] or 0:.2f} ms)")
    fig.tight_layout()
    fig.savefig(paths["fig3"], dpi=110)
    plt.close(fig)

    # Fig. 4: near the mean, with the normal model the paper used.
    fig, ax = plt.subplots(figsize=(8, 4.5))
    if lat["n"]:
        mean, std = lat["mean"], max(lat["std"], 1e-6)
        lo, hi = max(lat["min"], mean - 3 * std, 0.0), min(lat["max"], mean + 4 * std)
        if hi <= lo:
            hi = lo + 1e-3
        counts, edges = acc.rebinned(lo, hi, 200)
        width = edges[1] - edges[0]
        ax.bar(edges[:-1], counts, width=width, align="edge", color="tab:blue", edgecolor="none", label="measured")
        x = np.linspace(lo, hi, 400)
        pdf = np.exp(-0.5 * ((x - mean) / std) ** 2) / (std * math.sqrt(2 * math.pi))
        ax.plot(x, pdf * lat["n"] * width, color="tab:red", lw=1.5,
                label=f"normal model (mean {mean:.3f}, std {std:.3f} ms)")
        ax.axvline(lat["p50"], color="k", lw=1, label=f"p50 {lat['p50']:.3f} ms")
        ax.legend()
    ax.set_xlabel("sensing-to-actuation latency (ms)")
    ax.set_ylabel("count")
    ax.set_title(f"latency near the mean ({title})")
    fig.tight_layout()
    fig.savefig(paths["fig4"], dpi=110)
    plt.close(fig)

    # Latency over time.
    s = series["latency"]
    fig, ax = plt.subplots(figsize=(10, 4.5))
    if len(s["t_s"]):
        ax.plot(s["t_s"], s["max"], color="tab:red", lw=0.8, label="max")
        ax.plot(s["t_s"], s["p99"], color="tab:orange", lw=1, label="p99")
        ax.plot(s["t_s"], s["p50"], color="tab:blue", lw=1.2, label="p50")
        ax.set_yscale("log")
        ax.legend(loc="upper right")
    ax.set_xlabel(f"time since start (s), {series['bucket_s']:.2f} s buckets")
    ax.set_ylabel("latency (ms, log)")
    ax.set_title(f"sensing-to-actuation latency over time ({report.get('recording', '')})")
    fig.tight_layout()
    fig.savefig(paths["latency_time"], dpi=110)
    plt.close(fig)

    # Distance and override over time.
    c = series["commands"]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    if len(c["t_s"]):
        ax1.plot(c["t_s"], c["distance_min_m"], color="tab:blue", lw=1, label="min")
        ax1.plot(c["t_s"], c["distance_mean_m"], color="tab:cyan", lw=0.8, label="mean")
        gov = report.get("configuration", {}).get("governor", {})
        for key, color in (("d_stop_m", "tab:red"), ("d_slow_m", "tab:orange")):
            if isinstance(gov.get(key), (int, float)):
                ax1.axhline(gov[key], color=color, ls="--", lw=1, label=key)
        ax1.legend(loc="upper right")
        ax2.plot(c["t_s"], c["override_mean"], color="tab:green", lw=1, label="mean")
        ax2.plot(c["t_s"], c["override_min"], color="tab:olive", lw=0.8, label="min")
        ax2.fill_between(c["t_s"], 0, 100 * c["stop_fraction"], color="tab:red", alpha=0.2, step="mid",
                         label="stop (% of commands)")
        ax2.legend(loc="upper right")
    ax1.set_ylabel("separation (m)")
    ax2.set_ylabel("override (%)")
    ax2.set_ylim(-2, 102)
    ax2.set_xlabel(f"time since start (s), {series['bucket_s']:.2f} s buckets")
    ax1.set_title(f"separation and speed override ({report.get('recording', '')})")
    fig.tight_layout()
    fig.savefig(paths["distance_time"], dpi=110)
    plt.close(fig)
    return paths


def write_report(report: dict, out_dir: str) -> str:
    path = os.path.join(out_dir, "report.json")
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(report, fh, indent=2, sort_keys=True, default=_json_default)
        fh.write("\n")
    return path


def _json_default(obj):
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")

"""``cellguard replay RECORDING.mcap``: re-run the distance and governor on recorded inputs.

Behaviour: republishes the recorded inputs (``human`` and ``joints/raw`` by default) at the
recorded pace (``--speed 2`` twice as fast), in log-time order, restamped to now so the age
checks downstream hold: each message gets a new header (same source id, sequence from 1,
``stamp_ns`` now) and the stamps inside it are shifted by the same offset. A replayed human
pose carries a trace stamp ``replay`` whose ``receive_ns`` is its recorded ``stamp_ns``, so
every separation and command computed from it can be matched to the recorded ones.

By default it also runs the stages to re-run (``--run joints,distance,governor``) and a
recorder, each its own process on an embedded Zenoh router, with ``-c FILE`` (new
parameters, e.g. ``{ governor: { d_stop_m: 0.08 } }``) passed to them, and at the end
compares the re-run with the recording: ``compare.json`` in ``--out``.

Safety: replayed samples are published under the cell ``<recorded cell>-replay`` unless
``--cell`` says otherwise; never replay into a cell whose robot is live.

Outputs: the republished streams; with ``--run``: ``<out>/recording.mcap``, the services'
logs, ``<out>/report.json`` and ``<out>/compare.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time

import numpy as np
import zenoh
from mcap.reader import make_reader

from cellguard.runtime.bus import open_session
from cellguard.runtime.config import DEFAULT_ZENOH_PORT, BusSettings, ConfigError
from cellguard.runtime.messages import now_ns
from cellguard.runtime.streams import KEY_PREFIX, encoding_for, key, message_type, split_key
from cellguard.telemetry.latency import format_table
from cellguard.tools.report import compute_report, iter_recording, write_report
from cellguard.v1 import messages_pb2 as pb

INPUT_STREAMS = ("human", "joints/raw", "robot_state")
DEFAULT_STREAMS = ("human", "joints/raw")
DEFAULT_RUN = ("joints", "distance", "governor")
RUNNABLE = ("joints", "distance", "governor")
REPLAY_STAGE = "replay"


class ReplayError(RuntimeError):
    pass


def recording_cell(mcap_path: str) -> tuple[str, str]:
    """(cell, robot) of the first of our topics in a recording."""
    with open(mcap_path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    if summary is not None:
        for ch in summary.channels.values():
            try:
                cell, robot, _ = split_key(ch.topic)
                return cell, robot
            except ValueError:
                continue
    raise ReplayError(f"{mcap_path}: no cellguard topics in this recording")


def restamp(stream: str, msg, *, offset_ns: int, seq: int, controller_seq_offset: int = 0) -> None:
    """Shift a recorded input to replay time (in place); header seq ``seq``, stamp now."""
    original_ns = msg.header.stamp_ns
    stamp = now_ns()
    shift = stamp - original_ns if offset_ns is None else offset_ns
    msg.header.seq = seq
    msg.header.stamp_ns = stamp
    if stream == "human":
        for t in msg.trace:
            t.receive_ns += shift
            t.publish_ns += shift
        t = msg.trace.add()
        t.stage, t.receive_ns, t.publish_ns = REPLAY_STAGE, original_ns, stamp
    elif stream == "joints/raw":
        msg.received_ns = stamp
        msg.controller_seq = (msg.controller_seq + controller_seq_offset) & 0xFFFFFFFF
    elif stream == "robot_state":
        msg.joints_stamp_ns += shift
        for t in msg.trace:
            t.receive_ns += shift
            t.publish_ns += shift


def replay(mcap_path: str, session: zenoh.Session, *, cell: str, robot: str, streams=DEFAULT_STREAMS,
           speed: float = 1.0, loops: int = 1, stop_event: threading.Event | None = None,
           on_progress=None) -> dict:
    """Republish a recording's input streams on ``session`` under ``cell``/``robot``.

    Paced by the recorded log times divided by ``speed``. Returns counts per stream.
    """
    if not speed > 0:
        raise ValueError(f"speed {speed}: must be > 0")
    for s in streams:
        if s not in INPUT_STREAMS:
            raise ValueError(f"stream {s!r} is not a replayable input; choose from {list(INPUT_STREAMS)}")
    pubs = {s: session.declare_publisher(key(cell, robot, s), encoding=zenoh.Encoding(encoding_for(message_type(s))),
                                         congestion_control=zenoh.CongestionControl.BLOCK,
                                         priority=zenoh.Priority.REAL_TIME, express=True) for s in streams}
    counts = {s: 0 for s in streams}
    seqs = {s: 0 for s in streams}
    max_controller_seq = 0
    controller_seq_offset = 0
    try:
        for lap in range(loops):
            t0_log = None
            t0_mono = time.monotonic()
            lap_max_seq = 0
            with open(mcap_path, "rb") as fh:
                reader = make_reader(fh)
                summary = reader.get_summary()
                topics = None
                if summary is not None:
                    topics = [ch.topic for ch in summary.channels.values()
                              if _stream(ch.topic) in streams]
                    if not topics:
                        raise ReplayError(f"{mcap_path}: none of the streams {list(streams)} are recorded")
                for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
                    stream = _stream(channel.topic)
                    if stream not in pubs:
                        continue
                    if stop_event is not None and stop_event.is_set():
                        return counts
                    if t0_log is None:
                        t0_log = message.log_time
                    due = t0_mono + (message.log_time - t0_log) * 1e-9 / speed
                    delay = due - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    msg = message_type(stream)()
                    msg.ParseFromString(message.data)
                    seqs[stream] += 1
                    if stream == "joints/raw":
                        lap_max_seq = max(lap_max_seq, msg.controller_seq + controller_seq_offset)
                    restamp(stream, msg, offset_ns=None, seq=seqs[stream], controller_seq_offset=controller_seq_offset)
                    pubs[stream].put(msg.SerializeToString())
                    counts[stream] += 1
                    if on_progress is not None:
                        on_progress(stream)
            max_controller_seq = max(max_controller_seq, lap_max_seq)
            controller_seq_offset = max_controller_seq + 1
    finally:
        for p in pubs.values():
            p.undeclare()
    return counts


def _stream(topic: str) -> str | None:
    try:
        return split_key(topic)[2]
    except ValueError:
        return None


# ---- comparing a re-run with the recording ----

def _original_human_stamp(msg) -> int | None:
    for t in msg.trace:
        if t.stage == REPLAY_STAGE:
            return t.receive_ns
    return None


def _diff_stats(a, b) -> dict:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.size == 0:
        return {"n": 0}
    d = b - a
    ok = np.isfinite(d)
    d = d[ok]
    if d.size == 0:
        return {"n": int(a.size), "finite": 0}
    return {"n": int(a.size), "finite": int(d.size), "mean": float(d.mean()), "mean_abs": float(np.abs(d).mean()),
            "max_abs": float(np.abs(d).max()), "equal_fraction": float(np.mean(np.abs(d) <= 1e-9))}


def compare_recordings(original_mcap: str, rerun_mcap: str) -> dict:
    """Separations and commands of a re-run matched to the recorded ones by human sample.

    Matching key: the recorded human ``stamp_ns`` (the replay trace stamp in the re-run, the
    ``human_stamp_ns`` in the recording), human-triggered messages only. Differences are
    re-run minus recorded.
    """
    orig_sep, orig_cmd = {}, {}
    orig_states: dict[str, int] = {}
    for stream, _t, msg, _log in iter_recording(original_mcap, streams={"separation", "speed_cmd"}):
        if msg.trigger != pb.Separation.HUMAN:
            continue
        if stream == "separation":
            orig_sep[msg.human_stamp_ns] = (msg.distance_m if msg.valid else math.nan)
        else:
            orig_cmd[msg.human_stamp_ns] = (msg.override_percent, msg.state)
    sep_pairs, cmd_pairs, state_pairs = [], [], []
    rerun_states: dict[str, int] = {}
    rerun_counts = {"separation": 0, "speed_cmd": 0}
    for stream, _t, msg, _log in iter_recording(rerun_mcap, streams={"separation", "speed_cmd"}):
        rerun_counts[stream] += 1
        if stream == "speed_cmd":
            rerun_states[msg.state] = rerun_states.get(msg.state, 0) + 1
        if msg.trigger != pb.Separation.HUMAN:
            continue
        orig = _original_human_stamp(msg)
        if orig is None:
            continue
        if stream == "separation" and orig in orig_sep:
            sep_pairs.append((orig_sep[orig], msg.distance_m if msg.valid else math.nan))
        elif stream == "speed_cmd" and orig in orig_cmd:
            o_override, o_state = orig_cmd[orig]
            cmd_pairs.append((o_override, msg.override_percent))
            state_pairs.append((o_state, msg.state))
    for o_override, o_state in orig_cmd.values():
        orig_states[o_state] = orig_states.get(o_state, 0) + 1
    sep = np.array(sep_pairs, dtype=float).reshape(-1, 2)
    cmd = np.array(cmd_pairs, dtype=float).reshape(-1, 2)
    transitions: dict[str, int] = {}
    for a, b in state_pairs:
        if a != b:
            transitions[f"{a}->{b}"] = transitions.get(f"{a}->{b}", 0) + 1
    return {
        "original": os.path.basename(original_mcap), "rerun": rerun_mcap,
        "matched_by": "recorded human stamp_ns (replay trace stamp); human-triggered messages",
        "separation_m": {"recorded": len(orig_sep), "rerun": rerun_counts["separation"], "matched": len(sep),
                         "difference": _diff_stats(sep[:, 0], sep[:, 1])},
        "override_percent": {"recorded": len(orig_cmd), "rerun": rerun_counts["speed_cmd"], "matched": len(cmd),
                             "difference": _diff_stats(cmd[:, 0], cmd[:, 1]),
                             "recorded_mean": float(cmd[:, 0].mean()) if len(cmd) else None,
                             "rerun_mean": float(cmd[:, 1].mean()) if len(cmd) else None,
                             "recorded_stop_fraction": float(np.mean(cmd[:, 0] <= 0)) if len(cmd) else None,
                             "rerun_stop_fraction": float(np.mean(cmd[:, 1] <= 0)) if len(cmd) else None},
        "governor_state": {"agreement": (sum(a == b for a, b in state_pairs) / len(state_pairs)) if state_pairs else None,
                           "changed": dict(sorted(transitions.items())),
                           "recorded_human_triggered": dict(sorted(orig_states.items())),
                           "rerun_all": dict(sorted(rerun_states.items()))},
    }


def format_comparison(c: dict) -> str:
    s, o, g = c["separation_m"], c["override_percent"], c["governor_state"]
    sd, od = s["difference"], o["difference"]
    lines = ["re-run vs recording (matched by human sample)",
             f"  separation: {s['matched']} matched; mean |diff| "
             f"{sd.get('mean_abs', float('nan')) * 1000:.3f} mm, max |diff| {sd.get('max_abs', float('nan')) * 1000:.3f} mm",
             f"  override:   {o['matched']} matched; mean |diff| {od.get('mean_abs', float('nan')):.3f} %, "
             f"max |diff| {od.get('max_abs', float('nan')):.3f} %; stop fraction recorded "
             f"{o['recorded_stop_fraction']} re-run {o['rerun_stop_fraction']}",
             f"  state agreement {g['agreement']}; changed {g['changed']}"]
    return "\n".join(lines)


# ---- the command ----

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cellguard replay", description=__doc__.splitlines()[0])
    p.add_argument("recording")
    p.add_argument("--speed", type=float, default=1.0, help="pace relative to the recording (default 1: recorded speed)")
    p.add_argument("--streams", default=",".join(DEFAULT_STREAMS),
                   help=f"inputs to republish, comma-separated, from {','.join(INPUT_STREAMS)} (default "
                        f"{','.join(DEFAULT_STREAMS)})")
    p.add_argument("--loops", type=int, default=1, help="play the recording this many times (default 1)")
    p.add_argument("--run", default=",".join(DEFAULT_RUN),
                   help=f"stages to start on the replayed data, comma-separated, from {','.join(RUNNABLE)}, "
                        f"or 'none' to only publish (default {','.join(DEFAULT_RUN)})")
    p.add_argument("-c", "--config", metavar="FILE", help="cellguard JSON5 configuration for the stages run (new parameters)")
    p.add_argument("--out", metavar="DIR", help="folder for the re-run's recording, logs, report and comparison "
                                                "(default runs/replay-<timestamp>/)")
    p.add_argument("--cell", help="cell to publish under (default <recorded cell>-replay)")
    p.add_argument("--robot", help="robot name to publish under (default the recorded one)")
    p.add_argument("-l", "--listen", default=None,
                   help=f"with --run: the embedded router's endpoint (default tcp/127.0.0.1:{DEFAULT_ZENOH_PORT + 1})")
    p.add_argument("-e", "--connect", action="append", metavar="ENDPOINT",
                   help="with --run none: connect to this endpoint instead of opening a router")
    return p


def main(argv=None) -> int:
    try:
        return _main(argv)
    except ReplayError as exc:
        print(f"cellguard replay: {exc}", file=sys.stderr)
        return 1


def _main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if not os.path.exists(args.recording):
        print(f"cellguard replay: {args.recording}: no such file", file=sys.stderr)
        return 2
    streams = tuple(s for s in args.streams.split(",") if s)
    run = () if args.run in ("", "none") else tuple(s for s in args.run.split(",") if s)
    bad = [s for s in streams if s not in INPUT_STREAMS] + [s for s in run if s not in RUNNABLE]
    if bad or not streams or not args.speed > 0 or args.loops < 1:
        print(f"cellguard replay: bad --streams/--run/--speed/--loops ({bad or 'value'}); streams from "
              f"{list(INPUT_STREAMS)}, stages from {list(RUNNABLE)}, speed > 0, loops >= 1", file=sys.stderr)
        return 2
    try:
        rec_cell, rec_robot = recording_cell(args.recording)
    except ReplayError as exc:
        print(f"cellguard replay: {exc}", file=sys.stderr)
        return 2
    cell = args.cell or f"{rec_cell}-replay"
    robot = args.robot or rec_robot
    if cell == rec_cell:
        print(f"cellguard replay: warning: publishing into the recorded cell {cell!r}; make sure no robot is live there",
              file=sys.stderr)
    listen = args.listen or f"tcp/127.0.0.1:{DEFAULT_ZENOH_PORT + 1}"
    try:
        if run or not args.connect:
            bus = BusSettings(cell=cell, robot=robot, mode="router", listen=(listen,))
        else:
            bus = BusSettings(cell=cell, robot=robot, mode="peer", connect=tuple(args.connect))
    except ConfigError as exc:
        print(f"cellguard replay: {exc}", file=sys.stderr)
        return 2

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    out_dir = None
    cell_procs = None
    with open_session(bus) as session:
        if run:
            # local: the launcher costs 0.03 s at import; only --run uses it
            from cellguard.tools.launcher import Cell
            out_dir = args.out or os.path.join("runs", time.strftime("replay-%Y%m%d-%H%M%S"))
            os.makedirs(out_dir, exist_ok=True)
            common = ["-m", "client", "-e", listen, "--cell", cell, "--robot", robot] + (["-c", args.config] if args.config else [])
            cell_procs = Cell(out_dir)
            seen: set[str] = set()
            lock = threading.Lock()

            def on_health(sample):
                try:
                    h = pb.Health()
                    h.ParseFromString(sample.payload.to_bytes())
                except Exception:  # noqa: BLE001
                    return
                with lock:
                    seen.add(h.service)

            hsub = session.declare_subscriber(f"{KEY_PREFIX}/{cell}/{robot}/health/*", on_health)
            try:
                for name in ("recorder", *run):
                    extra = ["--out", out_dir, "--rerun", "false"] if name == "recorder" else []
                    cell_procs.start(name, common + extra)
                    _wait(lambda n=name: n in seen, cell_procs, stop, what=name)
                print(f"cellguard replay: {args.recording} -> cell {cell}, robot {robot}, speed {args.speed}, "
                      f"stages {','.join(run)}, out {out_dir}", flush=True)
                counts = replay(args.recording, session, cell=cell, robot=robot, streams=streams, speed=args.speed,
                                loops=args.loops, stop_event=stop)
                time.sleep(0.3)   # the last outputs in flight
            finally:
                hsub.undeclare()
                codes = cell_procs.stop(order=("mocap", "joints", "distance", "governor", "recorder"))
        else:
            print(f"cellguard replay: {args.recording} -> cell {cell}, robot {robot}, speed {args.speed}", flush=True)
            counts = replay(args.recording, session, cell=cell, robot=robot, streams=streams, speed=args.speed,
                            loops=args.loops, stop_event=stop)
    print(f"cellguard replay: republished {counts}")
    if out_dir is None:
        return 0
    bad_codes = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT)}
    if bad_codes:
        print(f"cellguard replay: stages exited with errors: {bad_codes} (logs in {out_dir})", file=sys.stderr)
        return 1
    rerun_mcap = os.path.join(out_dir, "recording.mcap")
    report = compute_report(rerun_mcap)
    write_report(report, out_dir)
    comparison = compare_recordings(args.recording, rerun_mcap)
    comparison["republished"] = counts
    comparison["speed"] = args.speed
    with open(os.path.join(out_dir, "compare.json"), "w", encoding="utf-8") as fh:
        json.dump(comparison, fh, indent=2, sort_keys=True)
        fh.write("\n")
    print(format_comparison(comparison))
    print(format_table(report["latency_ms"], title="re-run: replay-to-command latency is not measured (no gateway)")
          if report["latency_ms"]["n"] else "re-run: no actuation (no gateway in a replay)")
    print(f"compare: {os.path.join(out_dir, 'compare.json')}  recording: {rerun_mcap}")
    return 0


def _wait(predicate, cell, stop, *, what: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop.is_set():
        if predicate():
            return
        dead = cell.exited()
        if dead:
            raise ReplayError(f"{dead[0][0]} exited during start-up (code {dead[0][1]}); see "
                              f"{os.path.join(cell.out_dir, dead[0][0] + '.log')}")
        time.sleep(0.05)
    if not stop.is_set():
        raise ReplayError(f"{what} did not report health in {timeout_s:.0f} s")

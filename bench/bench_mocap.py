"""Tracker adapter and whole-body distance cost.

1. ``adapter``: two whole-body people (24 rigid bodies) over NatNet at 360 Hz from
   tests/natnet_server.py (its own process), through the service's own frame handler
   (``tracker_source.FrameHandler``: body map, occlusion hold, HumanPose, trace, Zenoh put on a
   real session): the time from the library's callback (our receive stamp, taken first thing
   in the callback of the ``natnet`` package, or right after libmotioncapture's
   ``waitForNextFrame`` returns) to the HumanPose published. Both NatNet decoders. The library's
   own decode (before its callback) is measured apart for the ``natnet`` package (CPU per frame).
   Target p99 <= 0.1 ms. Twice: at normal priority in this process (``adapter_ms``), and as
   deploy/systemd runs the service, ``--rt-priority 10`` (SCHED_FIFO for every thread of the
   process, the library's reader included), in a process of its own (``adapter_rt_ms``; as
   root, else it says why not).
2. ``distance``: one distance cycle with 2 people x 9 segments (18 capsules) on the reduced
   CAD (reference visual meshes simplified with a proven bound), against the single arm (2
   capsules) on the same robot poses. Target p99 <= 0.3 ms.
3. ``loop``: the whole cell (``cellguard up``: emulated robot, every service its own process)
   with the two people over NatNet at 360 Hz, and its sensing-to-actuation latency as
   ``cellguard report`` gives it: from our receive of each frame (``latency_ms``) and from the
   tracker's frame timestamp (``latency_from_tracker_ms``; see services/cellguard_mocap/TRACKERS.md for what that start
   can and cannot include).

    python -m bench.bench_mocap [--seconds 10] [--cycles 2000] [--parts adapter,distance,loop]

Writes bench/results/mocap.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
RESULTS_DIR = Path(__file__).resolve().parent / "results"
TESTS = REPO / "tests"
REFERENCE_URDF = REPO.parent / "shared" / "reference" / "abb_irb120_support" / "irb120_3_58.urdf"
TARGET_ADAPTER_P99_MS = 0.1
TARGET_DISTANCE_P99_MS = 0.3


def _stats_ms(values_ms) -> dict:
    v = np.asarray(values_ms, dtype=float)
    if not len(v):
        return {"n": 0}
    return {"n": int(len(v)), "mean": float(v.mean()), "p50": float(np.percentile(v, 50)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def _server(rate_hz: float, seconds: float):
    import random
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    group = f"239.255.{random.randint(1, 254)}.{random.randint(1, 254)}"
    proc = subprocess.Popen([sys.executable, str(TESTS / "natnet_server.py"), "--rate-hz", str(rate_hz), "--group", group,
                             "--data-port", str(port), "--steps", str(int(rate_hz * seconds))],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    command_port = int(proc.stdout.readline().split()[1])
    return proc, group, port, command_port


def adapter(decoder: str, *, rate_hz: float = 360.0, seconds: float = 10.0, rt_priority: int = 0) -> dict:
    sys.path.insert(0, str(TESTS))
    from natnet_server import body_map

    from cellguard.runtime.config import BusSettings, ProcessSettings
    from cellguard.runtime.messages import Stamper
    from cellguard.runtime.service import ServiceRuntime
    from cellguard_mocap.main import MocapSettings
    from cellguard_mocap.tracker_backends import make_backend
    from cellguard_mocap.tracker_source import FrameHandler, make_builder

    proc, group, port, command_port = _server(rate_hz, seconds)
    settings = MocapSettings(source="natnet", tracker_host="127.0.0.1", body_map=body_map(), natnet_decoder=decoder,
                             natnet_multicast_address=group, natnet_data_port=port, natnet_command_port=command_port)
    builder, _ = make_builder(settings)
    backend = make_backend(settings)
    costs_ms = []
    try:
        backend.connect()
        with ServiceRuntime("mocap", BusSettings(cell="bench-mocap"), settings, source_id="mocap/bench",
                            process=ProcessSettings(rt_priority=rt_priority), install_signals=False) as rt:
            handler = FrameHandler(rt, settings, builder, rt.publisher("human"), Stamper("mocap/bench"))

            def sink(frame):
                done = handler(frame)
                if done:
                    costs_ms.append((done - frame.receive_ns) * 1e-6)
            backend.set_sink(sink)
            time.sleep(seconds + 0.5)
            backend.set_sink(None)
    finally:
        backend.close()
        proc.stdin.close()
        proc.wait(10)
    out = _stats_ms(costs_ms[int(rate_hz * 0.5):])     # the first half second warms up
    out["frames_expected"] = int(rate_hz * (seconds - 0.5))
    out["rate_hz"] = rate_hz
    out["rt_priority"] = rt_priority
    return out


RT_PRIORITY = 10                     # deploy/systemd's --rt-priority for the loop's services


def adapter_rt(decoder: str, *, seconds: float) -> dict:
    """``adapter`` at SCHED_FIFO RT_PRIORITY, in a process of its own (the priority stays with
    the process that set it)."""
    import os

    if os.geteuid() != 0:
        return {"skipped": "SCHED_FIFO needs root (or CAP_SYS_NICE) here"}
    proc = subprocess.run([sys.executable, "-m", "bench.bench_mocap", "--adapter-only", decoder,
                           "--seconds", str(seconds), "--rt-priority", str(RT_PRIORITY)],
                          capture_output=True, text=True, cwd=str(REPO), timeout=seconds + 120)
    if proc.returncode != 0:
        return {"skipped": f"the adapter run exited {proc.returncode}: {proc.stderr[-500:]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def natnet_decode_cpu_ms(n: int = 2000) -> float:
    """CPU time of the natnet package's own decode of one 24-body frame (before its callback)."""
    sys.path.insert(0, str(TESTS))
    from natnet.data_frame import DataFrame
    from natnet.packet_buffer import PacketBuffer
    from natnet.version import Version
    from natnet_server import frame_of_data, scene_bodies

    pkt = frame_of_data(5, scene_bodies(0.1), 0.1)
    version = Version(4, 1, 0, 0)
    t = time.process_time()
    for _ in range(n):
        buf = PacketBuffer(pkt)
        buf.read_uint16()
        buf.read_uint16()
        DataFrame.read_from_buffer(buf, version)
    return (time.process_time() - t) / n * 1e3


def _body_template():
    sys.path.insert(0, str(TESTS))
    from natnet_server import POINT_OFFSETS_M

    return {k: np.array(v) for k, v in POINT_OFFSETS_M.items()}


def distance(cycles: int = 2000, seed: int = 11) -> dict:
    from bench.bench_distance import _cycles
    from cellguard.core.body import HIP_CENTRE, SEGMENTS, DEFAULT_RADII_M, segment_kind
    from cellguard.core.robot_model import load_robot_model
    from cellguard.core.workspace import HumanSegment, Workspace

    if not REFERENCE_URDF.exists():
        return {"skipped": f"reference CAD not found at {REFERENCE_URDF}"}
    model = load_robot_model(REFERENCE_URDF, geometry_source="visual", mesh_mode="reduced")
    ws = Workspace(model)
    cad_free = Workspace(load_robot_model())
    arm_cycles = _cycles(cycles * 3, seed, ws, model.chain, cad_free)
    template = _body_template()
    rows = []
    rejected = 0
    for q, arm in arm_cycles:
        if len(rows) == cycles:
            break
        # a whole body whose right wrist is the arm's wrist (translation only), and a second
        # person 0.8 m further out, away from the robot's base axis
        shift = np.asarray(arm[0].b) - template["right_wrist"]
        away = np.asarray(arm[0].b)[:2]
        away = np.append(away / (np.linalg.norm(away) or 1.0) * 0.8, 0.0)
        segs = []
        for person, offset in (("p1", shift), ("p2", shift + away)):
            pts = {k: v + offset for k, v in template.items()}
            pts[HIP_CENTRE] = (pts["left_hip"] + pts["right_hip"]) / 2
            for name, (a, b) in SEGMENTS.items():
                segs.append(HumanSegment(f"{person}/{name}", pts[a], pts[b], DEFAULT_RADII_M[segment_kind(name)]))
        if cad_free.min_distance(q, segs).penetrating:      # a body inside the robot: not a cycle to time
            rejected += 1
            continue
        rows.append((q, arm, segs))
    for q, arm, segs in rows[:50]:                       # compile and warm
        ws.min_distance(q, segs)
        ws.min_distance(q, arm)
    t_body, t_arm = [], []
    for q, arm, segs in rows:
        t0 = time.perf_counter_ns()
        ws.min_distance(q, segs)
        t1 = time.perf_counter_ns()
        ws.min_distance(q, arm)
        t2 = time.perf_counter_ns()
        t_body.append((t1 - t0) * 1e-6)
        t_arm.append((t2 - t1) * 1e-6)
    return {"two_people_9_segments": _stats_ms(t_body), "single_arm_2_segments": _stats_ms(t_arm),
            "model": "reference visual CAD, reduced (mesh_mode reduced)", "cycles": len(rows),
            "rejected_penetrating": rejected}


def loop(*, rate_hz: float = 360.0, seconds: float = 20.0) -> dict:
    """The whole cell with NatNet in; the report's latency from our receive and from the tracker."""
    import socket
    import tempfile

    sys.path.insert(0, str(TESTS))
    from natnet_server import body_map

    from cellguard.tools.report import compute_report

    proc, group, port, command_port = _server(rate_hz, seconds + 60)
    with tempfile.TemporaryDirectory(prefix="bench-mocap-loop-") as tmp:
        cfg = Path(tmp) / "cell.json5"
        cfg.write_text(json.dumps({"mocap": {"source": "natnet", "tracker_host": "127.0.0.1", "body_map": body_map(),
                                             "natnet_multicast_address": group, "natnet_data_port": port,
                                             "natnet_command_port": command_port}}))
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            listen = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        try:
            run_cell = subprocess.run([str(Path(sys.executable).parent / "cellguard"), "up", "--duration", str(seconds),
                                       "--out", str(Path(tmp) / "run"), "-c", str(cfg), "-l", listen, "--no-rerun"],
                                      capture_output=True, text=True, timeout=seconds + 180)
        finally:
            proc.stdin.close()
            proc.wait(10)
        if run_cell.returncode != 0:
            raise RuntimeError(f"cellguard up failed ({run_cell.returncode}): {run_cell.stderr[-2000:]}")
        r = compute_report(str(Path(tmp) / "run" / "recording.mcap"))
    keep = ("n", "mean", "p50", "p99", "p99_99", "max")
    return {"rate_hz": rate_hz, "seconds": seconds,
            "latency_ms": {k: r["latency_ms"].get(k) for k in keep},
            "latency_from_tracker_ms": {k: r["latency_from_tracker_ms"].get(k) for k in keep},
            "latency_definition": r["latency_definition"],
            "latency_from_tracker_definition": r["latency_from_tracker_definition"]}


def run(out_dir: str | Path = RESULTS_DIR, *, seconds: float = 10.0, cycles: int = 2000,
        parts=("adapter", "distance", "loop")) -> dict:
    import platform

    report = {"machine": {"python": platform.python_version(), "cpus": __import__("os").cpu_count()},
              "date": time.strftime("%Y-%m-%d"), "targets_ms": {"adapter_p99": TARGET_ADAPTER_P99_MS,
                                                               "distance_p99": TARGET_DISTANCE_P99_MS}}
    out = Path(out_dir) / "mocap.json"

    def save():                                   # after each part: a long part cut short keeps the rest
        met = {f"adapter_{d}_p99": r.get("p99", 1e9) <= TARGET_ADAPTER_P99_MS
               for d, r in report.get("adapter_ms", {}).items()}
        met.update({f"adapter_rt_{d}_p99": r.get("p99", 1e9) <= TARGET_ADAPTER_P99_MS
                    for d, r in report.get("adapter_rt_ms", {}).items() if "skipped" not in r})
        if "two_people_9_segments" in report.get("distance_ms", {}):
            met["distance_p99"] = report["distance_ms"]["two_people_9_segments"]["p99"] <= TARGET_DISTANCE_P99_MS
        report["targets_met"] = met
        out.write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")

    if "adapter" in parts:
        report["adapter_ms"] = {d: adapter(d, seconds=seconds) for d in ("natnet", "motioncapture")}
        report["adapter_rt_ms"] = {d: adapter_rt(d, seconds=seconds) for d in ("natnet", "motioncapture")}
        report["natnet_package_decode_cpu_ms_per_frame"] = natnet_decode_cpu_ms()
        save()
    if "distance" in parts:
        report["distance_ms"] = distance(cycles)
        save()
    if "loop" in parts:
        report["loop"] = loop(seconds=max(seconds, 20.0))
        save()
    print(json.dumps(report, indent=2, sort_keys=True))
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--parts", default="adapter,distance,loop", help="adapter, distance, loop (comma-separated)")
    ap.add_argument("--adapter-only", metavar="DECODER", help="only the adapter with this decoder, its JSON on stdout")
    ap.add_argument("--rt-priority", type=int, default=0, help="with --adapter-only: SCHED_FIFO at this priority")
    args = ap.parse_args(argv)
    if args.adapter_only:
        print(json.dumps(adapter(args.adapter_only, seconds=args.seconds, rt_priority=args.rt_priority)))
        return 0
    run(seconds=args.seconds, cycles=args.cycles, parts=tuple(args.parts.split(",")))
    return 0


if __name__ == "__main__":
    sys.exit(main())

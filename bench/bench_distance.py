"""Distance query cost and accuracy: one cycle = the robot's 7 bodies vs 2 human segments.

Modes (same random cycles for all; human forearm + hand with the elbow 5..35 cm from a CAD
vertex, pointing anywhere, not touching the capsule model: an arm near the robot):

- ``default``: the project IRB-120 model (enclosing capsules, closed form, numba).
- ``reduced``: the reference URDF's CAD (visual meshes) simplified with a proven
  deviation bound (default 0.75 mm), fcl BVH, broad-phase culling, deviation subtracted.
- ``cad``: the full CAD with our method (fcl BVH + culling), also the accuracy reference.
- ``paper``: the paper's approach — full CAD meshes, no reduction, no culling: fcl
  distance from every link mesh to each human *cylinder* (GJK), every cycle.

Reported: median / p99 per cycle (µs), speed-up ratios vs ``paper``, and errors vs the full
CAD: the reduced model must never report more than the CAD distance and at most 1 mm less;
for the default model, how conservative the capsules are (CAD minus capsule distance).
Targets: reduced p99 <= 300 µs, default p99 <= 100 µs.

    python -m bench.bench_distance [--cycles 2000] [--paper-cycles 200]

Writes bench/results/distance.json (or ``out_dir/distance.json`` from ``run(out_dir)``).
Needs the reference support package at ``<repo>/../shared/reference/abb_irb120_support``
for the CAD modes; without it only ``default`` is measured.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from cellguard.core.robot_model import load_robot_model
from cellguard.core.workspace import HumanSegment, Workspace

REPO = Path(__file__).resolve().parent.parent
RESULTS_DIR = Path(__file__).resolve().parent / "results"
REFERENCE_URDF = REPO.parent / "shared" / "reference" / "abb_irb120_support" / "irb120_3_58.urdf"
TARGET_P99_US = {"default": 100.0, "reduced": 300.0}


def _cycles(n: int, seed: int, cad_ws: Workspace | None, chain, free_ws: Workspace | None = None):
    """Random (q, [forearm, hand]) cycles with the arm near the robot surface (and, with
    ``free_ws``, not touching that model: an arm approaching, not inside, the robot)."""
    rng = np.random.default_rng(seed)
    out = []
    verts = None
    if cad_ws is not None:
        verts = [(cad_ws._chain.link_index(p.link), np.asarray(p.points_in_link())) for p in cad_ws.model.primitives]
    while len(out) < n:
        q = rng.uniform(chain.lower_rad, chain.upper_rad)
        poses = chain.link_poses(q)
        if verts is not None:
            li, pts = verts[rng.integers(len(verts))]
            p = pts[rng.integers(len(pts))]
            anchor = poses[li, :3, :3] @ p + poses[li, :3, 3]
        else:
            anchor = poses[chain.link_index("link_5"), :3, 3]
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        elbow = anchor + d * rng.uniform(0.05, 0.35)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        wrist = elbow + u * 0.26
        u2 = u + rng.normal(size=3) * 0.3
        hand = wrist + u2 / np.linalg.norm(u2) * 0.19
        segs = [HumanSegment("forearm", elbow, wrist, 0.045), HumanSegment("hand", wrist, hand, 0.05)]
        if free_ws is not None and free_ws.min_distance(q, segs).penetrating:
            continue
        out.append((q, segs))
    return out


def _time_mode(ws: Workspace, cycles, repeats: int = 1):
    """Per-cycle wall time (µs) and results (first repeat)."""
    times = []
    results = []
    for _ in range(2):  # warm-up (numba compile, caches)
        ws.min_distance(cycles[0][0], cycles[0][1])
    for r in range(repeats):
        for q, segs in cycles:
            t0 = time.perf_counter()
            res = ws.min_distance(q, segs)
            times.append((time.perf_counter() - t0) * 1e6)
            if r == 0:
                results.append(res.distance_m)
    return np.array(times), np.array(results)


class PaperBaseline:
    """Full CAD, no reduction, no culling: fcl distance of every link mesh to each human
    cylinder, every cycle (as OpenRAVE + PQP with the paper's cylinders would)."""

    def __init__(self, cad_ws: Workspace) -> None:
        import fcl

        self.fcl = fcl
        self.chain = cad_ws._chain
        self.bodies = cad_ws._fcl_bodies
        self.req = fcl.DistanceRequest()

    def min_distance(self, q, segs):
        fcl = self.fcl
        poses = self.chain.link_poses(q)
        humans = []
        from cellguard.core.geometry import z_axis_frame

        for s in segs:
            f = z_axis_frame(s.a, s.b)
            humans.append(fcl.CollisionObject(fcl.Cylinder(s.radius_m, s.length_m), fcl.Transform(f[:3, :3], f[:3, 3])))
        best = np.inf
        for body in self.bodies:
            t = poses[body.link_index] @ body.link_from_geometry
            body.obj.setTransform(fcl.Transform(t[:3, :3], t[:3, 3]))
            for h in humans:
                best = min(best, fcl.distance(body.obj, h, self.req, fcl.DistanceResult()))
        return max(best, 0.0)


def _stats(times_us: np.ndarray) -> dict:
    return {
        "median_us": round(float(np.median(times_us)), 2),
        "p99_us": round(float(np.percentile(times_us, 99)), 2),
        "mean_us": round(float(np.mean(times_us)), 2),
        "max_us": round(float(np.max(times_us)), 2),
        "n": int(len(times_us)),
    }


def run(out_dir: str | Path = RESULTS_DIR, *, cycles: int = 2000, paper_cycles: int = 200, seed: int = 7) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    default_ws = Workspace(load_robot_model())
    have_ref = REFERENCE_URDF.is_file()
    cad_ws = reduced_ws = None
    report: dict = {
        "what": "one cycle = robot (7 bodies) vs 2 human segments (forearm, hand); wall time per cycle incl. FK",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "machine": platform.machine()},
        "targets_p99_us": TARGET_P99_US,
        "modes": {},
    }
    if have_ref:
        cad_ws = Workspace(load_robot_model(REFERENCE_URDF, geometry_source="visual"))
        t0 = time.perf_counter()
        reduced_model = load_robot_model(REFERENCE_URDF, geometry_source="visual", mesh_mode="reduced")
        report["reduced_load_s"] = round(time.perf_counter() - t0, 2)
        reduced_ws = Workspace(reduced_model)
        report["faces"] = {
            body: {"before": b, "after": a} for body, (b, a) in reduced_model.face_counts().items()
        }
        report["faces_total"] = {
            "before": sum(b for b, _ in reduced_model.face_counts().values()),
            "after": sum(a for _, a in reduced_model.face_counts().values()),
        }
        report["reduction_bounds_mm"] = {
            p.body: {"subtracted": round(p.deviation_m * 1e3, 4), "error_bound": round(p.error_bound_m * 1e3, 4)}
            for p in reduced_model.primitives
        }
    chain = default_ws._chain
    cyc = _cycles(cycles, seed, cad_ws, chain, free_ws=default_ws)

    t_def, d_def = _time_mode(default_ws, cyc)
    report["modes"]["default"] = _stats(t_def)
    if have_ref:
        t_cad, d_cad = _time_mode(cad_ws, cyc)
        t_red, d_red = _time_mode(reduced_ws, cyc)
        paper = PaperBaseline(cad_ws)
        pc = cyc[:paper_cycles]
        t_pap = []
        d_pap = []
        for q, segs in pc:
            t0 = time.perf_counter()
            d_pap.append(paper.min_distance(q, segs))
            t_pap.append((time.perf_counter() - t0) * 1e6)
        t_pap = np.array(t_pap)
        report["modes"]["reduced"] = _stats(t_red)
        report["modes"]["cad"] = _stats(t_cad)
        report["modes"]["paper"] = _stats(t_pap)
        for m, t in (("default", t_def), ("reduced", t_red), ("cad", t_cad)):
            report["modes"][m]["speedup_vs_paper_median"] = round(float(np.median(t_pap) / np.median(t)), 1)
            report["modes"][m]["speedup_vs_paper_p99"] = round(float(np.percentile(t_pap, 99) / np.percentile(t, 99)), 1)
        pos = d_cad > 0
        red_err = d_cad - d_red  # >= 0 required (never above the CAD distance)
        report["accuracy_vs_full_cad_mm"] = {
            "reduced": {
                "max_too_small": round(float(red_err.max()) * 1e3, 4),
                "mean_too_small": round(float(red_err.mean()) * 1e3, 4),
                "max_too_large": round(float(max(0.0, -red_err.min())) * 1e3, 6),
                "within_1mm": bool(red_err.max() <= 1e-3 and red_err.min() >= -1e-9),
            },
            "default_capsules_conservativeness": {
                "mean": round(float((d_cad - d_def)[pos].mean()) * 1e3, 2),
                "median": round(float(np.median((d_cad - d_def)[pos])) * 1e3, 2),
                "p95": round(float(np.percentile((d_cad - d_def)[pos], 95)) * 1e3, 2),
                "max": round(float((d_cad - d_def)[pos].max()) * 1e3, 2),
                "min": round(float((d_cad - d_def)[pos].min()) * 1e3, 2),
                "never_above_cad": bool(np.all(d_def <= d_cad + 1e-9)),
                "n_cycles": int(pos.sum()),
            },
            "paper_cylinders_vs_our_capsules_mean": round(float((np.array(d_pap) - d_cad[:paper_cycles]).mean()) * 1e3, 3),
        }
        red = report["modes"]["reduced"]
        report["meets_targets"] = {
            "default_p99": report["modes"]["default"]["p99_us"] <= TARGET_P99_US["default"],
            "reduced_p99": red["p99_us"] <= TARGET_P99_US["reduced"],
            "reduced_error_le_1mm": report["accuracy_vs_full_cad_mm"]["reduced"]["within_1mm"],
        }
    else:
        report["note"] = f"reference package not found at {REFERENCE_URDF.parent}: CAD modes skipped"
        report["meets_targets"] = {"default_p99": report["modes"]["default"]["p99_us"] <= TARGET_P99_US["default"]}
    (out_dir / "distance.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--paper-cycles", type=int, default=200)
    ap.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)
    report = run(args.out_dir, cycles=args.cycles, paper_cycles=args.paper_cycles)
    print(json.dumps({k: report[k] for k in ("modes", "meets_targets") if k in report}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

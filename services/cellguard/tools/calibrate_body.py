"""``cellguard calibrate-body RECORDING.csv``: one person's segment lengths and radii.

CSV header ``time_s`` and ``<point>_x,<point>_y,<point>_z`` for any of the body points of
``cellguard.core.body`` (``right_elbow_x, ...``; metres, any frame; an empty cell or ``nan`` is a
point not seen in that frame). For every segment whose two points are present: length = the
median over frames of the point distance, jitter = 1.4826 MAD. Markers give no girth, so the
radius is the anthropometric table's (``cellguard.core.body.DEFAULT_RADII_M``, a 95th-percentile
adult) scaled by this person's length over the table's length, plus a marker margin and 3
sigma of jitter, and never below ``--min-radius-fraction`` (0.8) of the table's radius. Prints
JSON whose ``radii_m`` object is the mocap setting ``radii_m`` (or a person's
``body_map.<person>.radii_m``). Exit 1 with the reason when the recording is unusable.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from cellguard.core.body import BODY_POINTS, DEFAULT_RADII_M, HIP_CENTRE, REACH_LENGTHS_M, SEGMENTS, segment_kind
from cellguard.tools.calibration import CalibrationError, read_csv_columns

TORSO_REFERENCE_POINTS = ("neck", "left_hip", "right_hip")


def _header(path: Path) -> list[str]:
    try:
        with path.open(newline="") as fh:
            return [h.strip() for h in fh.readline().split(",")]
    except OSError as exc:
        raise CalibrationError("recording", f"cannot open {path}: {exc.strerror}") from None


def calibrate_body(points: dict[str, np.ndarray], *, min_frames: int = 10, marker_margin_m: float = 0.01,
                   min_radius_fraction: float = 0.8) -> dict:
    """points: {point: (n, 3) metres, NaN where unseen} -> {"segments": {...}, "radii_m": {...}}."""
    pts = dict(points)
    hips = [pts[h] for h in ("left_hip", "right_hip") if h in pts]
    if hips:
        pts[HIP_CENTRE] = np.nanmean(np.stack(hips), axis=0) if len(hips) > 1 else hips[0]
    segments, radii = {}, {}
    for name, (a, b) in SEGMENTS.items():
        if a not in pts or b not in pts:
            continue
        d = np.linalg.norm(pts[b] - pts[a], axis=1)
        d = d[np.isfinite(d)]
        if len(d) < min_frames:
            raise CalibrationError(name, f"only {len(d)} frames with both {a} and {b}; need at least {min_frames}")
        med = float(np.median(d))
        jitter = 1.4826 * float(np.median(np.abs(d - med)))
        kind = segment_kind(name)
        ref_len = REACH_LENGTHS_M[kind]
        if not 0.2 * ref_len <= med <= 2.0 * ref_len:
            raise CalibrationError(name, f"length {med:.3f} m is not a human {kind} ({0.2 * ref_len:.2f}.."
                                         f"{2.0 * ref_len:.2f} m): check the point columns")
        table_r = DEFAULT_RADII_M[kind]
        r = max(table_r * med / ref_len, min_radius_fraction * table_r) + marker_margin_m + 3 * jitter
        segments[name] = {"length_m": med, "length_jitter_m": jitter, "radius_m": r, "table_radius_m": table_r,
                          "n_frames": int(len(d))}
        radii[name] = round(r, 4)
    if not segments:
        raise CalibrationError("recording", "no segment has both of its points: columns name body points as "
                                            f"<point>_x,_y,_z with points from {', '.join(BODY_POINTS)}")
    return {"segments": segments, "radii_m": radii}


def main(argv=None, stdout=sys.stdout, stderr=sys.stderr) -> int:
    ap = argparse.ArgumentParser(prog="cellguard calibrate-body", description=__doc__.splitlines()[0])
    ap.add_argument("recording", type=Path, help="CSV: time_s and <point>_x,<point>_y,<point>_z columns")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    ap.add_argument("--marker-margin-m", type=float, default=0.01)
    ap.add_argument("--min-radius-fraction", type=float, default=0.8)
    ap.add_argument("--min-frames", type=int, default=10)
    args = ap.parse_args(argv)
    try:
        header = _header(args.recording)
        present = [p for p in BODY_POINTS if all(f"{p}_{c}" in header for c in "xyz")]
        if not present:
            raise CalibrationError("recording", f"no body point columns in {args.recording}; header has: "
                                                f"{', '.join(header)}")
        cols = [f"{p}_{c}" for p in present for c in "xyz"]
        table = read_csv_columns(args.recording, cols)
        points = {p: table[:, 3 * i:3 * i + 3] for i, p in enumerate(present)}
        out = calibrate_body(points, min_frames=args.min_frames, marker_margin_m=args.marker_margin_m,
                             min_radius_fraction=args.min_radius_fraction)
    except CalibrationError as exc:
        print(f"calibrate-body: {exc}", file=stderr)
        return 1
    text = json.dumps(out, indent=2, sort_keys=True)
    print(text, file=stdout)
    if args.out:
        args.out.write_text(text + "\n")
    return 0

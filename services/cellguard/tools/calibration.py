"""Calibration: a person's arm segments from a short marker recording, and the rigid
transform from the motion-capture frame to the robot base frame.

``cellguard calibrate-arm RECORDING.csv`` (``main_calibrate_arm``)
    CSV header ``time_s,elbow_x,elbow_y,elbow_z,wrist_x,wrist_y,wrist_z,hand_x,hand_y,hand_z``
    (metres, any frame). Segment length = median over frames of the marker distance;
    its jitter (1.4826 * MAD) is reported. Radii that enclose the limb: markers give no
    girth, so the radius is an anthropometric fraction of the segment length (forearm
    0.19 L, hand 0.27 L: a 0.26 m forearm gets 49 mm, a 0.19 m hand 51 mm, covering the
    95th-percentile adult forearm girth and half hand breadth) plus a margin for marker
    placement and 3 sigma of jitter; both can be overridden. Prints JSON.

``cellguard calibrate-frame PAIRS.csv`` (``main_calibrate_frame``)
    CSV header ``mocap_x,mocap_y,mocap_z,base_x,base_y,base_z``: the same physical points
    measured in both frames (e.g. a marker on the flange at several robot poses, base
    coordinates from forward kinematics). Least-squares rigid fit (Kabsch/Umeyama, no
    scale) ``p_base = R p_mocap + t``; prints ``base_from_mocap`` (4x4), RMS and max
    residual. Refuses (exit 1, message on stderr, nothing on stdout) when the RMS
    residual exceeds ``--max-rms-m`` (default 2 mm), any residual exceeds
    ``--max-residual-m`` (default 5 mm), or the points are too few or collinear.

Human model
    ``SegmentSpec`` describes a body segment between two markers (both arms, upper arm,
    torso, head: any marker pair); ``segments_from_markers`` turns one frame of markers into
    ``HumanSegment`` capsules in the robot base frame.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from cellguard.core.geometry import InvalidInput
from cellguard.core.workspace import HumanSegment

__all__ = [
    "ARM_COLUMNS",
    "FRAME_COLUMNS",
    "CalibrationError",
    "SegmentCalibration",
    "ArmCalibration",
    "FrameCalibration",
    "SegmentSpec",
    "DEFAULT_ARM_SEGMENTS",
    "calibrate_arm",
    "fit_rigid_transform",
    "calibrate_frame",
    "segments_from_markers",
    "read_csv_columns",
    "main_calibrate_arm",
    "main_calibrate_frame",
]

ARM_COLUMNS = ("time_s", "elbow_x", "elbow_y", "elbow_z", "wrist_x", "wrist_y", "wrist_z", "hand_x", "hand_y", "hand_z")
FRAME_COLUMNS = ("mocap_x", "mocap_y", "mocap_z", "base_x", "base_y", "base_z")
FOREARM_RADIUS_PER_LENGTH = 0.19
HAND_RADIUS_PER_LENGTH = 0.27


class CalibrationError(ValueError):
    """Calibration input is unusable or the result is refused. ``field`` names the cause."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


@dataclass(frozen=True)
class SegmentCalibration:
    """One calibrated segment: length and enclosing radius, metres."""

    name: str
    length_m: float
    length_jitter_m: float
    radius_m: float


@dataclass(frozen=True)
class ArmCalibration:
    forearm: SegmentCalibration
    hand: SegmentCalibration
    n_frames: int
    n_rejected: int
    duration_s: float

    def to_dict(self) -> dict:
        return {
            "forearm": asdict(self.forearm),
            "hand": asdict(self.hand),
            "n_frames": self.n_frames,
            "n_rejected": self.n_rejected,
            "duration_s": self.duration_s,
        }


@dataclass(frozen=True)
class FrameCalibration:
    """``base_from_mocap`` (4, 4) and the fit residuals (metres)."""

    base_from_mocap: np.ndarray
    rms_m: float
    max_m: float
    n_pairs: int
    residuals_m: np.ndarray

    def to_dict(self) -> dict:
        return {
            "base_from_mocap": np.asarray(self.base_from_mocap).round(9).tolist(),
            "rms_m": self.rms_m,
            "max_m": self.max_m,
            "n_pairs": self.n_pairs,
        }


@dataclass(frozen=True)
class SegmentSpec:
    """A human body segment between two markers.

    Attributes:
        name: reported segment name, e.g. "right_forearm".
        from_marker, to_marker: marker names (keys of the marker mapping).
        radius_m: enclosing radius, metres.
        shape: "capsule" or "cylinder".
        extend_m: length added beyond ``to_marker`` along the segment (e.g. when the hand
            marker sits on the back of the hand rather than at the fingertips).
    """

    name: str
    from_marker: str
    to_marker: str
    radius_m: float
    shape: str = "capsule"
    extend_m: float = 0.0


DEFAULT_ARM_SEGMENTS = (
    SegmentSpec("forearm", "elbow", "wrist", 0.05),
    SegmentSpec("hand", "wrist", "hand", 0.055),
)


def segments_from_markers(
    markers_in_base: Mapping[str, Sequence[float]], specs: Sequence[SegmentSpec] = DEFAULT_ARM_SEGMENTS
) -> list[HumanSegment]:
    """Human segments (base frame) for one frame of markers (each (3,), metres, base frame).

    Raises:
        InvalidInput: a marker a spec needs is missing (lists the markers present), or a
            segment is degenerate / non-finite (field names the segment).
    """
    out = []
    for spec in specs:
        for m in (spec.from_marker, spec.to_marker):
            if m not in markers_in_base:
                raise InvalidInput(
                    f"markers.{m}", f"needed by segment {spec.name!r}; present: {', '.join(sorted(markers_in_base))}"
                )
        a = np.asarray(markers_in_base[spec.from_marker], dtype=float)
        b = np.asarray(markers_in_base[spec.to_marker], dtype=float)
        if spec.extend_m:
            d = b - a
            n = float(np.linalg.norm(d))
            if n > 0:
                b = b + d / n * spec.extend_m
        out.append(HumanSegment(spec.name, a, b, spec.radius_m, spec.shape))
    return out


# --------------------------------------------------------------------------- CSV
def read_csv_columns(path: str | Path, columns: Sequence[str]) -> np.ndarray:
    """Read the named numeric columns of a CSV with a header. Shape (n_rows, len(columns)).

    Empty cells and "nan" read as NaN (a missing marker). Raises CalibrationError naming
    the file, the missing column (listing the header found) or the bad row.
    """
    path = Path(path)
    try:
        fh = path.open(newline="")
    except OSError as exc:
        raise CalibrationError("recording", f"cannot open {path}: {exc.strerror}") from None
    with fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise CalibrationError("recording", f"{path} is empty") from None
        missing = [c for c in columns if c not in header]
        if missing:
            raise CalibrationError(missing[0], f"column missing in {path}; header has: {', '.join(header)}; need: {', '.join(columns)}")
        idx = [header.index(c) for c in columns]
        rows = []
        for lineno, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            vals = []
            for c, i in zip(columns, idx):
                cell = row[i].strip() if i < len(row) else ""
                try:
                    vals.append(float(cell) if cell else math.nan)
                except ValueError:
                    raise CalibrationError(c, f"{path} line {lineno}: not a number: {cell!r}") from None
            rows.append(vals)
    return np.array(rows, dtype=float).reshape(-1, len(columns))


# --------------------------------------------------------------------------- arm
def _robust_length(a: np.ndarray, b: np.ndarray) -> tuple[float, float, np.ndarray]:
    lengths = np.linalg.norm(b - a, axis=1)
    med = float(np.median(lengths))
    mad = float(np.median(np.abs(lengths - med)))
    return med, 1.4826 * mad, lengths


def calibrate_arm(
    table: np.ndarray,
    *,
    min_frames: int = 10,
    marker_margin_m: float = 0.01,
    forearm_radius_m: float | None = None,
    hand_radius_m: float | None = None,
    outlier_sigma: float = 5.0,
) -> ArmCalibration:
    """Segment lengths and enclosing radii from an arm recording.

    Args:
        table: shape (n, 10), columns ``ARM_COLUMNS`` (seconds, metres).
        min_frames: frames with all markers needed.
        marker_margin_m: added to the anthropometric radius (marker placement, skin).
        forearm_radius_m, hand_radius_m: measured radii (override the anthropometric ones).
        outlier_sigma: frames whose lengths deviate more than this many jitter sigmas
            (or 2 cm) from the median are rejected (marker swaps, occlusion artefacts).
    """
    table = np.asarray(table, dtype=float)
    if table.ndim != 2 or table.shape[1] != len(ARM_COLUMNS):
        raise CalibrationError("recording", f"expected {len(ARM_COLUMNS)} columns {', '.join(ARM_COLUMNS)}")
    ok = np.all(np.isfinite(table), axis=1)
    t = table[ok]
    if len(t) < min_frames:
        raise CalibrationError("recording", f"only {len(t)} frames with all markers; need at least {min_frames}")
    elbow, wrist, hand = t[:, 1:4], t[:, 4:7], t[:, 7:10]
    fl, fj, flen = _robust_length(elbow, wrist)
    hl, hj, hlen = _robust_length(wrist, hand)
    keep = (np.abs(flen - fl) <= max(outlier_sigma * fj, 0.02)) & (np.abs(hlen - hl) <= max(outlier_sigma * hj, 0.02))
    if keep.sum() < min_frames:
        raise CalibrationError("recording", f"only {int(keep.sum())} consistent frames; need at least {min_frames}")
    fl, fj, _ = _robust_length(elbow[keep], wrist[keep])
    hl, hj, _ = _robust_length(wrist[keep], hand[keep])
    for name, length in (("forearm", fl), ("hand", hl)):
        if not 0.05 <= length <= 0.6:
            raise CalibrationError(name, f"length {length:.3f} m is not a human {name} (0.05..0.6 m): check marker columns")
    fr = forearm_radius_m if forearm_radius_m is not None else FOREARM_RADIUS_PER_LENGTH * fl + marker_margin_m + 3 * fj
    hr = hand_radius_m if hand_radius_m is not None else HAND_RADIUS_PER_LENGTH * hl + marker_margin_m + 3 * hj
    times = t[keep, 0]
    return ArmCalibration(
        forearm=SegmentCalibration("forearm", fl, fj, float(fr)),
        hand=SegmentCalibration("hand", hl, hj, float(hr)),
        n_frames=int(keep.sum()),
        n_rejected=int(len(table) - keep.sum()),
        duration_s=float(times.max() - times.min()) if len(times) else 0.0,
    )


# --------------------------------------------------------------------------- frame
def fit_rigid_transform(points_in_mocap: np.ndarray, points_in_base: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform (Kabsch): ``base_from_mocap`` shape (4, 4).

    Args:
        points_in_mocap, points_in_base: shape (n, 3), metres, n >= 3, not collinear.

    Raises:
        CalibrationError: too few / collinear points.
    """
    p = np.asarray(points_in_mocap, dtype=float)
    q = np.asarray(points_in_base, dtype=float)
    if p.shape != q.shape or p.ndim != 2 or p.shape[1] != 3:
        raise CalibrationError("pairs", f"expected two (n, 3) point sets, got {p.shape} and {q.shape}")
    if len(p) < 3:
        raise CalibrationError("pairs", f"need at least 3 point pairs, got {len(p)}")
    pc = p.mean(axis=0)
    qc = q.mean(axis=0)
    sv = np.linalg.svd(p - pc, compute_uv=False)
    if sv[1] < 1e-3 * max(sv[0], 1e-12) or sv[1] < 1e-4:
        raise CalibrationError("pairs", "points are (nearly) collinear: the rotation about their line is undetermined")
    h = (p - pc).T @ (q - qc)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, 1.0, d if d != 0 else 1.0]) @ u.T
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = qc - rot @ pc
    return out


def calibrate_frame(
    table: np.ndarray, *, max_rms_m: float = 0.002, max_residual_m: float = 0.005
) -> FrameCalibration:
    """Fit ``base_from_mocap`` from a (n, 6) table (``FRAME_COLUMNS``) and check residuals.

    Raises:
        CalibrationError: unusable pairs, or residuals above the limits (the message gives
            the RMS, the worst pair and the limit).
    """
    table = np.asarray(table, dtype=float)
    ok = np.all(np.isfinite(table), axis=1)
    table = table[ok]
    t = fit_rigid_transform(table[:, 0:3], table[:, 3:6])
    pred = table[:, 0:3] @ t[:3, :3].T + t[:3, 3]
    res = np.linalg.norm(pred - table[:, 3:6], axis=1)
    rms = float(np.sqrt(np.mean(res**2)))
    worst = int(np.argmax(res))
    if rms > max_rms_m:
        raise CalibrationError(
            "residual", f"RMS residual {rms * 1e3:.2f} mm exceeds the limit {max_rms_m * 1e3:.2f} mm (worst pair {worst}: {res[worst] * 1e3:.2f} mm)"
        )
    if res[worst] > max_residual_m:
        raise CalibrationError(
            "residual", f"pair {worst} residual {res[worst] * 1e3:.2f} mm exceeds the limit {max_residual_m * 1e3:.2f} mm (RMS {rms * 1e3:.2f} mm)"
        )
    return FrameCalibration(base_from_mocap=t, rms_m=rms, max_m=float(res[worst]), n_pairs=int(len(table)), residuals_m=res)


# --------------------------------------------------------------------------- CLI
def _write(doc: dict, out: Path | None, stdout) -> None:
    text = json.dumps(doc, indent=2) + "\n"
    if out is not None:
        out.write_text(text)
    stdout.write(text)
    stdout.flush()


def main_calibrate_arm(argv=None, stdout=sys.stdout, stderr=sys.stderr) -> int:
    """``cellguard calibrate-arm RECORDING``: prints the arm calibration as JSON. Exit 0/1."""
    ap = argparse.ArgumentParser(prog="cellguard calibrate-arm", description="Arm segment lengths and radii from a recording.")
    ap.add_argument("recording", type=Path, help="CSV with columns " + ",".join(ARM_COLUMNS))
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    ap.add_argument("--marker-margin-m", type=float, default=0.01, help="added to anthropometric radii (metres)")
    ap.add_argument("--forearm-radius-m", type=float, default=None, help="measured forearm radius (metres)")
    ap.add_argument("--hand-radius-m", type=float, default=None, help="measured hand radius (metres)")
    ap.add_argument("--min-frames", type=int, default=10)
    args = ap.parse_args(argv)
    try:
        table = read_csv_columns(args.recording, ARM_COLUMNS)
        cal = calibrate_arm(
            table,
            min_frames=args.min_frames,
            marker_margin_m=args.marker_margin_m,
            forearm_radius_m=args.forearm_radius_m,
            hand_radius_m=args.hand_radius_m,
        )
    except CalibrationError as exc:
        print(f"calibrate-arm: {exc}", file=stderr)
        return 1
    _write(cal.to_dict(), args.out, stdout)
    return 0


def main_calibrate_frame(argv=None, stdout=sys.stdout, stderr=sys.stderr) -> int:
    """``cellguard calibrate-frame PAIRS.csv``: prints base_from_mocap as JSON; exit 1 if refused."""
    ap = argparse.ArgumentParser(prog="cellguard calibrate-frame", description="base_from_mocap from point pairs (Kabsch).")
    ap.add_argument("pairs", type=Path, help="CSV with columns " + ",".join(FRAME_COLUMNS))
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    ap.add_argument("--max-rms-m", type=float, default=0.002, help="refuse above this RMS residual (metres)")
    ap.add_argument("--max-residual-m", type=float, default=0.005, help="refuse if any pair is off by more (metres)")
    args = ap.parse_args(argv)
    try:
        table = read_csv_columns(args.pairs, FRAME_COLUMNS)
        cal = calibrate_frame(table, max_rms_m=args.max_rms_m, max_residual_m=args.max_residual_m)
    except CalibrationError as exc:
        print(f"calibrate-frame: refused: {exc}", file=stderr)
        return 1
    _write(cal.to_dict(), args.out, stdout)
    return 0

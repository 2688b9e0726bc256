"""Arm and frame calibration on synthetic data with noise (fixed seeds)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellguard.tools.calibration import (
    ARM_COLUMNS,
    FRAME_COLUMNS,
    CalibrationError,
    SegmentSpec,
    calibrate_arm,
    calibrate_frame,
    fit_rigid_transform,
    main_calibrate_arm,
    main_calibrate_frame,
    segments_from_markers,
)
from cellguard.core.geometry import InvalidInput


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def synthetic_arm(rng, forearm=0.27, hand=0.19, n=300, noise=0.002):
    """A moving arm: elbow wanders, forearm and hand point in smoothly varying directions."""
    t = np.arange(n) / 100.0
    elbow = np.stack([0.3 + 0.1 * np.sin(t), 0.2 * np.cos(0.7 * t), 0.4 + 0.05 * np.sin(1.3 * t)], axis=1)
    d1 = np.stack([np.cos(t), np.sin(t), 0.3 * np.sin(2 * t)], axis=1)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    d2 = np.stack([np.cos(t + 0.4), np.sin(t + 0.4), 0.2 * np.cos(t)], axis=1)
    d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
    wrist = elbow + forearm * d1
    handp = wrist + hand * d2
    m = np.concatenate([elbow, wrist, handp], axis=1) + rng.normal(size=(n, 9)) * noise
    return np.concatenate([t[:, None], m], axis=1)


def write_csv(path, header, rows):
    with open(path, "w") as fh:
        fh.write(",".join(header) + "\n")
        for r in rows:
            fh.write(",".join("" if not np.isfinite(v) else f"{v:.9f}" for v in r) + "\n")


def test_arm_lengths_recovered_with_noise():
    rng = np.random.default_rng(1)
    table = synthetic_arm(rng, noise=0.002)
    # a few occluded frames and one marker swap
    table[10, 4:7] = np.nan
    table[50, 1:4], table[50, 7:10] = table[50, 7:10].copy(), table[50, 1:4].copy()
    cal = calibrate_arm(table)
    # noise on both markers biases the distance up by ~ sigma^2 / L: well under 1 mm
    assert cal.forearm.length_m == pytest.approx(0.27, abs=1e-3)
    assert cal.hand.length_m == pytest.approx(0.19, abs=1e-3)
    assert 0.001 < cal.forearm.length_jitter_m < 0.006
    assert cal.n_rejected == 2
    # radii enclose a typical limb: at least the anthropometric fraction, plus margin
    assert cal.forearm.radius_m >= 0.19 * 0.27 + 0.01
    assert cal.hand.radius_m >= 0.27 * 0.19 + 0.01
    assert cal.forearm.radius_m < 0.1 and cal.hand.radius_m < 0.1


def test_arm_radius_override():
    rng = np.random.default_rng(2)
    cal = calibrate_arm(synthetic_arm(rng), forearm_radius_m=0.04, hand_radius_m=0.05)
    assert cal.forearm.radius_m == 0.04 and cal.hand.radius_m == 0.05


def test_arm_too_few_frames():
    rng = np.random.default_rng(3)
    table = synthetic_arm(rng, n=20)
    table[:15, 1] = np.nan
    with pytest.raises(CalibrationError) as err:
        calibrate_arm(table)
    assert err.value.field == "recording" and "5 frames" in str(err.value)


def test_arm_cli(tmp_path):
    rng = np.random.default_rng(4)
    path = tmp_path / "rec.csv"
    write_csv(path, ARM_COLUMNS, synthetic_arm(rng))
    out = io.StringIO()
    err = io.StringIO()
    assert main_calibrate_arm([str(path), "--out", str(tmp_path / "arm.json")], stdout=out, stderr=err) == 0
    doc = json.loads(out.getvalue())
    assert doc["forearm"]["length_m"] == pytest.approx(0.27, abs=1e-3)
    assert json.loads((tmp_path / "arm.json").read_text()) == doc


def test_arm_cli_bad_header(tmp_path):
    path = tmp_path / "rec.csv"
    path.write_text("time_s,elbow_x,elbow_y\n0,1,2\n")
    err = io.StringIO()
    assert main_calibrate_arm([str(path)], stdout=io.StringIO(), stderr=err) == 1
    assert "elbow_z" in err.getvalue() and "header has" in err.getvalue()


def test_arm_cli_non_number(tmp_path):
    path = tmp_path / "rec.csv"
    rows = synthetic_arm(np.random.default_rng(5), n=20)
    write_csv(path, ARM_COLUMNS, rows)
    text = path.read_text().splitlines()
    text[3] = text[3].replace(text[3].split(",")[4], "oops", 1)
    path.write_text("\n".join(text) + "\n")
    err = io.StringIO()
    assert main_calibrate_arm([str(path)], stdout=io.StringIO(), stderr=err) == 1
    assert "line 4" in err.getvalue() and "oops" in err.getvalue()


# ---------------------------------------------------------------- frame
def synthetic_pairs(rng, n=12, noise=0.0005):
    rot = random_rotation(rng)
    trans = rng.uniform(-2, 2, size=3)
    base = rng.uniform([-0.5, -0.5, 0.0], [0.5, 0.5, 0.8], size=(n, 3))
    mocap = (base - trans) @ rot  # inverse transform: base = rot @ mocap + trans
    mocap = mocap + rng.normal(size=mocap.shape) * noise
    return rot, trans, np.concatenate([mocap, base], axis=1)


def test_frame_fit_recovers_transform():
    rng = np.random.default_rng(10)
    rot, trans, table = synthetic_pairs(rng)
    cal = calibrate_frame(table)
    np.testing.assert_allclose(cal.base_from_mocap[:3, :3], rot, atol=3e-3)
    np.testing.assert_allclose(cal.base_from_mocap[:3, 3], trans, atol=2e-3)
    assert np.linalg.det(cal.base_from_mocap[:3, :3]) == pytest.approx(1.0)
    assert 0.0003 < cal.rms_m < 0.0015


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_kabsch_exact_without_noise(seed):
    rng = np.random.default_rng(seed)
    rot, trans, table = synthetic_pairs(rng, n=int(rng.integers(3, 20)), noise=0.0)
    t = fit_rigid_transform(table[:, :3], table[:, 3:])
    np.testing.assert_allclose(t[:3, :3], rot, atol=1e-9)
    np.testing.assert_allclose(t[:3, 3], trans, atol=1e-9)


def test_frame_refused_above_limit(tmp_path):
    rng = np.random.default_rng(11)
    _, _, table = synthetic_pairs(rng, noise=0.004)
    path = tmp_path / "pairs.csv"
    write_csv(path, FRAME_COLUMNS, table)
    out, err = io.StringIO(), io.StringIO()
    assert main_calibrate_frame([str(path)], stdout=out, stderr=err) == 1
    assert out.getvalue() == ""
    assert "refused" in err.getvalue() and "RMS residual" in err.getvalue() and "limit" in err.getvalue()
    # the same data passes with a looser limit
    out = io.StringIO()
    assert main_calibrate_frame([str(path), "--max-rms-m", "0.01", "--max-residual-m", "0.03"], stdout=out, stderr=err) == 0
    doc = json.loads(out.getvalue())
    assert np.array(doc["base_from_mocap"]).shape == (4, 4) and doc["n_pairs"] == 12


def test_frame_single_outlier_refused():
    rng = np.random.default_rng(12)
    _, _, table = synthetic_pairs(rng, n=30, noise=0.0002)
    table[7, 3] += 0.02  # one bad pair
    with pytest.raises(CalibrationError) as err:
        calibrate_frame(table, max_rms_m=0.01)
    assert "pair 7" in str(err.value)


def test_frame_degenerate_refused():
    pts = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], dtype=float)
    with pytest.raises(CalibrationError) as err:
        fit_rigid_transform(pts, pts)
    assert "collinear" in str(err.value)
    with pytest.raises(CalibrationError):
        fit_rigid_transform(pts[:2], pts[:2])


# ---------------------------------------------------------------- human model
def test_segments_from_markers_both_arms_and_torso():
    markers = {
        "r_elbow": [0.3, -0.2, 0.4],
        "r_wrist": [0.5, -0.2, 0.4],
        "r_hand": [0.6, -0.2, 0.4],
        "l_elbow": [0.3, 0.2, 0.4],
        "l_wrist": [0.5, 0.2, 0.4],
        "neck": [0.0, 0.0, 0.6],
        "pelvis": [0.0, 0.0, 0.1],
    }
    specs = [
        SegmentSpec("right_forearm", "r_elbow", "r_wrist", 0.05),
        SegmentSpec("right_hand", "r_wrist", "r_hand", 0.055, extend_m=0.05),
        SegmentSpec("left_forearm", "l_elbow", "l_wrist", 0.05, shape="cylinder"),
        SegmentSpec("torso", "pelvis", "neck", 0.18),
    ]
    segs = segments_from_markers(markers, specs)
    assert [s.name for s in segs] == ["right_forearm", "right_hand", "left_forearm", "torso"]
    np.testing.assert_allclose(segs[1].b, [0.65, -0.2, 0.4])
    assert segs[2].shape == "cylinder"
    with pytest.raises(InvalidInput) as err:
        segments_from_markers({"r_elbow": [0, 0, 0]}, specs[:1])
    assert err.value.field == "markers.r_wrist" and "r_elbow" in str(err.value)

"""``cellguard probe``: JSON lines in, JSON lines out, bad lines answered and skipped."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cellguard.tools.probe import main
from cellguard.core.robot_model import load_robot_model
from cellguard.core.workspace import HumanSegment, Workspace

REPO = Path(__file__).resolve().parent.parent
REFERENCE = REPO.parent / "shared" / "reference" / "abb_irb120_support"
REFERENCE_URDF = REFERENCE / "irb120_3_58.urdf"
needs_reference = pytest.mark.skipif(
    not REFERENCE_URDF.is_file(), reason=f"reference IRB-120 support package not found at {REFERENCE}"
)

GOOD = {
    "q": [0.1, 0.2, -0.3, 0.4, 0.5, 0.6],
    "segments": [
        {"name": "forearm", "a": [0.5, 0.2, 0.4], "b": [0.45, 0.35, 0.5], "radius": 0.045},
        {"name": "hand", "a": [0.45, 0.35, 0.5], "b": [0.43, 0.42, 0.52], "radius": 0.055, "shape": "cylinder"},
    ],
}


def run_probe(lines, argv=()):
    stdin = io.StringIO("".join((json.dumps(x) if not isinstance(x, str) else x) + "\n" for x in lines))
    stdout = io.StringIO()
    assert main(list(argv), stdin=stdin, stdout=stdout) == 0
    return [json.loads(x) for x in stdout.getvalue().splitlines()]


def test_good_line_matches_workspace():
    (out,) = run_probe([GOOD])
    ws = Workspace(load_robot_model())
    segs = [HumanSegment.from_dict(s, index=i) for i, s in enumerate(GOOD["segments"])]
    ref = ws.min_distance(np.array(GOOD["q"]), segs)
    assert out["distance_m"] == pytest.approx(ref.distance_m, abs=1e-12)
    assert out["robot_link"] == ref.robot_link and out["human_segment"] == ref.human_segment
    assert len(out["robot_point"]) == 3 and len(out["human_point"]) == 3
    assert out["query_us"] > 0
    assert out["penetrating"] is False


def nan_line():
    return '{"q": [0, NaN, 0, 0, 0, 0], "segments": [{"name": "f", "a": [1, 0, 0], "b": [1, 0.2, 0], "radius": 0.05}]}'


def with_seg(**changes):
    line = json.loads(json.dumps(GOOD))
    line["segments"][0].update(changes)
    return line


@pytest.mark.parametrize(
    "line, field",
    [
        (nan_line(), "q[1]"),
        ({**GOOD, "q": [0, 0, 0, 0, 0]}, "q"),
        ({**GOOD, "q": [0, 0, 2.0, 0, 0, 0]}, "q[2]"),
        ({**GOOD, "q": "zero"}, "q"),
        (with_seg(b=[0.5, 0.2, 0.4]), "segments[0].b"),
        (with_seg(radius=-0.01), "segments[0].radius"),
        (with_seg(shape="cone"), "segments[0].shape"),
        (with_seg(a=[0, 0]), "segments[0].a"),
        ({**GOOD, "model": "fancy"}, "model"),
        ({"segments": GOOD["segments"]}, "q"),
        ({**GOOD, "extra": 1}, "extra"),
        ("{not json", "line"),
        ("[1, 2]", "line"),
    ],
)
def test_bad_lines_are_answered_and_skipped(line, field):
    outs = run_probe([line, GOOD])
    assert len(outs) == 2
    assert "error" in outs[0] and outs[0]["field"] == field, outs[0]
    assert field in outs[0]["error"]
    assert "distance_m" in outs[1]


def test_model_option_lists_valid():
    (out,) = run_probe([{**GOOD, "model": "fancy"}])
    for name in ("default", "cad", "reduced"):
        assert name in out["error"]


def test_missing_mesh_names_link_and_path(tmp_path):
    urdf = tmp_path / "broken.urdf"
    urdf.write_text(
        """<robot name="broken"><link name="base_link"><collision><geometry>
        <mesh filename="package://nowhere_pkg/meshes/base.stl"/></geometry></collision></link></robot>"""
    )
    (out,) = run_probe([{"q": [], "segments": GOOD["segments"], "urdf": str(urdf), "model": "collision"}])
    assert "base_link" in out["error"] and "nowhere_pkg/meshes/base.stl" in out["error"]
    assert str(tmp_path) in out["error"]  # the paths tried are listed


def test_missing_urdf_is_an_error_not_a_crash(tmp_path):
    outs = run_probe([{**GOOD, "urdf": str(tmp_path / "nope.urdf")}, GOOD])
    assert "error" in outs[0] and "nope.urdf" in outs[0]["error"]
    assert "distance_m" in outs[1]


def test_tool_flag_is_included():
    far = {"q": [0] * 6, "segments": [{"name": "h", "a": [0.374 + 0.25, -0.1, 0.63], "b": [0.374 + 0.25, 0.1, 0.63], "radius": 0.02}]}
    (plain,) = run_probe([far])
    (tool,) = run_probe([far], argv=["--tool", json.dumps({"kind": "sphere", "radius_m": 0.05, "xyz_m": [0.15, 0, 0]})])
    assert tool["robot_link"] == "tool"
    assert tool["distance_m"] == pytest.approx(0.25 - 0.15 - 0.05 - 0.02, abs=1e-9)
    assert plain["distance_m"] > tool["distance_m"]


@needs_reference
def test_cad_and_reduced_models_on_reference_urdf():
    lines = [{**GOOD, "urdf": str(REFERENCE_URDF), "model": m} for m in ("cad", "default")]
    cad, default = run_probe(lines)
    assert "error" not in cad and "error" not in default
    # the project capsules enclose the CAD: never farther than the CAD distance
    (capsules,) = run_probe([GOOD])
    assert capsules["distance_m"] <= cad["distance_m"]
    # the reference URDF's own collision hulls are coarse but not wildly off
    assert abs(default["distance_m"] - cad["distance_m"]) < 0.05


def test_process_roundtrip():
    """Whole process: stdin lines in, one line out per line, exit 0 at EOF."""
    lines = json.dumps(GOOD) + "\n" + "garbage\n" + json.dumps(GOOD) + "\n"
    proc = subprocess.run(
        [sys.executable, "-m", "cellguard.tools.probe"], input=lines, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    outs = [json.loads(x) for x in proc.stdout.splitlines()]
    assert len(outs) == 3
    assert "distance_m" in outs[0] and "error" in outs[1] and outs[2]["distance_m"] == outs[0]["distance_m"]

"""The default capsule model encloses the ABB CAD (reference visual meshes), link by link."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yourdfpy

from cellguard.core.robot_model import default_urdf_path, load_robot_model

REPO = Path(__file__).resolve().parent.parent
REFERENCE = REPO.parent / "shared" / "reference" / "abb_irb120_support"
REFERENCE_URDF = REFERENCE / "irb120_3_58.urdf"
pytestmark = pytest.mark.skipif(
    not REFERENCE_URDF.is_file(), reason=f"reference IRB-120 support package not found at {REFERENCE}"
)
LINKS = ("base_link", "link_1", "link_2", "link_3", "link_4", "link_5", "link_6")


def _seg_dist(points, a, b):
    d = b - a
    t = np.clip((points - a) @ d / max(float(d @ d), 1e-300), 0.0, 1.0)
    return np.linalg.norm(points - a - t[:, None] * d, axis=1)


def _reference_visual_meshes_in_link():
    """Visual meshes of the reference URDF, transformed by their visual origins (link frame)."""
    urdf = yourdfpy.URDF.load(str(REFERENCE_URDF), load_meshes=False, build_scene_graph=False)
    out = {}
    for link in urdf.robot.links:
        for vis in link.visuals:
            mesh = trimesh.load(REFERENCE / vis.geometry.mesh.filename, force="mesh")
            origin = np.eye(4) if vis.origin is None else np.asarray(vis.origin)
            mesh.apply_transform(origin)
            out.setdefault(link.name, []).append(mesh)
    return {k: trimesh.util.concatenate(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def meshes():
    return _reference_visual_meshes_in_link()


@pytest.fixture(scope="module")
def model():
    return load_robot_model()


def _slack_m(points, capsules):
    """For each point: max over capsules of (radius - distance to axis). >= 0 means inside."""
    slack = np.full(len(points), -np.inf)
    for p in capsules:
        a, b = p.endpoints_in_link()
        slack = np.maximum(slack, p.radius_m - _seg_dist(points, a, b))
    return slack


@pytest.mark.parametrize("link", LINKS)
def test_every_visual_vertex_inside_link_capsules(meshes, model, link):
    caps = model.primitives_of(link)
    assert caps and all(p.kind == "capsule" for p in caps)
    slack = _slack_m(np.asarray(meshes[link].vertices), caps)
    # every vertex at least ~1 mm (the fit margin, minus rounding) inside
    assert slack.min() >= 0.999e-3, f"{link}: vertex {slack.argmin()} only {slack.min() * 1e3:.3f} mm inside"


@pytest.mark.parametrize("link", LINKS)
def test_surface_samples_inside_link_capsules(meshes, model, link):
    """Whole triangles, not just vertices, are enclosed (dense random surface samples)."""
    pts, _ = trimesh.sample.sample_surface(meshes[link], 50_000, seed=11)
    assert _slack_m(pts, model.primitives_of(link)).min() >= 0.999e-3


def test_sidecar_and_urdf_agree():
    """irb120.urdf writes every capsule as cylinder + two spheres matching collision.json."""
    doc = json.loads((default_urdf_path().parent / "collision.json").read_text())
    urdf = yourdfpy.URDF.load(str(default_urdf_path()), load_meshes=False, build_scene_graph=False)
    by_link = {lk.name: lk for lk in urdf.robot.links}
    for link, caps in doc["links"].items():
        cols = by_link[link].collisions
        assert len(cols) == 3 * len(caps)
        for i, cap in enumerate(caps):
            cyl, sa, sb = cols[3 * i : 3 * i + 3]
            a, b, r = np.array(cap["a"]), np.array(cap["b"]), cap["radius_m"]
            assert cyl.geometry.cylinder.radius == pytest.approx(r, abs=1e-6)
            assert cyl.geometry.cylinder.length == pytest.approx(np.linalg.norm(b - a), abs=1e-6)
            np.testing.assert_allclose(cyl.origin[:3, 3], (a + b) / 2, atol=1e-6)
            np.testing.assert_allclose(cyl.origin[:3, 2] * np.linalg.norm(b - a), b - a, atol=1e-6)
            np.testing.assert_allclose(sa.origin[:3, 3], a, atol=1e-6)
            np.testing.assert_allclose(sb.origin[:3, 3], b, atol=1e-6)
            assert sa.geometry.sphere.radius == pytest.approx(r, abs=1e-6)


def test_capsules_are_tight(meshes, model):
    """No inflated radius: some CAD vertex lies within margin + 0.5 mm of each capsule surface."""
    for link in LINKS:
        verts = np.asarray(meshes[link].vertices)
        for p in model.primitives_of(link):
            a, b = p.endpoints_in_link()
            gap_m = p.radius_m - float(_seg_dist(verts, a, b).max())
            assert gap_m < 1.5e-3, f"{link}/{p.name}: radius {gap_m * 1e3:.2f} mm larger than needed"

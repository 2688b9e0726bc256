"""Mesh reduction with proven deviation bounds: bounds checked independently (trimesh),
distance guarantee on the reference CAD, cache behaviour, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from cellguard.core.geometry import InvalidInput, MeshNotFound
from cellguard.core.mesh_reduction import PointToMesh, reduce_mesh
from cellguard.core.robot_model import load_robot_model
from cellguard.core.workspace import HumanSegment, Workspace

REPO = Path(__file__).resolve().parent.parent
REFERENCE = REPO.parent / "shared" / "reference" / "abb_irb120_support"
REFERENCE_URDF = REFERENCE / "irb120_3_58.urdf"
needs_reference = pytest.mark.skipif(
    not REFERENCE_URDF.is_file(), reason=f"reference IRB-120 support package not found at {REFERENCE}"
)
BOUND_M = 0.00075
SLACK_M = 0.00025


def load_link(name):
    m = trimesh.load(REFERENCE / "meshes" / "irb120_3_58" / "visual" / f"{name}.stl", force="mesh")
    v, inv = np.unique(m.vertices, axis=0, return_inverse=True)
    return v, inv.reshape(-1)[m.faces]


def exact_distance(points, vertices, faces):
    """Independent exact point-to-mesh distance: trimesh's closest point on *every*
    triangle near the point (brute force over candidates from a loose bound)."""
    tris = vertices[faces]
    centre = tris.mean(axis=1)
    rad = np.linalg.norm(tris - centre[:, None], axis=2).max(axis=1)
    out = np.empty(len(points))
    for i, p in enumerate(points):
        dc = np.linalg.norm(centre - p, axis=1)
        upper = float(np.min(dc + rad))
        cand = np.flatnonzero(dc - rad <= upper)
        cp = trimesh.triangles.closest_point(tris[cand], np.tile(p, (len(cand), 1)))
        out[i] = np.linalg.norm(cp - p, axis=1).min()
    return out


@pytest.fixture(scope="module")
def link6(tmp_path_factory):
    v, f = load_link("link_6") if REFERENCE_URDF.is_file() else (None, None)
    if v is None:
        pytest.skip(f"reference IRB-120 support package not found at {REFERENCE}")
    cache = tmp_path_factory.mktemp("cache")
    return v, f, reduce_mesh(v, f, max_deviation_m=BOUND_M, cache_dir=cache), cache


def test_reduces_and_reports_faces(link6):
    v, f, red, _ = link6
    assert red.faces_before == len(f)
    assert red.faces_after == len(red.faces) < 0.75 * len(f)
    assert 0 < red.forward_m <= BOUND_M
    assert red.forward_m + red.backward_m <= BOUND_M + SLACK_M


def test_bounds_hold_on_dense_samples(link6):
    v, f, red, _ = link6
    orig = trimesh.Trimesh(v, f, process=False)
    simp = trimesh.Trimesh(np.array(red.vertices_m), np.array(red.faces), process=False)
    po, _ = trimesh.sample.sample_surface(orig, 4000, seed=1)
    ps, _ = trimesh.sample.sample_surface(simp, 4000, seed=2)
    fwd = exact_distance(po, np.array(red.vertices_m), np.array(red.faces))
    back = exact_distance(ps, v, f)
    assert fwd.max() <= red.forward_m + 1e-9
    assert back.max() <= red.backward_m + 1e-9
    # and the same with exact (fcl) distances
    assert PointToMesh(np.array(red.vertices_m), np.array(red.faces))(po).max() <= red.forward_m + 1e-12
    assert PointToMesh(v, f)(ps).max() <= red.backward_m + 1e-12
    # the bounds are not wildly loose either
    assert red.forward_m - fwd.max() < 0.3e-3


def test_point_to_mesh_is_exact(link6):
    v, f, _, _ = link6
    rng = np.random.default_rng(3)
    pts = v[rng.integers(len(v), size=300)] + rng.normal(size=(300, 3)) * 0.004
    ours = PointToMesh(v, f)(pts)
    ref = exact_distance(pts, v, f)
    # trimesh's closest point on a triangle is sometimes off by a few micrometres (too far)
    # on sliver triangles; a dense grid confirms fcl there. Ours is never above it.
    assert np.all(ours <= ref + 1e-12)
    np.testing.assert_allclose(ours, ref, atol=1e-5)


def test_cache_roundtrip(link6):
    v, f, red, cache = link6
    again = reduce_mesh(v, f, max_deviation_m=BOUND_M, cache_dir=cache)
    assert again.from_cache and not red.from_cache
    np.testing.assert_array_equal(again.faces, red.faces)
    assert again.forward_m == red.forward_m
    files = list((cache / "reduced").glob("*.npz"))
    assert len(files) == 1
    # a different bound is a different entry
    other = reduce_mesh(v, f, max_deviation_m=0.002, cache_dir=cache, steps=2)
    assert not other.from_cache and len(list((cache / "reduced").glob("*.npz"))) == 2


def test_corrected_distance_never_above_original(link6):
    v, f, red, _ = link6
    rng = np.random.default_rng(4)
    simp_v, simp_f = np.array(red.vertices_m), np.array(red.faces)
    pts = v[rng.integers(len(v), size=200)] + rng.normal(size=(200, 3)) * 0.01
    d_orig = exact_distance(pts, v, f)
    d_red = exact_distance(pts, simp_v, simp_f) - red.forward_m
    assert np.all(d_red <= d_orig + 1e-12)
    assert np.all(d_red >= d_orig - (BOUND_M + SLACK_M))


def test_invalid_bound():
    v = np.eye(3)
    with pytest.raises(InvalidInput) as err:
        reduce_mesh(v, np.array([[0, 1, 2]]), max_deviation_m=-1.0)
    assert err.value.field == "max_deviation_m"


def test_missing_mesh_is_named(tmp_path):
    urdf = tmp_path / "r.urdf"
    urdf.write_text(
        """<robot name="r"><link name="base_link"/><link name="arm"><visual><geometry>
        <mesh filename="meshes/arm.stl"/></geometry></visual></link>
        <joint name="j" type="fixed"><parent link="base_link"/><child link="arm"/></joint></robot>"""
    )
    with pytest.raises(MeshNotFound) as err:
        load_robot_model(urdf, geometry_source="visual", mesh_mode="reduced")
    assert err.value.link == "arm" and str(tmp_path / "meshes" / "arm.stl") in str(err.value)


@needs_reference
def test_reduced_robot_never_above_cad():
    """Whole robot: reduced-CAD distances vs full-CAD distances (the first run builds the
    on-disk cache, a few minutes; later runs read it)."""
    cad = Workspace(load_robot_model(REFERENCE_URDF, geometry_source="visual"))
    reduced_model = load_robot_model(REFERENCE_URDF, geometry_source="visual", mesh_mode="reduced")
    counts = reduced_model.face_counts()
    assert sum(a for _, a in counts.values()) < sum(b for b, _ in counts.values())
    red = Workspace(reduced_model)
    rng = np.random.default_rng(8)
    chain = cad.model.chain
    n_pos = 0
    for _ in range(150):
        q = rng.uniform(chain.lower_rad, chain.upper_rad)
        a = rng.uniform([-0.6, -0.6, 0.0], [0.7, 0.6, 0.9])
        b = a + rng.normal(size=3) * 0.15
        seg = [HumanSegment("forearm", a, b, 0.04)]
        dc = cad.min_distance(q, seg).distance_m
        dr = red.min_distance(q, seg).distance_m
        assert dr <= dc + 1e-9
        assert dr >= dc - (BOUND_M + SLACK_M) - 1e-9
        n_pos += dc > 0
    assert n_pos > 50

"""The compiled segment-to-mesh narrow phase (cellguard.core.mesh_distance) against independent
answers: fcl's BVH distance (mesh vs a collinear triangle on the segment), trimesh's
closest points densely sampled along the segment, and closed-form cases."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import fcl
import numpy as np
import pytest
import trimesh

from cellguard.core import mesh_distance as md
from cellguard.core.robot_model import load_robot_model

REFERENCE_URDF = Path(__file__).resolve().parent.parent.parent / "shared" / "reference" / "abb_irb120_support" / "irb120_3_58.urdf"
needs_reference = pytest.mark.skipif(not REFERENCE_URDF.is_file(), reason=f"reference package not found: {REFERENCE_URDF}")


def _meshes():
    """Synthetic meshes of different character: curved, boxy, long and thin."""
    return [
        trimesh.creation.icosphere(subdivisions=3, radius=0.1),
        trimesh.creation.box(extents=(0.3, 0.1, 0.05)),
        trimesh.creation.cylinder(radius=0.04, height=0.5, sections=48),
        trimesh.creation.capsule(height=0.2, radius=0.06, count=[16, 16]),
    ]


def _fcl_segment_distance(vertices, faces, a, b) -> float:
    def bvh(v, f):
        m = fcl.BVHModel()
        m.beginModel(len(v), len(f))
        m.addSubModel(np.asarray(v, dtype=float), np.asarray(f, dtype=np.int32))
        m.endModel()
        return fcl.CollisionObject(m)

    seg = bvh([a, (a + b) / 2, b], [[0, 1, 2]])
    return max(fcl.distance(bvh(vertices, faces), seg, fcl.DistanceRequest(), fcl.DistanceResult()), 0.0)


def _random_segments(rng, vertices, n, spread_m=0.1):
    for _ in range(n):
        v = vertices[rng.integers(len(vertices))]
        a = v + rng.normal(size=3) * spread_m
        yield a, a + rng.normal(size=3) * spread_m * 1.5


def _distance(trees, tree, a, b):
    out = np.empty(6)
    d = md.segment_mesh_distance(*trees.arrays(), *trees.heap(1), tree, np.asarray(a, float), np.asarray(b, float), out)
    return d, out


def test_matches_fcl_on_synthetic_meshes():
    meshes = _meshes()
    trees = md.MeshTrees([(m.vertices, m.faces) for m in meshes])
    rng = np.random.default_rng(3)
    for t, mesh in enumerate(meshes):
        for a, b in _random_segments(rng, mesh.vertices, 150):
            d, pts = _distance(trees, t, a, b)
            assert d == pytest.approx(_fcl_segment_distance(mesh.vertices, mesh.faces, a, b), abs=1e-9)
            # the points are on the mesh and the segment, and that far apart
            assert np.linalg.norm(pts[:3] - pts[3:]) == pytest.approx(d, abs=1e-12)
            u = (pts[3:] - a) @ (b - a) / ((b - a) @ (b - a))
            assert -1e-12 <= u <= 1 + 1e-12
            np.testing.assert_allclose(a + u * (b - a), pts[3:], atol=1e-12)
            assert trimesh.proximity.closest_point(mesh, pts[None, :3])[1][0] == pytest.approx(0.0, abs=1e-9)


def test_matches_dense_sampling_with_trimesh():
    """Independent of fcl: the distance is the minimum over the segment's points of the
    point-to-mesh distance (trimesh), within the sampling step."""
    mesh = _meshes()[0]
    trees = md.MeshTrees([(mesh.vertices, mesh.faces)])
    rng = np.random.default_rng(5)
    n = 400
    for a, b in _random_segments(rng, mesh.vertices, 25):
        d, _ = _distance(trees, 0, a, b)
        samples = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        sampled = trimesh.proximity.closest_point(mesh, samples)[1].min()
        if mesh.contains(samples).any():
            assert d == 0.0  # the segment goes through the surface
            continue
        step = np.linalg.norm(b - a) / (n - 1)
        assert sampled - step / 2 - 1e-12 <= d <= sampled + 1e-12


@needs_reference
def test_matches_fcl_on_the_reference_cad():
    model = load_robot_model(REFERENCE_URDF, geometry_source="visual")
    meshes = [p for p in model.primitives if p.kind == "mesh"]
    trees = md.MeshTrees([(p.vertices_m, p.faces) for p in meshes])
    rng = np.random.default_rng(11)
    for t, p in enumerate(meshes):
        for a, b in _random_segments(rng, p.vertices_m, 40):
            d, _ = _distance(trees, t, a, b)
            assert d == pytest.approx(_fcl_segment_distance(p.vertices_m, p.faces, a, b), abs=1e-9), p.body


def test_closed_form_cases():
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))  # faces at +-0.1
    trees = md.MeshTrees([(box.vertices, box.faces)])
    # end point above a face (its projection inside the face): the height
    d, pts = _distance(trees, 0, [0.02, 0.03, 0.35], [0.02, 0.03, 0.15])
    assert d == pytest.approx(0.05, abs=1e-15)
    np.testing.assert_allclose(pts, [0.02, 0.03, 0.1, 0.02, 0.03, 0.15], atol=1e-15)
    # parallel to a face, above it
    d, _ = _distance(trees, 0, [-0.05, 0.0, 0.13], [0.05, 0.0, 0.13])
    assert d == pytest.approx(0.03, abs=1e-15)
    # past an edge: segment-edge distance
    d, _ = _distance(trees, 0, [0.15, -0.3, 0.15], [0.15, 0.3, 0.15])
    assert d == pytest.approx(np.hypot(0.05, 0.05), abs=1e-15)
    # through the box: contact
    d, pts = _distance(trees, 0, [0.0, 0.0, -0.5], [0.0, 0.0, 0.5])
    assert d == 0.0
    assert abs(pts[2]) == pytest.approx(0.1, abs=1e-15)
    # wholly inside: distance to the surface (the workspace's documented limitation)
    d, _ = _distance(trees, 0, [0.0, 0.0, -0.02], [0.0, 0.0, 0.02])
    assert d == pytest.approx(0.08, abs=1e-15)


def test_degenerate_triangles_count_as_their_edges():
    # a zero-area triangle (collinear corners) and a point triangle
    vertices = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0], [0.5, 0.5, 0.5]])
    faces = np.array([[0, 1, 2], [3, 3, 3]])
    trees = md.MeshTrees([(vertices, faces)])
    d, _ = _distance(trees, 0, [0.1, 0.1, -0.1], [0.1, 0.1, 0.1])
    assert d == pytest.approx(0.1, abs=1e-15)
    d, _ = _distance(trees, 0, [0.5, 0.5, 0.6], [0.5, 0.5, 0.9])
    assert d == pytest.approx(0.1, abs=1e-15)


def test_every_node_encloses_its_triangles():
    meshes = _meshes()
    trees = md.MeshTrees([(m.vertices, m.faces) for m in meshes])
    n_nodes = len(trees.node_left)
    assert trees.node_count[trees.node_left < 0].sum() == sum(len(m.faces) for m in meshes)
    below = [None] * n_nodes

    def corners(node):
        if below[node] is None:
            if trees.node_left[node] < 0:
                f = trees.node_first[node]
                below[node] = trees.tris[f:f + trees.node_count[node]].reshape(-1, 3)
            else:
                below[node] = np.concatenate([corners(trees.node_left[node]), corners(trees.node_right[node])])
        return below[node]

    for node in range(n_nodes):
        pts = corners(node)
        proj = pts @ trees.node_axes[node].T
        assert (proj >= trees.node_lo[node] - 1e-15).all() and (proj <= trees.node_hi[node] + 1e-15).all()
        a, b, r = trees.node_lss[node, :3], trees.node_lss[node, 3:6], trees.node_lss[node, 6]
        t = np.clip((pts - a) @ (b - a) / max((b - a) @ (b - a), 1e-300), 0.0, 1.0)
        assert (np.linalg.norm(pts - (a + t[:, None] * (b - a)), axis=1) <= r).all()


def test_pure_python_fallback_gives_the_same_answers(tmp_path):
    """CELLGUARD_NO_NUMBA=1 runs the same kernels as plain Python: same distances."""
    mesh_file = tmp_path / "tool.stl"
    _meshes()[3].export(mesh_file)
    rng = np.random.default_rng(8)
    queries = [{"q": rng.uniform(-1, 1, 6).tolist(),
                "segments": [{"name": "forearm", "a": a.tolist(), "b": b.tolist(), "radius": 0.04}]}
               for a, b in (rng.uniform([0.2, -0.3, 0.3], [0.6, 0.3, 0.8], size=(2, 3)) for _ in range(6))]
    script = (
        "import json, sys\n"
        "from cellguard.core.robot_model import load_robot_model\n"
        "from cellguard.core.workspace import Workspace, HumanSegment\n"
        "from cellguard.core import geometry\n"
        "ws = Workspace(load_robot_model(tool={'kind': 'mesh', 'mesh_path': sys.argv[1], 'name': 'tool'}))\n"
        "out = [ws.min_distance(x['q'], x['segments']).distance_m for x in json.loads(sys.argv[2])]\n"
        "print(json.dumps({'numba': geometry.HAVE_NUMBA, 'd': out}))\n"
    )
    results = {}
    for flag in ("0", "1"):
        env = dict(os.environ, CELLGUARD_NO_NUMBA=flag)
        proc = subprocess.run([sys.executable, "-c", script, str(mesh_file), json.dumps(queries)],
                              env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        results[flag] = json.loads(proc.stdout)
    assert results["0"]["numba"] is True and results["1"]["numba"] is False
    np.testing.assert_allclose(results["0"]["d"], results["1"]["d"], atol=1e-12)

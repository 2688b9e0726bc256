"""Robot-human minimum distance: exactness of the kernels, conservativeness against the
CAD ground truth, and input validation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
import yourdfpy
from hypothesis import given, settings
from hypothesis import strategies as st

from cellguard.core.geometry import InvalidInput, segment_segment_closest
from cellguard.core.robot_model import Primitive, load_robot_model
from cellguard.core.workspace import FCL_TOLERANCE_M, DistanceResult, HumanSegment, Workspace

REPO = Path(__file__).resolve().parent.parent
REFERENCE = REPO.parent / "shared" / "reference" / "abb_irb120_support"
REFERENCE_URDF = REFERENCE / "irb120_3_58.urdf"
needs_reference = pytest.mark.skipif(
    not REFERENCE_URDF.is_file(), reason=f"reference IRB-120 support package not found at {REFERENCE}"
)
LINKS = ("base_link", "link_1", "link_2", "link_3", "link_4", "link_5", "link_6")


@pytest.fixture(scope="module")
def ws():
    return Workspace(load_robot_model())


# ---------------------------------------------------------------- kernels
def _brute_segment_distance(p1, q1, p2, q2, n=801):
    s = np.linspace(0, 1, n)
    a = p1 + s[:, None] * (q1 - p1)
    b = p2 + s[:, None] * (q2 - p2)
    return float(np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)))


coord = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord, coord).map(np.array)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(point, point, point, point)
def test_segment_segment_matches_brute_force(p1, q1, p2, q2):
    d, c1, c2 = segment_segment_closest(p1[None], q1[None], p2[None], q2[None])
    brute = _brute_segment_distance(p1, q1, p2, q2)
    # closed form is exact up to rounding (nanometres, found by hypothesis: 2.5e-9 m on nearly
    # parallel segments): never above the sampled minimum, and within sampling error
    assert d[0] <= brute + 1e-8
    assert d[0] >= brute - 2 * np.linalg.norm(q1 - p1) / 800 - 2 * np.linalg.norm(q2 - p2) / 800 - 1e-9
    # closest points lie on their segments and realise the distance
    assert np.linalg.norm(c1[0] - c2[0]) == pytest.approx(d[0], abs=1e-12)


def test_segment_segment_degenerate_and_parallel():
    p = np.array([[0.0, 0, 0]])
    d, _, _ = segment_segment_closest(p, p, np.array([[1.0, 1, 0]]), np.array([[1.0, -1, 0]]))
    assert d[0] == pytest.approx(1.0)
    d, _, _ = segment_segment_closest(
        np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]]), np.array([[0.5, 0.3, 0]]), np.array([[2.0, 0.3, 0]])
    )
    assert d[0] == pytest.approx(0.3)
    d, _, _ = segment_segment_closest(p, p, np.array([[0.0, 0, 2]]), np.array([[0.0, 0, 2]]))
    assert d[0] == pytest.approx(2.0)


# ---------------------------------------------------------------- basic behaviour
def _forearm(a, b, r=0.04, name="forearm", shape="capsule"):
    return HumanSegment(name, np.array(a, float), np.array(b, float), r, shape)


def test_far_and_near(ws):
    q = np.zeros(6)
    far = ws.min_distance(q, [_forearm([2.0, 0, 0.5], [2.0, 0.3, 0.5])])
    near = ws.min_distance(q, [_forearm([0.6, 0, 0.63], [0.6, 0.3, 0.63])])
    assert isinstance(far, DistanceResult)
    assert far.distance_m > 1.5 and not far.penetrating
    assert 0.0 < near.distance_m < 0.25
    assert near.robot_link in ("link_5", "link_6")
    # reported points realise the distance
    assert np.linalg.norm(near.robot_point - near.human_point) == pytest.approx(near.distance_m, abs=1e-9)


def test_penetration_reports_zero(ws):
    # a forearm straight through the wrist
    r = ws.min_distance(np.zeros(6), [_forearm([0.33, -0.3, 0.63], [0.33, 0.3, 0.63])])
    assert r.penetrating and r.distance_m == 0.0


def test_cylinder_not_closer_than_capsule(ws):
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = rng.uniform(ws.model.chain.lower_rad, ws.model.chain.upper_rad)
        a = rng.uniform([-0.6, -0.6, 0.0], [0.6, 0.6, 0.9])
        b = a + rng.normal(size=3) * 0.15
        cap = ws.min_distance(q, [_forearm(a, b)])
        cyl = ws.min_distance(q, [_forearm(a, b, shape="cylinder")])
        assert cyl.distance_m >= cap.distance_m - 1e-6


def test_pairs_table_consistent(ws):
    q = np.array([0.4, 0.3, -0.2, 0.5, 0.6, 0.0])
    segs = [_forearm([0.5, 0.2, 0.3], [0.4, 0.4, 0.5]), _forearm([0.4, 0.4, 0.5], [0.35, 0.5, 0.55], 0.05, "hand")]
    full = ws.min_distance(q, segs, pairs=True)
    fast = ws.min_distance(q, segs)
    assert fast.distance_m == pytest.approx(full.distance_m, abs=1e-12)
    per_body = full.per_body_m()
    assert set(per_body) == set(LINKS)
    assert min(per_body.values()) == pytest.approx(full.distance_m, abs=1e-12)
    assert set(full.per_segment_m()) == {"forearm", "hand"}


def test_mapping_segments_accepted(ws):
    r = ws.min_distance(np.zeros(6), [{"name": "f", "a": [1, 0, 0.5], "b": [1, 0.2, 0.5], "radius": 0.04}])
    assert r.human_segment == "f"


# ---------------------------------------------------------------- invalid input
def _seg_ok():
    return _forearm([1.0, 0, 0.5], [1.0, 0.2, 0.5])


@pytest.mark.parametrize(
    "q, field",
    [
        ([0, 0, 0, 0, 0], "q_rad"),
        ([0, 0, 0, 0, 0, 0, 0], "q_rad"),
        ([0, np.nan, 0, 0, 0, 0], "q_rad[1]"),
        ([0, 0, np.inf, 0, 0, 0], "q_rad[2]"),
        ([3.0, 0, 0, 0, 0, 0], "q_rad[0]"),
        ([0, 0, 1.3, 0, 0, 0], "q_rad[2]"),
        ([0, 0, 0, 0, 0, -7.0], "q_rad[5]"),
    ],
)
def test_invalid_joints(ws, q, field):
    with pytest.raises(InvalidInput) as err:
        ws.min_distance(np.array(q, dtype=float), [_seg_ok()])
    assert err.value.field == field
    assert str(err.value).startswith(field)
    assert isinstance(err.value, ValueError)


def test_joint_limit_tolerance(ws):
    q = np.array(ws.model.chain.upper_rad) + 5e-7
    ws.min_distance(q, [_seg_ok()])  # within 1e-6 rad: accepted


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(a=[0, 0, np.nan], b=[0, 0, 1], radius_m=0.05), "segments[x].a"),
        (dict(a=[0, 0, 0], b=[0, np.inf, 1], radius_m=0.05), "segments[x].b"),
        (dict(a=[0, 0, 0], b=[0, 0, 1e-7], radius_m=0.05), "segments[x].b"),
        (dict(a=[0, 0, 0], b=[0, 0, 1], radius_m=-0.01), "segments[x].radius_m"),
        (dict(a=[0, 0, 0], b=[0, 0, 1], radius_m=np.nan), "segments[x].radius_m"),
        (dict(a=[0, 0], b=[0, 0, 1], radius_m=0.05), "segments[x].a"),
        (dict(a=[0, 0, 0], b=[0, 0, 1], radius_m=0.05, shape="sphere"), "segments[x].shape"),
    ],
)
def test_invalid_segments(kwargs, field):
    with pytest.raises(InvalidInput) as err:
        HumanSegment("x", **kwargs)
    assert err.value.field == field


def test_invalid_segment_mapping_names_index(ws):
    with pytest.raises(InvalidInput) as err:
        ws.min_distance(np.zeros(6), [_seg_ok(), {"name": "h", "a": [0, 0, 0], "b": [0, 0, 0], "radius": 0.05}])
    assert err.value.field == "segments[1].b"
    with pytest.raises(InvalidInput) as err:
        ws.min_distance(np.zeros(6), [])
    assert err.value.field == "segments"
    with pytest.raises(InvalidInput) as err:
        HumanSegment.from_dict({"a": [0, 0, 0], "b": [0, 0, 1], "radius": 0.1, "colour": "red"}, index=3)
    assert err.value.field == "segments[3].colour" and "valid" in str(err.value)


def test_shape_option_lists_valid():
    with pytest.raises(InvalidInput) as err:
        HumanSegment("x", [0, 0, 0], [0, 0, 1], 0.05, "cone")
    assert "capsule" in str(err.value) and "cylinder" in str(err.value)


# ---------------------------------------------------------------- ground truth on the CAD
def _seg_points(a, b, spacing_m):
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / spacing_m)) + 1)
    return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)


class CadTruth:
    """Independent ground truth: the reference visual meshes posed by *yourdfpy* FK, and
    trimesh's exact point-to-mesh distance evaluated along the human segment axis."""

    def __init__(self):
        self.urdf = yourdfpy.URDF.load(str(REFERENCE_URDF), load_meshes=False)
        self.meshes = {}
        for link in self.urdf.robot.links:
            for vis in link.visuals:
                m = trimesh.load(REFERENCE / vis.geometry.mesh.filename, force="mesh")
                m.apply_transform(np.eye(4) if vis.origin is None else vis.origin)
                self.meshes[link.name] = m

    def posed(self, q):
        self.urdf.update_cfg(np.asarray(q))
        out = {}
        for name, m in self.meshes.items():
            mm = m.copy()
            mm.apply_transform(self.urdf.get_transform(name, "base_link"))
            out[name] = mm
        return out

    def distance(self, q, seg: HumanSegment, spacing_m=0.5e-3):
        """(sampled distance, per-link) — an upper bound, within spacing_m / 2 of the truth."""
        pts = _seg_points(seg.a, seg.b, spacing_m)
        posed = self.posed(q)
        # Cull links: the vertex distance is an upper bound of a link's distance, the
        # bounding-sphere distance a lower bound.
        upper = {}
        lower = {}
        for name, mesh in posed.items():
            v = np.asarray(mesh.vertices)
            upper[name] = _point_segment(v, seg.a, seg.b).min()
            c = mesh.bounding_sphere.primitive.center
            lower[name] = _point_segment(c[None], seg.a, seg.b)[0] - mesh.bounding_sphere.primitive.radius
        best_upper = min(upper.values())
        per_link = {}
        for name, mesh in posed.items():
            if lower[name] > best_upper:
                continue
            _, d, _ = trimesh.proximity.closest_point(mesh, pts)
            per_link[name] = float(d.min()) - seg.radius_m
        return min(per_link.values()), per_link


def _point_segment(points, a, b):
    d = b - a
    t = np.clip((points - a) @ d / float(d @ d), 0.0, 1.0)
    return np.linalg.norm(points - a - t[:, None] * d, axis=1)


@pytest.fixture(scope="module")
def truth():
    return CadTruth()


def _near_segments(truth, q, rng, n):
    """Segments placed near the posed CAD surface: within 0..15 cm of a random surface point."""
    posed = truth.posed(q)
    allm = trimesh.util.concatenate(list(posed.values()))
    pts, fid = trimesh.sample.sample_surface(allm, n, seed=int(rng.integers(1 << 30)))
    normals = allm.face_normals[fid]
    out = []
    for p, nrm in zip(pts, normals):
        a = p + nrm * rng.uniform(0.005, 0.15)
        tangent = np.cross(nrm, rng.normal(size=3))
        b = a + tangent / np.linalg.norm(tangent) * 0.25 + nrm * rng.uniform(-0.05, 0.1)
        out.append(HumanSegment("forearm", a, b, float(rng.uniform(0.0, 0.05))))
    return out


@needs_reference
def test_default_model_never_exceeds_cad_distance(ws, truth):
    rng = np.random.default_rng(2024)
    chain = ws.model.chain
    n_checked = 0
    over = []
    n_contact = 0
    for _ in range(12):
        q = rng.uniform(chain.lower_rad, chain.upper_rad)
        for seg in _near_segments(truth, q, rng, 4):
            ours = ws.min_distance(q, [seg])
            gt, _ = truth.distance(q, seg, spacing_m=1e-3)
            if gt <= 0.0:
                assert ours.distance_m == 0.0 and ours.penetrating
                n_contact += 1
                continue
            # gt is an upper bound of the true distance within 0.25 mm; the capsules sit at
            # least 1 mm outside the CAD, so ours <= true - 1 mm <= gt - 1 mm (+ slack).
            assert ours.distance_m <= gt - 0.75e-3, (q, seg, ours.distance_m, gt)
            over.append(gt - ours.distance_m)
            n_checked += 1
    assert n_checked >= 15 and n_checked + n_contact == 48
    # and it is not uselessly conservative near the robot
    assert float(np.median(over)) < 0.03


@needs_reference
def test_cad_model_matches_ground_truth(truth):
    """The reference URDF loaded with mesh geometry gives CAD-accurate distances."""
    model = load_robot_model(REFERENCE_URDF, geometry_source="visual")
    ws_cad = Workspace(model)
    rng = np.random.default_rng(99)
    chain = model.chain
    for _ in range(6):
        q = rng.uniform(chain.lower_rad, chain.upper_rad)
        for seg in _near_segments(truth, q, rng, 4):
            ours = ws_cad.min_distance(q, [seg])
            gt, _ = truth.distance(q, seg)
            if gt <= 0:
                assert ours.penetrating
                continue
            # never larger than the true distance; at most the sampling error smaller
            assert ours.distance_m <= gt + 1e-9
            assert ours.distance_m >= gt - 0.3e-3, (ours.distance_m, gt)


def test_primitives_for_tool_and_boxes():
    model = load_robot_model(
        tool={"kind": "cylinder", "radius_m": 0.03, "length_m": 0.12, "xyz_m": [0.06, 0, 0], "rpy_rad": [0, np.pi / 2, 0]}
    )
    assert "tool" in model.body_names
    ws_tool = Workspace(model)
    # a segment just beyond the flange, along the tool axis: the tool is the closest body
    seg = _forearm([0.374 + 0.12 + 0.05, -0.2, 0.63], [0.374 + 0.12 + 0.05, 0.2, 0.63], 0.02)
    r = ws_tool.min_distance(np.zeros(6), [seg])
    assert r.robot_link == "tool"
    assert r.distance_m == pytest.approx(0.05 - 0.02, abs=1e-4)
    assert isinstance(model.primitives_of("tool")[0], Primitive)


def test_compiled_and_numpy_kernels_agree(ws):
    """The numba kernels (if present) and the numpy fallbacks give the same numbers."""
    from cellguard.core import geometry

    chain = ws.model.chain
    rng = np.random.default_rng(17)
    for _ in range(50):
        q = rng.uniform(chain.lower_rad, chain.upper_rad)
        fast = chain.link_poses(q)
        slow = chain.local_transforms(q)
        for i, parent in enumerate(chain.parent_index):
            if parent >= 0:
                slow[i] = slow[parent] @ slow[i]
        np.testing.assert_allclose(fast, slow, atol=1e-12)
        ha = rng.uniform(-0.8, 0.8, size=(3, 3))
        hb = ha + rng.normal(size=(3, 3)) * 0.2
        hr = rng.uniform(0, 0.06, size=3)
        t1 = np.empty((len(ws._cap_r), 3))
        t2 = np.empty_like(t1)
        i1, j1, o1 = geometry.capsule_min(fast, ws._cap_link, ws._cap_a, ws._cap_b, ws._cap_r, ha, hb, hr, t1)
        i2, j2, o2 = geometry._capsule_min_np(fast, ws._cap_link, ws._cap_a, ws._cap_b, ws._cap_r, ha, hb, hr, t2)
        np.testing.assert_allclose(t1, t2, atol=1e-12)
        assert (int(i1), int(j1)) == (int(i2), int(j2))
        np.testing.assert_allclose(o1, o2, atol=1e-12)


@needs_reference
def test_broad_phase_never_changes_the_answer():
    """Culling by bounding capsules gives the same minimum as evaluating every pair."""
    ws_cad = Workspace(load_robot_model(REFERENCE_URDF, geometry_source="visual"))
    rng = np.random.default_rng(21)
    chain = ws_cad.model.chain
    for _ in range(40):
        q = rng.uniform(chain.lower_rad, chain.upper_rad)
        a = rng.uniform([-0.6, -0.6, 0.0], [0.7, 0.6, 0.9])
        segs = [_forearm(a, a + rng.normal(size=3) * 0.15), _forearm(a, a + rng.normal(size=3) * 0.1, 0.05, "hand")]
        fast = ws_cad.min_distance(q, segs)
        full = ws_cad.min_distance(q, segs, pairs=True)
        # both exact: the culled best-first walk over all pairs and every pair on its own
        assert fast.distance_m == pytest.approx(full.distance_m, abs=1e-12)
        # (the segments share an end point, so the nearest pair may tie: check the points)
        if not fast.penetrating:
            gap = np.linalg.norm(np.asarray(fast.robot_point) - fast.human_point)
            assert gap == pytest.approx(fast.distance_m, abs=2 * FCL_TOLERANCE_M)
        assert fast.n_exact_queries <= full.n_exact_queries


def test_mesh_tool_distance_is_exact_end_on_and_side_on(tmp_path):
    """A capsule against a mesh tool: the distance from the box to the capsule's axis minus
    its radius, exact (less the 1 um margin) whether the axis ends near the box or passes it.
    (STL stores float32: the box's corners are off by up to 1e-9 m.)"""
    box = tmp_path / "box.stl"
    trimesh.creation.box(extents=(0.1, 0.1, 0.1)).export(box)
    model = load_robot_model(tool={"kind": "mesh", "mesh_path": str(box), "name": "tool"})
    ws_box = Workspace(model)
    q = np.zeros(6)
    flange = model.chain.link_poses(q)[model.chain.link_index("flange")]
    centre, x_axis, y_axis = flange[:3, 3], flange[:3, 0], flange[:3, 1]
    gap_m, radius_m = 0.08, 0.03
    exact = gap_m - radius_m - FCL_TOLERANCE_M
    for length_m in np.linspace(0.05, 0.4, 15):
        near = centre + x_axis * (0.05 + gap_m)
        end_on = ws_box.min_distance(q, [HumanSegment("hand", near + x_axis * length_m, near, radius_m)])
        assert end_on.robot_link == "tool"
        assert end_on.distance_m == pytest.approx(exact, abs=1e-8), length_m
        np.testing.assert_allclose(end_on.human_point, near - x_axis * radius_m, atol=1e-8)
        side_on = ws_box.min_distance(q, [HumanSegment("hand", near - y_axis * length_m / 2, near + y_axis * length_m / 2, radius_m)])
        assert side_on.distance_m == pytest.approx(exact, abs=1e-8), length_m

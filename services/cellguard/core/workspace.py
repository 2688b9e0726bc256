"""Minimum distance between the posed robot model and human body segments.

``Workspace(model)`` builds every collision object once (python-fcl objects for boxes,
cylinders and meshes; flat numpy arrays for capsules and spheres) and then, per call,
only updates transforms:

    ws = Workspace(load_robot_model())
    result = ws.min_distance(q_rad, [HumanSegment("forearm", elbow, wrist, 0.05)])
    result.distance_m, result.robot_point, result.robot_link

Method
------
1. Forward kinematics for every link (``Chain.link_poses``).
2. Robot capsules/spheres vs human capsules: closed-form segment-segment distance minus
   both radii, vectorised over all pairs (exact, no solver tolerance).
3. Every other pair has a lower bound from bounding capsules computed at load time, so
   pairs are evaluated in increasing order of that bound and skipped once the bound is not
   below the best distance found (broad phase). Robot meshes vs human capsules: the
   distance from the mesh to the capsule's axis segment minus its radius, all such pairs
   in one compiled call (``cellguard.core.mesh_distance``: exact segment-triangle distances over
   a bounding-volume tree built once per mesh). The rest (robot boxes and cylinders, human
   cylinders) go to fcl.
4. Simplified meshes carry ``deviation_m`` (an upper bound on how far the original
   surface can be from them); it is subtracted, so a reported distance never exceeds the
   distance to the original geometry. Every result is also reduced by ``FCL_TOLERANCE_M``
   (fcl's iterative solvers' tolerance; for the closed-form mesh distances a margin).

Contact (any pair at or below zero) is reported as ``distance_m == 0.0`` with
``penetrating=True`` — never a positive number. With a simplified mesh, "contact" means
"cannot be excluded within the deviation bound".

Frames: every point and segment passed in or returned is in the robot base frame
(the root link of the URDF), metres.

Limitation: mesh distances are between surfaces; a human segment entirely inside a
closed robot mesh (it would have to pass through the surface first) reads as positive.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import fcl
import numpy as np

from cellguard.core.geometry import (
    InvalidInput,
    capsule_min,
    readonly,
    segment_segment_closest_scalar,
    z_axis_frame,
)
from cellguard.core.mesh_distance import MeshTrees, mesh_capsules_min, mesh_capsules_table
from cellguard.core.robot_model import Primitive, RobotModel

__all__ = [
    "HUMAN_SHAPES",
    "JOINT_LIMIT_TOLERANCE_RAD",
    "MIN_SEGMENT_LENGTH_M",
    "FCL_TOLERANCE_M",
    "InvalidInput",
    "HumanSegment",
    "PairDistance",
    "DistanceResult",
    "Workspace",
]

HUMAN_SHAPES = ("capsule", "cylinder")
JOINT_LIMIT_TOLERANCE_RAD = 1e-6
MIN_SEGMENT_LENGTH_M = 1e-6
FCL_TOLERANCE_M = 1e-6


def _point3(value, field_name: str) -> np.ndarray:
    # Fast path (every segment of every distance cycle): a tuple or list of three finite
    # plain numbers. Everything else takes the checked path below.
    x = None
    if type(value) in (tuple, list) and len(value) == 3:
        try:
            x, y, z = float(value[0]), float(value[1]), float(value[2])
        except (TypeError, ValueError):
            x = None
    if x is not None:
        if math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
            arr = np.array((x, y, z))
            arr.flags.writeable = False
            return arr
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise InvalidInput(field_name, f"expected 3 numbers, got {value!r}") from None
    if arr.shape != (3,):
        raise InvalidInput(field_name, f"expected 3 numbers (x, y, z metres), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInput(field_name, f"must be finite, got {arr.tolist()}")
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True)
class HumanSegment:
    """A human body segment: a capsule (points within ``radius_m`` of segment a-b) or a
    cylinder (flat ends at a and b).

    Attributes:
        name: segment name reported in results, e.g. "right_forearm".
        a, b: endpoints, shape (3,), metres, robot base frame. |a - b| >= 1e-6 m.
        radius_m: radius in metres, finite and >= 0.
        shape: "capsule" (default) or "cylinder".

    Raises:
        InvalidInput: field named ``segments[<name>].<attribute>``.
    """

    name: str
    a: np.ndarray
    b: np.ndarray
    radius_m: float
    shape: str = "capsule"

    def __post_init__(self) -> None:
        prefix = f"segments[{self.name}]"
        a = _point3(self.a, f"{prefix}.a")
        b = _point3(self.b, f"{prefix}.b")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        try:
            r = float(self.radius_m)
        except (TypeError, ValueError):
            raise InvalidInput(f"{prefix}.radius_m", f"expected a number, got {self.radius_m!r}") from None
        if not math.isfinite(r) or r < 0:
            raise InvalidInput(f"{prefix}.radius_m", f"must be finite and >= 0 metres, got {r}")
        object.__setattr__(self, "radius_m", r)
        if self.shape not in HUMAN_SHAPES:
            raise InvalidInput(f"{prefix}.shape", f"got {self.shape!r}; valid: {', '.join(HUMAN_SHAPES)}")
        length = math.dist(a, b)
        if length < MIN_SEGMENT_LENGTH_M:
            raise InvalidInput(
                f"{prefix}.b", f"segment length {length:.3g} m is below {MIN_SEGMENT_LENGTH_M} m (a and b coincide)"
            )

    @property
    def length_m(self) -> float:
        return math.dist(self.a, self.b)

    @classmethod
    def from_dict(cls, d: Mapping, *, index: int = 0) -> "HumanSegment":
        """From ``{"name", "a", "b", "radius" | "radius_m", "shape"?}``; errors name ``segments[index]``."""
        prefix = f"segments[{index}]"
        if not isinstance(d, Mapping):
            raise InvalidInput(prefix, f"expected an object with name, a, b, radius; got {type(d).__name__}")
        allowed = ("name", "a", "b", "radius", "radius_m", "shape")
        unknown = sorted(set(d) - set(allowed))
        if unknown:
            raise InvalidInput(f"{prefix}.{unknown[0]}", f"unknown key; valid: {', '.join(allowed)}")
        for key in ("a", "b"):
            if key not in d:
                raise InvalidInput(f"{prefix}.{key}", "required (3 numbers, metres, base frame)")
        radius = d.get("radius_m", d.get("radius"))
        if radius is None:
            raise InvalidInput(f"{prefix}.radius", "required (metres)")
        name = str(d.get("name", f"segment_{index}"))
        try:
            return cls(name=name, a=d["a"], b=d["b"], radius_m=radius, shape=d.get("shape", "capsule"))
        except InvalidInput as exc:
            # Re-label with the positional index so the caller can find the line item.
            field_name = exc.field.replace(f"segments[{name}]", prefix, 1)
            if field_name.endswith(".radius_m") and "radius_m" not in d:
                field_name = field_name[: -len("_m")]  # name the key the caller used
            raise InvalidInput(field_name, exc.message) from None


@dataclass(frozen=True)
class PairDistance:
    """Distance between one robot body primitive and one human segment.

    ``exact`` is False when the pair was skipped by the broad phase; ``distance_m`` is
    then the (smaller) lower bound and the points are those of the bounding capsule.
    """

    robot_body: str
    human_segment: str
    distance_m: float
    robot_point: np.ndarray
    human_point: np.ndarray
    exact: bool = True


@dataclass(frozen=True)
class DistanceResult:
    """Minimum distance between robot and humans.

    Attributes:
        distance_m: minimum separation, metres, >= 0 (0.0 when penetrating).
        penetrating: True if some pair touches or overlaps (or, for simplified meshes,
            cannot be shown not to).
        robot_point, human_point: closest points, shape (3,), metres, base frame.
        robot_link: body (link or tool name) holding ``robot_point``.
        human_segment: name of the segment holding ``human_point``.
        pairs: per robot primitive x segment table (only with ``pairs=True``).
        n_exact_queries: narrow-phase fcl queries made this call (for profiling).
    """

    distance_m: float
    penetrating: bool
    robot_point: np.ndarray
    human_point: np.ndarray
    robot_link: str
    human_segment: str
    pairs: tuple[PairDistance, ...] = ()
    n_exact_queries: int = 0

    def per_body_m(self) -> dict[str, float]:
        """Minimum distance per robot body over all segments (needs ``pairs=True``)."""
        out: dict[str, float] = {}
        for p in self.pairs:
            out[p.robot_body] = min(out.get(p.robot_body, math.inf), p.distance_m)
        return out

    def per_segment_m(self) -> dict[str, float]:
        """Minimum distance per human segment over all bodies (needs ``pairs=True``)."""
        out: dict[str, float] = {}
        for p in self.pairs:
            out[p.human_segment] = min(out.get(p.human_segment, math.inf), p.distance_m)
        return out


@dataclass(frozen=True, eq=False)
class _FclBody:
    primitive: Primitive
    link_index: int
    link_from_geometry: np.ndarray
    obj: object  # fcl.CollisionObject
    is_mesh: bool
    at_link_origin: bool  # link_from_geometry is the identity (no per-call product)


class Workspace:
    """Persistent collision scene for one robot model. Not thread-safe (fcl objects are
    updated in place); use one Workspace per thread."""

    def __init__(self, model: RobotModel) -> None:
        self._fcl = fcl
        self.model = model
        chain = model.chain
        self._chain = chain
        self._lower = np.asarray(chain.lower_rad) - JOINT_LIMIT_TOLERANCE_RAD
        self._upper = np.asarray(chain.upper_rad) + JOINT_LIMIT_TOLERANCE_RAD

        cap_link, cap_a, cap_b, cap_r, cap_body, cap_prim = [], [], [], [], [], []
        self._fcl_bodies: list[_FclBody] = []
        bound_link, bound_a, bound_b, bound_r, bound_owner = [], [], [], [], []
        for prim in model.primitives:
            li = chain.link_index(prim.link)
            if prim.kind in ("capsule", "sphere"):
                a, b = prim.endpoints_in_link() if prim.kind == "capsule" else (prim.link_from_geometry[:3, 3],) * 2
                cap_link.append(li)
                cap_a.append(a)
                cap_b.append(b)
                cap_r.append(prim.radius_m)
                cap_body.append(prim.body)
                cap_prim.append(prim)
            geom = self._fcl_geometry(prim)
            obj = fcl.CollisionObject(geom, fcl.Transform())
            lfg = np.array(prim.link_from_geometry)
            body = _FclBody(prim, li, lfg, obj, prim.kind == "mesh", bool(np.array_equal(lfg, np.eye(4))))
            self._fcl_bodies.append(body)
            for a, b, r in _bounding_capsules(prim):
                bound_owner.append(len(self._fcl_bodies) - 1)
                bound_link.append(li)
                bound_a.append(a)
                bound_b.append(b)
                bound_r.append(r)
        self._cap_link = np.array(cap_link, dtype=np.int64)
        self._cap_a = np.array(cap_a, dtype=float).reshape(-1, 3)
        self._cap_b = np.array(cap_b, dtype=float).reshape(-1, 3)
        self._cap_r = np.array(cap_r, dtype=float)
        self._cap_body = tuple(cap_body)
        self._is_closed_form = np.array([p.kind in ("capsule", "sphere") for p in model.primitives], dtype=bool)
        self._bound_link = np.array(bound_link, dtype=np.int64).reshape(-1)
        # bounding capsules are grouped by primitive (contiguous): start index of each
        wholes = [_bounding_capsule(p) for p in model.primitives]
        self._whole_link = np.array([chain.link_index(p.link) for p in model.primitives], dtype=np.int64).reshape(-1)
        self._whole_a = np.array([w[0] for w in wholes], dtype=float).reshape(-1, 3)
        self._whole_b = np.array([w[1] for w in wholes], dtype=float).reshape(-1, 3)
        self._whole_r = np.array([w[2] for w in wholes], dtype=float)
        self._bound_start = np.searchsorted(np.array(bound_owner, dtype=np.int64), np.arange(len(model.primitives)))
        self._bound_a = np.array(bound_a, dtype=float).reshape(-1, 3)
        self._bound_b = np.array(bound_b, dtype=float).reshape(-1, 3)
        self._bound_r = np.array(bound_r, dtype=float)
        self._deviation = np.array([p.deviation_m for p in model.primitives], dtype=float)
        self._deviation_list = self._deviation.tolist()
        self._request = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True)
        # robot meshes: bounding-volume trees for the compiled mesh-capsule narrow phase
        meshes = [i for i, p in enumerate(model.primitives) if p.kind == "mesh"]
        self._mesh_of = np.full(len(model.primitives), -1, dtype=np.int64)
        self._mesh_of[meshes] = np.arange(len(meshes))
        self._mesh_link = np.array([self._fcl_bodies[i].link_index for i in meshes], dtype=np.int64)
        self._mesh_lfg = np.array([self._fcl_bodies[i].link_from_geometry for i in meshes], dtype=float).reshape(-1, 4, 4)
        self._mesh_deviation = self._deviation[meshes] if meshes else np.zeros(0)
        self._mesh_body = [model.primitives[i].body for i in meshes]
        self._trees = MeshTrees([(model.primitives[i].vertices_m, model.primitives[i].faces) for i in meshes])
        self._tree_arrays = self._trees.arrays()

    # ------------------------------------------------------------------ build helpers
    def _fcl_geometry(self, prim: Primitive):
        fcl = self._fcl
        if prim.kind == "capsule":
            return fcl.Capsule(prim.radius_m, prim.length_m)
        if prim.kind == "sphere":
            return fcl.Sphere(prim.radius_m)
        if prim.kind == "cylinder":
            return fcl.Cylinder(prim.radius_m, prim.length_m)
        if prim.kind == "box":
            return fcl.Box(*[float(s) for s in prim.size_m])
        return _bvh(fcl, prim.vertices_m, prim.faces)

    # ------------------------------------------------------------------ validation
    def validate_q(self, q_rad) -> np.ndarray:
        """Check a joint vector; returns it as float array shape (n_joints,).

        Raises:
            InvalidInput: field ``q_rad`` (shape) or ``q_rad[i]`` (NaN/inf, outside limits).
        """
        chain = self._chain
        try:
            q = np.asarray(q_rad, dtype=float)
        except (TypeError, ValueError):
            raise InvalidInput("q_rad", f"expected {chain.n_joints} numbers (radians), got {q_rad!r}") from None
        if q.shape != (chain.n_joints,):
            raise InvalidInput(
                "q_rad",
                f"expected {chain.n_joints} joint values ({', '.join(chain.joint_names)}), got shape {q.shape}",
            )
        finite = np.isfinite(q)
        if not finite.all():
            i = int(np.argmin(finite))
            raise InvalidInput(f"q_rad[{i}]", f"{chain.joint_names[i]} must be finite, got {q[i]}")
        bad = (q < self._lower) | (q > self._upper)
        if bad.any():
            i = int(np.argmax(bad))
            raise InvalidInput(
                f"q_rad[{i}]",
                f"{chain.joint_names[i]} = {q[i]:.6f} rad is outside its limits "
                f"[{chain.lower_rad[i]:.6f}, {chain.upper_rad[i]:.6f}] rad",
            )
        return q

    # ------------------------------------------------------------------ query
    def min_distance(self, q_rad, segments: Sequence[HumanSegment], *, pairs: bool = False) -> DistanceResult:
        """Minimum distance between the robot at ``q_rad`` and the human ``segments``.

        Args:
            q_rad: joint vector, shape (n_joints,), radians, within limits (+1e-6 rad).
            segments: one or more HumanSegment (base frame). Mappings are accepted too
                (see ``HumanSegment.from_dict``).
            pairs: also return the per-primitive x segment table (disables culling).

        Returns:
            DistanceResult (base frame, metres).

        Raises:
            InvalidInput: naming the offending field.
        """
        q = self.validate_q(q_rad)
        segs = self._as_segments(segments)
        poses = self._chain.link_poses(q)
        h_a = np.array([s.a for s in segs])
        h_b = np.array([s.b for s in segs])
        h_r = np.array([s.radius_m for s in segs])
        h_capsule = np.array([s.shape == "capsule" for s in segs])

        best_d = math.inf
        best = None  # (robot_point, human_point, body, segment)
        table: list[PairDistance] = []

        # ---- closed form: robot capsules/spheres vs human capsules
        n_c = len(self._cap_r)
        if n_c and h_capsule.any():
            if h_capsule.all():
                hi = None
                ha, hb, hr = h_a, h_b, h_r
            else:
                hi = np.flatnonzero(h_capsule)
                ha, hb, hr = h_a[hi], h_b[hi], h_r[hi]
            d = np.empty((n_c, len(hr)))
            i, j, out = capsule_min(poses, self._cap_link, self._cap_a, self._cap_b, self._cap_r, ha, hb, hr, d)
            best_d = float(out[0])
            jj = int(j) if hi is None else int(hi[j])
            best = (out[1:4], out[4:7], self._cap_body[i], segs[jj].name)
            if pairs:
                rot = poses[self._cap_link, :3, :3]
                trans = poses[self._cap_link, :3, 3]
                ra = np.einsum("nij,nj->ni", rot, self._cap_a) + trans
                rb = np.einsum("nij,nj->ni", rot, self._cap_b) + trans
                for i2 in range(n_c):
                    for j2 in range(len(hr)):
                        rp, hp = _capsule_points(ra[i2], rb[i2], self._cap_r[i2], ha[j2], hb[j2], hr[j2])
                        name = segs[j2 if hi is None else int(hi[j2])].name
                        table.append(PairDistance(self._cap_body[i2], name, max(float(d[i2, j2]), 0.0), rp, hp))

        # ---- every pair not both closed-form, nearest lower bound first
        need = ~(self._is_closed_form[:, None] & h_capsule[None, :])
        n_queries = 0
        if need.any():
            pi_idx, si_idx = np.nonzero(need)
            mesh_of = self._mesh_of[pi_idx]
            in_tree = (mesh_of >= 0) & h_capsule[si_idx]
            if in_tree.any():
                # robot meshes vs human capsules: one compiled call (mesh_distance)
                caps = np.flatnonzero(h_capsule)
                trees = self._tree_arrays
                if pairs:
                    rows = np.empty((len(self._mesh_link), len(caps), 7))
                    mesh_capsules_table(poses, self._mesh_link, self._mesh_lfg, self._mesh_deviation, FCL_TOLERANCE_M,
                                        *trees, *self._trees.heap(1), h_a, h_b, h_r, caps, rows)
                    n_queries += rows.shape[0] * rows.shape[1]
                    for m, c in np.ndindex(rows.shape[:2]):
                        d, body, seg = float(rows[m, c, 0]), self._mesh_body[m], segs[caps[c]].name
                        table.append(PairDistance(body, seg, max(d, 0.0), rows[m, c, 1:4].copy(), rows[m, c, 4:7].copy()))
                        if d < best_d:
                            best_d, best = d, (rows[m, c, 1:4], rows[m, c, 4:7], body, seg)
                else:
                    out = np.empty(7)
                    m, c, n = mesh_capsules_min(poses, self._mesh_link, self._mesh_lfg, self._mesh_deviation,
                                                FCL_TOLERANCE_M, *trees, *self._trees.heap(len(caps)),
                                                h_a, h_b, h_r, caps, best_d, out)
                    n_queries += int(n)
                    if m >= 0:
                        best_d = float(out[0])
                        best = (out[1:4], out[4:7], self._mesh_body[m], segs[caps[c]].name)
            # everything else (robot boxes and cylinders, human cylinders): fcl shape queries
            rest = np.flatnonzero(~in_tree)
            lb = self._lower_bounds(poses, pi_idx[rest], si_idx[rest], h_a, h_b, h_r) if len(rest) else None
            fcl = self._fcl
            bodies, deviation, request = self._fcl_bodies, self._deviation_list, self._request
            for j in np.argsort(lb, kind="stable").tolist() if lb is not None else ():
                k = int(rest[j])
                if not pairs and (lb[j] >= best_d or best_d <= 0.0):
                    break
                pi, si = int(pi_idx[k]), int(si_idx[k])
                body, seg = bodies[pi], segs[si]
                pose = poses[body.link_index]
                if not body.at_link_origin:
                    pose = pose @ body.link_from_geometry
                body.obj.setTransform(fcl.Transform(pose[:3, :3], pose[:3, 3]))
                res = fcl.DistanceResult()
                raw = fcl.distance(body.obj, self._human_object(seg), request, res)
                n_queries += 1
                rp, hp = res.nearest_points
                d = raw - FCL_TOLERANCE_M - deviation[pi] if raw > 0.0 else -1.0
                if pairs:
                    table.append(PairDistance(body.primitive.body, seg.name, max(d, 0.0), np.array(rp), np.array(hp)))
                if d < best_d:
                    best_d = d
                    best = (rp, hp, body.primitive.body, seg.name)

        if best is None:
            raise InvalidInput("model", "robot model has no collision geometry")
        rp, hp, body_name, seg_name = best
        penetrating = best_d <= 0.0
        if penetrating:
            hp = rp
        rp = readonly(np.array(rp, dtype=float))
        hp = readonly(np.array(hp, dtype=float))
        return DistanceResult(
            distance_m=0.0 if penetrating else best_d,
            penetrating=bool(penetrating),
            robot_point=rp,
            human_point=hp,
            robot_link=body_name,
            human_segment=seg_name,
            pairs=tuple(table),
            n_exact_queries=n_queries,
        )

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _as_segments(segments) -> list[HumanSegment]:
        if isinstance(segments, (HumanSegment, Mapping)):
            segments = [segments]
        try:
            seq = list(segments)
        except TypeError:
            raise InvalidInput("segments", f"expected a list of segments, got {type(segments).__name__}") from None
        if not seq:
            raise InvalidInput("segments", "at least one human segment is required")
        out = []
        for i, s in enumerate(seq):
            if isinstance(s, HumanSegment):
                out.append(s)
            elif isinstance(s, Mapping):
                out.append(HumanSegment.from_dict(s, index=i))
            else:
                raise InvalidInput(f"segments[{i}]", f"expected HumanSegment or mapping, got {type(s).__name__}")
        return out

    def _lower_bounds(self, poses, pi_idx, si_idx, h_a, h_b, h_r) -> np.ndarray:
        """Bounding-capsule distance (<= true distance) for the listed pairs, shape (k,).

        A primitive may have several bounding capsules whose union encloses it; its bound
        is the smallest of their distances."""
        table = np.empty((len(self._bound_r), len(h_r)))
        capsule_min(poses, self._bound_link, self._bound_a, self._bound_b, self._bound_r, h_a, h_b, h_r, table)
        per_prim = np.minimum.reduceat(table, self._bound_start, axis=0)
        # both the one enclosing capsule and the slab union are valid bounds: take the larger
        whole = np.empty((len(self._whole_r), len(h_r)))
        capsule_min(poses, self._whole_link, self._whole_a, self._whole_b, self._whole_r, h_a, h_b, h_r, whole)
        per_prim = np.maximum(per_prim, whole)
        return per_prim[pi_idx, si_idx] - self._deviation[pi_idx]

    def _human_object(self, seg: HumanSegment):
        fcl = self._fcl
        frame = z_axis_frame(seg.a, seg.b)
        length = seg.length_m
        if seg.shape == "capsule":
            geom = fcl.Capsule(seg.radius_m, length) if seg.radius_m > 0 else fcl.Capsule(1e-9, length)
        else:
            geom = fcl.Cylinder(max(seg.radius_m, 1e-9), length)
        return fcl.CollisionObject(geom, fcl.Transform(frame[:3, :3], frame[:3, 3]))


def _bvh(fcl, vertices, faces):
    """An fcl BVH model of triangles (vertices (n, 3) metres, faces (m, 3) indices)."""
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int32)
    bvh = fcl.BVHModel()
    bvh.beginModel(len(vertices), len(faces))
    bvh.addSubModel(vertices, faces)
    bvh.endModel()
    return bvh


def _capsule_points(a1, b1, r1, a2, b2, r2) -> tuple[np.ndarray, np.ndarray]:
    """Closest surface points of two capsules (axes a-b, radii r), base frame."""
    axis_dist, c1, c2 = segment_segment_closest_scalar(a1.tolist(), b1.tolist(), a2.tolist(), b2.tolist())
    c1 = np.array(c1)
    c2 = np.array(c2)
    if axis_dist > 1e-12:
        u = (c2 - c1) / axis_dist
        return c1 + float(r1) * u, c2 - float(r2) * u
    return c1, c2


def _bounding_capsules(prim: Primitive, n_slabs: int = 3) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Capsules whose union encloses the primitive (link frame).

    Meshes are cut into slabs along their principal axis; each triangle goes to the slab of
    its centroid and the slab's capsule encloses all vertices of its triangles (so, by
    convexity, the triangles themselves). Other primitives get one capsule.
    """
    if prim.kind != "mesh" or len(prim.faces) < 8 * n_slabs:
        return [_bounding_capsule(prim)]
    pts = prim.points_in_link()
    centre = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - centre, full_matrices=False)
    faces = np.asarray(prim.faces)
    proj = (pts[faces].mean(axis=1) - centre) @ vt[0]
    edges = np.quantile(proj, np.linspace(0.0, 1.0, n_slabs + 1)[1:-1])
    slab = np.searchsorted(edges, proj)
    out = []
    for k in range(n_slabs):
        idx = np.unique(faces[slab == k])
        if len(idx):
            out.append(_capsule_around(pts[idx]))
    return out


def _bounding_capsule(prim: Primitive) -> tuple[np.ndarray, np.ndarray, float]:
    """A capsule (a, b in link frame, radius) enclosing the primitive."""
    if prim.kind == "sphere":
        c = prim.link_from_geometry[:3, 3]
        return c.copy(), c.copy(), prim.radius_m
    if prim.kind in ("capsule", "cylinder"):
        a, b = prim.endpoints_in_link()
        # A cylinder of radius r lies inside the capsule of radius r on the same axis.
        return a, b, prim.radius_m
    return _capsule_around(prim.points_in_link())


def _capsule_around(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """A capsule (a, b, radius) enclosing the points (n, 3)."""
    centre = pts.mean(axis=0)
    if len(pts) >= 2:
        _, _, vt = np.linalg.svd(pts - centre, full_matrices=False)
        axis = vt[0]
    else:
        axis = np.array([1.0, 0.0, 0.0])
    proj = (pts - centre) @ axis
    radial = np.linalg.norm((pts - centre) - proj[:, None] * axis, axis=1)
    r = float(radial.max())
    # Shrink the axis at each end as far as the radial extent allows (still enclosing):
    # a point at axial position t and radial distance rho is inside the end sphere if
    # (t - t_end)^2 + rho^2 <= r^2.
    slack = np.sqrt(np.maximum(r * r - radial**2, 0.0))
    t_hi = float(np.max(proj - slack))
    t_lo = float(np.min(proj + slack))
    if t_lo > t_hi:
        t_lo = t_hi = 0.5 * (t_lo + t_hi)
        r = float(np.max(np.hypot(proj - t_lo, radial)))
    r *= 1.0 + 1e-9
    return centre + t_lo * axis, centre + t_hi * axis, r + 1e-9

"""Forward kinematics and point Jacobians for a URDF kinematic tree.

The URDF is parsed once (with yourdfpy); afterwards ``Chain`` is a flat numpy
description: for every link its parent link, the fixed origin transform of the joint
that connects them, the joint type and axis and the index of the joint variable.
Evaluating the pose of every link is one pass over that table — no scene graph.

Frames: all poses are ``base_from_link`` transforms, i.e. they map points in the link
frame to the root link's frame (called "base" everywhere in cellguard).

Example::

    chain = Chain.from_urdf("models/irb120/irb120.urdf")
    poses = chain.link_poses(np.zeros(chain.n_joints))   # (n_links, 4, 4)
    flange_in_base = chain.link_pose(q_rad, "flange")
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cellguard.core.geometry import InvalidInput, ModelLoadError, UnknownName, readonly
from cellguard.core.geometry import chain_fk as _chain_fk

__all__ = ["Chain", "JOINT_FIXED", "JOINT_REVOLUTE", "JOINT_PRISMATIC"]

JOINT_FIXED = 0
JOINT_REVOLUTE = 1  # also "continuous"
JOINT_PRISMATIC = 2

_JOINT_KINDS = {"fixed": JOINT_FIXED, "revolute": JOINT_REVOLUTE, "continuous": JOINT_REVOLUTE, "prismatic": JOINT_PRISMATIC}


@dataclass(frozen=True, eq=False)
class Chain:
    """A kinematic tree flattened into arrays, links in topological order (root first).

    Attributes:
        name: robot name from the URDF.
        joint_names: actuated joints, in the order of the joint vector ``q``.
        link_names: every link, root first, parents before children. This order is used
            for every per-link array in cellguard.
        lower_rad, upper_rad: joint position limits, shape (n_joints,). Radians for
            revolute joints, metres for prismatic ones; +-inf for continuous joints.
        velocity_limit_rad_s: joint speed limits, shape (n_joints,) (rad/s or m/s).
        parent_index: shape (n_links,), index of the parent link, -1 for the root.
        parent_from_joint: shape (n_links, 4, 4), the fixed joint origin transform of the
            joint whose child is that link (identity for the root).
        joint_kind: shape (n_links,), JOINT_FIXED / JOINT_REVOLUTE / JOINT_PRISMATIC.
        joint_axis: shape (n_links, 3), unit joint axis in the joint frame.
        q_index: shape (n_links,), index into ``q`` of the joint variable driving the
            link (-1 for fixed joints); mimic joints point at the mimicked joint.
        q_multiplier, q_offset: shape (n_links,), mimic factors (1, 0 if not a mimic).
        link_joint_names: name of the joint whose child is the link ("" for the root).
    """

    name: str
    joint_names: tuple[str, ...]
    link_names: tuple[str, ...]
    lower_rad: np.ndarray
    upper_rad: np.ndarray
    velocity_limit_rad_s: np.ndarray
    parent_index: np.ndarray
    parent_from_joint: np.ndarray
    joint_kind: np.ndarray
    joint_axis: np.ndarray
    q_index: np.ndarray
    q_multiplier: np.ndarray
    q_offset: np.ndarray
    link_joint_names: tuple[str, ...]

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_urdf(cls, path: str | Path) -> "Chain":
        """Parse a URDF file (meshes are not loaded). Raises ModelLoadError on failure."""
        import yourdfpy   # local: yourdfpy (with trimesh) costs 0.57 s at import; only a URDF load needs it

        path = Path(path)
        if not path.is_file():
            raise ModelLoadError(f"urdf: file not found: {path}")
        try:
            urdf = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False, load_collision_meshes=False)
        except Exception as exc:  # yourdfpy/lxml raise many types
            raise ModelLoadError(f"urdf: cannot parse {path}: {exc}") from exc
        return cls.from_yourdfpy(urdf)

    @classmethod
    def from_yourdfpy(cls, urdf) -> "Chain":
        """Build from an already-parsed ``yourdfpy.URDF``."""
        robot = urdf.robot
        joints = list(robot.joints)
        child_joint = {}
        children: dict[str, list] = {}
        for j in joints:
            if j.type not in _JOINT_KINDS:
                raise ModelLoadError(
                    f"joint {j.name!r}: unsupported type {j.type!r}; valid: {', '.join(sorted(_JOINT_KINDS))}"
                )
            if j.child in child_joint:
                raise ModelLoadError(f"link {j.child!r}: has two parent joints (not a tree)")
            child_joint[j.child] = j
            children.setdefault(j.parent, []).append(j)
        link_set = [lk.name for lk in robot.links]
        roots = [n for n in link_set if n not in child_joint]
        if len(roots) != 1:
            raise ModelLoadError(f"urdf: expected exactly one root link, found {roots}")

        # Actuated joints: non-fixed, non-mimic, in URDF order (same as yourdfpy).
        actuated = [j for j in joints if j.type != "fixed" and j.mimic is None]
        joint_names = tuple(j.name for j in actuated)
        jidx = {n: i for i, n in enumerate(joint_names)}

        # Topological order: breadth-first from the root, children in URDF order.
        order = [roots[0]]
        k = 0
        while k < len(order):
            for j in children.get(order[k], []):
                order.append(j.child)
            k += 1
        if len(order) != len(link_set):
            missing = sorted(set(link_set) - set(order))
            raise ModelLoadError(f"urdf: links not connected to root {roots[0]!r}: {missing}")
        lidx = {n: i for i, n in enumerate(order)}

        n = len(order)
        parent_index = np.full(n, -1, dtype=np.int64)
        parent_from_joint = np.tile(np.eye(4), (n, 1, 1))
        joint_kind = np.zeros(n, dtype=np.int64)
        joint_axis = np.zeros((n, 3))
        q_index = np.full(n, -1, dtype=np.int64)
        q_mult = np.ones(n)
        q_off = np.zeros(n)
        link_joint_names = [""] * n
        for i, lname in enumerate(order):
            j = child_joint.get(lname)
            if j is None:
                continue
            link_joint_names[i] = j.name
            parent_index[i] = lidx[j.parent]
            if j.origin is not None:
                parent_from_joint[i] = np.asarray(j.origin, dtype=float)
            kind = _JOINT_KINDS[j.type]
            joint_kind[i] = kind
            if kind != JOINT_FIXED:
                axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=float)
                norm = float(np.linalg.norm(axis))
                if norm < 1e-12:
                    raise ModelLoadError(f"joint {j.name!r}: zero-length axis")
                joint_axis[i] = axis / norm
                if j.mimic is not None:
                    if j.mimic.joint not in jidx:
                        raise UnknownName("mimicked joint", j.mimic.joint, joint_names)
                    q_index[i] = jidx[j.mimic.joint]
                    q_mult[i] = float(j.mimic.multiplier if j.mimic.multiplier is not None else 1.0)
                    q_off[i] = float(j.mimic.offset if j.mimic.offset is not None else 0.0)
                else:
                    q_index[i] = jidx[j.name]

        lower = np.full(len(actuated), -np.inf)
        upper = np.full(len(actuated), np.inf)
        vel = np.full(len(actuated), np.inf)
        for i, j in enumerate(actuated):
            if j.limit is not None and j.type != "continuous":
                if j.limit.lower is not None:
                    lower[i] = float(j.limit.lower)
                if j.limit.upper is not None:
                    upper[i] = float(j.limit.upper)
            if j.limit is not None and j.limit.velocity is not None:
                vel[i] = float(j.limit.velocity)

        return cls(
            name=str(robot.name),
            joint_names=joint_names,
            link_names=tuple(order),
            lower_rad=readonly(lower),
            upper_rad=readonly(upper),
            velocity_limit_rad_s=readonly(vel),
            parent_index=readonly(parent_index, dtype=np.int64),
            parent_from_joint=readonly(parent_from_joint),
            joint_kind=readonly(joint_kind, dtype=np.int64),
            joint_axis=readonly(joint_axis),
            q_index=readonly(q_index, dtype=np.int64),
            q_multiplier=readonly(q_mult),
            q_offset=readonly(q_off),
            link_joint_names=tuple(link_joint_names),
        )

    def __post_init__(self) -> None:
        # Plain-Python copies of the table for the hot loop (numpy scalar access is slow).
        steps = []
        for i in range(len(self.link_names)):
            steps.append(
                (
                    int(self.parent_index[i]),
                    int(self.joint_kind[i]),
                    int(self.q_index[i]),
                    float(self.q_multiplier[i]),
                    float(self.q_offset[i]),
                    tuple(float(v) for v in self.joint_axis[i]),
                    np.array(self.parent_from_joint[i]),
                )
            )
        object.__setattr__(self, "_steps", tuple(steps))
        kind = np.asarray(self.joint_kind)
        ax = np.asarray(self.joint_axis)
        cross = np.zeros((len(kind), 3, 3))
        cross[:, 0, 1], cross[:, 0, 2], cross[:, 1, 2] = -ax[:, 2], ax[:, 1], -ax[:, 0]
        cross[:, 1, 0], cross[:, 2, 0], cross[:, 2, 1] = ax[:, 2], -ax[:, 1], ax[:, 0]
        object.__setattr__(self, "_axis_cross", cross)
        object.__setattr__(self, "_axis_outer", ax[:, :, None] * ax[:, None, :])
        object.__setattr__(self, "_moving", kind != JOINT_FIXED)
        object.__setattr__(self, "_revolute", kind == JOINT_REVOLUTE)
        object.__setattr__(self, "_prismatic", kind == JOINT_PRISMATIC)
        object.__setattr__(self, "_q_safe", np.where(np.asarray(self.q_index) >= 0, self.q_index, 0))
        origins = np.array(self.parent_from_joint)
        rev = np.flatnonzero(kind == JOINT_REVOLUTE)
        pri = np.flatnonzero(kind == JOINT_PRISMATIC)
        object.__setattr__(self, "_origins_work", origins)
        object.__setattr__(self, "_k_parent", np.array(self.parent_index, dtype=np.int64))
        object.__setattr__(self, "_k_kind", np.array(self.joint_kind, dtype=np.int64))
        object.__setattr__(self, "_k_axis", np.array(self.joint_axis, dtype=float))
        object.__setattr__(self, "_k_qidx", np.where(np.asarray(self.q_index) >= 0, self.q_index, 0).astype(np.int64))
        object.__setattr__(self, "_k_mult", np.array(self.q_multiplier, dtype=float))
        object.__setattr__(self, "_k_off", np.array(self.q_offset, dtype=float))
        object.__setattr__(self, "_rev_links", rev)
        object.__setattr__(self, "_pri_links", pri)
        object.__setattr__(self, "_rev_cross", cross[rev])
        object.__setattr__(self, "_rev_outer", (ax[:, :, None] * ax[:, None, :])[rev])
        object.__setattr__(self, "_rev_origin_rot", origins[rev, :3, :3].copy())
        object.__setattr__(self, "_pri_origin_rot", origins[pri, :3, :3].copy())
        object.__setattr__(self, "_pri_axis", ax[pri].copy())
        object.__setattr__(
            self, "_has_mimic", bool(np.any(np.asarray(self.q_multiplier) != 1.0) or np.any(np.asarray(self.q_offset) != 0.0))
        )
        object.__setattr__(
            self, "_chain_steps", tuple((i, int(p)) for i, p in enumerate(self.parent_index) if p >= 0)
        )
        object.__setattr__(self, "_link_index", {n: i for i, n in enumerate(self.link_names)})

    # ------------------------------------------------------------------ queries
    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_links(self) -> int:
        return len(self.link_names)

    def link_index(self, link_name: str) -> int:
        """Index of ``link_name`` in ``link_names``; raises UnknownName listing valid links."""
        try:
            return self._link_index[link_name]
        except KeyError:
            raise UnknownName("link", link_name, self.link_names) from None

    def _as_q(self, q_rad) -> np.ndarray:
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (self.n_joints,):
            raise InvalidInput("q_rad", f"expected shape ({self.n_joints},) for joints {', '.join(self.joint_names)}, got {q.shape}")
        return q

    def local_transforms(self, q_rad) -> np.ndarray:
        """``parent_from_link`` for every link at ``q_rad``, shape (n_links, 4, 4)."""
        q = self._as_q(q_rad)
        out = self._origins_work.copy()
        if self._has_mimic:
            v_all = q[self._q_safe] * self.q_multiplier + self.q_offset
        else:
            v_all = q[self._q_safe]
        rev = self._rev_links
        if len(rev):
            v = v_all[rev]
            c = np.cos(v)[:, None, None]
            sn = np.sin(v)[:, None, None]
            # Rodrigues, batched: R = c I + s [k]x + (1 - c) k k^T
            rot = c * _EYE3 + sn * self._rev_cross + (1.0 - c) * self._rev_outer
            out[rev, :3, :3] = np.matmul(self._rev_origin_rot, rot)
        pri = self._pri_links
        if len(pri):
            v = v_all[pri]
            out[pri, :3, 3] += np.einsum("nij,nj->ni", self._pri_origin_rot, self._pri_axis * v[:, None])
        return out

    def link_poses(self, q_rad) -> np.ndarray:
        """Pose of every link in the base (root) frame.

        Args:
            q_rad: joint vector, shape (n_joints,), order ``joint_names``; radians
                (metres for prismatic joints). Limits are not checked here.

        Returns:
            ``base_from_link`` for every link in ``link_names`` order, shape (n_links, 4, 4).
        """
        if _chain_fk is not None:
            q = self._as_q(q_rad)
            return _chain_fk(
                q,
                self._k_parent,
                self._k_kind,
                self._k_axis,
                self._k_qidx,
                self._k_mult,
                self._k_off,
                self._origins_work,
                np.empty((self.n_links, 4, 4)),
            )
        out = self.local_transforms(q_rad)
        for i, parent in self._chain_steps:
            out[i] = out[parent] @ out[i]
        return out

    def link_pose(self, q_rad, link_name: str) -> np.ndarray:
        """``base_from_link`` for one link, shape (4, 4). Raises UnknownName for a bad name."""
        i = self.link_index(link_name)
        return self.link_poses(q_rad)[i]

    def ancestors(self, link_name: str) -> tuple[int, ...]:
        """Indices of the links on the path root -> ``link_name`` (inclusive), root first."""
        i = self.link_index(link_name)
        path = []
        while i >= 0:
            path.append(i)
            i = int(self.parent_index[i])
        return tuple(reversed(path))

    def jacobian_point(self, q_rad, link_name: str, point_in_base) -> np.ndarray:
        """Linear-velocity Jacobian of a point rigidly attached to ``link_name``.

        Args:
            q_rad: joint vector, shape (n_joints,).
            link_name: the link the point moves with.
            point_in_base: the point's current position, shape (3,), metres, base frame.

        Returns:
            J, shape (3, n_joints): ``v_in_base = J @ qdot`` (m/s for rad/s). Columns of
            joints that do not move the link are zero; mimic joints add into the column
            of the mimicked joint scaled by the multiplier.
        """
        q = self._as_q(q_rad)
        p = np.asarray(point_in_base, dtype=float).reshape(3)
        poses = self.link_poses(q)
        jac = np.zeros((3, self.n_joints))
        for i in self.ancestors(link_name):
            parent, kind, qi, mult, _off, axis, origin = self._steps[i]
            if kind == JOINT_FIXED or parent < 0:
                continue
            # The joint frame coincides with the child link frame up to the joint motion,
            # which preserves both the axis direction and (for revolute) the origin.
            base_from_joint = poses[parent] @ origin
            axis_in_base = base_from_joint[:3, :3] @ np.asarray(axis)
            if kind == JOINT_REVOLUTE:
                col = np.cross(axis_in_base, p - base_from_joint[:3, 3])
            else:
                col = axis_in_base
            jac[:, qi] += mult * col
        return jac


_EYE3 = np.eye(3)


def _rotation4(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    """4x4 homogeneous rotation about a unit axis; fast paths for the coordinate axes."""
    c = math.cos(angle)
    s = math.sin(angle)
    x, y, z = axis
    if x == 1.0 and y == 0.0 and z == 0.0:
        return np.array([[1.0, 0.0, 0.0, 0.0], [0.0, c, -s, 0.0], [0.0, s, c, 0.0], [0.0, 0.0, 0.0, 1.0]])
    if x == 0.0 and y == 1.0 and z == 0.0:
        return np.array([[c, 0.0, s, 0.0], [0.0, 1.0, 0.0, 0.0], [-s, 0.0, c, 0.0], [0.0, 0.0, 0.0, 1.0]])
    if x == 0.0 and y == 0.0 and z == 1.0:
        return np.array([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    t = 1.0 - c
    return np.array(
        [
            [t * x * x + c, t * x * y - s * z, t * x * z + s * y, 0.0],
            [t * x * y + s * z, t * y * y + c, t * y * z - s * x, 0.0],
            [t * x * z - s * y, t * y * z + s * x, t * z * z + c, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )



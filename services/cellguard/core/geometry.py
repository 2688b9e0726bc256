"""Small geometry kernels shared by the robot model, the workspace and the fit script.

Everything here is plain numpy, metres and radians. Arrays returned to callers are
read-only where they describe loaded geometry.

Exceptions
----------
``GeometryError`` is the base of the errors raised by the geometry layer:

- ``InvalidInput(field, message)``: a caller passed a bad value (NaN, wrong shape,
  out-of-limit joint, zero-length segment, negative radius). Subclass of ``ValueError``;
  ``str(exc)`` starts with the field name.
- ``UnknownName(kind, name, valid)``: an unknown link/joint/segment name; the message
  lists the valid names.
- ``ModelLoadError`` / ``MeshNotFound(link, paths_tried)``: a robot description could
  not be loaded.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from cellguard.core.jit import HAVE_NUMBA, numba

__all__ = [
    "GeometryError",
    "InvalidInput",
    "UnknownName",
    "ModelLoadError",
    "MeshNotFound",
    "readonly",
    "rotation_about_axis",
    "rpy_to_matrix",
    "transform_from_xyz_rpy",
    "transform_points",
    "segment_segment_closest",
    "segment_segment_params",
    "segment_segment_closest_scalar",
    "point_segment_distance",
    "z_axis_frame",
]


class GeometryError(Exception):
    """Base class of errors raised by cellguard's geometry layer."""


class InvalidInput(GeometryError, ValueError):
    """A caller-supplied value is invalid.

    Attributes:
        field: dotted name of the offending input, e.g. ``"q_rad[2]"`` or
            ``"segments[0].radius_m"``.
        message: human-readable reason (without the field name).
    """

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


class UnknownName(GeometryError, KeyError):
    """An unknown link, joint or frame name; the message lists the valid ones."""

    def __init__(self, kind: str, name: str, valid: Iterable[str]) -> None:
        self.kind = kind
        self.name = name
        self.valid = tuple(valid)
        super().__init__(f"unknown {kind} {name!r}; valid: {', '.join(self.valid)}")

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0])


class ModelLoadError(GeometryError):
    """A robot description (URDF, mesh, collision sidecar) could not be loaded."""


class MeshNotFound(ModelLoadError, FileNotFoundError):
    """A mesh referenced by a URDF link was not found.

    Attributes:
        link: link whose geometry references the mesh.
        filename: the filename as written in the URDF.
        paths_tried: every absolute path that was tried, in order.
    """

    def __init__(self, link: str, filename: str, paths_tried: Sequence[str]) -> None:
        self.link = link
        self.filename = filename
        self.paths_tried = tuple(str(p) for p in paths_tried)
        super().__init__(
            f"link {link!r}: mesh {filename!r} not found; tried: "
            + (", ".join(self.paths_tried) if self.paths_tried else "(no candidate paths)")
        )

    def __str__(self) -> str:
        return str(self.args[0])


def readonly(array: np.ndarray | Sequence, dtype=np.float64) -> np.ndarray:
    """Return a C-contiguous read-only copy of ``array``."""
    out = np.array(array, dtype=dtype, copy=True, order="C")
    out.flags.writeable = False
    return out


def rotation_about_axis(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rotation matrix for ``angle_rad`` about the unit vector ``axis`` (Rodrigues). Shape (3, 3)."""
    x, y, z = (float(v) for v in axis)
    c = np.cos(angle_rad)
    s = np.sin(angle_rad)
    t = 1.0 - c
    return np.array(
        [
            [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
            [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
            [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
        ]
    )


def rpy_to_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z; R = Rz(yaw) Ry(pitch) Rx(roll)). Shape (3, 3)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr = np.cos(r), np.sin(r)
    cp, sp = np.cos(p), np.sin(p)
    cy, sy = np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def transform_from_xyz_rpy(xyz: Sequence[float], rpy: Sequence[float]) -> np.ndarray:
    """Homogeneous transform from a URDF ``<origin xyz rpy>``. Shape (4, 4)."""
    out = np.eye(4)
    out[:3, :3] = rpy_to_matrix(rpy)
    out[:3, 3] = np.asarray(xyz, dtype=float)
    return out


def transform_points(frame_from_points: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to points of shape (n, 3); returns shape (n, 3)."""
    return points @ frame_from_points[:3, :3].T + frame_from_points[:3, 3]


def z_axis_frame(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A (4, 4) frame centred at the midpoint of a-b whose +z axis points from a to b.

    Used to express capsules/cylinders (z-aligned and centred in URDF and fcl).
    For a == b the frame is axis-aligned. Scalar arithmetic: this runs per segment per
    distance cycle, where numpy's small-array calls (cross, norm) cost tens of µs.
    """
    ax, ay, az = (float(v) for v in a)
    bx, by, bz = (float(v) for v in b)
    out = np.eye(4)
    out[0, 3] = 0.5 * (ax + bx)
    out[1, 3] = 0.5 * (ay + by)
    out[2, 3] = 0.5 * (az + bz)
    dx, dy, dz = bx - ax, by - ay, bz - az
    n = math.sqrt(dx * dx + dy * dy + dz * dz)
    if n < 1e-12:
        return out
    zx, zy, zz = dx / n, dy / n, dz / n
    # x = helper x z, with helper = e_x unless z is near e_x (then e_y)
    if abs(zx) < 0.9:
        xx, xy, xz = 0.0, -zz, zy
    else:
        xx, xy, xz = zz, 0.0, -zx
    k = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / k, xy / k, xz / k
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    out[:3, 0] = (xx, xy, xz)
    out[:3, 1] = (yx, yy, yz)
    out[:3, 2] = (zx, zy, zz)
    return out


def point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points (n, 3) to the segment a-b (each (3,)). Shape (n,), metres."""
    d = b - a
    dd = float(d @ d)
    if dd < 1e-300:
        return np.linalg.norm(points - a, axis=1)
    t = np.clip((points - a) @ d / dd, 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * d), axis=1)


def segment_segment_closest(
    p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points between segments p1-q1 and p2-q2, vectorised over leading axes.

    Args:
        p1, q1: first segments' endpoints, shape (..., 3).
        p2, q2: second segments' endpoints, shape (..., 3) (broadcastable with the first).

    Returns:
        (distance, c1, c2): distance shape (...), closest points c1 on segment 1 and c2
        on segment 2, shape (..., 3). Degenerate (point) segments are handled.
    """
    s, t, dist = segment_segment_params(p1, q1 - p1, p2, q2 - p2)
    c1 = p1 + s[..., None] * (q1 - p1)
    c2 = p2 + t[..., None] * (q2 - p2)
    return dist, c1, c2


def segment_segment_params(
    p1: np.ndarray, d1: np.ndarray, p2: np.ndarray, d2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segment parameters (s, t) in [0, 1] of the closest points and the distance.

    Segments are ``p1 + s d1`` and ``p2 + t d2``, arrays broadcastable to (..., 3).

    Algorithm (Ericson, *Real-Time Collision Detection* 5.1.9): s from the infinite
    lines (0 if parallel), clamped; t = best for that s, clamped; then s = best for
    that t, clamped. The last step is always taken: it can only lower the distance, and
    it makes (nearly) parallel pairs exact up to rounding.
    """
    r = p1 - p2
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    b = np.einsum("...i,...i->...", d1, d2)
    c = np.einsum("...i,...i->...", d1, r)
    f = np.einsum("...i,...i->...", d2, r)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 0.0, (b * f - c * e) / denom, 0.0)
        s = np.clip(s, 0.0, 1.0)
        t = np.where(e > 0.0, np.clip((b * s + f) / e, 0.0, 1.0), 0.0)
        s = np.where(a > 0.0, np.clip((b * t - c) / a, 0.0, 1.0), 0.0)
    diff = r + s[..., None] * d1 - t[..., None] * d2
    dist = np.sqrt(np.einsum("...i,...i->...", diff, diff))
    return s, t, dist


def segment_segment_closest_scalar(p1, q1, p2, q2) -> tuple[float, tuple, tuple]:
    """Single-pair version of ``segment_segment_closest`` in plain Python floats.

    Arguments are 3-sequences; returns (distance, c1, c2) with c1, c2 as 3-tuples.
    """
    d1 = (q1[0] - p1[0], q1[1] - p1[1], q1[2] - p1[2])
    d2 = (q2[0] - p2[0], q2[1] - p2[1], q2[2] - p2[2])
    r = (p1[0] - p2[0], p1[1] - p2[1], p1[2] - p2[2])
    a = d1[0] * d1[0] + d1[1] * d1[1] + d1[2] * d1[2]
    e = d2[0] * d2[0] + d2[1] * d2[1] + d2[2] * d2[2]
    b = d1[0] * d2[0] + d1[1] * d2[1] + d1[2] * d2[2]
    c = d1[0] * r[0] + d1[1] * r[1] + d1[2] * r[2]
    f = d2[0] * r[0] + d2[1] * r[1] + d2[2] * r[2]
    denom = a * e - b * b
    s = (b * f - c * e) / denom if denom > 0.0 else 0.0
    s = min(max(s, 0.0), 1.0)
    t = min(max((b * s + f) / e, 0.0), 1.0) if e > 0.0 else 0.0
    s = min(max((b * t - c) / a, 0.0), 1.0) if a > 0.0 else 0.0
    c1 = (p1[0] + s * d1[0], p1[1] + s * d1[1], p1[2] + s * d1[2])
    c2 = (p2[0] + t * d2[0], p2[1] + t * d2[1], p2[2] + t * d2[2])
    dist = ((c1[0] - c2[0]) ** 2 + (c1[1] - c2[1]) ** 2 + (c1[2] - c2[2]) ** 2) ** 0.5
    return dist, c1, c2


# --------------------------------------------------------------------------- compiled kernels
# numba is optional (cellguard.core.jit): without it the numpy versions are used.
# The kernels compute exactly the same formulas; tests compare both paths.


def _segseg_py(px, py, pz, qx, qy, qz, ux, uy, uz, vx, vy, vz):
    """Squared distance between segments p-q and u-v and the parameters of the closest
    points: (d2, s on u-v, t on p-q), scalars in and out (for the compiled kernels)."""
    d1x = vx - ux
    d1y = vy - uy
    d1z = vz - uz
    d2x = qx - px
    d2y = qy - py
    d2z = qz - pz
    rx = ux - px
    ry = uy - py
    rz = uz - pz
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    b = d1x * d2x + d1y * d2y + d1z * d2z
    c = d1x * rx + d1y * ry + d1z * rz
    f = d2x * rx + d2y * ry + d2z * rz
    denom = a * e - b * b
    s = (b * f - c * e) / denom if denom > 0.0 else 0.0
    s = min(max(s, 0.0), 1.0)
    t = min(max((b * s + f) / e, 0.0), 1.0) if e > 0.0 else 0.0
    s = min(max((b * t - c) / a, 0.0), 1.0) if a > 0.0 else 0.0
    wx = rx + s * d1x - t * d2x
    wy = ry + s * d1y - t * d2y
    wz = rz + s * d1z - t * d2z
    return wx * wx + wy * wy + wz * wz, s, t


segseg = numba.njit(cache=True, nogil=True, inline="always")(_segseg_py) if HAVE_NUMBA else _segseg_py


def _capsule_min_py(poses, cap_link, cap_a, cap_b, cap_r, ha, hb, hr, table):
    """Minimum over all (robot capsule, human capsule) pairs, plain Python loops.

    Args:
        poses: (L, 4, 4) base_from_link. cap_link: (n,) int link index per capsule.
        cap_a, cap_b: (n, 3) capsule axis endpoints in link frame. cap_r: (n,) radii.
        ha, hb: (m, 3) human segment endpoints in base. hr: (m,) radii.
        table: (n, m) output array, filled with every pair's signed distance (metres).

    Returns:
        (best_i, best_j, out) with out = [d, rx, ry, rz, hx, hy, hz] (signed distance and
        the closest surface points on the robot and human capsules, base frame).
    """
    n = cap_a.shape[0]
    m = ha.shape[0]
    best = 1e300
    bi = -1
    bj = -1
    out = np.zeros(7)
    ra = np.empty(3)
    rb = np.empty(3)
    for i in range(n):
        li = cap_link[i]
        for k in range(3):
            ra[k] = poses[li, k, 0] * cap_a[i, 0] + poses[li, k, 1] * cap_a[i, 1] + poses[li, k, 2] * cap_a[i, 2] + poses[li, k, 3]
            rb[k] = poses[li, k, 0] * cap_b[i, 0] + poses[li, k, 1] * cap_b[i, 1] + poses[li, k, 2] * cap_b[i, 2] + poses[li, k, 3]
        for j in range(m):
            _, s, t = segseg(ha[j, 0], ha[j, 1], ha[j, 2], hb[j, 0], hb[j, 1], hb[j, 2],
                             ra[0], ra[1], ra[2], rb[0], rb[1], rb[2])
            c1x = ra[0] + s * (rb[0] - ra[0])
            c1y = ra[1] + s * (rb[1] - ra[1])
            c1z = ra[2] + s * (rb[2] - ra[2])
            c2x = ha[j, 0] + t * (hb[j, 0] - ha[j, 0])
            c2y = ha[j, 1] + t * (hb[j, 1] - ha[j, 1])
            c2z = ha[j, 2] + t * (hb[j, 2] - ha[j, 2])
            ux = c2x - c1x
            uy = c2y - c1y
            uz = c2z - c1z
            axis = (ux * ux + uy * uy + uz * uz) ** 0.5
            d = axis - cap_r[i] - hr[j]
            table[i, j] = d
            if d < best:
                best = d
                bi = i
                bj = j
                if axis > 1e-12:
                    ux /= axis
                    uy /= axis
                    uz /= axis
                    out[1] = c1x + cap_r[i] * ux
                    out[2] = c1y + cap_r[i] * uy
                    out[3] = c1z + cap_r[i] * uz
                    out[4] = c2x - hr[j] * ux
                    out[5] = c2y - hr[j] * uy
                    out[6] = c2z - hr[j] * uz
                else:
                    out[1] = c1x
                    out[2] = c1y
                    out[3] = c1z
                    out[4] = c2x
                    out[5] = c2y
                    out[6] = c2z
    out[0] = best
    return bi, bj, out


def _capsule_min_np(poses, cap_link, cap_a, cap_b, cap_r, ha, hb, hr, table):
    """numpy version of ``_capsule_min_py`` (same signature and results)."""
    rot = poses[cap_link, :3, :3]
    trans = poses[cap_link, :3, 3]
    ra = np.einsum("nij,nj->ni", rot, cap_a) + trans
    rb = np.einsum("nij,nj->ni", rot, cap_b) + trans
    _, _, axis_dist = segment_segment_params(ra[:, None, :], (rb - ra)[:, None, :], ha[None], (hb - ha)[None])
    d = axis_dist - cap_r[:, None] - hr[None, :]
    table[...] = d
    k = int(np.argmin(d))
    i, j = divmod(k, d.shape[1])
    axis, c1, c2 = segment_segment_closest_scalar(ra[i].tolist(), rb[i].tolist(), ha[j].tolist(), hb[j].tolist())
    c1 = np.array(c1)
    c2 = np.array(c2)
    out = np.zeros(7)
    out[0] = d[i, j]
    if axis > 1e-12:
        u = (c2 - c1) / axis
        out[1:4] = c1 + cap_r[i] * u
        out[4:7] = c2 - hr[j] * u
    else:
        out[1:4] = c1
        out[4:7] = c2
    return i, j, out


if HAVE_NUMBA:
    capsule_min = numba.njit(cache=True, nogil=True)(_capsule_min_py)
else:  # pragma: no cover
    capsule_min = _capsule_min_np


def _chain_fk_py(q, parent, kind, axis, qidx, mult, off, origins, out):
    """Forward kinematics of a flattened tree (see ``cellguard.core.kinematics.Chain``).

    ``out`` (n_links, 4, 4) receives base_from_link; kind 0 fixed, 1 revolute, 2 prismatic.
    """
    n = parent.shape[0]
    loc = np.empty((4, 4))
    mot = np.empty((4, 4))
    for i in range(n):
        k = kind[i]
        if k == 0:
            for r in range(4):
                for c in range(4):
                    loc[r, c] = origins[i, r, c]
        else:
            v = q[qidx[i]] * mult[i] + off[i]
            x = axis[i, 0]
            y = axis[i, 1]
            z = axis[i, 2]
            for r in range(4):
                for c in range(4):
                    mot[r, c] = 1.0 if r == c else 0.0
            if k == 1:
                cs = np.cos(v)
                sn = np.sin(v)
                t = 1.0 - cs
                mot[0, 0] = t * x * x + cs
                mot[0, 1] = t * x * y - sn * z
                mot[0, 2] = t * x * z + sn * y
                mot[1, 0] = t * x * y + sn * z
                mot[1, 1] = t * y * y + cs
                mot[1, 2] = t * y * z - sn * x
                mot[2, 0] = t * x * z - sn * y
                mot[2, 1] = t * y * z + sn * x
                mot[2, 2] = t * z * z + cs
            else:
                mot[0, 3] = x * v
                mot[1, 3] = y * v
                mot[2, 3] = z * v
            for r in range(4):
                for c in range(4):
                    acc = 0.0
                    for j in range(4):
                        acc += origins[i, r, j] * mot[j, c]
                    loc[r, c] = acc
        p = parent[i]
        if p < 0:
            for r in range(4):
                for c in range(4):
                    out[i, r, c] = loc[r, c]
        else:
            for r in range(4):
                for c in range(4):
                    acc = 0.0
                    for j in range(4):
                        acc += out[p, r, j] * loc[j, c]
                    out[i, r, c] = acc
    return out


chain_fk = numba.njit(cache=True, nogil=True)(_chain_fk_py) if HAVE_NUMBA else None

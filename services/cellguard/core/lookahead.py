"""Look-ahead: how close can the person and the robot get before the robot acts on a command?

The governor's command takes effect only after the reaction time T_r; the separation it must
respect is the minimum, over that horizon, of the *predicted* separation:

* robot: the current joints advanced by their velocity, ``q + qdot * tau`` (clipped to the
  joint limits; the controller does not publish its planned trajectory, so the known-trajectory
  variant is not available here);
* person: each segment grown by the largest human speed times ``tau`` (``grow``), or moved by its
  measured velocity times ``tau`` (``extrapolate``).

Two ways to evaluate it:

* ``geometric``: distance queries (``Workspace.min_distance``) at a few predicted instants,
  ``tau = H k / n`` for k = 1..n (plus the measured separation at tau = 0);
* ``bound``: ``d - (v_h + v_r_max) * H`` with ``v_r_max`` the fastest point of the robot's collision
  geometry at the current joint velocities. A strict lower bound of the predicted separation
  (the distance between two bodies changes no faster than the sum of their fastest points'
  speeds); cheap, and it needs no human pose.

Robot velocities come from link twists: for a point p on link L, ``v(p) = omega_L x p + c_L``
(base frame), with ``omega_L = sum qdot_j a_j`` and ``c_L = -sum qdot_j a_j x o_j`` over the
revolute joints j on the path to L (``+ qdot_j a_j`` for prismatic ones). This is the same
linear map as ``Chain.jacobian_point(q, L, p) @ qdot``, evaluated for many points at once.

Units: metres, seconds, radians; every point in the robot base frame.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from cellguard.core.jit import HAVE_NUMBA, numba as _numba

HUMAN_PREDICTIONS = ("grow", "extrapolate")
LOOKAHEAD_METHODS = ("geometric", "bound")


def _speeds_py(poses, parent, kind, axis, qidx, mult, qd, link_index, point, toward,
               hull_link, hull_pts, hull_r, omega, c, out):
    """Link twists and speeds, plain loops (compiled with numba when available).

    Fills omega, c (n_links, 3) and out = [speed of ``point`` on ``link_index`` along
    ``toward`` (or its full speed if toward is all zeros), largest hull-point speed,
    vx, vy, vz of the point].
    """
    n = poses.shape[0]
    for i in range(n):
        p = parent[i]
        for k in range(3):
            omega[i, k] = omega[p, k] if p >= 0 else 0.0
            c[i, k] = c[p, k] if p >= 0 else 0.0
        if p < 0 or qidx[i] < 0 or kind[i] == 0:
            continue
        r = qd[qidx[i]] * mult[i]
        ax = poses[i, 0, 0] * axis[i, 0] + poses[i, 0, 1] * axis[i, 1] + poses[i, 0, 2] * axis[i, 2]
        ay = poses[i, 1, 0] * axis[i, 0] + poses[i, 1, 1] * axis[i, 1] + poses[i, 1, 2] * axis[i, 2]
        az = poses[i, 2, 0] * axis[i, 0] + poses[i, 2, 1] * axis[i, 1] + poses[i, 2, 2] * axis[i, 2]
        if kind[i] == 1:   # revolute: omega += a r; c -= (a r) x o
            wx, wy, wz = ax * r, ay * r, az * r
            ox, oy, oz = poses[i, 0, 3], poses[i, 1, 3], poses[i, 2, 3]
            omega[i, 0] += wx
            omega[i, 1] += wy
            omega[i, 2] += wz
            c[i, 0] -= wy * oz - wz * oy
            c[i, 1] -= wz * ox - wx * oz
            c[i, 2] -= wx * oy - wy * ox
        else:              # prismatic: c += a r
            c[i, 0] += ax * r
            c[i, 1] += ay * r
            c[i, 2] += az * r
    li = link_index
    px, py, pz = point[0], point[1], point[2]
    vx = omega[li, 1] * pz - omega[li, 2] * py + c[li, 0]
    vy = omega[li, 2] * px - omega[li, 0] * pz + c[li, 1]
    vz = omega[li, 0] * py - omega[li, 1] * px + c[li, 2]
    if toward[0] == 0.0 and toward[1] == 0.0 and toward[2] == 0.0:
        out[0] = (vx * vx + vy * vy + vz * vz) ** 0.5
    else:
        out[0] = vx * toward[0] + vy * toward[1] + vz * toward[2]
    best = 0.0
    for j in range(hull_link.shape[0]):
        L = hull_link[j]
        q0, q1, q2 = hull_pts[j, 0], hull_pts[j, 1], hull_pts[j, 2]
        x = poses[L, 0, 0] * q0 + poses[L, 0, 1] * q1 + poses[L, 0, 2] * q2 + poses[L, 0, 3]
        y = poses[L, 1, 0] * q0 + poses[L, 1, 1] * q1 + poses[L, 1, 2] * q2 + poses[L, 1, 3]
        z = poses[L, 2, 0] * q0 + poses[L, 2, 1] * q1 + poses[L, 2, 2] * q2 + poses[L, 2, 3]
        ux = omega[L, 1] * z - omega[L, 2] * y + c[L, 0]
        uy = omega[L, 2] * x - omega[L, 0] * z + c[L, 1]
        uz = omega[L, 0] * y - omega[L, 1] * x + c[L, 2]
        w2 = omega[L, 0] ** 2 + omega[L, 1] ** 2 + omega[L, 2] ** 2
        s = (ux * ux + uy * uy + uz * uz) ** 0.5 + hull_r[j] * w2 ** 0.5
        if s > best:
            best = s
    out[1] = best
    out[2], out[3], out[4] = vx, vy, vz


_speeds = _numba.njit(cache=True, nogil=True)(_speeds_py) if HAVE_NUMBA else _speeds_py


class RobotMotion:
    """Velocities of points of the robot from joint positions and velocities.

    ``model`` is a ``cellguard.core.robot_model.RobotModel``; the hull points of its collision
    primitives (capsule axis ends plus radius, box corners, mesh vertices) bound the robot's
    surface speed: a rigid body's point velocities are affine in the point, so the fastest point
    of a convex hull is a hull vertex.
    """

    def __init__(self, model):
        chain = model.chain
        self.chain = chain
        self._parent = np.array(chain.parent_index, dtype=np.int64)
        self._kind = np.array(chain.joint_kind, dtype=np.int64)
        self._axis = np.array(chain.joint_axis, dtype=float)
        self._qidx = np.array(chain.q_index, dtype=np.int64)
        self._mult = np.array(chain.q_multiplier, dtype=float)
        body_link = {}
        pts, links, radii = [], [], []
        for prim in model.primitives:
            li = chain.link_index(prim.link)
            body_link.setdefault(prim.body, li)
            r = prim.radius_m if prim.kind in ("capsule", "sphere", "cylinder") else 0.0
            for p in prim.points_in_link():
                pts.append(p)
                links.append(li)
                radii.append(r)
        self._hull_pts = np.array(pts, dtype=float).reshape(-1, 3)
        self._hull_link = np.array(links, dtype=np.int64)
        self._hull_r = np.array(radii, dtype=float)
        self._body_link = body_link
        self._omega = np.zeros((chain.n_links, 3))
        self._c = np.zeros((chain.n_links, 3))
        self._out = np.zeros(5)
        self._zero3 = np.zeros(3)
        self.lower_rad = np.asarray(chain.lower_rad, dtype=float)
        self.upper_rad = np.asarray(chain.upper_rad, dtype=float)

    def body_link_index(self, body: str) -> int:
        """Link index of a body name as the distance service reports it (link or tool name)."""
        try:
            return self._body_link[body]
        except KeyError:
            return self.chain.link_index(body)   # raises UnknownName listing the links

    def _run(self, q_rad, qdot_rad_s, link_index, point_in_base, toward_unit):
        q = np.asarray(q_rad, dtype=float)
        qd = np.asarray(qdot_rad_s, dtype=float)
        if qd.shape != q.shape:
            raise ValueError(f"joint velocities shape {qd.shape} != positions shape {q.shape}")
        poses = self.chain.link_poses(q)
        _speeds(poses, self._parent, self._kind, self._axis, self._qidx, self._mult, qd, int(link_index),
                np.asarray(point_in_base, dtype=float), self._zero3 if toward_unit is None else np.asarray(toward_unit, float),
                self._hull_link, self._hull_pts, self._hull_r, self._omega, self._c, self._out)
        return self._out

    def point_velocity(self, q_rad, qdot_rad_s, link_index: int, point_in_base) -> np.ndarray:
        """Velocity (m/s, shape (3,)) of a point rigidly attached to a link, base frame
        (``Chain.jacobian_point(q, link, p) @ qdot``)."""
        return self._run(q_rad, qdot_rad_s, link_index, point_in_base, None)[2:5].copy()

    def speeds(self, q_rad, qdot_rad_s, link_index: int, point_in_base, toward_unit) -> tuple[float, float]:
        """(speed of the point along ``toward_unit``, largest surface speed of the robot), m/s.

        ``toward_unit``: unit vector from the robot point to the person, or None: then the
        first value is the point's full speed.
        """
        out = self._run(q_rad, qdot_rad_s, link_index, point_in_base, toward_unit)
        return float(out[0]), float(out[1])

    def max_surface_speed_mps(self, q_rad, qdot_rad_s) -> float:
        """Upper bound of the speed of any point of the collision geometry (m/s)."""
        return float(self._run(q_rad, qdot_rad_s, 0, self._zero3, None)[1])

    def snapshot(self, q_rad, qdot_rad_s, *, other_qdot_rad_s=None) -> "MotionSnapshot":
        """Twists of every link at one robot state, for cheap point queries afterwards.

        ``other_qdot_rad_s``: a second joint velocity at the same pose (the governor's speed
        supervision uses a windowed mean): its surface-speed bound comes in
        ``other_max_surface_speed_mps``, for the cost of the twists only (one forward
        kinematics for both)."""
        q = np.asarray(q_rad, dtype=float)
        qd = np.asarray(qdot_rad_s, dtype=float)
        if qd.shape != q.shape:
            raise ValueError(f"joint velocities shape {qd.shape} != positions shape {q.shape}")
        poses = self.chain.link_poses(q)
        other = math.nan
        if other_qdot_rad_s is not None:
            qo = np.asarray(other_qdot_rad_s, dtype=float)
            if qo.shape != q.shape:
                raise ValueError(f"other joint velocities shape {qo.shape} != positions shape {q.shape}")
            other = float(self._speeds_at(poses, qo)[1])
        out = self._speeds_at(poses, qd)       # last: omega and c are this velocity's
        return MotionSnapshot(tuple(map(tuple, self._omega.tolist())), tuple(map(tuple, self._c.tolist())),
                              float(out[1]), other)

    def _speeds_at(self, poses, qd):
        _speeds(poses, self._parent, self._kind, self._axis, self._qidx, self._mult, qd, 0, self._zero3, self._zero3,
                self._hull_link, self._hull_pts, self._hull_r, self._omega, self._c, self._out)
        return self._out

    def advance(self, q_rad, qdot_rad_s, tau_s: float) -> np.ndarray:
        """Joints advanced by their velocity for ``tau_s``, clipped to the limits."""
        q = np.asarray(q_rad, dtype=float) + np.asarray(qdot_rad_s, dtype=float) * tau_s
        return np.clip(q, self.lower_rad, self.upper_rad)


@dataclass(frozen=True)
class MotionSnapshot:
    """Link twists at one robot state (base frame): ``omega`` rad/s and ``c`` m/s per link, so
    a point p on link L moves at ``omega[L] x p + c[L]``; ``max_surface_speed_mps`` bounds every
    point of the collision geometry; ``other_max_surface_speed_mps`` the same bound for the
    second velocity ``snapshot`` was given (NaN: none)."""

    omega: tuple
    c: tuple
    max_surface_speed_mps: float
    other_max_surface_speed_mps: float = math.nan

    def speed_toward(self, link_index: int, px: float, py: float, pz: float, ux: float, uy: float, uz: float) -> float:
        """Speed (m/s) of point p on the link along the unit vector u (negative: moving away)."""
        wx, wy, wz = self.omega[link_index]
        cx, cy, cz = self.c[link_index]
        return ((wy * pz - wz * py + cx) * ux + (wz * px - wx * pz + cy) * uy + (wx * py - wy * px + cz) * uz)

    def speed(self, link_index: int, px: float, py: float, pz: float) -> float:
        wx, wy, wz = self.omega[link_index]
        cx, cy, cz = self.c[link_index]
        vx, vy, vz = wy * pz - wz * py + cx, wz * px - wx * pz + cy, wx * py - wy * px + cz
        return math.sqrt(vx * vx + vy * vy + vz * vz)


@dataclass(frozen=True)
class HumanEstimate:
    """The person's newest segments and endpoint velocities, base frame.

    a, b: shape (n, 3) metres; va, vb: shape (n, 3) m/s; radius_m: shape (n,);
    speed_mps: the largest endpoint speed; stamp_ns: the newest sample's stamp.
    """

    names: tuple[str, ...]
    a: np.ndarray
    b: np.ndarray
    radius_m: np.ndarray
    va: np.ndarray
    vb: np.ndarray
    speed_mps: float
    stamp_ns: int


class HumanMotion:
    """Human segment velocities from successive poses of one source (finite differences
    over at least ``window_s``, so mocap noise is not amplified by a 2 ms step)."""

    def __init__(self, window_s: float = 0.02, max_history: int = 64):
        self.window_ns = int(window_s * 1e9)
        self._hist: deque = deque(maxlen=max_history)

    def add(self, stamp_ns: int, names, a, b, radius_m) -> None:
        if self._hist and stamp_ns <= self._hist[-1][0]:
            return
        self._hist.append((int(stamp_ns), tuple(names), np.asarray(a, float), np.asarray(b, float),
                           np.asarray(radius_m, float)))

    def estimate(self) -> HumanEstimate | None:
        if not self._hist:
            return None
        t1, names, a1, b1, r1 = self._hist[-1]
        ref = None
        for item in reversed(self._hist):
            if t1 - item[0] >= self.window_ns:
                ref = item
                break
        if ref is None or ref[1] != names or ref[2].shape != a1.shape:
            zero = np.zeros_like(a1)
            return HumanEstimate(names, a1, b1, r1, zero, zero, math.nan if ref is None else math.nan, t1)
        dt = (t1 - ref[0]) * 1e-9
        va, vb = (a1 - ref[2]) / dt, (b1 - ref[3]) / dt
        speed = float(max(np.sqrt((va * va).sum(axis=1)).max(), np.sqrt((vb * vb).sum(axis=1)).max()))
        return HumanEstimate(names, a1, b1, r1, va, vb, speed, t1)


def predicted_segments(est: HumanEstimate, tau_s: float, *, mode: str, human_speed_mps: float, margin_m: float = 0.0):
    """HumanSegments at ``tau_s`` ahead: grown by ``human_speed_mps * tau_s`` (``grow``) or moved
    by the measured velocity (``extrapolate``); ``margin_m`` is added to every radius."""
    # local: cellguard.core.workspace costs the governor 0.04 s at start-up; the bound method needs none
    from cellguard.core.workspace import HumanSegment

    out = []
    for i, name in enumerate(est.names):
        if mode == "extrapolate":
            a, b, r = est.a[i] + est.va[i] * tau_s, est.b[i] + est.vb[i] * tau_s, est.radius_m[i] + margin_m
        else:
            a, b, r = est.a[i], est.b[i], est.radius_m[i] + human_speed_mps * tau_s + margin_m
        out.append(HumanSegment(name=name, a=a, b=b, radius_m=float(r)))
    return out


def geometric_min_separation_m(workspace, motion: RobotMotion, q_rad, qdot_rad_s, est: HumanEstimate, *,
                               horizon_s: float, steps: int, mode: str, human_speed_mps: float,
                               robot_speed_max_mps: float, robot_age_s: float = 0.0,
                               human_age_s: float = 0.0) -> float:
    """Minimum predicted separation over ``tau`` in (0, horizon], ``steps`` instants (metres).

    The samples' own ages are added (a 10 ms old pose is 10 ms further behind the person).
    Between instants the separation can dip by at most the distance both move in half a
    step, which is subtracted, so the result stays a lower bound of the continuous minimum
    under the prediction.
    """
    best = math.inf
    dt = horizon_s / steps
    for k in range(1, steps + 1):
        tau = dt * k
        q = motion.advance(q_rad, qdot_rad_s, tau + robot_age_s)
        segs = predicted_segments(est, tau + human_age_s, mode=mode, human_speed_mps=human_speed_mps)
        d = workspace.min_distance(q, segs).distance_m
        best = min(best, d)
    return best - (human_speed_mps + robot_speed_max_mps) * 0.5 * dt


def bound_min_separation_m(separation_m: float, *, horizon_s: float, human_speed_mps: float,
                           robot_speed_max_mps: float, robot_age_s: float = 0.0, human_age_s: float = 0.0) -> float:
    """``d - v_h (H + age_h) - v_r_max (H + age_r)``: a lower bound of the separation over the
    horizon (metres, may be negative)."""
    return separation_m - human_speed_mps * (horizon_s + human_age_s) - robot_speed_max_mps * (horizon_s + robot_age_s)

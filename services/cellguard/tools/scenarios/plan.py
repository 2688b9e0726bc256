"""Where the scripted person goes: approach targets placed on the robot's own program.

The robot program is the emulator's pick-and-place loop (``cellguard_emulator.trajectory``);
a target part (base column, upper arm, forearm, tool) is posed by forward kinematics at the
*meeting phase* ``tau_meet_s`` of the program (by default on the long swing from pick to place,
where joint 1 passes ``meet_joint1_rad``: the robot is near its fastest there). The hand:

- the person walks in (``walk_speed_mps``, from ``walk_in_m`` further out, so every law
  starts with the robot at full speed), then the hand starts ``start_distance_m`` back along
  its approach line and moves along it at the scenario's hand speed (trapezoidal profile,
  ``accel_mps2``, from rest);
- ends ``depth_m`` inside the path of a moving part (the hand capsule would overlap the
  part at ``tau_meet_s``: without a speed monitor the robot runs into the hand), or
  ``clearance_m`` short of a part that does not move (the base column; the hand itself never
  touches the robot);
- arrives when the part is still ``lead_m`` away (surface distance, robot at full speed): the
  runner starts the script so that script time of arrival = when the robot is at
  ``tau_meet_s - lead_s``;
- holds, withdraws along the same line, then walks back out (the person leaves the cell) and
  stays away for ``away_s``.

Directions (unit vector of the hand's motion): ``head_on`` horizontal towards the robot's z
axis at the part's azimuth (from the side the part swings to when the part is within 0.12 m
of the axis, where a frontal approach would meet the tool first); ``oblique`` that direction
turned 45 degrees about z towards the robot's front and descending 20 degrees; ``closing``
horizontal, against the part's velocity (closing speed = hand + robot).

All geometry here uses the project's enclosing capsule model (fast, conservative); the
evaluation uses the CAD meshes. Metres, radians, robot base frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from cellguard_mocap.motion import ArmScript

PARTS = {
    "base_column": ("base_link", "link_1"),
    "upper_arm": ("link_2",),
    "forearm": ("link_3", "link_4"),
    "tool": ("link_5", "link_6"),
}
DIRECTIONS = ("head_on", "oblique", "closing", "behind")
NEAR_AXIS_M = 0.12
STATIC_PART_MPS = 0.15       # a part slower than this at full speed counts as not moving (upper arm: ~0.07)
MARCH_STEP_M = 0.0025


class PlanError(ValueError):
    pass


@dataclass(frozen=True)
class Program:
    """The emulated robot's program (joint trajectory at 100 % override)."""

    program_speed_fraction: float = 0.5

    @property
    def trajectory(self):
        return _trajectory(self.program_speed_fraction)


@lru_cache(maxsize=8)
def _trajectory(fraction: float):
    # local: the emulator's trajectory (scipy) costs 0.8 s at import; a suite is checked without it
    from cellguard_emulator.trajectory import PickPlaceTrajectory

    return PickPlaceTrajectory(program_speed_fraction=fraction)


@lru_cache(maxsize=2)
def capsule_workspace():
    # local: the robot model and workspace (fcl, numba kernels) cost 0.4 s at import; a suite is checked without them
    from cellguard.core.robot_model import load_robot_model
    from cellguard.core.workspace import Workspace

    return Workspace(load_robot_model())


def _part_reference_in_link(ws, part: str) -> list[tuple[int, np.ndarray]]:
    """(link index, centre point in link frame) of each capsule of the part."""
    out = []
    for prim in ws.model.primitives:
        if prim.link in PARTS[part] and prim.kind == "capsule":
            a, b = prim.endpoints_in_link()
            out.append((ws.model.chain.link_index(prim.link), 0.5 * (a + b), prim.radius_m))
    if not out:
        raise PlanError(f"part {part!r}: no capsules for links {PARTS[part]}")
    return out


def part_reference(part: str, q_rad) -> np.ndarray:
    """A point at the centre of a part (radius-weighted mean of its capsule centres), base frame."""
    ws = capsule_workspace()
    poses = ws.model.chain.link_poses(np.asarray(q_rad, dtype=float))
    pts, w = [], []
    for li, c, r in _part_reference_in_link(ws, part):
        pts.append(poses[li][:3, :3] @ c + poses[li][:3, 3])
        w.append(r)
    return np.average(np.array(pts), axis=0, weights=np.array(w))


def meeting_phase(program: Program, joint1_rad: float) -> float:
    """Trajectory time on the long swing (the segment with the largest joint-1 travel) at
    which joint 1 passes ``joint1_rad``."""
    tr = program.trajectory
    seg = max(tr._segments, key=lambda s: abs(float(s.dq_rad[0])))
    lo, hi = seg.start_tau_s, seg.start_tau_s + seg.duration_s
    q_lo, q_hi = tr.position_rad(lo)[0], tr.position_rad(hi)[0]
    if not min(q_lo, q_hi) <= joint1_rad <= max(q_lo, q_hi):
        raise PlanError(f"meet_joint1_rad {joint1_rad}: the long swing covers [{min(q_lo, q_hi):.3f}, "
                        f"{max(q_lo, q_hi):.3f}] rad")
    sign = 1.0 if q_hi > q_lo else -1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if sign * (tr.position_rad(mid)[0] - joint1_rad) < 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _arm_segments(tip: np.ndarray, reach_dir: np.ndarray, arm: dict):
    # local: as capsule_workspace
    from cellguard.core.workspace import HumanSegment

    wrist = tip - reach_dir * arm["hand_length_m"]
    elbow = wrist - reach_dir * arm["forearm_length_m"] + np.array([0.0, 0.0, -arm["elbow_drop_m"]])
    return [HumanSegment("forearm", elbow, wrist, arm["forearm_radius_m"]),
            HumanSegment("hand", wrist, tip, arm["hand_radius_m"])]


def distances(q_rad, tip, reach_dir, arm) -> dict[str, float]:
    """Per robot body (link) capsule distance to the arm with its hand tip at ``tip``."""
    res = capsule_workspace().min_distance(np.asarray(q_rad, float), _arm_segments(tip, reach_dir, arm), pairs=True)
    return res.per_body_m()


def _horizontal(v: np.ndarray) -> np.ndarray:
    h = np.array([v[0], v[1], 0.0])
    n = np.linalg.norm(h)
    return h / n if n > 1e-9 else h


def _rot_z(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


@dataclass(frozen=True)
class ApproachPlan:
    script: dict                   # ArmScript data (without start_file / dropouts / active)
    arrival_script_s: float        # script time at which the hand reaches its end point
    sync_tau_s: float              # robot program phase (full speed) at that script time
    info: dict = field(default_factory=dict)


def plan_approach(*, part: str, direction: str, hand_speed_mps: float, program: Program, arm: dict,
                  meet_joint1_rad: float = -0.35, start_distance_m: float = 0.9, accel_mps2: float = 8.0,
                  depth_m: float = 0.03, clearance_m: float = 0.03, lead_m: float = 0.15,
                  max_lead_s: float = 0.8, hold_s: float = 1.5, withdraw_speed_mps: float = 1.0,
                  walk_in_m: float = 2.5, walk_speed_mps: float = 1.6, away_s: float = 2.0,
                  end_distance_m: float | None = None) -> ApproachPlan:
    """An approach of the hand towards ``part`` (see the module docstring).

    ``end_distance_m`` (optional): stop the hand where its capsule distance to the whole robot
    at the meeting phase is this (e.g. inside the slow zone), instead of depth/clearance.
    """
    if part not in PARTS:
        raise PlanError(f"target {part!r}: valid: {', '.join(PARTS)}")
    if direction not in DIRECTIONS:
        raise PlanError(f"direction {direction!r}: valid: {', '.join(DIRECTIONS)}")
    tr = program.trajectory
    tau = meeting_phase(program, meet_joint1_rad)
    q = tr.position_rad(tau)
    ref = part_reference(part, q)
    dt = 1e-3
    v_part = (part_reference(part, tr.position_rad(tau + dt)) - part_reference(part, tr.position_rad(tau - dt))) / (2 * dt)
    part_speed = float(np.linalg.norm(v_part))
    moving = part_speed >= STATIC_PART_MPS
    radial = np.array([ref[0], ref[1], 0.0])
    if direction == "closing":
        if not moving:
            raise PlanError(f"direction closing: part {part} does not move at the meeting phase")
        d = -_horizontal(v_part)
    elif direction == "behind":
        d = _horizontal(_rot_z(np.array([1.0, 0.0, 0.0]), float(q[0])))    # from behind the robot towards its front
    else:
        if np.linalg.norm(radial) >= NEAR_AXIS_M:
            d = -_horizontal(radial)
        else:   # from the side the arm swings to, towards the axis
            swing = -1.0 if (v_part @ _rot_z(np.array([0.0, 1.0, 0.0]), float(q[0]))) < 0 else 1.0
            side = _rot_z(np.array([0.0, swing, 0.0]), float(q[0]))
            d = -side
        if direction == "oblique":
            front = _rot_z(np.array([1.0, 0.0, 0.0]), float(q[0]))
            turn = math.radians(45.0)
            # turn towards coming from the front: the start point (at -d) rotates towards +front
            cand = [_rot_z(d, turn), _rot_z(d, -turn)]
            d = min(cand, key=lambda c: float(c @ front))     # -d most along +front
            d = _horizontal(d) * math.cos(math.radians(20.0)) + np.array([0.0, 0.0, -math.sin(math.radians(20.0))])
    d = d / np.linalg.norm(d)
    bodies = PARTS[part]

    # March the hand tip along the line through ref (tip = ref - d * s) from outside inwards.
    def part_dist(s: float, q_use=q) -> float:
        per = distances(q_use, ref - d * s, d, arm)
        return min(per[b] for b in bodies if b in per)

    def robot_dist(s: float, q_use=q) -> float:
        return min(distances(q_use, ref - d * s, d, arm).values())

    s = start_distance_m
    if part_dist(s) <= 0.0:
        raise PlanError(f"{part} {direction}: the start point is already in contact; increase start_distance_m")
    mode = "end_distance" if end_distance_m is not None else ("depth" if moving else "clearance")
    goal = end_distance_m if end_distance_m is not None else (0.0 if moving else clearance_m)
    fn = robot_dist if end_distance_m is not None else part_dist
    while s > -0.3 and fn(s) > goal:
        s -= MARCH_STEP_M
    if s <= -0.3:
        raise PlanError(f"{part} {direction}: the approach line never reaches the part")
    s_end = s - depth_m if mode == "depth" else s
    end = ref - d * s_end
    # The robot's phase at arrival: lead_m (surface distance) before the meeting phase.
    lead_s = 0.0
    if moving and end_distance_m is None:
        while lead_s < max_lead_s and robot_dist(s_end, tr.position_rad(tau - lead_s)) < lead_m:
            lead_s += 0.01
    start = end - d * start_distance_m
    far = start - _horizontal(d) * walk_in_m
    moves = [
        {"label": "walk_in", "to_m": start.tolist(), "speed_mps": walk_speed_mps, "accel_mps2": accel_mps2},
        {"label": "approach", "to_m": end.tolist(), "speed_mps": hand_speed_mps, "accel_mps2": accel_mps2},
        {"label": "hold", "hold_s": hold_s},
        {"label": "withdraw", "to_m": start.tolist(), "speed_mps": withdraw_speed_mps, "accel_mps2": accel_mps2},
        {"label": "leave", "to_m": far.tolist(), "speed_mps": walk_speed_mps, "accel_mps2": accel_mps2},
        {"label": "away", "hold_s": away_s},
    ]
    script = {"start_m": far.tolist(), "reach_dir": d.tolist(), "moves": moves, "arm": dict(arm)}
    compiled = ArmScript.from_dict(script)
    arrival = compiled.events()["approach"][1]
    info = {"part": part, "direction": direction, "meet_tau_s": tau, "lead_s": round(lead_s, 3),
            "end_mode": mode, "part_speed_full_mps": part_speed, "reference_m": ref.tolist(),
            "end_m": end.tolist(), "approach_dir": d.tolist(),
            "clearance_at_arrival_m": robot_dist(s_end, tr.position_rad(tau - lead_s)),
            "part_distance_at_meet_m": part_dist(s_end)}
    return ApproachPlan(script=script, arrival_script_s=arrival, sync_tau_s=(tau - lead_s) % tr.period_s, info=info)

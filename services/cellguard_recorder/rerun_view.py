"""The virtual workspace as a Rerun recording: posed robot, arm capsules, closest points,
distance and override over time."""

from __future__ import annotations

import time

import numpy as np
import rerun as rr

from cellguard.core.robot_model import load_robot_model
from cellguard.runtime.messages import vec3
from cellguard.v1 import messages_pb2 as pb

# Closest-point line colour by governor state.
STATE_COLORS = {"RUN": (40, 180, 60), "SLOW": (240, 170, 20), "STOP": (220, 30, 30),
                "FAULT": (160, 0, 200), "INIT": (120, 120, 120)}
ROBOT_COLOR = (255, 140, 0, 150)
HUMAN_COLOR = (60, 120, 230, 180)


def _z_to(v: np.ndarray):
    """Rotation taking +z onto unit vector v, as a Rerun axis-angle."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, v)
    s = np.linalg.norm(axis)
    c = float(np.dot(z, v))
    if s < 1e-12:
        return rr.RotationAxisAngle(axis=(1.0, 0.0, 0.0), radians=0.0 if c > 0 else np.pi)
    return rr.RotationAxisAngle(axis=axis / s, radians=float(np.arctan2(s, c)))


class WorkspaceView:
    """Feeds decoded bus messages to a Rerun recording saved at ``path`` (throttled)."""

    def __init__(self, path: str, *, urdf: str | None = None, rate_hz: float = 25.0):
        self.model = load_robot_model(urdf)
        self.rec = rr.RecordingStream("cellguard_workspace")
        self.rec.save(path)
        self.period_s = 1.0 / rate_hz
        self.next_s = 0.0
        self.robot: pb.RobotState | None = None
        self.human: pb.HumanPose | None = None
        self.sep: pb.Separation | None = None
        self.cmd: pb.SpeedCommand | None = None
        self.dirty = False
        self._log_static()

    def _log_static(self) -> None:
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for i, prim in enumerate(self.model.primitives):
            if prim.kind == "capsule":
                continue
            path = f"world/robot/{prim.link}/{prim.name or i}"
            if prim.kind == "mesh":
                self.rec.log(path, rr.Mesh3D(vertex_positions=prim.vertices_m, triangle_indices=prim.faces,
                                             albedo_factor=ROBOT_COLOR), static=True)
            elif prim.kind == "box":
                self.rec.log(path, rr.Boxes3D(half_sizes=[np.asarray(prim.size_m) / 2], colors=[ROBOT_COLOR]),
                             static=True)
            elif prim.kind == "sphere":
                self.rec.log(path, rr.Ellipsoids3D(half_sizes=[[prim.radius_m] * 3], colors=[ROBOT_COLOR]),
                             static=True)
            elif prim.kind == "cylinder":
                self.rec.log(path, rr.Cylinders3D(lengths=[prim.length_m], radii=[prim.radius_m],
                                                  colors=[ROBOT_COLOR]), static=True)

    def on_message(self, stream: str, msg) -> None:
        if stream == "robot_state":
            if not msg.stale:
                self.robot = msg
        elif stream == "human":
            self.human = msg
        elif stream == "separation":
            self.sep = msg
        elif stream == "speed_cmd":
            self.cmd = msg
        else:
            return
        self.dirty = True

    def flush_if_due(self) -> None:
        now = time.monotonic()
        if not self.dirty or now < self.next_s:
            return
        self.next_s = now + self.period_s
        self.dirty = False
        stamp_s = time.time()
        self.rec.set_time("time", timestamp=stamp_s)
        if self.robot is not None and len(self.robot.positions_rad) == len(self.model.chain.joint_names):
            self._log_robot(np.asarray(self.robot.positions_rad))
        if self.human is not None:
            self._log_human(self.human)
        if self.sep is not None:
            state = self.cmd.state if self.cmd is not None else "INIT"
            if self.sep.valid:
                self.rec.log("world/closest", rr.LineStrips3D([[vec3(self.sep.robot_point), vec3(self.sep.human_point)]],
                                                             colors=[STATE_COLORS.get(state, (255, 255, 255))],
                                                             radii=[0.003],
                                                             labels=[f"{self.sep.distance_m * 1000:.0f} mm"]))
                self.rec.log("plots/distance_m", rr.Scalars(self.sep.distance_m))
            else:
                self.rec.log("world/closest", rr.Clear(recursive=False))
        if self.cmd is not None:
            self.rec.log("plots/override_percent", rr.Scalars(self.cmd.override_percent))

    def _log_robot(self, q: np.ndarray) -> None:
        poses = self.model.chain.link_poses(q)
        index = {name: i for i, name in enumerate(self.model.chain.link_names)}
        starts, lengths, radii, rots = [], [], [], []
        for i, prim in enumerate(self.model.primitives):
            base_from_prim = poses[index[prim.link]] @ prim.link_from_geometry
            if prim.kind == "capsule":
                axis = base_from_prim[:3, 2]
                a = base_from_prim[:3, 3] - axis * prim.length_m / 2
                starts.append(a)
                lengths.append(prim.length_m)
                radii.append(prim.radius_m)
                rots.append(_z_to(axis))
            else:
                self.rec.log(f"world/robot/{prim.link}/{prim.name or i}",
                             rr.Transform3D(translation=base_from_prim[:3, 3], mat3x3=base_from_prim[:3, :3]))
        if starts:
            self.rec.log("world/robot/capsules", rr.Capsules3D(lengths=lengths, radii=radii, translations=starts,
                                                              rotation_axis_angles=rots, colors=[ROBOT_COLOR]))

    def _log_human(self, pose: pb.HumanPose) -> None:
        starts, lengths, radii, rots, labels = [], [], [], [], []
        for s in pose.segments:
            a, b = np.array(vec3(s.a)), np.array(vec3(s.b))
            v = b - a
            n = float(np.linalg.norm(v))
            if not np.isfinite(n) or n < 1e-9:
                continue
            starts.append(a)
            lengths.append(n)
            radii.append(s.radius_m)
            rots.append(_z_to(v / n))
            labels.append(s.name)
        if starts:
            self.rec.log("world/human", rr.Capsules3D(lengths=lengths, radii=radii, translations=starts,
                                                      rotation_axis_angles=rots, colors=[HUMAN_COLOR], labels=labels))

    def rotate(self, path: str) -> None:
        """Go on in a new file (a new segment): what is buffered goes to the old one first; the
        robot's static geometry is logged again, so each file opens on its own."""
        self.rec.flush()
        self.rec.save(path)
        self._log_static()
        self.dirty = True

    def flush(self, *, blocking: bool = True) -> None:
        """Hand what is batched to the file (non-blocking: started, not waited for)."""
        self.rec.flush(timeout_sec=1e38 if blocking else 0.0)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()

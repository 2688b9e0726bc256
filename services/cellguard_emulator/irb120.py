"""ABB IRB-120 joint limits and speeds as the emulator uses them (radians, rad/s).

The numbers are not repeated here: they are read from the project's robot model
(models/irb120/irb120.urdf, via :class:`cellguard.core.kinematics.Chain`), the one place for them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellguard.core.kinematics import Chain
from cellguard.core.robot_model import default_urdf_path


@dataclass(frozen=True, slots=True)
class JointLimits:
    """Per-joint limits. Shapes (6,); radians and rad/s; arrays are read-only."""

    lower_rad: np.ndarray
    upper_rad: np.ndarray
    max_speed_rad_s: np.ndarray

    def __post_init__(self) -> None:
        for name in ("lower_rad", "upper_rad", "max_speed_rad_s"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if not (self.lower_rad < self.upper_rad).all() or not (self.max_speed_rad_s > 0).all():
            raise ValueError("joint limits must satisfy lower < upper and max_speed > 0")

    @property
    def n_joints(self) -> int:
        return int(self.lower_rad.shape[0])

    def contains(self, q_rad: np.ndarray, *, tol_rad: float = 1e-9) -> bool:
        q = np.asarray(q_rad, dtype=float)
        return bool(((q >= self.lower_rad - tol_rad) & (q <= self.upper_rad + tol_rad)).all())


def load_limits(urdf_path=None) -> JointLimits:
    """Joint limits of the robot model (default: the project's IRB-120 URDF)."""
    chain = Chain.from_urdf(urdf_path or default_urdf_path())
    return JointLimits(
        lower_rad=chain.lower_rad,
        upper_rad=chain.upper_rad,
        max_speed_rad_s=chain.velocity_limit_rad_s,
    )


IRB120 = load_limits()

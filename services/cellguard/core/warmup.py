"""Compile the numba kernels once and leave them in numba's on-disk cache.

``make setup`` runs this, so services start with compiled kernels instead of compiling on
their first cycle (which can take seconds on a busy 2-core machine, during which a service
cannot even handle SIGINT). Services also call ``warm_up_workspace`` before serving.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cellguard.core.lookahead import RobotMotion
from cellguard.core.robot_model import load_robot_model
from cellguard.core.workspace import HumanSegment, Workspace


def warm_up_workspace(workspace) -> None:
    """One distance query at the middle of the joint range (compiles the hot path)."""
    chain = workspace.model.chain
    q = (np.asarray(chain.lower_rad) + np.asarray(chain.upper_rad)) / 2
    segs = [HumanSegment(name="forearm", a=np.array([0.4, -0.4, 0.3]), b=np.array([0.4, -0.2, 0.3]), radius_m=0.05),
            HumanSegment(name="hand", a=np.array([0.4, -0.2, 0.3]), b=np.array([0.4, -0.05, 0.3]), radius_m=0.06)]
    workspace.min_distance(q, segs)


def warm_up_mesh_kernels() -> None:
    """Both mesh narrow-phase kernels (robots with mesh geometry: CAD URDFs, mesh tools),
    on the default model with a small mesh tool."""
    import trimesh   # local: trimesh costs 0.44 s at import; the distance service imports this module, needs none

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "tool.stl"
        trimesh.creation.box(extents=(0.05, 0.05, 0.05)).export(path)
        ws = Workspace(load_robot_model(tool={"kind": "mesh", "mesh_path": str(path), "name": "tool"}))
    warm_up_workspace(ws)
    flange = ws.model.chain.link_poses(np.zeros(ws.model.chain.n_joints))[-1, :3, 3]
    seg = HumanSegment(name="hand", a=flange + [0.0, 0.0, 0.2], b=flange + [0.0, 0.1, 0.2], radius_m=0.05)
    ws.min_distance(np.zeros(ws.model.chain.n_joints), [seg], pairs=True)


def main(argv=None) -> int:
    t0 = time.perf_counter()
    model = load_robot_model()
    warm_up_workspace(Workspace(model))
    warm_up_mesh_kernels()
    model.chain.link_poses(np.zeros(len(model.chain.joint_names)))
    n = len(model.chain.joint_names)
    RobotMotion(model)._run(np.zeros(n), np.zeros(n), 1, np.zeros(3), None)
    print(f"numba kernels compiled and cached in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

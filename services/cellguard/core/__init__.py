"""The math: robot model, kinematics, distances, the speed laws. No Zenoh, no protobuf, no bus.

geometry, kinematics, robot_model, mesh_reduction, mesh_distance, workspace (robot-to-human
separation), lookahead, speed_law, iso15066, body (the human body model), jit (numba, optional),
warmup (compiles the kernels). Imports nothing from the other layers (pyproject.toml
[tool.importlinter]; tests/test_layers.py runs the contracts in ``make test``).
"""

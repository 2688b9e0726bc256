"""The service runtime: bus sessions, configuration, streams and messages, process tuning,
liveliness, logs, the controller wire protocols (wire, egm_feedback, joint_sources).

Imports no math (``cellguard.core``) and nothing from telemetry or the tools (pyproject.toml
[tool.importlinter]; tests/test_layers.py).
"""

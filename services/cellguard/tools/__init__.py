"""The user tools: ``cellguard`` and its subcommands (up, report, replay, probe, calibration,
safety-report, scenarios, fleet, health, reset) and the service README renderer.

The only layer that may import the services (``cellguard_*``); no service imports it
(pyproject.toml [tool.importlinter]; tests/test_layers.py).
"""

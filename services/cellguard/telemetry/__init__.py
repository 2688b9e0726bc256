"""Recordings and measurements: MCAP writing and file names, latency statistics, Prometheus metrics.

Builds on the runtime (streams, messages); imports no tools (pyproject.toml [tool.importlinter]).
"""

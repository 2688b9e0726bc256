"""``cellguard``: the umbrella command.

    cellguard up            the whole cell on this machine (make run)
    cellguard report FILE   the latency report of a recording
    cellguard replay FILE   re-run distance and governor on a recording's inputs
    cellguard probe         distance queries as JSON lines on stdin
"""

from __future__ import annotations

import importlib
import sys

# subcommand -> (module, function, one-line help). Each function takes argv and returns an exit code.
COMMANDS = {
    "up": ("cellguard.tools.launcher", "up", "run the whole cell on this machine"),
    "report": ("cellguard.tools.report_cli", "main", "latency report of a recording"),
    "replay": ("cellguard.tools.replay", "main", "republish a recording's inputs; re-run distance and governor, compare"),
    "health": ("cellguard.tools.health_cli", "main", "exit 0 when a service publishes its health (health checks)"),
    "probe": ("cellguard.tools.probe", "main", "distance queries: JSON lines on stdin -> JSON lines on stdout"),
    "calibrate-arm": ("cellguard.tools.calibration", "main_calibrate_arm", "segment lengths and radii from a recording"),
    "calibrate-frame": ("cellguard.tools.calibration", "main_calibrate_frame", "base_from_mocap from point pairs"),
    "calibrate-body": ("cellguard.tools.calibrate_body", "main", "whole-body segment lengths and radii from a recording"),
    "safety-report": ("cellguard.tools.safety_report", "main", "S_p, safe d_stop per robot speed, reaction budget, speed-law plots"),
    "learn-path": ("cellguard.tools.learn_path", "main", "the robot program's path from a recording (the governor's program_path)"),
    "reset": ("cellguard.tools.reset_cli", "main", "operator reset of the governor's latched fault"),
    "scenarios": ("cellguard.tools.scenarios.cli", "main", "closed-loop safety scenarios: run a suite per speed law, report"),
    "fleet": ("cellguard.tools.fleet", "main", "fleet operations: Prometheus targets and Zenoh routers from the plant inventory"),
}


def usage() -> str:
    lines = ["usage: cellguard COMMAND [ARGS]", "", "commands:"]
    lines += [f"  {name:<16} {help_text}" for name, (_, _, help_text) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"cellguard: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module, func, _ = COMMANDS[name]
    try:
        fn = getattr(importlib.import_module(module), func)
    except (ImportError, AttributeError) as exc:
        print(f"cellguard {name}: not available in this build: {exc}", file=sys.stderr)
        return 2
    code = fn(rest)
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())

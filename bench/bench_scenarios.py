"""Closed-loop safety scenarios: the suite under every speed law (``make bench``).

Runs the default suite's ``default`` subset (24 scenarios, listed in
services/cellguard/tools/scenarios/suites/default.yaml) under each law of the suite, one whole cell
at a time, and writes ``scenarios.json`` and ``scenarios.md`` here; the runs, recordings and
plots go to ``scenarios_runs/`` next to them. Environment:

    CELLGUARD_BENCH_SCENARIOS=default|all|<subset>|<pattern,...>   what to run (default: default)
    CELLGUARD_BENCH_SUITE=FILE                                      another suite file
    CELLGUARD_BENCH_LAWS=lasota,iso15066                             some of the suite's laws (or ablations)
    CELLGUARD_BENCH_RESUME=1                                         keep runs that already ran

    python -m bench.run scenarios
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path


def run(results_dir: str) -> dict:
    from cellguard.tools.scenarios.cli import run_selection
    from cellguard.tools.scenarios.suite import load_suite

    suite = load_suite(os.environ.get("CELLGUARD_BENCH_SUITE") or None)
    what = os.environ.get("CELLGUARD_BENCH_SCENARIOS", "default")
    scenarios = suite.selection(what)
    laws = [x.strip() for x in os.environ.get("CELLGUARD_BENCH_LAWS", "").split(",") if x.strip()] or list(suite.run_laws)
    out = Path(results_dir) / "scenarios_runs"
    resume = os.environ.get("CELLGUARD_BENCH_RESUME", "") not in ("", "0")
    if out.exists() and not resume:
        shutil.rmtree(out)
    result = run_selection(suite, scenarios, laws, out, resume=resume)
    for name in ("scenarios.json", "scenarios.md"):
        shutil.copyfile(out / name, Path(results_dir) / name)
    summary = {"selection": what, "scenarios": len(scenarios), "laws": laws, "findings": result["findings"],
               "table": {n: {law: {k: t.get(k) for k in ("status", "contact", "min_separation_m", "stop_distance_m",
                                                         "cycle_time_lost")}
                             for law, t in e["laws"].items()} for n, e in result["scenarios"].items()}}
    with open(Path(results_dir) / "scenarios_summary.json", "w") as fh:
        json.dump(summary, fh, indent=2, default=str)
    return summary

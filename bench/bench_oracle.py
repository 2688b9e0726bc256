"""The oracle over the whole suite, beside the laws' recorded results (``make bench ARGS=oracle``).

For every scenario of the default suite (all 167 unless ``CELLGUARD_BENCH_SCENARIOS`` names a
subset or patterns) the offline oracle (``cellguard.tools.scenarios.oracle``) plans the robot's
speed knowing the scripted person's whole motion, over the window the laws' runs had in
``bench/results/scenarios_full.json`` (``CELLGUARD_BENCH_ORACLE_AGAINST=FILE`` for another
results file; a scenario it lacks gets the script's duration plus the suite's tail). Writes
``oracle.json``: per scenario the oracle's cycle time lost and each law's, and per law the
medians over the scenarios both have. The oracle is CPU only (about 2 s a scenario here).

``CELLGUARD_BENCH_ORACLE_CONSTRAINTS=d_stop,sp,sp_path,sp_resume`` adds the oracles bound by
a law's S_p (``sp``: the fastest point's speed, as the laws charge it; ``sp_path``: the robot's
approach along its known path; ``_resume`` after either: through the controller's resume
gate, the scenario's reaction delay at every restart), with the ISO parameters of the suite's law
``CELLGUARD_BENCH_ORACLE_LAW`` (default ``iso15066_stop_program``); each appears per scenario
as ``oracle_<constraint>`` and per law as ``oracle_<constraint>_cycle_time_lost_median``.
``CELLGUARD_BENCH_ORACLE_OUT`` names the file (default ``oracle.json``).

    python -m bench.run oracle
    CELLGUARD_BENCH_SCENARIOS=default CELLGUARD_BENCH_ORACLE_CONSTRAINTS=d_stop,sp,sp_path,sp_resume,sp_path_resume \
      CELLGUARD_BENCH_ORACLE_AGAINST=bench/results/scenarios_iso15066_stop_program.json \
      CELLGUARD_BENCH_ORACLE_OUT=oracle_sp.json python -m bench.run oracle
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from pathlib import Path

RUN_BY_DEFAULT = False     # six minutes of CPU; named when wanted


def _median(values):
    values = list(values)
    return statistics.median(values) if values else None


def run(results_dir: str) -> dict:
    from cellguard_mocap.motion import ArmScript
    from cellguard.tools.scenarios.oracle import CONSTRAINTS, OracleLimits, oracle
    from cellguard_governor.settings import GovernorSettings
    from cellguard.tools.scenarios.plan import Program
    from cellguard.tools.scenarios.runner import prepare
    from cellguard.tools.scenarios.suite import load_suite

    suite = load_suite(os.environ.get("CELLGUARD_BENCH_SUITE") or None)
    what = os.environ.get("CELLGUARD_BENCH_SCENARIOS", "all")
    scenarios = suite.selection(what)
    against = Path(os.environ.get("CELLGUARD_BENCH_ORACLE_AGAINST") or Path(results_dir) / "scenarios_full.json")
    recorded = json.loads(against.read_text())["scenarios"] if against.exists() else {}
    tail_s = float(suite.run.get("tail_s", 1.0))
    variants = CONSTRAINTS + tuple(f"{c}_resume" for c in CONSTRAINTS[1:])
    constraints = [c.strip() for c in os.environ.get("CELLGUARD_BENCH_ORACLE_CONSTRAINTS", "d_stop").split(",") if c.strip()]
    if "d_stop" not in constraints or any(c not in variants for c in constraints):
        raise ValueError(f"CELLGUARD_BENCH_ORACLE_CONSTRAINTS {constraints}: d_stop and any of {variants}")
    iso_law = os.environ.get("CELLGUARD_BENCH_ORACLE_LAW", "iso15066_stop_program")
    iso = GovernorSettings(**suite.laws[iso_law]).iso() if len(constraints) > 1 else None

    def limits_for(variant: str, sc) -> OracleLimits:
        """``<constraint>``, or ``<constraint>_resume``: through the resume gate (the scenario's
        reaction delay between moving on becoming safe and the robot moving)."""
        if variant == "d_stop":
            return OracleLimits()
        constraint = variant.removesuffix("_resume")
        return OracleLimits(constraint=constraint, iso=iso,
                            resume_delay_s=sc.reaction_delay_ms / 1000.0 if variant.endswith("_resume") else 0.0)
    rows = {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for sc in scenarios:
            prep = prepare(sc, suite, str(Path(tmp) / "start"))
            script = ArmScript.from_dict(prep.truth)
            laws = {law: t for law, t in recorded.get(sc.name, {}).get("laws", {}).items() if t.get("status") == "ran"}
            windows = [t["window_s"] for t in laws.values() if t.get("window_s")]
            window = statistics.median(windows) if windows else script.duration_s + tail_s
            if prep.sync_tau_s is None:      # an unsynchronised script: the phase the runs had
                phases = [t["program_phase_at_start_s"] for t in laws.values() if "program_phase_at_start_s" in t]
                if not phases:
                    rows[sc.name] = {"oracle": None, "reason": "unsynchronised script without a recorded phase"}
                    continue
                phase = phases[0]
            else:
                phase = prep.sync_tau_s - prep.arrival_script_s
            row = {"laws": {law: t.get("cycle_time_lost") for law, t in laws.items()}}
            for c in constraints:
                res = oracle(script, Program(sc.program_speed_fraction).trajectory, phase_at_start_s=phase,
                             window_s=window, limits=limits_for(c, sc))
                row["oracle" if c == "d_stop" else f"oracle_{c}"] = res.as_dict()
            rows[sc.name] = row
    keys = ["oracle"] + [f"oracle_{c}" for c in constraints[1:]]    # d_stop first, then the S_p bounds
    planned = [r for r in rows.values() if r.get("oracle")]
    per_law: dict = {}
    for law in sorted({law for r in rows.values() for law in (r.get("laws") or {})}):
        had = [r for r in planned if r["laws"].get(law) is not None]
        per_law[law] = {"scenarios": len(had), "cycle_time_lost_median": _median(r["laws"][law] for r in had),
                        **{f"{k}_cycle_time_lost_median": _median(r[k]["cycle_time_lost"] for r in had) for k in keys}}
    result = {"against": str(against.name), "scenarios": len(rows), "wall_s": time.perf_counter() - t0,
              "limits": OracleLimits().__dict__, "constraints": constraints,
              "iso_law": iso_law if iso else None, "iso": iso.__dict__ if iso else None,
              **{f"{k}_cycle_time_lost_median": _median(r[k]["cycle_time_lost"] for r in planned) for k in keys},
              "oracle_min_separation_moving_m": min((r["oracle"]["min_separation_moving_m"] for r in planned),
                                                    default=None),
              "per_law": per_law, "rows": rows}
    with open(Path(results_dir) / os.environ.get("CELLGUARD_BENCH_ORACLE_OUT", "oracle.json"), "w") as fh:
        json.dump(result, fh, indent=2)
    return {k: v for k, v in result.items() if k != "rows"}

"""Laws against each other on identical inputs: recorded scenario runs replayed under other laws
(``cellguard replay -c``), named only.

A closed-loop run records what its law made the robot do; replaying its ``human`` and
``joints/raw`` through joints, distance and a governor with another law's configuration gives
that law's commands for the very same inputs (open loop: the robot still moves as the
recorded law made it, so the replayed governors run without their speed supervision, which
would otherwise judge the recorded motion against their own commands). The recorded law itself
is replayed too, as the control: its commands must come back.

    CELLGUARD_BENCH_REPLAY_RUNS=DIR python -m bench.run replay_laws

``DIR``: a ``cellguard scenarios run --out DIR`` folder holding runs of
``CELLGUARD_BENCH_REPLAY_LAW`` (default ``iso15066_stop_program``);
``CELLGUARD_BENCH_REPLAY_SCENARIOS``: comma-separated scenario names (default three: a hand
head-on, a person beside the path, a steady walk-in); ``CELLGUARD_BENCH_REPLAY_AGAINST``: the
suite's laws to replay (default ``iso15066`` and the recorded law). Writes
``replay_laws.json``: per scenario and law the recorded and replayed mean override, the
share of commands that are stops, the mean override difference and the governor states'
agreement (from ``compare.json``).
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

RUN_BY_DEFAULT = False     # needs recorded runs (CELLGUARD_BENCH_REPLAY_RUNS)
DEFAULT_SCENARIOS = ("approach_tool_head_on_1.6mps_400ms", "stand_near_path_reaching",
                     "steady_walk_in_tool_0.5mps_500ms")


def run(results_dir: str) -> dict:
    from cellguard.tools.scenarios.runner import _cellguard_exe
    from cellguard.tools.scenarios.suite import load_suite

    runs_dir = os.environ.get("CELLGUARD_BENCH_REPLAY_RUNS")
    if not runs_dir or not Path(runs_dir, "runs").is_dir():
        raise ValueError("CELLGUARD_BENCH_REPLAY_RUNS must name a `cellguard scenarios run --out` folder")
    suite = load_suite(None)
    recorded_law = os.environ.get("CELLGUARD_BENCH_REPLAY_LAW", "iso15066_stop_program")
    scenarios = [s.strip() for s in os.environ.get("CELLGUARD_BENCH_REPLAY_SCENARIOS", ",".join(DEFAULT_SCENARIOS)).split(",")
                 if s.strip()]
    against = [s.strip() for s in os.environ.get("CELLGUARD_BENCH_REPLAY_AGAINST", f"iso15066,{recorded_law}").split(",")
               if s.strip()]
    unknown = [law for law in against + [recorded_law] if law not in suite.laws]
    if unknown:
        raise ValueError(f"laws not in the suite: {unknown}")
    rows: dict = {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for sc in scenarios:
            recording = Path(runs_dir, "runs", sc, recorded_law, "cell", "recording.mcap")
            if not recording.exists():
                rows[sc] = {"error": f"no recording of {recorded_law} for {sc}"}
                continue
            rows[sc] = {}
            for law in against:
                config = Path(tmp, f"{law}.json5")
                config.write_text(json.dumps({"governor": {**suite.laws[law], "speed_supervision": False}}))
                out = Path(tmp, f"{sc}-{law}")
                proc = subprocess.run([*_cellguard_exe(), "replay", str(recording), "-c", str(config), "--out", str(out)],
                                      capture_output=True, text=True, timeout=600)
                compare = out / "compare.json"
                if proc.returncode != 0 or not compare.exists():
                    rows[sc][law] = {"error": (proc.stdout + proc.stderr)[-500:]}
                    continue
                c = json.loads(compare.read_text())
                o, g = c["override_percent"], c["governor_state"]
                rows[sc][law] = {
                    "recorded_mean_percent": o.get("recorded_mean"), "rerun_mean_percent": o.get("rerun_mean"),
                    "recorded_stop_fraction": o.get("recorded_stop_fraction"),
                    "rerun_stop_fraction": o.get("rerun_stop_fraction"),
                    "mean_abs_diff_percent": o.get("difference", {}).get("mean_abs"), "matched": o.get("matched"),
                    "state_agreement": g.get("agreement")}
    result = {"recorded_law": recorded_law, "replayed_laws": against, "speed_supervision": False,
              "wall_s": time.perf_counter() - t0, "rows": rows}
    with open(Path(results_dir) / "replay_laws.json", "w") as fh:
        json.dump(result, fh, indent=2)
    return {k: v for k, v in result.items() if k != "rows"}

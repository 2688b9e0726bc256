"""The fault tests, run again and again: does every fault stop the robot in time, every time?

``tests/test_faults.py`` (one cell on four network namespaces; every fault injected in turn,
each stop asserted within 50 ms age limit + one 10 ms detection period) run
``CELLGUARD_BENCH_FAULT_RUNS`` times in a row (default 10), each a fresh pytest process
without reruns, so a failure is a failure. Per fault, over the runs: how many passed, the
worst (largest) time from the fault to the controller's stop, and for the faults timed from
the staleness (loss, jitter), the worst time from the input going stale, as the loop saw it,
to the stop.

    python -m bench.bench_faults_repeat       # or: make bench ARGS=faults_repeat

Needs root and ip netns (as the tests do). Writes bench/results/faults_repeat.json.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RUN_BY_DEFAULT = False        # ten runs of the fault suite: `make bench` runs it only when named
DEFAULT_RUNS = 10
WORST_OF = ("fault_to_stop_ms", "loop_stale_to_stop_ms")


def _one_run(i: int, work: Path) -> dict:
    results = work / f"run{i}.json"
    junit = work / f"run{i}.xml"
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:rerunfailures", "-p", "no:cacheprovider",
                           f"--junitxml={junit}", "tests/test_faults.py"],
                          cwd=REPO, capture_output=True, text=True, timeout=3600,
                          env={**os.environ, "CELLGUARD_FAULT_RESULTS": str(results)})
    out = {"run": i, "exit": proc.returncode, "seconds": round(time.monotonic() - t0, 1),
           "failed": _failed_tests(junit), "tail": proc.stdout.strip().splitlines()[-1:] if proc.stdout else []}
    out["faults"] = json.loads(results.read_text())["faults"] if results.exists() else {}
    return out


def _failed_tests(junit: Path) -> list[str]:
    import xml.etree.ElementTree as ET

    if not junit.exists():
        return []
    failed = []
    for case in ET.parse(junit).getroot().iter("testcase"):
        if case.find("failure") is not None or case.find("error") is not None:
            failed.append(case.get("name", "?"))
    return failed


def summarize(runs: list[dict]) -> dict:
    """Per fault: runs it was in, runs it failed, the worst of each time over the runs."""
    per_fault: dict[str, dict] = {}
    for r in runs:
        failed_ids = {name.split("[", 1)[-1].rstrip("]") for name in r["failed"]}
        for fid, rec in r["faults"].items():
            f = per_fault.setdefault(fid, {"runs": 0, "failed_runs": 0, "expects_stop": rec.get("expects_stop")})
            f["runs"] += 1
            if fid in failed_ids:
                f["failed_runs"] += 1
            for key in WORST_OF:
                if rec.get(key) is not None:
                    f[f"worst_{key}"] = max(f.get(f"worst_{key}", float("-inf")), rec[key])
    return {"runs": len(runs), "runs_passed": sum(1 for r in runs if r["exit"] == 0),
            "faults": dict(sorted(per_fault.items())),
            "worst_fault_to_stop_ms": max((f["worst_fault_to_stop_ms"] for f in per_fault.values()
                                           if "worst_fault_to_stop_ms" in f), default=None)}


def run(results_dir: str, *, runs: int | None = None) -> dict:
    runs = runs or int(os.environ.get("CELLGUARD_BENCH_FAULT_RUNS", str(DEFAULT_RUNS)))
    out_path = Path(results_dir) / "faults_repeat.json"
    if os.geteuid() != 0:
        result = {"skipped": "the fault tests need root (network namespaces)"}
        out_path.write_text(json.dumps(result, indent=2))
        return result
    work = Path(tempfile.mkdtemp(prefix="cellguard-bench-faults-"))
    done = []
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    for i in range(1, runs + 1):
        r = _one_run(i, work)
        done.append(r)
        print(f"run {i}/{runs}: exit {r['exit']} in {r['seconds']} s; failed: {r['failed'] or 'none'}", flush=True)
        result = {"started": started, "command": "python -m pytest -q -p no:rerunfailures tests/test_faults.py",
                  **summarize(done), "per_run": [{k: v for k, v in x.items() if k != "faults"} for x in done]}
        out_path.write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")   # a run cut short keeps the rest
    return result


if __name__ == "__main__":
    d = REPO / "bench" / "results"
    d.mkdir(parents=True, exist_ok=True)
    print(json.dumps(run(str(d)), indent=2, sort_keys=True))

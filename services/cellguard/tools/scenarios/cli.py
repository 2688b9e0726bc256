"""``cellguard scenarios``: closed-loop safety scenarios.

    cellguard scenarios list   [--suite FILE] [--subset NAME] [--only PATTERN ...]
    cellguard scenarios run    [--suite FILE] [--out DIR] [--subset NAME] [--only PATTERN ...] [--laws A,B]
    cellguard scenarios report [DIR]

``run`` runs every selected scenario under every law of the suite, one at a time, each as a
whole cell (``cellguard up``), evaluates it from the recording and writes the report
(``scenarios.md``, ``scenarios.json``, ``plots/``) in DIR (default ``runs/scenarios-<time>``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from cellguard.tools.scenarios.suite import SuiteError, load_suite, portable_path


def _selection_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", metavar="FILE", help="suite file, YAML or JSON (default: the package's default.yaml)")
    p.add_argument("--subset", metavar="NAME", help="a subset named in the suite (e.g. ci, default)")
    p.add_argument("--only", metavar="PATTERN", nargs="+", help="scenario name patterns (fnmatch)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cellguard scenarios", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    ls = sub.add_parser("list", help="the scenarios a selection holds")
    _selection_args(ls)
    run = sub.add_parser("run", help="run scenarios x laws through the whole loop, evaluate, report")
    _selection_args(run)
    run.add_argument("--out", metavar="DIR", help="output folder (default runs/scenarios-<timestamp>)")
    run.add_argument("--laws", help="comma-separated law or ablation names of the suite (default: its laws)")
    run.add_argument("--no-plots", action="store_true")
    run.add_argument("--resume", action="store_true", help="keep the runs in --out that already ran")
    rep = sub.add_parser("report", help="(re)write the table and plots of a run folder")
    rep.add_argument("dir", nargs="?", default=None, help="a `scenarios run` output folder (default: the newest)")
    rep.add_argument("--no-plots", action="store_true")
    rep.add_argument("--reevaluate", action="store_true", help="evaluate every run again (ignore truth.json)")
    return p


def run_selection(suite, scenarios, laws, out: Path, *, plots: bool = True, resume: bool = False,
                  log=print) -> dict:
    """Run and evaluate every (scenario, law), one at a time; then write the report.

    ``resume``: keep the runs in ``out`` that already ran (``run.json`` status ``ran``)."""
    # local: running and reporting pull in the governor, the bus and the recording reader (0.3 s at
    # import); `list` and `check` read the suite only
    from cellguard.tools.scenarios.report import write_report
    from cellguard.tools.scenarios.runner import run_scenario, with_learned_paths
    from cellguard.tools.scenarios.truth import evaluate_run, truth_workspaces

    out.mkdir(parents=True, exist_ok=True)
    meta = {"suite": portable_path(suite.path), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "scenarios": len(scenarios), "laws": ", ".join(laws), "geometry": truth_workspaces()[2]}
    if resume and (out / "meta.json").exists():
        old = json.loads((out / "meta.json").read_text())
        meta["previous_passes"] = old.pop("previous_passes", []) + [old]
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    t_start = time.monotonic()
    suite = with_learned_paths(suite, laws, scenarios, out, log=log)
    n = len(scenarios) * len(laws)
    k = 0
    for sc in scenarios:
        for law in laws:
            if sc.laws is not None and law not in sc.laws:
                continue
            k += 1
            log(f"[{k}/{n}] {sc.name} under {law}")
            run_dir = out / "runs" / sc.name / law
            if resume and (run_dir / "run.json").exists():
                if json.loads((run_dir / "run.json").read_text()).get("status") == "ran":
                    log("  kept (already ran)")
                    continue
            rec = run_scenario(sc, suite, law, run_dir, log=log)
            if rec["status"] == "ran":
                try:
                    t = evaluate_run(run_dir)
                except Exception as exc:   # one unreadable run must not end the suite
                    t = {"status": "error", "reason": f"evaluation failed: {type(exc).__name__}: {exc}"}
                    (run_dir / "truth.json").write_text(json.dumps({"scenario": sc.name, "law": law, **t}, indent=2))
                    log(f"  {t['reason']}")
                    continue
                log(f"  contact {t.get('contact')}, min separation {t.get('min_separation_m', float('nan')):.3f} m, "
                    f"stop distance {t.get('stop_distance_m')}, cycle time lost {t.get('cycle_time_lost')}")
            else:
                log(f"  {rec['status']}: {rec.get('reason', '')}")
    meta["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    meta["wall_s"] = round(time.monotonic() - t_start, 1)
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    return write_report(out, plots=plots, log=log)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "report":
        d = Path(args.dir) if args.dir else _newest()
        if d is None or not (d / "runs").is_dir():
            print(f"cellguard scenarios report: no run folder {d or '(none under runs/)'}", file=sys.stderr)
            return 2
        from cellguard.tools.scenarios.report import write_report   # local: as in run_selection

        if args.reevaluate:
            for t in (d / "runs").glob("*/*/truth.json"):
                t.unlink()
        write_report(d, plots=not args.no_plots)
        print((d / "scenarios.md").read_text())
        print(f"report: {d / 'scenarios.md'}  {d / 'scenarios.json'}  {d / 'plots'}/")
        return 0
    try:
        suite = load_suite(args.suite)
        scenarios = suite.select(subset=args.subset, only=args.only)
    except SuiteError as exc:
        print(f"cellguard scenarios: {exc}", file=sys.stderr)
        return 2
    if args.command == "list":
        for sc in scenarios:
            print(f"{sc.name:48s} {sc.kind:8s} {sc.target:12s} {sc.direction:8s} {sc.hand_speed_mps:5.2f} m/s "
                  f"{sc.reaction_delay_ms:5.0f} ms")
        ablations = [x for x in suite.laws if x not in suite.run_laws]
        print(f"{len(scenarios)} scenarios x {len(suite.run_laws)} laws ({', '.join(suite.run_laws)})"
              + (f"; ablations, run when named: {', '.join(ablations)}" if ablations else ""))
        return 0
    laws = list(suite.run_laws)
    if args.laws:
        laws = [x.strip() for x in args.laws.split(",") if x.strip()]
        bad = [x for x in laws if x not in suite.laws]
        if bad:
            print(f"cellguard scenarios: laws {bad} not in the suite ({', '.join(suite.laws)})", file=sys.stderr)
            return 2
    if not scenarios:
        print("cellguard scenarios: the selection is empty", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("runs") / time.strftime("scenarios-%Y%m%d-%H%M%S")
    result = run_selection(suite, scenarios, laws, out, plots=not args.no_plots, resume=args.resume)
    print((out / "scenarios.md").read_text())
    print(f"report: {out / 'scenarios.md'}  {out / 'scenarios.json'}  {out / 'plots'}/")
    errors = [(n, law) for n, e in result["scenarios"].items() for law, t in e["laws"].items()
              if t.get("status") == "error"]
    return 1 if errors else 0


def _newest() -> Path | None:
    cands = sorted(Path("runs").glob("scenarios-*"))
    return cands[-1] if cands else None

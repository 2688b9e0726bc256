"""``cellguard report RECORDING.mcap [--out DIR]``: recompute the report from a recording.

A recording is every segment its paths stand for (``cellguard.telemetry.recording_files``): a segment
file alone, the ``recording.mcap`` link for the whole run it points into, a folder for its
newest run, or several of these in turn.

Writes ``report.json`` (latency from sensing to actuation and per hop, empirical and
normal-model quantiles) and PNG figures: the histogram over the full range with log counts
(the paper's Fig. 3), a zoom near the mean (Fig. 4), latency over time, and distance with
override over time. Streams the recording in bounded memory; a progress bar on a terminal.
"""

from __future__ import annotations

import argparse
import os
import sys

from cellguard.telemetry.latency import format_hops_table, format_table
from cellguard.telemetry.recording_files import recording_paths
from cellguard.tools.report import analyse, write_figures, write_report


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="cellguard report", description=__doc__.splitlines()[0])
    p.add_argument("recording", nargs="+",
                   help="a segment .mcap, the recording.mcap link (its whole run), or a folder (its newest run)")
    p.add_argument("--out", help="folder for report.json and the figures (default: beside the recording)")
    p.add_argument("--no-figures", action="store_true", help="report.json only")
    p.add_argument("--progress", dest="progress", action="store_true", default=None,
                   help="show a progress bar (default: when stderr is a terminal)")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--exact-cap", type=int, default=None, metavar="N",
                   help="keep at most N values per statistic for exact quantiles (default 1000000); "
                        "beyond, quantiles come from 1 us histogram bins")
    args = p.parse_args(argv)
    try:
        paths = recording_paths(args.recording)
    except FileNotFoundError as exc:
        p.exit(2, f"cellguard report: {exc}\n")
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    try:
        report, series = analyse(paths, progress=progress, exact_cap=args.exact_cap)
    except Exception as exc:  # noqa: BLE001 - a truncated or foreign file: say so, exit non-zero
        p.exit(1, f"cellguard report: cannot read {' '.join(args.recording)}: {exc}\n")
    first = args.recording[0]
    out = args.out or (first if os.path.isdir(first) else os.path.dirname(os.path.abspath(first)))
    os.makedirs(out, exist_ok=True)
    if not args.no_figures:
        report["figures"] = {k: os.path.basename(v) for k, v in write_figures(report, series, out).items()}
    path = write_report(report, out)
    print(format_table(report["latency_ms"], title="sensing-to-actuation latency (ms), from our receive of the frame"))
    if report["latency_from_tracker_ms"]["n"]:
        print(format_table(report["latency_from_tracker_ms"],
                           title="sensing-to-actuation latency (ms), from the tracker's frame timestamp"))
    else:
        print("from the tracker's frame timestamp: not measured (the human source stamps no tracker time)")
    print(format_hops_table(report["hops_ms"]))
    print(f"report: {path}")
    if not args.no_figures:
        print("figures: " + ", ".join(os.path.join(out, f) for f in report["figures"].values()))
    return 0

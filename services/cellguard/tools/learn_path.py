"""``cellguard learn-path``: the robot program's path from a recording of its cycles.

    cellguard learn-path REC --out PATH.npz

Reads the recording's ``robot_state`` and ``controller_status`` (``program_path.learn_from_recording``)
and writes the path the governor's ``program_path`` setting loads. Record the cell while the robot
runs its program, unmodified, for at least one whole cycle (people near it are fine: the path is
scaled by the override the controller applied, and a held robot adds nothing); a path the program
did not run while recording is not in it, and there the governor falls back to its easing without
one. Prints what it learned (samples, program time) as JSON; exit 1 when the recording shows no
motion of the program, 2 on a usage error.
"""

from __future__ import annotations

import argparse
import json
import sys

from cellguard.core.program_path import PathError, learn_from_recording


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="cellguard learn-path", description=__doc__.splitlines()[0])
    ap.add_argument("recording", nargs="+", help="recording(s): an MCAP file, its recording.mcap link or a folder")
    ap.add_argument("--out", required=True, help="the learned path (.npz) to write")
    ap.add_argument("--min-override-percent", type=float, default=0.0,
                    help="samples at a lower applied override count as held (default 0)")
    args = ap.parse_args(argv)
    try:
        path = learn_from_recording(args.recording, min_override_percent=args.min_override_percent)
    except PathError as exc:
        print(f"cellguard learn-path: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"cellguard learn-path: cannot read the recording: {exc}", file=sys.stderr)
        return 2
    path.save(args.out)
    print(json.dumps({"out": args.out, "samples": len(path.q_rad), "joints": path.n_joints,
                      "program_time_s": round(path.duration_s, 3)}))
    return 0

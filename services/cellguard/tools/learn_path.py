"""``cellguard learn-path``: the robot program's path from a recording of its cycles.

    cellguard learn-path REC --out PATH.npz

Reads the recording's ``robot_state`` and ``controller_status`` (``learn_from_recording``)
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

from cellguard.core.program_path import PathError, ProgramPath
from cellguard.tools.report import iter_recording
from cellguard.v1 import messages_pb2 as pb


def learn_from_recording(recording, *, min_override_percent: float = 0.0) -> ProgramPath:
    """The path of the program a recording shows: each robot_state's joints with the override
    the newest controller_status says the motion task applied (0 while StopMove holds it or
    it did not acknowledge; samples before the first status are skipped: at what speed they
    ran is unknown). Raises PathError when it shows no motion."""
    def samples():
        status = None
        for stream, _topic, msg, _log in iter_recording(recording, ("robot_state", "controller_status"),
                                                          log_time_order=True):
            if stream == "controller_status":
                status = msg
                continue
            if status is None or msg.stale or not msg.positions_rad:
                continue
            applied = status.applied_override_percent
            running = status.acknowledged and status.held != pb.ControllerStatus.TRI_TRUE
            frac = applied / 100.0 if running and applied >= min_override_percent else 0.0
            yield msg.joints_stamp_ns or msg.header.stamp_ns, list(msg.positions_rad), frac

    paths = ", ".join(str(p) for p in (recording if isinstance(recording, (list, tuple)) else [recording]))
    return ProgramPath.learn(samples(), source=paths)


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

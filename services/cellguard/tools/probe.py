"""``cellguard probe``: distance queries as JSON lines on stdin/stdout.

Behaviour
    Reads one JSON object per line from stdin and writes exactly one JSON object per line
    to stdout (flushed), in order. Uses the same ``Workspace.min_distance`` code as the
    distance service.

Inputs (one line)
    ``{"q": [6 radians], "segments": [{"name": "forearm", "a": [x,y,z], "b": [x,y,z],
    "radius": r, "shape": "capsule"|"cylinder"}], "urdf": PATH?, "model": NAME?,
    "pairs": false?}`` — base frame, metres. ``model``: "default" (capsules of the
    project model, or the URDF's own collision geometry for another URDF), "cad" (the
    URDF's visual meshes, full resolution), "reduced" (visual meshes simplified with a
    guaranteed deviation), "collision" (the URDF's collision elements as they are).

Outputs (one line)
    ``{"distance_m", "penetrating", "robot_point", "human_point", "robot_link",
    "human_segment", "query_us"}`` (plus ``"pairs"`` if asked), or ``{"error": message,
    "field": name}`` for a bad line; the probe then goes on with the next line.

Configuration (flags)
    ``--urdf PATH`` default URDF (default: the project IRB-120); ``--model NAME`` default
    model (default "default"); ``--mesh-path DIR`` (repeatable) mesh search path;
    ``--max-deviation-m`` reduction bound (0.00075); ``--tool JSON`` tool/payload spec.

Failure behaviour
    Exit 0 at end of input. A model that cannot be loaded is reported per line as an
    error (the line names the model and the path tried) and does not stop the probe.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cellguard.core.geometry import GeometryError, InvalidInput
from cellguard.core.robot_model import default_urdf_path, load_robot_model
from cellguard.core.workspace import HumanSegment, Workspace

__all__ = ["MODELS", "ProbeConfig", "Probe", "main"]

MODELS = ("default", "cad", "reduced", "collision")


@dataclass(frozen=True)
class ProbeConfig:
    """Probe settings (see module docstring)."""

    urdf_path: Path
    model: str = "default"
    mesh_search_path: tuple[Path, ...] = ()
    max_deviation_m: float = 0.00075
    tool: tuple = ()


class Probe:
    """Answers probe lines; caches one Workspace per (urdf, model)."""

    def __init__(self, config: ProbeConfig) -> None:
        self.config = config
        self._workspaces: dict[tuple[str, str], Workspace] = {}

    def workspace(self, urdf: str | Path | None, model: str) -> Workspace:
        if model not in MODELS:
            raise InvalidInput("model", f"got {model!r}; valid: {', '.join(MODELS)}")
        path = Path(urdf).expanduser().resolve() if urdf else self.config.urdf_path
        key = (str(path), model)
        ws = self._workspaces.get(key)
        if ws is None:
            kw = dict(mesh_search_path=self.config.mesh_search_path, tool=list(self.config.tool) or None)
            if model == "default":
                m = load_robot_model(path, **kw)
            elif model == "collision":
                m = load_robot_model(path, use_capsule_sidecar=False, **kw)
            elif model == "cad":
                m = load_robot_model(path, geometry_source="visual", **kw)
            else:
                m = load_robot_model(
                    path, geometry_source="visual", mesh_mode="reduced", max_deviation_m=self.config.max_deviation_m, **kw
                )
            ws = Workspace(m)
            self._workspaces[key] = ws
        return ws

    def answer(self, line: str) -> dict:
        """One output object for one input line (never raises for bad input)."""
        try:
            req = json.loads(line)
        except json.JSONDecodeError as exc:
            return {"error": f"line: not JSON: {exc}", "field": "line"}
        try:
            return self._answer(req)
        except InvalidInput as exc:
            field = "q" + exc.field[len("q_rad") :] if exc.field.startswith("q_rad") else exc.field
            message = str(exc).replace(exc.field, field, 1)
            return {"error": message, "field": field}
        except GeometryError as exc:
            return {"error": str(exc), "field": "model"}

    def _answer(self, req) -> dict:
        if not isinstance(req, dict):
            raise InvalidInput("line", f"expected a JSON object, got {type(req).__name__}")
        allowed = ("q", "segments", "urdf", "model", "pairs")
        unknown = sorted(set(req) - set(allowed))
        if unknown:
            raise InvalidInput(unknown[0], f"unknown key; valid: {', '.join(allowed)}")
        if "q" not in req:
            raise InvalidInput("q", "required: joint angles in radians")
        if "segments" not in req:
            raise InvalidInput("segments", "required: list of {name, a, b, radius}")
        q = req["q"]
        if not isinstance(q, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in q):
            raise InvalidInput("q", f"expected a list of numbers (radians), got {q!r}")
        segs_in = req["segments"]
        if not isinstance(segs_in, list):
            raise InvalidInput("segments", f"expected a list, got {type(segs_in).__name__}")
        segments = [HumanSegment.from_dict(s, index=i) for i, s in enumerate(segs_in)]
        model = req.get("model", self.config.model)
        if not isinstance(model, str):
            raise InvalidInput("model", f"expected a string; valid: {', '.join(MODELS)}")
        urdf = req.get("urdf")
        if urdf is not None and not isinstance(urdf, str):
            raise InvalidInput("urdf", "expected a file path string")
        ws = self.workspace(urdf, model)
        pairs = bool(req.get("pairs", False))
        t0 = time.perf_counter()
        res = ws.min_distance(np.asarray(q, dtype=float), segments, pairs=pairs)
        query_us = (time.perf_counter() - t0) * 1e6
        out = {
            "distance_m": res.distance_m,
            "penetrating": res.penetrating,
            "robot_point": [float(v) for v in res.robot_point],
            "human_point": [float(v) for v in res.human_point],
            "robot_link": res.robot_link,
            "human_segment": res.human_segment,
            "query_us": round(query_us, 1),
        }
        if pairs:
            out["pairs"] = [
                {"robot_link": p.robot_body, "human_segment": p.human_segment, "distance_m": p.distance_m} for p in res.pairs
            ]
        return out


def _parse(argv) -> ProbeConfig:
    ap = argparse.ArgumentParser(prog="cellguard probe", description="Distance queries as JSON lines (stdin -> stdout).")
    ap.add_argument("--urdf", type=Path, default=None, help="URDF file (default: the project IRB-120 model)")
    ap.add_argument("--model", default="default", choices=MODELS, help="geometry used (default: default)")
    ap.add_argument("--mesh-path", type=Path, action="append", default=[], help="mesh search directory (repeatable)")
    ap.add_argument("--max-deviation-m", type=float, default=0.00075, help="reduction bound, metres (model 'reduced')")
    ap.add_argument("--tool", default=None, help='tool/payload as JSON, e.g. \'{"kind": "sphere", "radius_m": 0.05}\'')
    args = ap.parse_args(argv)
    tool = ()
    if args.tool:
        try:
            spec = json.loads(args.tool)
        except json.JSONDecodeError as exc:
            ap.error(f"--tool: not JSON: {exc}")
        tool = tuple(spec) if isinstance(spec, list) else (spec,)
    if not (math.isfinite(args.max_deviation_m) and args.max_deviation_m > 0):
        ap.error("--max-deviation-m: must be > 0")
    urdf = args.urdf.expanduser().resolve() if args.urdf else default_urdf_path()
    return ProbeConfig(
        urdf_path=urdf,
        model=args.model,
        mesh_search_path=tuple(args.mesh_path),
        max_deviation_m=args.max_deviation_m,
        tool=tool,
    )


def run(config: ProbeConfig, stdin, stdout) -> int:
    """Answer every line of ``stdin``; returns the exit code (0)."""
    probe = Probe(config)
    for line in stdin:
        if not line.strip():
            continue
        stdout.write(json.dumps(probe.answer(line)) + "\n")
        stdout.flush()
    return 0


def main(argv=None, stdin=sys.stdin, stdout=sys.stdout) -> int:
    """Entry point of ``cellguard probe``."""
    config = _parse(argv)
    try:
        return run(config, stdin, stdout)
    except KeyboardInterrupt:
        return 0
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())

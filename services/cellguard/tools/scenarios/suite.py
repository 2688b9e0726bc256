"""Scenario suites: data files (YAML or JSON) a user extends with their own motions.

A suite file::

    name: default
    robot: {program_speed_fraction: 0.5, reaction_delay_ms: 400}   # the emulated robot
    human: {arm: {...}, start_distance_m: 0.9, accel_mps2: 8, hold_s: 1.5, ...}  # plan defaults
    laws:                       # name -> the governor section of the cellguard config
      lasota: {law: lasota, lookahead: false}
      lasota_lookahead: {law: lasota, lookahead: true}
      iso15066: {law: iso15066}
    ablations:                  # laws run only when named (--laws): one mean turned off at a time
      iso15066_no_margin: {law: iso15066, command_margin_m: 0}
    run: {tail_s: 1.0, settle_s: 1.0, robot_wait_s: 20}
    subsets: {ci: [name patterns], default: [...]}
    scenarios:
      - name: "approach_{target}_{direction}_{hand_speed_mps}mps_{reaction_delay_ms}ms"
        kind: approach          # approach (planned on the robot program) | script (your own motion)
        matrix: {target: [tool, forearm], hand_speed_mps: [1.0, 1.6], reaction_delay_ms: [300, 400]}
        direction: head_on
        dropouts_s: [[-0.3, -0.1]]          # relative to the hand's arrival (script seconds)
        swap: {at_s: -0.4, overlap_s: 0.2, offset_m: [0.01, 0, 0]}   # a second sensor takes over
        plan: {end_distance_m: 0.10}        # any plan_approach keyword (see plan.py)
      - name: my_cell_reach
        kind: script
        script: {start_m: [...], reach_dir: [...], moves: [...]}     # see motion.py
        sync: {tau_s: 2.1, script_s: 0.8}   # robot program phase at that script time (optional)

``matrix`` expands to the cartesian product of its lists; ``{key}`` in the name is replaced by
the value. Unknown keys are refused with the list of valid ones.
"""

from __future__ import annotations

import copy
import fnmatch
import itertools
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from cellguard.tools.scenarios.plan import DIRECTIONS, PARTS

SUITES_DIR = Path(__file__).resolve().parent / "suites"
DEFAULT_SUITE = SUITES_DIR / "default.yaml"
CI_SUITE = SUITES_DIR / "ci.yaml"

KINDS = ("approach", "script")
SCENARIO_KEYS = ("name", "kind", "matrix", "target", "direction", "hand_speed_mps", "reaction_delay_ms",
                 "program_speed_fraction", "dropouts_s", "swap", "plan", "script", "sync", "laws", "tags",
                 "description", "meet_joint1_rad")
SUITE_KEYS = ("name", "description", "robot", "human", "laws", "ablations", "run", "subsets", "scenarios")
DEFAULT_LAWS = {
    "lasota": {"law": "lasota", "lookahead": False},
    "lasota_lookahead": {"law": "lasota", "lookahead": True},
    "iso15066": {"law": "iso15066"},
}
DEFAULT_RUN = {"tail_s": 1.0, "settle_s": 1.0, "robot_wait_s": 15.0, "startup_timeout_s": 120.0}
DEFAULT_HUMAN = {"start_distance_m": 0.9, "accel_mps2": 8.0, "hold_s": 1.5, "withdraw_speed_mps": 1.0,
                 "walk_in_m": 2.5, "walk_speed_mps": 1.6, "away_s": 2.0, "depth_m": 0.03, "clearance_m": 0.03,
                 "lead_m": 0.15}


class SuiteError(ValueError):
    """A suite file that cannot be used; the message names the file and entry."""


@dataclass(frozen=True)
class Scenario:
    name: str
    kind: str = "approach"
    target: str = "tool"
    direction: str = "head_on"
    hand_speed_mps: float = 1.0
    reaction_delay_ms: float = 400.0
    program_speed_fraction: float = 0.5
    meet_joint1_rad: float = -0.35
    dropouts_s: tuple = ()
    swap: dict | None = None
    plan: dict = field(default_factory=dict)
    script: dict | None = None
    sync: dict | None = None
    laws: tuple | None = None
    tags: tuple = ()
    description: str = ""

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Suite:
    name: str
    path: str
    laws: dict                  # every law a run may name: ``laws`` and ``ablations``
    scenarios: tuple
    human: dict
    run: dict
    subsets: dict
    description: str = ""
    default_laws: tuple = ()    # the laws run when none are named (the file's ``laws``)

    @property
    def run_laws(self) -> tuple:
        """The laws a run takes when none are named: the file's ``laws`` (not its ablations)."""
        return self.default_laws or tuple(self.laws)

    def selection(self, what: str) -> list[Scenario]:
        """The scenarios a benchmark's ``CELLGUARD_BENCH_SCENARIOS`` names: ``all``, a subset's
        name, or comma-separated name patterns."""
        if what == "all":
            return list(self.scenarios)
        if what in self.subsets:
            return self.select(subset=what)
        return self.select(only=[p.strip() for p in what.split(",") if p.strip()])

    def select(self, *, subset: str | None = None, only: list[str] | None = None) -> list[Scenario]:
        """Scenarios of a named subset and/or matching ``only`` name patterns (fnmatch)."""
        chosen = list(self.scenarios)
        if subset:
            if subset not in self.subsets:
                raise SuiteError(f"subset {subset!r}: valid: {', '.join(self.subsets) or '(none defined)'}")
            pats = self.subsets[subset]
            chosen = [s for s in chosen if any(fnmatch.fnmatchcase(s.name, p) for p in pats)]
        if only:
            chosen = [s for s in chosen if any(fnmatch.fnmatchcase(s.name, p) for p in only)]
        return chosen


def _read(path: Path):
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            return yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise SuiteError(f"{path}: not YAML: {exc}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise SuiteError(f"{path}:{exc.lineno}: not JSON: {exc.msg}") from None


def _fmt(value) -> str:
    if isinstance(value, float) and value.is_integer():
        return f"{value:.1f}" if abs(value) < 10 else str(int(value))
    return str(value)


def portable_path(path: str | os.PathLike) -> str:
    """``path`` as written into a committed report: relative to the working directory when it
    lies under it, else its file name alone (no absolute path of one machine in a report)."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return p.name


def load_suite(path: str | os.PathLike | None = None) -> Suite:
    """Read and expand a suite file (default: the package's ``suites/default.yaml``)."""
    p = Path(path) if path else DEFAULT_SUITE
    if not p.is_file():
        raise SuiteError(f"{p}: suite file not found")
    data = _read(p)
    if not isinstance(data, dict):
        raise SuiteError(f"{p}: expected a mapping at the top level")
    unknown = sorted(set(data) - set(SUITE_KEYS))
    if unknown:
        raise SuiteError(f"{p}: unknown key {unknown[0]!r}; valid: {', '.join(SUITE_KEYS)}")
    robot = dict(data.get("robot") or {})
    human = dict(DEFAULT_HUMAN)
    human.update(data.get("human") or {})
    run = dict(DEFAULT_RUN)
    run.update(data.get("run") or {})
    laws = data.get("laws") or DEFAULT_LAWS
    if not isinstance(laws, dict) or not laws:
        raise SuiteError(f"{p}: laws: expected a mapping name -> governor settings")
    ablations = data.get("ablations") or {}
    if not isinstance(ablations, dict):
        raise SuiteError(f"{p}: ablations: expected a mapping name -> governor settings")
    both = sorted(set(laws) & set(ablations))
    if both:
        raise SuiteError(f"{p}: {both[0]!r} is both a law and an ablation")
    default_laws = tuple(laws)
    laws = {**laws, **ablations}
    subsets = {k: list(v) for k, v in (data.get("subsets") or {}).items()}
    out: list[Scenario] = []
    for i, entry in enumerate(data.get("scenarios") or ()):
        where = f"{p}: scenarios[{i}]"
        if not isinstance(entry, dict) or "name" not in entry:
            raise SuiteError(f"{where}: expected a mapping with a name")
        bad = sorted(set(entry) - set(SCENARIO_KEYS))
        if bad:
            raise SuiteError(f"{where} ({entry['name']}): unknown key {bad[0]!r}; valid: {', '.join(SCENARIO_KEYS)}")
        matrix = entry.get("matrix") or {}
        keys = list(matrix)
        for k in keys:
            if k not in SCENARIO_KEYS or k in ("name", "matrix"):
                raise SuiteError(f"{where}: matrix key {k!r} is not a scenario field")
            if not isinstance(matrix[k], list) or not matrix[k]:
                raise SuiteError(f"{where}: matrix.{k}: expected a non-empty list")
        for combo in itertools.product(*(matrix[k] for k in keys)) if keys else [()]:
            fields = {k: copy.deepcopy(v) for k, v in entry.items() if k != "matrix"}
            fields.update(dict(zip(keys, combo)))
            try:
                fields["name"] = str(entry["name"]).format(**{k: _fmt(v) for k, v in fields.items()})
            except (KeyError, IndexError) as exc:
                raise SuiteError(f"{where}: name {entry['name']!r}: unknown field {exc}") from None
            fields.setdefault("reaction_delay_ms", robot.get("reaction_delay_ms", 400.0))
            fields.setdefault("program_speed_fraction", robot.get("program_speed_fraction", 0.5))
            out.append(_scenario(fields, where, laws))
    names = [s.name for s in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise SuiteError(f"{p}: duplicate scenario names: {', '.join(dup[:5])}")
    return Suite(name=str(data.get("name", p.stem)), path=str(p), laws=dict(laws), scenarios=tuple(out),
                 human=human, run=run, subsets=subsets, description=str(data.get("description", "")),
                 default_laws=default_laws)


def _scenario(f: dict, where: str, laws: dict) -> Scenario:
    kind = f.get("kind", "approach")
    if kind not in KINDS:
        raise SuiteError(f"{where} ({f['name']}): kind {kind!r}; valid: {', '.join(KINDS)}")
    if kind == "approach":
        if f.get("target", "tool") not in PARTS:
            raise SuiteError(f"{where} ({f['name']}): target {f.get('target')!r}; valid: {', '.join(PARTS)}")
        if f.get("direction", "head_on") not in DIRECTIONS:
            raise SuiteError(f"{where} ({f['name']}): direction {f.get('direction')!r}; valid: {', '.join(DIRECTIONS)}")
    elif not isinstance(f.get("script"), dict):
        raise SuiteError(f"{where} ({f['name']}): kind script needs a script mapping (see motion.py)")
    for k in ("hand_speed_mps", "reaction_delay_ms", "program_speed_fraction", "meet_joint1_rad"):
        if k in f:
            try:
                f[k] = float(f[k])
            except (TypeError, ValueError):
                raise SuiteError(f"{where} ({f['name']}): {k}: expected a number, got {f[k]!r}") from None
            if not math.isfinite(f[k]):
                raise SuiteError(f"{where} ({f['name']}): {k}: must be finite")
    if f.get("hand_speed_mps", 1.0) <= 0:
        raise SuiteError(f"{where} ({f['name']}): hand_speed_mps must be > 0")
    if not 0 <= f.get("reaction_delay_ms", 400.0) <= 5000:
        raise SuiteError(f"{where} ({f['name']}): reaction_delay_ms must be within 0..5000")
    if "laws" in f and f["laws"] is not None:
        bad = [x for x in f["laws"] if x not in laws]
        if bad:
            raise SuiteError(f"{where} ({f['name']}): laws {bad}: not in the suite's laws ({', '.join(laws)})")
        f["laws"] = tuple(f["laws"])
    f["dropouts_s"] = tuple(tuple(float(x) for x in w) for w in f.get("dropouts_s") or ())
    f["tags"] = tuple(f.get("tags") or ())
    f["plan"] = dict(f.get("plan") or {})
    return Scenario(**f)

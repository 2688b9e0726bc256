"""The comparison: every scenario under every law, as Markdown, JSON and plots.

``collect(out_dir)`` reads ``<out>/runs/<scenario>/<law>/truth.json`` (evaluating runs that
have none yet); ``write_report(out_dir)`` writes ``scenarios.json``, ``scenarios.md`` and
``plots/<scenario>.png`` (true separation, override and tool speed over script time, one
line per law).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from cellguard.tools.scenarios.oracle import oracle_for_run
from cellguard.tools.scenarios.truth import evaluate_run

TABLE_COLUMNS = ("contact", "min_separation_m", "stop_distance_m", "cycle_time_lost")
ISO_LAW = "iso15066"
LOOKAHEAD_LAW = "lasota_lookahead"
GENTLE_STOP_TOOL_MPS = 0.05   # a stop frame finding the tool at most this fast: the override had slowed it
PAPER_LAW = "lasota"


def run_dirs(out_dir: str | os.PathLike):
    root = Path(out_dir) / "runs"
    if not root.is_dir():
        return []
    return sorted(p.parent for p in root.glob("*/*/run.json"))


def collect(out_dir: str | os.PathLike, *, evaluate: bool = True, log=print) -> dict:
    """{"scenarios": {name: {"info": scenario, "laws": {law: truth}}}, "laws": [...]}"""
    scenarios: dict = {}
    laws: list[str] = []
    for d in run_dirs(out_dir):
        run = json.loads((d / "run.json").read_text())
        truth_path = d / "truth.json"
        if truth_path.exists() and truth_path.stat().st_mtime >= (d / "run.json").stat().st_mtime:
            truth = json.loads(truth_path.read_text())
        elif evaluate:
            try:
                truth = evaluate_run(d)
            except Exception as exc:   # a broken recording: say so in the table
                truth = {"status": "error", "reason": f"evaluation failed: {exc!r}"}
            log(f"  evaluated {d.parent.name} [{d.name}]")
        else:
            truth = {"status": run.get("status"), "reason": "not evaluated"}
        name = run["scenario"]["name"]
        entry = scenarios.setdefault(name, {"info": run["scenario"], "plan": run.get("plan", {}), "laws": {}})
        truth = dict(truth)
        truth.setdefault("status", run.get("status"))
        if run.get("status") != "ran":
            truth["status"], truth["reason"] = run.get("status"), run.get("reason", "")
        entry["laws"][run["law"]] = truth
        if run["law"] not in laws:
            laws.append(run["law"])
    if evaluate:
        for name, entry in scenarios.items():
            for law in entry["laws"]:
                res = oracle_for_run(Path(out_dir) / "runs" / name / law)
                if res is not None:
                    entry["oracle"] = res
                    break
    order = [x for x in (PAPER_LAW, LOOKAHEAD_LAW, ISO_LAW) if x in laws] + [x for x in laws if x not in
                                                                          (PAPER_LAW, LOOKAHEAD_LAW, ISO_LAW)]
    return {"scenarios": scenarios, "laws": order}


def _cell(t: dict) -> str:
    st = t.get("status")
    if st == "not available":
        return "not available"
    if st != "ran":
        return f"{st}"
    c = "**CONTACT**" if t.get("contact") else ("no (touched at rest)" if t.get("touch_robot_at_rest") else "no")
    d = t.get("min_separation_m")
    s = t.get("stop_distance_m")
    lost = t.get("cycle_time_lost")
    return (f"{c} / {_mm(d)} / {_mm(s) if s is not None else 'no stop'} / "
            f"{'-' if lost is None else f'{100 * lost:.0f} %'}")


def _mm(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{1000 * v:.0f} mm"


def findings(data: dict) -> dict:
    """Where the paper's law allowed contact; whether the targets hold."""
    out = {"paper_law_contacts": [], "lookahead_contacts": [], "iso15066_contacts": [], "targets": {}}
    for name, e in data["scenarios"].items():
        info = e["info"]
        for law, key in ((PAPER_LAW, "paper_law_contacts"), (LOOKAHEAD_LAW, "lookahead_contacts"),
                         (ISO_LAW, "iso15066_contacts")):
            t = e["laws"].get(law)
            if t and t.get("status") == "ran" and t.get("contact"):
                out[key].append({"scenario": name, "hand_speed_mps": info.get("hand_speed_mps"),
                                 "reaction_delay_ms": info.get("reaction_delay_ms"),
                                 "target": info.get("target"), "direction": info.get("direction"),
                                 "robot_moving": t.get("contact_robot_moving"),
                                 "tool_speed_mps": t.get("contact_tool_speed_mps")})
    for law in [x for x in data["laws"] if x != PAPER_LAW] or [LOOKAHEAD_LAW, ISO_LAW]:
        runs = [(n, e["info"], e["laws"][law]) for n, e in data["scenarios"].items()
                if law in e["laws"] and e["laws"][law].get("status") == "ran"]
        upto16 = [n for n, i, t in runs if i.get("hand_speed_mps", 0) <= 1.6 + 1e-9 and t.get("contact")]
        at20 = [n for n, i, t in runs if i.get("hand_speed_mps", 0) > 1.6 + 1e-9 and t.get("contact")]
        out["targets"][law] = {
            "runs": len(runs),
            "no_contact_up_to_1.6_mps": not upto16 if runs else None, "contacts_up_to_1.6_mps": upto16,
            "no_contact_at_2.0_mps": not at20 if runs else None, "contacts_at_2.0_mps": at20,
            "not_run": [n for n, e in data["scenarios"].items()
                        if e["laws"].get(law, {}).get("status") != "ran"],
        }
    out["stops"] = {}
    for law in data["laws"]:
        def ran(key, _law=law):
            return [t[key] for e in data["scenarios"].values()
                    if (t := e["laws"].get(_law, {})).get("status") == "ran" and t.get(key) is not None]
        decel, jerk, v_stop = ran("peak_decel_mps2"), ran("peak_jerk_mps3"), ran("stop_command_tool_speed_mps")
        out["stops"][law] = {"runs_with_a_stop": len(decel),
                             "peak_decel_mps2_median": float(np.median(decel)) if decel else None,
                             "peak_decel_mps2_max": max(decel) if decel else None,
                             "peak_jerk_mps3_median": float(np.median(jerk)) if jerk else None,
                             "stop_commands": len(v_stop),
                             "stop_command_tool_speed_mps_median": float(np.median(v_stop)) if v_stop else None,
                             "stop_commands_near_rest": sum(v <= GENTLE_STOP_TOOL_MPS for v in v_stop)}
    out["per_law"] = {law: law_summary(data, law) for law in data["laws"]}
    return out


def law_summary(data: dict, law: str) -> dict:
    """One law over every scenario it ran: contacts with the robot moving, the smallest true
    separation, the median share of cycle time lost, the stops that found the robot near rest
    (tool at most GENTLE_STOP_TOOL_MPS when the stop frame came) and the median peak
    deceleration of the stops."""
    runs = [t for e in data["scenarios"].values() if (t := e["laws"].get(law, {})).get("status") == "ran"]

    def values(key):
        return [t[key] for t in runs if t.get(key) is not None]

    lost, sep, decel, v_stop = (values("cycle_time_lost"), values("min_separation_m"), values("peak_decel_mps2"),
                                values("stop_command_tool_speed_mps"))
    oracle = [e["oracle"]["cycle_time_lost"] for e in data["scenarios"].values()
              if e["laws"].get(law, {}).get("status") == "ran" and e.get("oracle")]
    return {"runs": len(runs),
            "oracle_cycle_time_lost_median": float(np.median(oracle)) if oracle else None,
            "contacts_robot_moving": sum(bool(t.get("contact")) for t in runs),
            "min_separation_m": min(sep) if sep else None,
            "cycle_time_lost_median": float(np.median(lost)) if lost else None,
            "stop_commands": len(v_stop),
            "stop_commands_near_rest": sum(v <= GENTLE_STOP_TOOL_MPS for v in v_stop),
            "peak_decel_mps2_median": float(np.median(decel)) if decel else None}


def markdown(data: dict, meta: dict | None = None) -> str:
    laws = data["laws"]
    lines = ["# Closed-loop safety scenarios", ""]
    meta = meta or {}
    if meta:
        for k, v in meta.items():
            if k == "previous_passes":
                v = "; ".join(p.get("note") or f"{p.get('started', '?')} to {p.get('finished', '?')}" for p in v)
            lines.append(f"- {k}: {v}")
        lines.append("")
    geometries = sorted({t.get("geometry") for e in data["scenarios"].values() for t in e["laws"].values()
                         if t.get("geometry")})
    lines.append(f"Truth geometry: {'; '.join(geometries) or '-'}. Each cell: contact / minimum true separation / "
                 "tool path from the first slow-down to standstill / share of cycle time lost. Contact: the "
                 "robot moving at separation 0; \"touched at rest\": the scripted hand (which never stops "
                 "for the robot) ran into the robot after it had stopped, which speed and separation "
                 "monitoring allows.")
    lines.append("")
    lines.append("| scenario | " + " | ".join(laws) + " |")
    lines.append("| --- | " + " | ".join("---" for _ in laws) + " |")
    for name in sorted(data["scenarios"]):
        e = data["scenarios"][name]
        lines.append(f"| {name} | " + " | ".join(_cell(e["laws"].get(law, {"status": "not run"})) for law in laws)
                     + " |")
    f = findings(data)
    lines += ["", "## Where the paper's law allows contact", ""]
    if f["paper_law_contacts"]:
        for c in f["paper_law_contacts"]:
            lines.append(f"- {c['scenario']}: hand {c['hand_speed_mps']} m/s, reaction delay "
                         f"{c['reaction_delay_ms']:g} ms, robot {'moving' if c['robot_moving'] else 'at rest'} at contact")
    else:
        lines.append("- none in the scenarios run" if PAPER_LAW in laws else "- the paper's law was not run")
    off = [(name, law, t["sync_error_s"]) for name, e in sorted(data["scenarios"].items())
           for law, t in e["laws"].items() if t.get("status") == "ran" and abs(t.get("sync_error_s") or 0.0) > 0.15]
    lines += ["", "## Runs that did not meet as planned", "",
              "The robot's program phase when the hand arrived differed from the plan by more than 0.15 s "
              "(the law or a stale-input stop had slowed the robot before; the hand then met another part "
              "of the program, or none):", ""]
    lines += [f"- {n} [{law}]: {err:+.2f} s" for n, law, err in off] or ["- none"]
    lines += ["", "## Targets", ""]
    for law, t in f["targets"].items():
        if not t["runs"]:
            lines.append(f"- {law}: not run")
            continue
        lines.append(f"- {law}: {t['runs']} runs; no contact up to 1.6 m/s: {t['no_contact_up_to_1.6_mps']}"
                     + (f" (contacts: {', '.join(t['contacts_up_to_1.6_mps'])})" if t["contacts_up_to_1.6_mps"] else "")
                     + f"; no contact at 2.0 m/s: {t['no_contact_at_2.0_mps']}"
                     + (f" (contacts: {', '.join(t['contacts_at_2.0_mps'])})" if t["contacts_at_2.0_mps"] else ""))
    lines += ["", "## Per law", "",
              "The oracle knows the person's whole motion and never moves the robot within 60 mm of the arm "
              "(services/cellguard/tools/scenarios/oracle.py: greedy latest braking through the emulator's override "
              "ramp and StopMove, capsule geometry); its column is its median over the same scenarios.", "",
              "| law | runs | contacts (robot moving) | min true separation | cycle time lost, median | "
              "oracle's, same scenarios | stops near rest | peak deceleration, median |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]

    def pct(v):
        return "-" if v is None else f"{v * 100:.0f} %"
    for law, t in f["per_law"].items():
        if not t["runs"]:
            lines.append(f"| {law} | 0 | - | - | - | - | - | - |")
            continue
        sep = "-" if t["min_separation_m"] is None else f"{t['min_separation_m'] * 1000:.0f} mm"
        decel = "-" if t["peak_decel_mps2_median"] is None else f"{t['peak_decel_mps2_median']:.1f} m/s^2"
        lines.append(f"| {law} | {t['runs']} | {t['contacts_robot_moving']} | {sep} | "
                     f"{pct(t['cycle_time_lost_median'])} | {pct(t['oracle_cycle_time_lost_median'])} | "
                     f"{t['stop_commands_near_rest']} of {t['stop_commands']} | {decel} |")
    lines += ["", "## The stops", "",
              "Peak tool deceleration and jerk from when the stop acts on the robot (the first stop frame, "
              "or the first lowered override plus the reaction delay) to standstill (the program's own "
              "blends reach about 16 m/s^2 at 50 % program speed; a stop at once from full speed, RAPID "
              "StopMove in the emulator, about 11-14 m/s^2), and the tool's speed when the stop frame came "
              f"(near rest: at most {GENTLE_STOP_TOOL_MPS} m/s, the override had already slowed the robot):", ""]
    for law, st in f["stops"].items():
        if not st["runs_with_a_stop"]:
            lines.append(f"- {law}: no stop")
            continue
        v_med = st.get("stop_command_tool_speed_mps_median")
        lines.append(f"- {law}: {st['runs_with_a_stop']} stops; peak deceleration median "
                     f"{st['peak_decel_mps2_median']:.1f}, max {st['peak_decel_mps2_max']:.1f} m/s^2; peak jerk "
                     f"median {st['peak_jerk_mps3_median']:.0f} m/s^3; tool speed at the stop frame median "
                     + (f"{v_med:.2f} m/s, near rest in {st['stop_commands_near_rest']} of {st['stop_commands']}"
                        if v_med is not None else "- (no stop frame)"))
    lines.append("")
    return "\n".join(lines)


def plot_scenario(out_dir: Path, name: str, entry: dict, laws: list[str]) -> str | None:
    import matplotlib   # local: matplotlib (with pyplot) costs 0.45 s at import; only --plots needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt   # local: must follow matplotlib.use("Agg")

    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    any_line = False
    for law in laws:
        d = out_dir / "runs" / name / law / "series.npz"
        if not d.exists():
            continue
        s = np.load(d)
        t = s["t_s"]
        dt = np.where(np.isnan(s["d_true"]), s["d_caps"], s["d_true"])
        (line,) = axes[0].plot(t, dt, label=f"{law} (true)")
        axes[0].plot(s["sep_t_s"], s["sep_d"], color=line.get_color(), alpha=0.4, lw=0.8, ls="--")
        axes[1].step(s["act_t_s"], s["act_override"], where="post", color=line.get_color(), label=law)
        axes[2].plot(s["grid_t_s"], s["tool_speed"], color=line.get_color(), label=law)
        any_line = True
    if not any_line:
        plt.close(fig)
        return None
    axes[0].set_ylabel("separation, m")
    axes[0].set_ylim(bottom=0, top=min(1.0, axes[0].get_ylim()[1]))
    axes[0].axhline(0.0, color="k", lw=0.6)
    axes[0].legend(fontsize=7, loc="upper right", title="solid: true (CAD), dashed: measured", title_fontsize=7)
    axes[1].set_ylabel("override written, %")
    axes[1].set_ylim(-5, 105)
    axes[2].set_ylabel("tool speed, m/s")
    axes[2].set_xlabel("script time, s")
    axes[0].set_title(name, fontsize=10)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.set_xlim(left=-0.5)
    plots = out_dir / "plots"
    plots.mkdir(exist_ok=True)
    path = plots / f"{name}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return str(path)


def write_report(out_dir: str | os.PathLike, *, plots: bool = True, meta: dict | None = None, log=print) -> dict:
    out = Path(out_dir)
    data = collect(out, log=log)
    meta = dict(meta or {})
    meta_path = out / "meta.json"
    if meta_path.exists():
        meta = {**json.loads(meta_path.read_text()), **meta}
    result = {"meta": meta, "laws": data["laws"], "findings": findings(data), "scenarios": {}}
    for name, e in sorted(data["scenarios"].items()):
        result["scenarios"][name] = {"scenario": e["info"], "plan": e.get("plan", {}), "laws": e["laws"]}
        if e.get("oracle"):
            result["scenarios"][name]["oracle"] = e["oracle"]
        if plots:
            p = plot_scenario(out, name, e, data["laws"])
            if p:
                result["scenarios"][name]["plot"] = os.path.relpath(p, out)
    (out / "scenarios.json").write_text(json.dumps(result, indent=2, default=str))
    (out / "scenarios.md").write_text(markdown(data, meta))
    return result

"""``cellguard safety-report [--config FILE] [--out DIR] [--recording REC]``: what a governor configuration guarantees.

For the governor settings of a configuration (built-in defaults when no file is given; the
environment applies as it does to the service), writes to DIR (default ``safety_report``):

* ``safety_report.json``: the worst-case reaction budget (sensing, transport, compute,
  controller reaction), S_p and its terms (ISO/TS 15066) at each robot speed, the smallest safe
  d_stop at each robot speed (with and without look-ahead), the largest robot speed the
  configured d_stop is safe for, and the law's curves;
* ``speed_law.png``: the speed law like the paper's Fig. 2 (override against separation), the
  configured mode bold with the paper's three modes (gamma < 1, = 1, > 1) for reference, and
  the configured law as it acts on the *measured* separation with look-ahead;
* ``iso15066.png``: the iso15066 override against separation at several robot speeds;
* ``protective_distance.png``: S_p split into its terms against the robot speed;
* ``reaction_budget.png``: the reaction budget;
* with ``--recording`` (a recording of the robot running its program), ``program_speed``: the
  program's fastest point per 100 % override, measured (``cellguard.tools.program_speed``), against
  ``robot_speed_full_mps``; exit 1 when the program is faster than configured or when the
  recording cannot show it.

Smallest safe d_stop. The lasota law commands stop only once the separation is below d_stop;
from then on the robot needs S_p(v) to be at rest before the person arrives. So without
look-ahead, d_stop must be at least S_p(v) for the speed v the robot may have there. With
look-ahead the person's and the robot's approach over the horizon (T_r + T_s) are already in
the separation used, and d_stop must cover only C + Z_d + Z_r.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import asdict

import numpy as np

from cellguard.runtime.config import ConfigError, load_settings, read_config_file
from cellguard.core.iso15066 import ISO13855_K_REACH_MPS, ISO13855_K_WALK_MPS, breakdown, iso13855_separation_m, \
    iso_override
from cellguard.core.lookahead import RobotMotion
from cellguard.core.speed_law import LasotaParams, lasota_override_percent
from cellguard_governor.settings import GovernorSettings

FIG2_MODES = ((0.5, "gamma 0.5: slowly at first, then quickly (Fig. 2 green dashed)", "g", "--"),
              (1.0, "gamma 1: balanced (Fig. 2 blue solid)", "b", "-"),
              (2.0, "gamma 2: quickly at first, then gently (Fig. 2 red dotted)", "r", ":"))


def _speeds(settings) -> np.ndarray:
    return np.round(np.linspace(0.0, settings.robot_speed_full_mps, 11), 6)


def compute(settings) -> dict:
    """The report's numbers (no files)."""
    iso = settings.iso()
    budget = settings.reaction_budget()
    uncert = iso.uncertainty_m
    rows = []
    for v in _speeds(settings):
        sp = iso13855_separation_m(float(v), iso)
        rows.append({
            "robot_speed_mps": float(v),
            "override_percent": 100.0 * float(v) / settings.robot_speed_full_mps,
            "S_p": sp.as_dict(),
            "S_p_at_1_6_mps_m": breakdown(float(v), ISO13855_K_WALK_MPS, iso).total_m,
            "S_p_at_2_0_mps_m": breakdown(float(v), ISO13855_K_REACH_MPS, iso).total_m,
            "smallest_safe_d_stop_m": sp.total_m,
            "smallest_safe_d_stop_with_lookahead_m": uncert,
        })
    d_stop = settings.d_stop_m
    safe = [r["robot_speed_mps"] for r in rows if r["smallest_safe_d_stop_m"] <= d_stop]
    verdict_plain = (f"d_stop {d_stop * 1000:.0f} mm is safe up to {max(safe):.2f} m/s without look-ahead" if safe else
                     f"d_stop {d_stop * 1000:.0f} mm is not safe at any robot speed without look-ahead: even a robot "
                     f"at rest needs S_p = {rows[0]['smallest_safe_d_stop_m'] * 1000:.0f} mm (the person keeps "
                     f"approaching during the {budget['total_s'] * 1000:.0f} ms reaction and the stop)")
    verdict_la = (f"with look-ahead (horizon {settings.horizon_s * 1000:.0f} ms) d_stop {d_stop * 1000:.0f} mm "
                  + ("covers C + Z_d + Z_r = " if d_stop >= uncert else "does NOT cover C + Z_d + Z_r = ")
                  + f"{uncert * 1000:.0f} mm")
    d = np.linspace(0.0, max(0.3, 1.5 * settings.d_slow_m), 301)
    law = settings.lasota()
    return {
        "config": asdict(settings),
        "law": settings.law,
        "lookahead": settings.lookahead,
        "reaction_budget_s": budget,
        "lookahead_horizon_s": settings.horizon_s,
        "iso15066_parameters": {k: v for k, v in asdict(iso).items()},
        "protective_separation": rows,
        "S_p_at_full_speed_m": rows[-1]["S_p"]["S_p_m"],
        "S_p_at_rest_m": rows[0]["S_p"]["S_p_m"],
        "d_stop_m": d_stop,
        "d_stop_verdict": verdict_plain,
        "d_stop_verdict_lookahead": verdict_la,
        "lasota_curve": {"distance_m": d.tolist(),
                         "override_percent": [lasota_override_percent(float(x), law) for x in d]},
        "notes": [
            "S_p uses the ISO 13855 human speed (2.0 m/s, 1.6 m/s where S_p exceeds 0.5 m) unless human_speed is fixed",
            "the reaction budget is worst case: sensing is the largest input age limit still accepted",
            "research-grade: not a certified safety function; a hardwired protective stop is still required",
        ],
    }


def _plot(report: dict, settings, out_dir: str) -> list[str]:
    import matplotlib   # local: matplotlib (with pyplot) costs 0.45 s at import; --help needs none

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt   # local: must follow matplotlib.use("Agg")

    files = []
    law = settings.lasota()
    # ---- speed_law.png: Fig. 2, and the configured law on the measured separation with look-ahead
    d = np.linspace(0.0, max(0.3, 1.5 * law.d_slow_m), 601)
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7, 7.5))
    for gamma, label, color, style in FIG2_MODES:
        p = LasotaParams(d_stop_m=law.d_stop_m, d_slow_m=law.d_slow_m, gamma=gamma)
        ax.plot(d * 100, [lasota_override_percent(x, p) for x in d], color=color, linestyle=style, lw=1.2, label=label)
    ax.plot(d * 100, [lasota_override_percent(x, law) for x in d], color="k", lw=2.5, alpha=0.6,
            label=f"configured: gamma {law.gamma:g}, beta {law.beta_effective:.4g}")
    ax.axvline(law.d_stop_m * 100, color="0.7", lw=0.8)
    ax.axvline(law.d_slow_m * 100, color="0.7", lw=0.8)
    ax.set_xlabel("separation distance d (cm)")
    ax.set_ylabel("speed override 100 (1 - alpha) (%)")
    ax.set_ylim(-2, 105)
    ax.set_title(f"speed law (d_stop {law.d_stop_m * 100:g} cm, d_slow {law.d_slow_m * 100:g} cm), as Fig. 2",
                 fontsize=10)
    ax.legend(fontsize=7, loc="lower right")
    horizon = settings.horizon_s
    d_la = np.linspace(0.0, law.d_slow_m + ISO13855_K_REACH_MPS * horizon + 0.2, 601)
    ax2.plot(d_la, [lasota_override_percent(x, law) for x in d_la], color="k", lw=2, label="no look-ahead")
    for v_h, style in ((ISO13855_K_WALK_MPS, "--"), (ISO13855_K_REACH_MPS, "-.")):
        shift = v_h * horizon
        ax2.plot(d_la, [lasota_override_percent(max(0.0, x - shift), law) for x in d_la], linestyle=style, lw=1.5,
                 label=f"look-ahead, person at {v_h:g} m/s, robot at rest (horizon {horizon * 1000:.0f} ms)")
    ax2.set_xlabel("measured separation (m)")
    ax2.set_ylabel("speed override (%)")
    ax2.set_ylim(-2, 105)
    ax2.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    files.append(os.path.join(out_dir, "speed_law.png"))
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    # ---- iso15066.png
    iso = settings.iso()
    sp_max = report["S_p_at_full_speed_m"]
    d = np.linspace(0.0, 1.3 * sp_max, 400)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for frac in (0.0, 0.25, 0.5, 1.0):
        v = frac * settings.robot_speed_full_mps
        ax.plot(d, [100 * iso_override(float(x), iso, robot_speed_measured_mps=v)[0] for x in d],
                label=f"robot already at {v:.2f} m/s towards the person")
    ax.set_xlabel("separation (m)")
    ax.set_ylabel("largest override keeping d >= S_p (%)")
    ax.set_title(f"iso15066 law (T_r {iso.reaction_time_s * 1000:.0f} ms, T_s {iso.stop_time_s * 1000:.0f} ms)",
                 fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    files.append(os.path.join(out_dir, "iso15066.png"))
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    # ---- protective_distance.png
    rows = report["protective_separation"]
    v = [r["robot_speed_mps"] for r in rows]
    terms = ("S_h_m", "S_r_m", "S_s_m", "C_m", "Z_d_m", "Z_r_m")
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.stackplot(v, *[[r["S_p"][t] for r in rows] for t in terms], labels=[t[:-2] for t in terms], alpha=0.8)
    ax.plot(v, [r["S_p_at_2_0_mps_m"] for r in rows], "k--", lw=1, label="S_p at 2.0 m/s")
    ax.axhline(settings.d_stop_m, color="r", lw=1, label=f"configured d_stop {settings.d_stop_m * 100:g} cm")
    ax.set_xlabel("robot speed towards the person (m/s)")
    ax.set_ylabel("S_p (m) = smallest safe d_stop")
    ax.set_title("protective separation distance (ISO/TS 15066)", fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    files.append(os.path.join(out_dir, "protective_distance.png"))
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    # ---- reaction_budget.png
    b = report["reaction_budget_s"]
    parts = ("sensing_s", "transport_s", "compute_s", "controller_reaction_s")
    fig, ax = plt.subplots(figsize=(7, 2.2))
    left = 0.0
    for name in parts:
        ax.barh([0], [b[name] * 1000], left=[left], label=f"{name[:-2]} {b[name] * 1000:.0f} ms")
        left += b[name] * 1000
    ax.set_yticks([])
    ax.set_xlabel(f"worst-case reaction time T_r = {b['total_s'] * 1000:.0f} ms")
    ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, 1.45))
    fig.tight_layout()
    files.append(os.path.join(out_dir, "reaction_budget.png"))
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)
    return files


def _plain(obj):
    """JSON-safe: NaN and infinities become null (strict JSON), tuples lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return _plain(obj.item())
    return obj


def write_report(settings, out_dir: str, *, recording=None) -> dict:
    """The report's files; with ``recording``, the program's measured v_full beside the
    configured one (``program_speed``)."""
    os.makedirs(out_dir, exist_ok=True)
    report = compute(settings)
    if recording is not None:
        # local: program_speed and the robot model cost 0.07 s at import; only --recording uses them
        from cellguard.core.robot_model import load_robot_model
        from cellguard.tools.program_speed import measure_program_speed, verdict

        measured = measure_program_speed(recording, RobotMotion(load_robot_model(settings.urdf or None)))
        measured["verdict"] = verdict(measured, settings.robot_speed_full_mps)
        measured["covers_configured"] = measured["full_speed_mps"] <= settings.robot_speed_full_mps  # NaN: not shown
        report["program_speed"] = measured
    report["figures"] = [os.path.basename(f) for f in _plot(report, settings, out_dir)]
    with open(os.path.join(out_dir, "safety_report.json"), "w") as fh:
        json.dump(_plain(report), fh, indent=2, allow_nan=False)
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="cellguard safety-report", description=__doc__.splitlines()[0])
    parser.add_argument("-c", "--config", metavar="FILE", help="cellguard JSON5 configuration (default: built-in defaults)")
    parser.add_argument("--out", metavar="DIR", default="safety_report", help="output directory (default safety_report)")
    parser.add_argument("--recording", metavar="REC", help="a recording of the robot running its program: measure "
                        "the program's fastest point per 100 %% override and check robot_speed_full_mps against it "
                        "(exit 1 when the program is faster)")
    args = parser.parse_args(argv)
    try:
        file_data = read_config_file(args.config) if args.config else {}
        settings = load_settings("governor", GovernorSettings, file_data=file_data)
    except ConfigError as exc:
        print(f"cellguard safety-report: configuration error: {exc}", file=sys.stderr)
        return 2
    try:
        report = write_report(settings, args.out, recording=args.recording)
    except (OSError, ValueError) as exc:
        print(f"cellguard safety-report: {args.recording}: {exc}", file=sys.stderr)
        return 2
    b = report["reaction_budget_s"]
    print(f"reaction budget: sensing {b['sensing_s'] * 1000:.0f} + transport {b['transport_s'] * 1000:.0f} + compute "
          f"{b['compute_s'] * 1000:.0f} + controller {b['controller_reaction_s'] * 1000:.0f} = {b['total_s'] * 1000:.0f} ms")
    print(f"S_p: {report['S_p_at_rest_m'] * 1000:.0f} mm at rest, {report['S_p_at_full_speed_m'] * 1000:.0f} mm at "
          f"{settings.robot_speed_full_mps:g} m/s")
    print(report["d_stop_verdict"])
    print(report["d_stop_verdict_lookahead"])
    print(f"written: {os.path.join(args.out, 'safety_report.json')} and {', '.join(report['figures'])}")
    if "program_speed" in report:
        print(report["program_speed"]["verdict"])
        return 0 if report["program_speed"]["covers_configured"] else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

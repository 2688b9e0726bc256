"""What really happened in a run: from the recorded truth, not from what the governor believed.

Truth:
- the robot: the emulator's actual joint positions, streamed every 8 ms as JOINT_POSITION
  frames, published by the gateway on ``joints/raw`` with the controller's sequence numbers and
  the receive stamp (``received_ns``, CLOCK_REALTIME) and recorded in the MCAP;
- the person: the suite's own motion script evaluated at those stamps (script time =
  ``received_ns`` - the run's ``script_start_ns``), not what mocap published (which has the
  dropouts and sensor offsets of the scenario);
- the distance: CAD-accurate, the reference visual meshes of the IRB-120
  (``../shared/reference/abb_irb120_support``, read in place) when present, otherwise the
  project's enclosing capsule model (a lower bound of the CAD distance); ``geometry`` in the
  result says which. The capsule distance is computed for every sample first; the CAD
  distance wherever the capsule distance is below ``CAD_BELOW_M`` (elsewhere the CAD distance
  is at least that, so the minimum is exact).

Measures (all in the scenario window: script time 0 to the end of the recording):
- ``min_separation_m`` and ``contact``: separation <= 0 while the robot moves (the robot
  touching the person), with the tool and hand speeds then; ``touch_robot_at_rest``: the
  scripted hand (which never stops for the robot) ran into the robot after it had stopped,
  which speed and separation monitoring allows (counted apart, not as contact);
- ``slowdown_t_s``: first actuated override below the one in force at script time 0 (by more
  than 1 point) or a stop frame; ``standstill_t_s``: first instant after it with the robot
  held (joints unchanged for 3 frames while the override written is 0: a dwell of the
  program at full override is not a stop); ``stop_time_s`` and ``stop_distance_m`` (tool path
  length) between the two;
- ``peak_decel_mps2`` and ``peak_jerk_mps3`` of the tool (flange) during the stop, from when
  it acts on the robot (``stop_acts_t_s``: the first stop frame, which StopMove obeys at once,
  or the slow-down plus the reaction delay, whichever is first) to standstill (or to the end
  without one): positions resampled to a uniform 8 ms grid, Savitzky-Golay derivatives over 7
  samples (56 ms), order 3; ``window_peak_*`` the same over the whole window (there the
  program's own blends dominate). Frames are placed at their receive time, so frames held
  back on the way (a pause of the receiving host: they then arrive together) are left out of
  the derivatives (``received_on_time``): three 8 ms frames bunched by a 24 ms pause at 1.1
  m/s read as a 34 m/s^2 deceleration otherwise;
- ``stop_command_tool_speed_mps``: the tool's speed when the first stop frame after the
  slow-down came (``stop_command_t_s``); StopMove brakes from there as hard as the controller
  does, so this is the figure of a gentle stop (0: the override had already brought the robot
  to rest; null: no stop frame);
- ``time_stopped_s`` (held, as above); ``time_to_resume_s``: from the start of the withdrawal
  to the robot moving again (0 if it was not held then; null if it did not move again before
  the end);
- ``cycle_time_lost``: 1 - (program progress / elapsed time) in the window, program progress
  being the trajectory time advanced (full speed = 1 per second);
- ``sync_error_s``: the robot's program phase when the hand arrived minus the planned one
  (trajectory seconds; large when the law or a fault had slowed the robot before, so the
  meeting did not happen where planned).
"""

from __future__ import annotations

import json
import math
import os
from functools import lru_cache
from pathlib import Path

import numpy as np

from cellguard_mocap.motion import ArmScript
from cellguard.tools.report import iter_recording
from cellguard.tools.scenarios.plan import Program
from cellguard.tools.scenarios.runner import ProgramClock

REFERENCE_DIR = Path(__file__).resolve().parents[4].parent / "shared" / "reference" / "abb_irb120_support"
REFERENCE_URDF = "irb120_3_58.urdf"
CAD_BELOW_M = 0.30
REST_RAD = 1e-6
MOVING_MPS = 0.005
GRID_S = 0.008


def reference_urdf() -> Path | None:
    env = os.environ.get("CELLGUARD_REFERENCE_DIR")
    d = Path(env) if env else REFERENCE_DIR
    p = d / REFERENCE_URDF
    return p if p.is_file() else None


@lru_cache(maxsize=2)
def truth_workspaces(prefer_cad: bool = True):
    """(capsule Workspace, CAD Workspace or None, geometry description)."""
    # local: the robot model and workspace (fcl, numba kernels) cost 0.4 s at import; a suite is checked without them
    from cellguard.core.robot_model import load_robot_model
    from cellguard.core.workspace import Workspace

    caps = Workspace(load_robot_model())
    urdf = reference_urdf() if prefer_cad else None
    if urdf is None:
        return caps, None, "enclosing capsule model (models/irb120/collision.json; reference meshes absent)"
    cad = Workspace(load_robot_model(urdf, geometry_source="visual"))
    return caps, cad, f"CAD visual meshes (reference {urdf.parent.name})"


def read_recording(path: str) -> dict:
    """The streams the evaluation needs, as arrays (times: CLOCK_REALTIME ns)."""
    joints, act, cmd, sep, human = [], [], [], [], []
    for stream, _topic, msg, _log in iter_recording(path, {"joints/raw", "actuation", "speed_cmd", "separation",
                                                           "human"}):
        if stream == "joints/raw":
            joints.append((msg.received_ns or msg.header.stamp_ns, msg.controller_seq, tuple(msg.positions_rad)))
        elif stream == "actuation":
            act.append((msg.actuated_stamp_ns, msg.override_percent, int(msg.mode)))
        elif stream == "speed_cmd":
            cmd.append((msg.header.stamp_ns, msg.override_percent, msg.state, msg.distance_m,
                        msg.measured_distance_m, msg.law_override_percent))
        elif stream == "separation":
            sep.append((msg.header.stamp_ns, bool(msg.valid), msg.distance_m))
        elif stream == "human":
            human.append((msg.header.stamp_ns, msg.header.source_id))
    joints.sort(key=lambda r: (r[0], r[1]))
    # one entry per controller frame (a reconnect restarts the sequence; keep time order)
    seen, uniq = set(), []
    for r in joints:
        k = (r[0], r[1])
        if k not in seen:
            seen.add(k)
            uniq.append(r)
    act.sort()
    cmd.sort(key=lambda r: r[0])
    sep.sort()
    human.sort()
    return {
        "joints_t_ns": np.array([r[0] for r in uniq], dtype=np.int64),
        "joints_q": np.array([r[2] for r in uniq], dtype=float).reshape(-1, 6),
        "act_t_ns": np.array([r[0] for r in act], dtype=np.int64),
        "act_override": np.array([r[1] for r in act], dtype=float),
        "act_stop": np.array([r[2] == 1 for r in act], dtype=bool),
        "cmd_t_ns": np.array([r[0] for r in cmd], dtype=np.int64),
        "cmd_override": np.array([r[1] for r in cmd], dtype=float),
        "cmd_state": [r[2] for r in cmd],
        "cmd_distance": np.array([r[3] for r in cmd], dtype=float),
        "cmd_measured": np.array([r[4] for r in cmd], dtype=float),
        "sep_t_ns": np.array([r[0] for r in sep], dtype=np.int64),
        "sep_valid": np.array([r[1] for r in sep], dtype=bool),
        "sep_d": np.array([r[2] for r in sep], dtype=float),
        "human_t_ns": np.array([r[0] for r in human], dtype=np.int64),
        "human_sources": sorted({r[1] for r in human}),
    }


def _segments(script: ArmScript, t_s: float):
    # local: as truth_workspaces
    from cellguard.core.workspace import HumanSegment

    return [HumanSegment(n, a, b, r) for n, a, b, r in script.segments_at(t_s)]


def received_on_time(t_s: np.ndarray) -> np.ndarray:
    """Mask of the frames not held back on their way: a frame followed by the next one within
    half the stream's usual interval (the median) arrived late, bunched with the next one, so
    its receive time is not when it was sampled. The last frame is kept. (A pause of the
    sender instead leaves a gap before a frame, whose receive time is then right.)"""
    t_s = np.asarray(t_s, dtype=float)
    keep = np.ones(len(t_s), dtype=bool)
    if len(t_s) > 2:
        dt = np.diff(t_s)
        keep[:-1] = dt >= 0.5 * float(np.median(dt))
    return keep


def _derivatives(t_s: np.ndarray, p: np.ndarray):
    """Tool speed, tangential acceleration and jerk magnitude on a uniform grid."""
    from scipy.signal import savgol_filter   # local: scipy.signal costs 1.1 s at import; only an evaluation needs it

    if len(t_s) < 9:
        z = np.zeros(len(t_s))
        return t_s, z, z, z
    grid = np.arange(t_s[0], t_s[-1], GRID_S)
    pg = np.stack([np.interp(grid, t_s, p[:, k]) for k in range(3)], axis=1)
    v = savgol_filter(pg, 7, 3, deriv=1, delta=GRID_S, axis=0)
    a = savgol_filter(pg, 7, 3, deriv=2, delta=GRID_S, axis=0)
    j = savgol_filter(pg, 7, 3, deriv=3, delta=GRID_S, axis=0)
    speed = np.linalg.norm(v, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(speed[:, None] > 1e-6, v / np.maximum(speed[:, None], 1e-12), 0.0)
    a_tan = np.sum(a * unit, axis=1)
    return grid, speed, a_tan, np.linalg.norm(j, axis=1)


def evaluate_run(run_dir: str | os.PathLike, *, prefer_cad: bool = True) -> dict:
    """Evaluate one run folder (``run.json``, ``truth_script.json``, ``cell/recording.mcap``).

    Writes ``truth.json`` (the measures) and ``series.npz`` (time series for the plots)."""
    run_dir = Path(run_dir)
    run = json.loads((run_dir / "run.json").read_text())
    out = {"scenario": run["scenario"]["name"], "law": run["law"], "status": run["status"]}
    if run["status"] != "ran":
        out["reason"] = run.get("reason", "")
        (run_dir / "truth.json").write_text(json.dumps(out, indent=2))
        return out
    script = ArmScript.from_dict(json.loads((run_dir / "truth_script.json").read_text()))
    rec = read_recording(run["recording"])
    t0_ns = int(run["script_start_ns"])
    caps, cad, geometry = truth_workspaces(prefer_cad)
    out["geometry"] = geometry
    tj = (rec["joints_t_ns"] - t0_ns) * 1e-9
    q = rec["joints_q"]
    keep = tj >= -1.0                               # a second before the script starts, to its end
    tj, q = tj[keep], q[keep]
    if len(tj) < 10:
        out.update(status="error", reason="fewer than 10 joint samples in the scenario window")
        (run_dir / "truth.json").write_text(json.dumps(out, indent=2))
        return out
    chain = caps.model.chain
    tool_index = chain.link_index("flange")
    d_caps = np.empty(len(tj))
    d_true = np.full(len(tj), np.nan)
    link_true = [""] * len(tj)
    tool = np.empty((len(tj), 3))
    for i, (t, qi) in enumerate(zip(tj, q)):
        segs = _segments(script, float(t))
        r = caps.min_distance(qi, segs)
        d_caps[i] = r.distance_m
        tool[i] = chain.link_poses(qi)[tool_index][:3, 3]
        if cad is None:
            d_true[i], link_true[i] = r.distance_m, r.robot_link
        elif r.distance_m < CAD_BELOW_M:
            rc = cad.min_distance(qi, segs)
            d_true[i], link_true[i] = rc.distance_m, rc.robot_link
    in_window = tj >= 0.0
    dt_known = np.where(np.isnan(d_true), np.inf, d_true)
    i_min = int(np.argmin(np.where(in_window, dt_known, np.inf)))
    min_sep = float(dt_known[i_min])
    if not math.isfinite(min_sep):
        min_sep = float(np.min(d_caps[in_window]))      # never within CAD_BELOW_M: at least this
    on_time = received_on_time(tj)
    grid, speed, a_tan, jerk = _derivatives(tj[on_time], tool[on_time])
    speed_at = lambda t: float(np.interp(t, grid, speed))   # noqa: E731
    out["min_separation_m"] = min_sep
    out["min_separation_t_s"] = float(tj[i_min])
    out["min_separation_link"] = link_true[i_min]
    # Contact = the robot touching the person: a sample at separation 0 with the robot moving
    # (joints changed since the previous frame). The scripted person does not stop for a robot
    # that is already at rest in its way; touching a robot at rest is what speed and separation
    # monitoring allows (ISO/TS 15066: the robot has stopped before contact), counted apart.
    moving_step = np.concatenate([[False], np.max(np.abs(np.diff(q, axis=0)), axis=1) > REST_RAD])
    touch_idx = np.flatnonzero(in_window & (dt_known <= 0.0))
    contact_idx = touch_idx[moving_step[touch_idx]]
    out["contact"] = bool(contact_idx.size)
    out["touch_robot_at_rest"] = bool(touch_idx.size and not contact_idx.size)
    out["touch_samples"] = int(touch_idx.size)
    if touch_idx.size:
        first = contact_idx[0] if contact_idx.size else touch_idx[0]
        tc = float(tj[first])
        out["contact_t_s" if contact_idx.size else "touch_t_s"] = tc
        out["contact_tool_speed_mps"] = speed_at(tc)
        out["contact_robot_moving"] = bool(contact_idx.size)
        out["contact_hand_speed_mps"] = script.hand_speed_at(tc)
        out["contact_samples"] = int(contact_idx.size)
    # ---- robot at rest: joints unchanged over 3 consecutive frames
    dq = np.max(np.abs(np.diff(q, axis=0)), axis=1)
    still_step = np.concatenate([[False], dq <= REST_RAD])
    rest = still_step.copy()
    for k in range(1, 3):
        rest[k:] &= still_step[:-k] if k else still_step
        rest[:k] = False
    # ---- slow-down: actuated override below the one at script time 0
    ta = (rec["act_t_ns"] - t0_ns) * 1e-9
    ov = rec["act_override"]
    stop = rec["act_stop"]
    ov_eff = np.where(stop, 0.0, ov)
    before = ta <= 0.0
    ov0 = float(ov_eff[before][-1]) if before.any() else (float(ov_eff[0]) if ov_eff.size else float("nan"))
    out["override_at_start_percent"] = ov0
    slow_idx = np.flatnonzero((ta > 0.0) & ((ov_eff < ov0 - 1.0) | stop))
    t_slow = float(ta[slow_idx[0]]) if slow_idx.size else None
    # Held: at rest with the written override at 0 (a program dwell at full override is not a stop).
    if ta.size:
        k = np.searchsorted(ta, tj, side="right") - 1
        ov_at = np.where(k >= 0, ov_eff[np.clip(k, 0, None)], 0.0)
    else:
        ov_at = np.zeros(len(tj))
    held = rest & (ov_at <= 1.0)
    out["slowdown_t_s"] = t_slow
    out["standstill_t_s"] = out["stop_time_s"] = out["stop_distance_m"] = None
    if t_slow is not None:
        cand = np.flatnonzero((tj >= t_slow) & held)
        if cand.size:
            # the robot stopped 2 frames before the third unchanged one
            i_slow = int(np.searchsorted(tj, t_slow))
            i_stand = max(int(cand[0]) - 2, i_slow)
            t_stand = max(float(tj[i_stand]), t_slow)
            path = float(np.sum(np.linalg.norm(np.diff(tool[i_slow:i_stand + 1], axis=0), axis=1))) \
                if i_stand > i_slow else 0.0
            out.update(standstill_t_s=t_stand, stop_time_s=max(0.0, t_stand - t_slow), stop_distance_m=path)
    # The stop: from the first slow-down to standstill (or to the end if the robot never came
    # to rest). Over the whole window the program's own blends dominate (up to 16 m/s^2 at
    # 50 % program speed): reported apart, as window_peak_*.
    gw = grid >= 0.0
    out["window_peak_decel_mps2"] = float(max(0.0, -np.min(a_tan[gw]))) if gw.any() else None
    out["window_peak_jerk_mps3"] = float(np.max(jerk[gw])) if gw.any() else None
    # The stop acts on the robot from the first stop frame at once (StopMove) or from a
    # lowered override after the reaction delay, whichever comes first; before that the robot
    # still runs its program at the old speed, whose own blends are not the stop's.
    out["peak_decel_mps2"] = out["peak_jerk_mps3"] = None
    out["stop_command_t_s"] = out["stop_command_tool_speed_mps"] = out["stop_acts_t_s"] = None
    if t_slow is not None:
        t_end = out["standstill_t_s"] if out["standstill_t_s"] is not None else float(grid[-1])
        first_stop = np.flatnonzero((ta >= t_slow) & stop)
        t_stop_cmd = float(ta[first_stop[0]]) if first_stop.size else None
        t_acts = t_slow + float(run["scenario"]["reaction_delay_ms"]) * 1e-3
        if t_stop_cmd is not None:
            t_acts = min(t_acts, t_stop_cmd)
            # Gentleness in one figure: the tool's speed when StopMove came (0: the override
            # path had already brought the robot to rest).
            out["stop_command_t_s"] = t_stop_cmd
            out["stop_command_tool_speed_mps"] = speed_at(t_stop_cmd)
        out["stop_acts_t_s"] = t_acts
        gs = (grid >= t_acts) & (grid <= max(t_end, t_acts))
        if gs.any():
            out["peak_decel_mps2"] = float(max(0.0, -np.min(a_tan[gs])))
            out["peak_jerk_mps3"] = float(np.max(jerk[gs]))
    out["peak_tool_speed_mps"] = float(np.max(speed[gw])) if gw.any() else None
    # ---- time stopped, time to resume
    dtj = np.diff(tj, append=tj[-1])
    out["time_stopped_s"] = float(np.sum(dtj[in_window & held]))
    ev = script.events()
    t_leave = ev.get("withdraw", (None, None))[0]
    out["withdraw_t_s"] = t_leave
    out["time_to_resume_s"] = None
    if t_leave is not None and tj[-1] > t_leave:
        i_l = int(np.searchsorted(tj, t_leave))
        if not held[min(i_l, len(held) - 1)]:
            out["time_to_resume_s"] = 0.0
        else:
            moving = np.flatnonzero((tj > t_leave) & ~still_step)
            out["time_to_resume_s"] = float(tj[moving[0]] - t_leave) if moving.size else None
    # ---- cycle time lost: program progress in the window
    clock = ProgramClock(Program(run["scenario"]["program_speed_fraction"]))
    prog_t, prog_u, prog_tau = [], [], []
    for t, qi in zip(tj, q):
        clock.update(float(t), qi)
        prog_t.append(float(t))
        prog_u.append(clock.unwrapped_s)
        prog_tau.append(clock.tau_s)
    # How well the person met the robot: its program phase when the hand arrived vs the plan.
    arrival, sync_tau = run.get("arrival_script_s"), run.get("sync_tau_s")
    if arrival is not None and sync_tau is not None and prog_t and prog_t[-1] >= arrival:
        tau_arr = prog_tau[int(np.searchsorted(prog_t, arrival))]
        err = (tau_arr - sync_tau + clock.period_s / 2) % clock.period_s - clock.period_s / 2
        out["sync_error_s"] = float(err)
    prog_t, prog_u = np.array(prog_t), np.array(prog_u)
    w = prog_t >= 0.0
    if w.any():                  # where the program was at script time 0 (the oracle starts there)
        out["program_phase_at_start_s"] = float(prog_tau[int(np.argmax(w))])
    if w.sum() >= 2:
        elapsed = prog_t[w][-1] - prog_t[w][0]
        progress = prog_u[w][-1] - prog_u[w][0]
        out["window_s"] = float(elapsed)
        out["program_progress_s"] = float(progress)
        out["cycle_time_lost"] = float(min(1.0, max(0.0, 1.0 - progress / elapsed))) if elapsed > 0 else None
    # ---- what the cell believed (for context)
    tc_ = (rec["cmd_t_ns"] - t0_ns) * 1e-9
    ts_ = (rec["sep_t_ns"] - t0_ns) * 1e-9
    sv = rec["sep_valid"] & (ts_ >= 0)
    out["min_measured_separation_m"] = float(np.min(rec["sep_d"][sv])) if sv.any() else None
    out["governor_states"] = sorted({s for s, t in zip(rec["cmd_state"], tc_) if t >= 0})
    out["mocap_sources"] = rec["human_sources"]
    th = (rec["human_t_ns"] - t0_ns) * 1e-9
    th = th[th >= 0]
    out["mocap_max_gap_s"] = float(np.max(np.diff(th))) if th.size > 1 else None
    out["reaction_delay_ms"] = run["scenario"]["reaction_delay_ms"]
    (run_dir / "truth.json").write_text(json.dumps(out, indent=2))
    # ---- series for the plots (script time)
    np.savez_compressed(run_dir / "series.npz", t_s=tj, d_true=d_true, d_caps=d_caps,
                        act_t_s=ta, act_override=ov_eff, grid_t_s=grid, tool_speed=speed,
                        sep_t_s=ts_, sep_d=np.where(rec["sep_valid"], rec["sep_d"], np.nan),
                        hand_t_s=th)
    return out

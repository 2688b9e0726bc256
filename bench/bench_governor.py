"""The governor's cycle time: decision logic, and the whole cycle without the bus.

Cases (each a sequence of separations that approaches, enters the stop zone and leaves, so
every branch runs, with the comfort steps on):

* ``decision_lasota``: ``Governor.on_separation`` on a decoded message (the default config);
* ``cycle_lasota``: decode the payload + decide + stamp + CRC seal + serialise (what the
  process does per separation, minus Zenoh);
* ``decision_iso15066``: the iso15066 law with the robot speed from joint velocities and the
  Jacobian at the closest point (the link twists are computed once per robot state:
  ``robot_state_update``, timed separately; robot states arrive at the joint rate);
* ``decision_iso15066_stop``: the same with ``protective_action: stop`` and ``command_margin_m``
  (the comfort step evaluates the law once more for the margin and per easing step without
  the in-flight floor);
* ``decision_lookahead_bound``: lasota with the bound look-ahead (fastest robot point);
* ``decision_lookahead_geometric``: lasota with distance queries at ``lookahead_steps``
  predicted instants (measured separately: it is distance computation, not decision logic);
* ``robot_state_speed_supervision``: ``Governor.on_robot_state`` at the joint rate (8 ms) with
  the joints moving along the emulator's pick-and-place trajectory, with the speed supervision
  (``supervised``, every state judged after the grace) and without (``unsupervised``); the
  difference of the medians is its cost per robot state.

Target: a governor cycle <= 50 us p99 (the decision logic). The machine has 2 shared, busy
cores; numbers are per call from ``perf_counter_ns``.
"""

from __future__ import annotations

import gc
import json
import math
import os
import time

import numpy as np

TARGET_P99_US = 50.0
MS = 1_000_000


def _stats(ns: list[int], rounds: int = 5) -> dict:
    """Per-call statistics; also the p99 of each of ``rounds`` consecutive chunks (the machine is
    shared: a burst of other load spoils one chunk, the median chunk shows the code)."""
    a = np.array(ns, dtype=float) / 1000.0
    chunks = [c for c in np.array_split(a, rounds) if c.size]
    p99s = sorted(float(np.percentile(c, 99)) for c in chunks)
    return {"n": int(a.size), "median_us": float(np.median(a)), "p90_us": float(np.percentile(a, 90)),
            "p99_us": float(np.percentile(a, 99)), "p99_9_us": float(np.percentile(a, 99.9)),
            "max_us": float(a.max()), "mean_us": float(a.mean()),
            "p99_per_round_us": p99s, "p99_median_round_us": p99s[len(p99s) // 2]}


def _distances(n: int) -> np.ndarray:
    t = np.linspace(0, 2 * math.pi * max(1, n // 2000), n)
    return np.clip(0.25 + 0.25 * np.cos(t), 0.0, None)       # 0.5 m -> 0 -> 0.5 m, repeatedly


def _separations(n: int, t0: int, *, with_points: bool):
    from cellguard.runtime.messages import Stamper
    from cellguard.v1 import messages_pb2 as pb

    st = Stamper("distance")
    out = []
    for k, d in enumerate(_distances(n)):
        t = t0 + k * 2 * MS
        m = pb.Separation(valid=True, distance_m=float(d), trigger=pb.Separation.HUMAN, human_stamp_ns=t - 2 * MS)
        if with_points:
            m.robot_link = "link_6"
            m.robot_point.x, m.robot_point.z = 0.3, 0.6
            m.human_point.x, m.human_point.z = 0.3 + float(d) + 1e-3, 0.6
        st.stamp(m, t - MS)
        out.append((t, m))
    return out


def _time_decisions(gov, seps, *, robot=None, human=None) -> dict:
    from cellguard.runtime.messages import Stamper
    from cellguard.v1 import messages_pb2 as pb

    rs_st = Stamper("joints")
    h_st = Stamper("mocap")
    times = []
    rs_times = []
    gc.collect()
    gc.disable()
    try:
        for t, m in seps:
            if robot is not None:
                rs = pb.RobotState(positions_rad=robot[0], velocities_rad_s=robot[1], joints_stamp_ns=t - MS)
                rs_st.stamp(rs, t - MS)
                t0 = time.perf_counter_ns()
                gov.on_robot_state(rs, t)
                rs_times.append(time.perf_counter_ns() - t0)
            if human is not None:
                hp = pb.HumanPose()
                hp.CopyFrom(human)
                h_st.stamp(hp, t - MS)
                gov.on_human(hp, t)
            t0 = time.perf_counter_ns()
            cmd = gov.on_separation(m, t)
            times.append(time.perf_counter_ns() - t0)
            assert cmd.state != "FAULT", cmd.reason
    finally:
        gc.enable()
    out = _stats(times[len(times) // 20:])        # drop the warm-up
    if rs_times:
        out["robot_state_update"] = _stats(rs_times[len(rs_times) // 20:])
    return out


def _time_robot_states(gov, n: int, t0: int) -> dict:
    """on_robot_state per call, joints moving along the emulator's trajectory at 100 %, one
    separation (far: 100 %) after each so that commands exist; the first 1.5 s (the grace)
    are not timed."""
    from cellguard.runtime.messages import Stamper
    from cellguard.v1 import messages_pb2 as pb
    from cellguard_emulator.trajectory import PickPlaceTrajectory

    traj = PickPlaceTrajectory()
    rs_st, sep_st = Stamper("joints"), Stamper("distance")
    warm = int(1.5 / 0.008)
    times = []
    gc.collect()
    gc.disable()
    try:
        for k in range(n + warm):
            t = t0 + k * 8 * MS
            tau = k * 0.008
            rs = pb.RobotState(positions_rad=traj.position_rad(tau).tolist(),
                               velocities_rad_s=traj.velocity_rad_per_tau(tau).tolist(), joints_stamp_ns=t - MS)
            rs_st.stamp(rs, t - MS // 2)
            c0 = time.perf_counter_ns()
            cmd = gov.on_robot_state(rs, t)
            dt = time.perf_counter_ns() - c0
            assert cmd is None, cmd.reason
            if k >= warm:
                times.append(dt)
            sep = pb.Separation(valid=True, distance_m=5.0, trigger=pb.Separation.HUMAN, human_stamp_ns=t - MS)
            sep_st.stamp(sep, t - MS // 2)
            gov.on_separation(sep, t)
    finally:
        gc.enable()
    return _stats(times)


def _time_cycles(gov, seps) -> dict:
    from cellguard.runtime.bus import Received
    from cellguard.runtime.messages import Stamper, add_trace, decode_received, seal_speed_command
    from cellguard.runtime.streams import encoding_for
    from cellguard.v1 import messages_pb2 as pb

    enc = encoding_for(pb.Separation)
    recs = [(t, Received(m.SerializeToString(), t, "cellguard/@v1/cell1/irb120/separation", enc)) for t, m in seps]
    stamper = Stamper("governor")
    times = []
    gc.collect()
    gc.disable()
    try:
        for t, rec in recs:
            t0 = time.perf_counter_ns()
            sep = decode_received("separation", rec)
            cmd = gov.on_separation(sep, t)
            add_trace(cmd, "governor", rec.receive_ns, upstream=sep.trace)
            stamper.stamp(cmd)
            seal_speed_command(cmd)
            cmd.SerializeToString()
            times.append(time.perf_counter_ns() - t0)
    finally:
        gc.enable()
    return _stats(times[len(times) // 20:])


def run(results_dir: str, *, n: int = int(os.environ.get("CELLGUARD_BENCH_GOVERNOR_N", "20000"))) -> dict:
    from cellguard.core.robot_model import load_robot_model
    from cellguard.v1 import messages_pb2 as pb
    from cellguard.core.workspace import Workspace
    from cellguard_governor.governor import Governor
    from cellguard_governor.settings import GovernorSettings

    t0 = 1_700_000_000_000_000_000
    model = load_robot_model()
    q = [0.0, 0.3, 0.2, 0.0, 0.8, 0.0]
    qd = [0.5, -0.3, 0.2, 0.0, 0.4, 0.8]
    results = {}
    results["decision_lasota"] = _time_decisions(Governor(GovernorSettings()), _separations(n, t0, with_points=False))
    results["cycle_lasota"] = _time_cycles(Governor(GovernorSettings()), _separations(n, t0, with_points=False))
    iso = Governor(GovernorSettings(law="iso15066"), model=model)
    results["decision_iso15066"] = _time_decisions(iso, _separations(n, t0, with_points=True), robot=(q, qd))
    iso_stop = Governor(GovernorSettings(law="iso15066", protective_action="stop", human_speed="fixed",
                                         human_speed_mps=2.0, command_margin_m=0.03), model=model)
    results["decision_iso15066_stop"] = _time_decisions(iso_stop, _separations(n, t0, with_points=True),
                                                        robot=(q, qd))
    bound = Governor(GovernorSettings(lookahead=True, lookahead_method="bound"), model=model)
    results["decision_lookahead_bound"] = _time_decisions(bound, _separations(n, t0, with_points=True), robot=(q, qd))
    geo_s = GovernorSettings(lookahead=True, lookahead_method="geometric")
    geo = Governor(geo_s, model=model, workspace=Workspace(model))
    human = pb.HumanPose(person_id="p1")
    for name, a, b, r in (("forearm", (0.7, 0.3, 0.4), (0.6, 0.2, 0.4), 0.05), ("hand", (0.6, 0.2, 0.4), (0.55, 0.15, 0.4), 0.065)):
        sg = human.segments.add(name=name, radius_m=r)
        sg.a.x, sg.a.y, sg.a.z = a
        sg.b.x, sg.b.y, sg.b.z = b
    results["decision_lookahead_geometric"] = _time_decisions(geo, _separations(max(200, n // 10), t0, with_points=True),
                                                              robot=(q, qd), human=human)
    results["decision_lookahead_geometric"]["distance_queries_per_decision"] = geo_s.lookahead_steps
    n_rs = max(2000, n // 4)
    sup = {on: _time_robot_states(Governor(GovernorSettings(lookahead=True, lookahead_method="bound",
                                                            speed_supervision=on), model=model), n_rs, t0)
           for on in (True, False)}
    results["robot_state_speed_supervision"] = {
        **sup[True], "supervised": sup[True], "unsupervised": sup[False],
        "added_median_us": sup[True]["median_us"] - sup[False]["median_us"],
        "added_p99_median_round_us": sup[True]["p99_median_round_us"] - sup[False]["p99_median_round_us"]}
    out = {
        "target_p99_us": TARGET_P99_US,
        "cases": results,
        "meets_target": {k: v["p99_us"] <= TARGET_P99_US for k, v in results.items()},
        "meets_target_median_round": {k: v["p99_median_round_us"] <= TARGET_P99_US for k, v in results.items()},
        "note": "decision = Governor.on_separation on a decoded message; cycle adds decode, trace, stamp, CRC, "
                "serialise; the geometric look-ahead is dominated by its distance queries. 2 shared busy cores.",
    }
    os.makedirs(results_dir, exist_ok=True)
    with open(os.path.join(results_dir, "governor.json"), "w") as fh:
        json.dump(out, fh, indent=2, sort_keys=True)
    print(json.dumps({k: {m: round(v[m], 1) for m in ("median_us", "p99_us", "p99_median_round_us")}
                      for k, v in results.items()}, indent=2))
    return out


if __name__ == "__main__":
    run(os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))

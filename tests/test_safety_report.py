"""``cellguard safety-report``: numbers against hand-worked values, files written, CLI."""

import json
import math

import numpy as np
import pytest

from cellguard.core.lookahead import RobotMotion
from cellguard.core.robot_model import load_robot_model
from cellguard.telemetry.recording import McapBusWriter
from cellguard.v1 import messages_pb2 as pb
from cellguard.tools.cli import main as cli_main
from cellguard.tools.program_speed import measure_program_speed
from cellguard.tools.safety_report import compute, write_report
from cellguard_emulator.trajectory import PickPlaceTrajectory
from cellguard_governor.settings import GovernorSettings


def test_defaults_hand_worked():
    s = GovernorSettings()
    r = compute(s)
    b = r["reaction_budget_s"]
    assert b == {"sensing_s": 0.05, "transport_s": 0.05, "compute_s": 0.005, "controller_reaction_s": 0.5,
                 "protective_action": "override", "total_s": pytest.approx(0.605)}
    stop = compute(GovernorSettings(protective_action="stop"))["reaction_budget_s"]
    assert stop["controller_reaction_s"] == 0.1 and stop["total_s"] == pytest.approx(0.205)
    # at rest: S_h = 1.6 (0.605 + 0.4) (K = 2.0 gives > 0.5 m, so 1.6 m/s) + C + Z_d + Z_r
    assert r["S_p_at_rest_m"] == pytest.approx(1.6 * 1.005 + 0.04)
    # at full speed 1.5 m/s: + S_r 1.5 * 0.605 + S_s 0.25
    assert r["S_p_at_full_speed_m"] == pytest.approx(1.6 * 1.005 + 1.5 * 0.605 + 0.25 + 0.04)
    rows = r["protective_separation"]
    assert [x["smallest_safe_d_stop_m"] for x in rows] == sorted(x["smallest_safe_d_stop_m"] for x in rows)
    assert all(x["smallest_safe_d_stop_with_lookahead_m"] == pytest.approx(0.04) for x in rows)
    assert "not safe at any robot speed" in r["d_stop_verdict"]
    assert "covers" in r["d_stop_verdict_lookahead"]


def test_short_cell_d_stop_safe_up_to_a_speed():
    s = GovernorSettings(controller_reaction_s=0.0, transport_latency_s=0.0, compute_latency_s=0.0,
                         separation_age_limit_s=0.01, robot_age_limit_s=0.01, human_age_limit_s=0.01, period_s=0.005,
                         stop_time_s=0.02, stop_distance_m=0.01, intrusion_m=0.0, human_uncertainty_m=0.0,
                         robot_uncertainty_m=0.0, d_stop_m=0.1, d_slow_m=0.2)
    r = compute(s)
    # S_p(v) = 2.0 (0.01 + 0.02) + 0.01 v + 0.01 v / 1.5 <= 0.1 for every v up to 1.5 m/s
    assert r["S_p_at_full_speed_m"] == pytest.approx(0.06 + 0.015 + 0.01)
    assert "safe up to 1.50 m/s" in r["d_stop_verdict"]


def test_files_and_strict_json(tmp_path):
    write_report(GovernorSettings(law="iso15066", lookahead=True), str(tmp_path))
    data = json.loads((tmp_path / "safety_report.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    for name in data["figures"]:
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert {"speed_law.png", "iso15066.png", "protective_distance.png", "reaction_budget.png"} <= set(data["figures"])
    assert data["law"] == "iso15066" and data["lookahead_horizon_s"] == pytest.approx(0.605)


def test_cli_with_config_file(tmp_path, capsys):
    cfg = tmp_path / "cell.json5"
    cfg.write_text("{ governor: { controller_reaction_s: 0.3, gamma: 2 } }")
    assert cli_main(["safety-report", "--config", str(cfg), "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "controller 300" in out and "S_p" in out
    data = json.loads((tmp_path / "out" / "safety_report.json").read_text())
    assert data["config"]["gamma"] == 2.0
    assert data["reaction_budget_s"]["total_s"] == pytest.approx(0.405)
    bad = tmp_path / "bad.json5"
    bad.write_text("{ governor: { beta: 5 } }")
    assert cli_main(["safety-report", "--config", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "jump" in capsys.readouterr().err
    assert math.isfinite(data["S_p_at_rest_m"])


def _program_recording(path, *, applied_percent: float, settle_after_s: float = 0.5, late_ms: float = 0.0):
    """The emulator's pick-and-place program recorded as the cell records it: robot_state at
    250 Hz, controller_status at 25 Hz. For the first ``settle_after_s`` the controller has
    applied ``applied_percent`` but not settled on it, and the robot still runs at 100 % (the
    planner's reaction): a measure that used those samples would scale 100 % speed up as if it
    were ``applied_percent``. A StopMove is held for one second in the middle.

    ``late_ms``: every seventh joint sample is stamped that late on receipt and the one after
    it is lost (a loaded gateway host, a sample the controller skipped), and the state's
    velocities are the joints service's finite difference of consecutive stamped samples: the
    raw velocities then spike."""
    prefix = "cellguard/@v1/cell1/irb120/"
    traj = PickPlaceTrajectory()
    frac = applied_percent / 100.0
    t0 = 1_800_000_000_000_000_000
    duration_s = settle_after_s + 2.0 * traj.period_s / frac + 1.0
    tri = {True: pb.ControllerStatus.TRI_TRUE, False: pb.ControllerStatus.TRI_FALSE}
    with open(path, "wb") as fh:
        w = McapBusWriter(fh)
        tau = 0.0
        for i in range(int(duration_s / 0.004)):
            t = i * 0.004
            ns = t0 + int(t * 1e9)
            settled = t >= settle_after_s
            held = duration_s / 2 <= t < duration_s / 2 + 1.0
            if i % 10 == 0:
                st = pb.ControllerStatus(acknowledged=True, applied_override_percent=applied_percent,
                                         commanded_override_percent=applied_percent,
                                         settled=tri[settled], held=tri[held])
                st.header.stamp_ns = ns
                w.write(prefix + "controller_status", st.SerializeToString(), log_time_ns=ns, publish_time_ns=ns)
            rate = 0.0 if held else (frac if settled else 1.0)
            q = traj.position_rad(tau)
            joints_ns = ns + (int(late_ms * 1e6) if late_ms and i % 7 == 3 else 0)
            if late_ms and i % 7 == 4:
                tau += 0.004 * rate
                continue
            if late_ms and i:
                velocity = (q - last_q) / ((joints_ns - last_joints_ns) * 1e-9)
            else:
                velocity = traj.velocity_rad_per_tau(tau) * rate
            last_q, last_joints_ns = q, joints_ns
            rs = pb.RobotState(positions_rad=q.tolist(), velocities_rad_s=velocity.tolist(),
                               joints_stamp_ns=joints_ns)
            rs.header.stamp_ns = ns
            w.write(prefix + "robot_state", rs.SerializeToString(), log_time_ns=ns + 1, publish_time_ns=ns + 1)
            tau += 0.004 * rate
        w.finish()
    return traj


def _program_full_speed_mps(traj) -> float:
    motion = RobotMotion(load_robot_model(None))
    return max(motion.max_surface_speed_mps(traj.position_rad(t), traj.velocity_rad_per_tau(t))
               for t in np.arange(0.0, traj.period_s, 0.004))


def test_program_speed_measured_from_a_recording_at_half_override(tmp_path, capsys):
    rec = tmp_path / "program.mcap"
    traj = _program_recording(rec, applied_percent=50.0)
    truth = _program_full_speed_mps(traj)
    cfg = tmp_path / "cell.json5"
    cfg.write_text("{ governor: { law: 'iso15066', robot_speed_full_mps: 1.5 } }")
    assert cli_main(["safety-report", "--config", str(cfg), "--out", str(tmp_path / "ok"), "--recording", str(rec)]) == 0
    data = json.loads((tmp_path / "ok" / "safety_report.json").read_text())
    ps = data["program_speed"]
    # scaled from 50 % to 100 %; the unsettled start (at twice the speed) and the held second
    # are left out; the median of five keeps the peak within 0.5 %
    assert truth * 0.995 <= ps["full_speed_mps"] <= truth * 1.001
    assert ps["samples"]["unsettled_or_held"] > 0 and ps["covers_configured"] is True
    assert ps["settled_motion_s"] == pytest.approx(2 * traj.period_s / 0.5, abs=0.1)
    assert "covers the measured" in capsys.readouterr().out
    # a configuration below the program's speed is refused with exit 1
    cfg.write_text("{ governor: { law: 'iso15066', robot_speed_full_mps: %.3f } }" % (truth * 0.9))
    assert cli_main(["safety-report", "--config", str(cfg), "--out", str(tmp_path / "low"), "--recording", str(rec)]) == 1
    assert "UNSAFE" in capsys.readouterr().out


def test_program_speed_without_controller_status_is_not_checked(tmp_path, capsys):

    rec = tmp_path / "joints_only.mcap"
    with open(rec, "wb") as fh:
        w = McapBusWriter(fh)
        rs = pb.RobotState(positions_rad=[0.0] * 6, velocities_rad_s=[1.0] * 6)
        w.write("cellguard/@v1/cell1/irb120/robot_state", rs.SerializeToString(), log_time_ns=1, publish_time_ns=1)
        w.finish()
    assert cli_main(["safety-report", "--out", str(tmp_path / "o"), "--recording", str(rec)]) == 1
    out = capsys.readouterr().out
    assert "not checked" in out
    assert cli_main(["safety-report", "--out", str(tmp_path / "o"), "--recording", str(tmp_path / "none.mcap")]) == 2


def test_program_speed_drops_the_spikes_of_late_joint_stamps(tmp_path):
    # Joint samples stamped 3 ms late now and then, the next one lost (a loaded gateway host):
    # the finite-difference velocities of the robot state spike; the time between samples
    # floored at the sample period and the median of five keep the program's peak. (At 100 %:
    # the unsettled start runs at the same speed.)
    rec = tmp_path / "late.mcap"
    traj = _program_recording(rec, applied_percent=100.0, late_ms=3.0)
    truth = _program_full_speed_mps(traj)
    motion = RobotMotion(load_robot_model(None))
    ps = measure_program_speed(rec, motion)
    assert ps["instantaneous_max_mps"] > 1.5 * truth
    assert truth * 0.98 <= ps["full_speed_mps"] <= truth * 1.02, (ps["full_speed_mps"], truth)
    assert ps["at_full_override_mps"] == pytest.approx(ps["full_speed_mps"])
    # one sample each: the lost sample's interval (8 ms of motion over 5 ms of stamps) is the
    # measure, 8/5 of the speed
    single = measure_program_speed(rec, motion, median_of=1)
    assert single["full_speed_mps"] > 1.4 * truth

"""The speed supervision in the loop with the emulator's robot: a controller whose path planner
stops applying the override (emulator fault ``override_ignored``: the program runs at 100 %
whatever SpeedRefresh ordered, and the motion task still acknowledges what it was ordered) is
stopped and latched from the joints alone.

A steady override: the paper's law with the robot model (look-ahead on, horizon 0) and
``d_slow_m`` 10 m, a person standing 2.6-2.7 m from the robot: about 26 %, which lets the robot's
fastest point reach about 0.33 m/s, allowed 1.5 x 0.26 + 0.2 = 0.59 m/s; at 100 % it reaches
1.27 m/s.

Two tiers: the governor on the emulator's RobotDynamics (no bus, simulated time), and the whole
cell (``cellguard up``) with the emulator playing the RAPID modules as first released (v1),
which send no controller status: only the joints can show the fault."""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from cellguard.runtime.messages import Stamper
from cellguard.v1 import messages_pb2 as pb
from cellguard_governor.governor import Governor
from cellguard_governor.settings import GovernorSettings
from conftest import free_port, venv_bin

T0 = 1_700_000_000_000_000_000
PERIOD_S = 0.008
STEADY = dict(lookahead=True, lookahead_method="bound", lookahead_horizon_s=0.0, d_slow_m=10.0)
D_PERSON_M = 2.6


def closed_loop(*, ignore_at_s=None, duration_s=8.0):
    """The governor driving the emulator's dynamics: a stop command is StopMove, a run command
    SpeedRefresh (when its value changes) and StartMove. Returns (governor, dynamics, log of
    (t, path speed fraction, command))."""
    from cellguard.core.robot_model import load_robot_model
    from cellguard_emulator.dynamics import DynamicsConfig, RobotDynamics
    from cellguard_emulator.trajectory import PickPlaceTrajectory

    gov = Governor(GovernorSettings(**STEADY), model=load_robot_model())
    dyn = RobotDynamics(PickPlaceTrajectory(), DynamicsConfig(seed=3), 0.0)
    st_rs, st_sep = Stamper("joints"), Stamper("distance")
    refreshed = None
    log = []
    for k in range(int(duration_s / PERIOD_S)):
        t = k * PERIOD_S
        now = T0 + int(t * 1e9)
        if ignore_at_s is not None and t >= ignore_at_s and not dyn.override_ignored:
            dyn.set_override_ignored(t, True)
        dyn.step(t)
        rs = pb.RobotState(positions_rad=dyn.joints_rad().tolist(),
                           velocities_rad_s=dyn.joint_velocities_rad_s().tolist(), joints_stamp_ns=now)
        st_rs.stamp(rs, now)
        cmds = [gov.on_robot_state(rs, now)]
        sep = pb.Separation(valid=True, distance_m=D_PERSON_M, trigger=pb.Separation.HUMAN, human_stamp_ns=now)
        st_sep.stamp(sep, now)
        cmds.append(gov.on_separation(sep, now))
        for cmd in cmds:
            if cmd is None:
                continue
            if cmd.mode == pb.SpeedCommand.STOP:
                dyn.stop(t)
            else:
                if cmd.override_percent != refreshed:
                    dyn.speed_refresh(t, cmd.override_percent)
                    refreshed = cmd.override_percent
                if dyn.held:
                    dyn.start(t)
            log.append((t, dyn.path_speed_fraction, cmd))
    return gov, dyn, log


def test_the_steady_loop_runs_without_a_speed_fault() -> None:
    gov, dyn, log = closed_loop()
    assert gov.state == "SLOW" and not gov.latched, gov.reason
    assert 20.0 < log[-1][2].override_percent < 30.0
    c = gov.counters
    assert c["speed_checks"] > 700 and "speed_violations" not in c
    assert c["speed_peak_mm_s"] > 250          # the robot did move, at about 26 %
    assert c["speed_peak_permille_of_allowed"] < 1000


def test_a_planner_ignoring_the_override_is_stopped_and_latched_from_the_joints() -> None:
    gov, dyn, log = closed_loop(ignore_at_s=3.0)
    faults = [(t, cmd) for t, _, cmd in log if cmd.fault == "override_not_applied"]
    assert faults, gov.counters
    t_fault, cmd = faults[0]
    assert cmd.latched and cmd.mode == pb.SpeedCommand.STOP and "m/s" in cmd.reason
    assert 3.0 < t_fault < 6.0, t_fault
    # after the fault every command is a stop, and StopMove brings the robot to rest and holds it
    assert all(c.mode == pb.SpeedCommand.STOP for t, _, c in log if t >= t_fault)
    assert all(f == 0.0 for t, f, _ in log if t >= t_fault + 0.2)
    assert gov.state == "FAULT" and gov.latched


def _run_up(out: Path, emulator_args: list[str], duration_s: float) -> dict:
    csv = out / "person.csv"
    rows = ["time_s,elbow_x,elbow_y,elbow_z,wrist_x,wrist_y,wrist_z,hand_x,hand_y,hand_z"]
    rows += [f"{k * 0.002:.3f},0.10,-3.30,0.25,0.10,-3.05,0.30,0.10,-2.90,0.30" for k in range(1000)]
    csv.write_text("\n".join(rows) + "\n")
    cfg = out / "cell.json5"
    # Age limits of 150 ms (as the abb_driver source gets) instead of 50: on a busy machine the
    # 50 ms ones kept the cell stopped for whole runs (the robot never moved: nothing to judge).
    # The supervision under test does not depend on them.
    age = {"separation_age_limit_s": 0.15, "robot_age_limit_s": 0.15, "human_age_limit_s": 0.15}
    cfg.write_text(json.dumps({"governor": {**STEADY, **age},
                               "distance": {"robot_age_limit_s": 0.15, "human_age_limit_s": 0.15},
                               "joints": {"age_limit_s": 0.15},
                               "abb-gateway": {"command_stale_s": 0.15, "valid_for_ms": 150}}))
    args = [venv_bin("cellguard"), "up", "--duration", str(duration_s), "--out", str(out / "run"),
            "-l", f"tcp/127.0.0.1:{free_port()}", "--no-rerun", "-c", str(cfg), "--human", str(csv)]
    for a in emulator_args:
        args.append(f"--emulator-arg={a}")
    proc = subprocess.run(args, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, f"stdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    from cellguard.tools.report import iter_recording

    streams = {}
    for stream, _, msg, _ in iter_recording(str(out / "run" / "recording.mcap")):
        streams.setdefault(stream, []).append(msg)
    report = json.loads((out / "run" / "report.json").read_text())
    return {"streams": streams, "governor": report["final_counters"]["governor"]}


@pytest.mark.slow
def test_whole_cell_without_controller_status_stops_and_latches_from_the_joints(tmp_path) -> None:
    """The emulator plays v1 (no controller status frames) and ignores the override from 4 s on."""
    got = _run_up(tmp_path, ["--rapid-logic", "v1", "--fault", "override_ignored:4:60"], 14.0)
    s = got["streams"]
    assert "controller_status" not in s            # the governor had only the joints
    cmds = sorted(s["speed_cmd"], key=lambda c: c.header.stamp_ns)
    faults = [c for c in cmds if c.fault == "override_not_applied"]
    assert faults, got["governor"]
    first = faults[0]
    assert first.latched and first.mode == pb.SpeedCommand.STOP and "fastest point" in first.reason, first.reason
    assert got["governor"]["speed_violations"] >= 1
    # latched: no run command after it, and the robot came to rest
    after = [c for c in cmds if c.header.stamp_ns > first.header.stamp_ns]
    assert after and all(c.mode == pb.SpeedCommand.STOP for c in after)
    states = [r for r in s["robot_state"] if not r.stale and r.joints_stamp_ns > first.header.stamp_ns + int(0.5e9)]
    assert len(states) > 50
    q = np.array([r.positions_rad for r in states])
    assert np.abs(q - q[0]).max() < 1e-6, "the robot moved after the latched stop"


@pytest.mark.slow
def test_whole_cell_same_run_without_the_fault_has_no_speed_fault(tmp_path) -> None:
    """The control: the same cell and emulator (v1, no controller status) without the fault."""
    got = _run_up(tmp_path, ["--rapid-logic", "v1"], 10.0)
    cmds = got["streams"]["speed_cmd"]
    assert not [c for c in cmds if c.fault == "override_not_applied"]
    gov = got["governor"]
    assert gov["speed_checks"] > 100 and "speed_violations" not in gov, gov
    assert gov.get("speed_peak_mm_s", 0) > 50, gov   # the robot moved (about 0.33 m/s at 26 %)
    assert any(c.mode == pb.SpeedCommand.RUN and c.override_percent > 20 for c in cmds)

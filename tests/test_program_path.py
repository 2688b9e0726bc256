"""The program path learned from a recording: program time, where the robot is, where it goes."""

import json

import numpy as np
import pytest

from cellguard.core.program_path import PathError, ProgramPath
from cellguard.tools.learn_path import learn_from_recording
from cellguard.tools.cli import main as cli_main
from cellguard.telemetry.recording import McapBusWriter
from cellguard.v1 import messages_pb2 as pb
from cellguard_emulator.trajectory import DEFAULT_WAYPOINTS_RAD, PickPlaceTrajectory

TRAJ = PickPlaceTrajectory()
T0_NS = 1_800_000_000_000_000_000
PREFIX = "cellguard/@v1/cell1/irb120/"


def _samples(override_of_t, seconds: float, *, period_s: float = 0.004, tau0_s: float = 0.0):
    """(stamp_ns, q, applied fraction) of the emulated program run at ``override_of_t(t)``
    (0: held), and the program time reached at each."""
    out, taus, tau = [], [], tau0_s
    for i in range(int(seconds / period_s)):
        t = i * period_s
        frac = override_of_t(t)
        out.append((T0_NS + int(t * 1e9), TRAJ.position_rad(tau), frac))
        taus.append(tau)
        tau += period_s * frac
    return out, np.array(taus)


def _recording(path, override_of_t, seconds: float):
    """The same run as the cell records it: robot_state at 250 Hz, controller_status at 25 Hz."""
    samples, _ = _samples(override_of_t, seconds)
    tri = {True: pb.ControllerStatus.TRI_TRUE, False: pb.ControllerStatus.TRI_FALSE}
    with open(path, "wb") as fh:
        w = McapBusWriter(fh)
        for i, (ns, q, frac) in enumerate(samples):
            if i % 10 == 0:
                st = pb.ControllerStatus(acknowledged=True, applied_override_percent=100.0 if frac == 0 else 100 * frac,
                                         settled=pb.ControllerStatus.TRI_TRUE, held=tri[frac == 0])
                st.header.stamp_ns = ns
                w.write(PREFIX + "controller_status", st.SerializeToString(), log_time_ns=ns, publish_time_ns=ns)
            rs = pb.RobotState(positions_rad=q.tolist(), velocities_rad_s=[0.0] * 6, joints_stamp_ns=ns)
            rs.header.stamp_ns = ns
            w.write(PREFIX + "robot_state", rs.SerializeToString(), log_time_ns=ns + 1, publish_time_ns=ns + 1)
        w.finish()


def _half_speed_with_a_hold(t: float) -> float:
    return 0.0 if 3.0 <= t < 4.0 else (1.0 if t < 2.0 else 0.5)


def test_program_time_is_scaled_by_the_applied_override_and_a_hold_adds_none():
    samples, taus = _samples(_half_speed_with_a_hold, 2.0 + 2 * TRAJ.period_s / 0.5)
    path = ProgramPath.learn(samples)
    # every learned sample sits where the program is at its learned program time
    for q, tau in zip(path.q_rad, path.tau_s):
        assert np.max(np.abs(q - TRAJ.position_rad(tau))) < 1e-3
    assert path.duration_s == pytest.approx(taus[-1], abs=0.01)


def test_locate_tells_the_two_passes_through_the_same_joints_apart_by_direction():
    # waypoints 1 and 3 are the same joints (above the pick point): the path passes them going
    # down to the pick and coming back up; the robot's velocity says which
    path = ProgramPath.learn(_samples(lambda t: 1.0, 1.5 * TRAJ.period_s)[0])
    assert np.allclose(DEFAULT_WAYPOINTS_RAD[1], DEFAULT_WAYPOINTS_RAD[3])
    for tau in (0.65, 1.3):    # on the way down to the pick, then back up, near the same joints
        q = TRAJ.position_rad(tau)
        qd = TRAJ.velocity_rad_per_tau(tau)
        matches = path.locate(q, qd, tolerance_rad=0.05, horizon_tau_s=0.5)
        assert matches, tau
        best = matches[0]
        phase_error_s = (best.tau_s - tau + 0.5 * TRAJ.period_s) % TRAJ.period_s - 0.5 * TRAJ.period_s
        assert abs(phase_error_s) < 0.02          # this pass, in either learned cycle
        # what it predicts is what the program does next
        for ahead in (0.1, 0.3, 0.5):
            assert np.max(np.abs(path.ahead(best, ahead) - TRAJ.position_rad(tau + ahead))) < 0.01


def test_at_rest_at_a_fine_point_the_robot_is_taken_to_leave_now():
    path = ProgramPath.learn(_samples(lambda t: 1.0, 1.5 * TRAJ.period_s)[0])
    dwell = [s for s in TRAJ._segments if not s.dq_rad.any()][0]          # the pick: 0.3 s at rest
    q = TRAJ.position_rad(dwell.start_tau_s + 0.1)
    (m,) = path.locate(q, np.zeros(6), tolerance_rad=0.05, horizon_tau_s=0.5)
    leave = dwell.start_tau_s + dwell.duration_s
    # the latest sample as near as the nearest (TIE_RAD): the move out has barely begun there
    assert leave - 0.01 <= m.tau_s <= leave + 0.03


def test_a_second_cycle_gives_no_second_match_and_off_the_path_gives_none():
    path = ProgramPath.learn(_samples(lambda t: 1.0, 2.5 * TRAJ.period_s)[0])
    q, qd = TRAJ.position_rad(1.5), TRAJ.velocity_rad_per_tau(1.5)
    matches = path.locate(q, qd, tolerance_rad=0.05, horizon_tau_s=0.5)
    assert len(matches) == 1                      # the same future learned twice counts once
    assert path.locate(q + 0.2, qd, tolerance_rad=0.05, horizon_tau_s=0.5) is None   # a jog off the path


def test_learn_refuses_a_robot_that_never_ran():
    with pytest.raises(PathError, match="no motion"):
        ProgramPath.learn(_samples(lambda t: 0.0, 2.0)[0])


def test_learn_path_cli_from_a_recording_and_the_file_round_trip(tmp_path, capsys):
    rec = tmp_path / "rec.mcap"
    seconds = 2.0 + TRAJ.period_s / 0.5 + 0.5
    _recording(rec, _half_speed_with_a_hold, seconds)
    out = tmp_path / "path.npz"
    assert cli_main(["learn-path", str(rec), "--out", str(out)]) == 0
    said = json.loads(capsys.readouterr().out)
    loaded = ProgramPath.load(out)
    direct = learn_from_recording(rec)
    assert said["samples"] == len(loaded.q_rad) == len(direct.q_rad)
    assert np.array_equal(loaded.q_rad, direct.q_rad) and np.array_equal(loaded.tau_s, direct.tau_s)
    for q, tau in zip(loaded.q_rad, loaded.tau_s):
        assert np.max(np.abs(q - TRAJ.position_rad(tau))) < 0.02   # status at 25 Hz: a step late at most
    assert loaded.duration_s == pytest.approx(_samples(_half_speed_with_a_hold, seconds)[1][-1], abs=0.01)


def test_a_file_that_is_not_a_path_is_refused_with_its_name(tmp_path):
    bad = tmp_path / "x.npz"
    bad.write_bytes(b"not a path")
    with pytest.raises(PathError, match="x.npz"):
        ProgramPath.load(bad)
    with open(bad, "wb") as fh:
        np.savez(fh, q_rad=np.zeros((3, 6)), tau_s=np.array([0.0, 1.0, 0.5]), joint_names=np.array([]),
                 source=np.array(""))
    with pytest.raises(PathError, match="goes back"):
        ProgramPath.load(bad)

"""The governor's easing with the robot's learned program path: the program's next move towards
the person is seen while the robot still stands at a fine point; off the path it falls back."""

import math

import numpy as np
import pytest

from cellguard.core.iso15066 import iso_override
from cellguard.core.program_path import ProgramPath
from cellguard.core.workspace import HumanSegment
from cellguard.runtime.config import ConfigError
from cellguard.tools.scenarios.suite import load_suite
from cellguard.v1 import messages_pb2 as pb
from cellguard_emulator.trajectory import PickPlaceTrajectory
from cellguard_governor.governor import Governor
from cellguard_governor.main import build_governor
from cellguard_governor.settings import GovernorSettings
from test_governor_logic import Feed, model, workspace  # noqa: F401  (model, workspace: the fixtures)

TRAJ = PickPlaceTrajectory()
PLACE = [s for s in TRAJ._segments if not s.dq_rad.any()][1]      # the dwell at the place point
LEAVE_TAU_S = PLACE.start_tau_s + PLACE.duration_s
PROGRAM_LAW = load_suite(None).laws["iso15066_stop_program"]


@pytest.fixture(scope="module")
def path():
    taus = np.arange(0.0, 2 * TRAJ.period_s, 0.004)
    return ProgramPath(np.array([TRAJ.position_rad(t) for t in taus]), taus)


def _person_ahead_of_the_move(model, workspace):
    """A hand 1.3 m beyond where the tool goes in the 0.6 s after leaving the place point,
    along that move: far enough now for the law's 100 %, nearer by what the move brings."""
    tool = model.chain.n_links - 1
    p_now = model.chain.link_poses(TRAJ.position_rad(LEAVE_TAU_S))[tool, :3, 3]
    p_then = model.chain.link_poses(TRAJ.position_rad(LEAVE_TAU_S + 0.6))[tool, :3, 3]
    u = (p_then - p_now) / np.linalg.norm(p_then - p_now)
    a = p_then + 1.3 * u
    return [HumanSegment("hand", a, a + np.array([0.0, 0.0, 0.1]), 0.05)]


def _stand_at(f: Feed, workspace, q, person, seconds: float, *, person_velocity_mps=(0.0, 0.0, 0.0)):
    """The robot standing at ``q``, the person still (or moving at ``person_velocity_mps``),
    for ``seconds``; the last command and separation."""
    v = np.asarray(person_velocity_mps, dtype=float)
    c = None
    for k in range(int(seconds / 0.004)):
        f.step(4.0)
        now = [HumanSegment(s.name, s.a + v * 0.004 * k, s.b + v * 0.004 * k, s.radius_m) for s in person]
        f.robot(q, np.zeros(6))
        f.human([(s.name, tuple(s.a), tuple(s.b), s.radius_m) for s in now])
        r = workspace.min_distance(q, now)
        c = f.sep(r.distance_m, robot_point=tuple(r.robot_point), human_point=tuple(r.human_point))
    return c, r.distance_m


def _governors(model, workspace, path):
    plain = Governor(GovernorSettings(**PROGRAM_LAW), model=model, workspace=workspace)
    learned = Governor(GovernorSettings(**PROGRAM_LAW, program_path="learned.npz"), model=model,
                       workspace=workspace, program_path=path)
    return plain, learned


def test_the_program_move_towards_the_person_is_eased_for_before_it_starts(model, workspace, path):
    person = _person_ahead_of_the_move(model, workspace)
    q = TRAJ.position_rad(PLACE.start_tau_s + 0.1)         # standing at the place point, about to leave
    d_then = workspace.min_distance(TRAJ.position_rad(LEAVE_TAU_S + 0.6), person).distance_m
    plain, learned = _governors(model, workspace, path)
    c_plain, d_now = _stand_at(Feed(plain), workspace, q, person, 1.0)
    c_learned, _ = _stand_at(Feed(learned), workspace, q, person, 1.0)
    # the premise: clear of S_p at full speed (1.18 m) now, short of it when a command sent
    # now acts (0.605 s), by what the move brings
    assert d_now > 1.25 and d_then < 1.16
    # without the path: a robot at rest and a person standing still close in at no rate
    assert c_plain.mode == pb.SpeedCommand.RUN and c_plain.override_percent == pytest.approx(100.0)
    # with it: the override is down already, by what the law allows where the move leads
    # (the law, once the commands in flight have acted, at the separation the move brings then,
    # less the command margin; within the 5 ms between 0.6 s and the command's 0.605 s flight)
    allowed_then = 100.0 * iso_override(d_then - PROGRAM_LAW["command_margin_m"], learned.iso)[0]
    assert c_learned.mode == pb.SpeedCommand.RUN
    assert allowed_then < 97.0
    assert c_learned.override_percent == pytest.approx(allowed_then, abs=2.0)
    assert "program's path" in c_learned.reason
    assert learned.counters.get("program_path_on", 0) > 0
    # and never above the law, nor the law's S_p changed
    assert c_learned.law_override_percent == pytest.approx(c_plain.law_override_percent)
    assert c_learned.protective_distance_m == pytest.approx(c_plain.protective_distance_m)


def test_off_the_learned_path_the_easing_is_the_one_without_it(model, workspace, path):
    person = _person_ahead_of_the_move(model, workspace)
    q = TRAJ.position_rad(PLACE.start_tau_s + 0.1) + np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0])   # jogged
    plain, learned = _governors(model, workspace, path)
    toward = (person[0].a - workspace.min_distance(q, person).robot_point)
    walking = -0.5 * toward / np.linalg.norm(toward)         # the person walks in at 0.5 m/s
    c_plain, _ = _stand_at(Feed(plain), workspace, q, person, 1.0, person_velocity_mps=walking)
    c_learned, _ = _stand_at(Feed(learned), workspace, q, person, 1.0, person_velocity_mps=walking)
    assert "easing" in c_plain.reason and c_plain.override_percent < 99.0    # the rate's easing binds
    assert c_learned.override_percent == pytest.approx(c_plain.override_percent)
    assert c_learned.reason == c_plain.reason
    assert learned.counters.get("program_path_off", 0) > 0 and "program_path_on" not in learned.counters


def test_program_path_settings_refused_with_reason(tmp_path):
    with pytest.raises(ConfigError, match="only with law iso15066"):
        GovernorSettings(program_path="p.npz")
    with pytest.raises(ConfigError, match="program_path_tolerance_rad"):
        GovernorSettings(law="iso15066", program_path="p.npz", program_path_tolerance_rad=0.0)
    s = GovernorSettings(**PROGRAM_LAW, program_path=str(tmp_path / "missing.npz"))
    assert s.needs_human and s.needs_workspace
    with pytest.raises(ConfigError, match="missing.npz"):
        build_governor(s)


def test_a_path_of_another_robot_is_refused(model, workspace):
    s = GovernorSettings(**PROGRAM_LAW, program_path="other.npz")
    with pytest.raises(ValueError, match="4 joints"):
        Governor(s, model=model, workspace=workspace, program_path=ProgramPath(np.zeros((3, 4)), [0.0, 0.1, 0.2]))


def test_the_learned_path_costs_a_query_only_when_an_easing_could_bind(model, workspace, path):
    """Beyond what the person (2.0 m/s) and the robot (1.3 m/s) could close in the easing's
    horizon (0.855 s) plus S_p, no easing can bind: no distance query is made (the counters say)."""
    far = [HumanSegment("hand", np.array([0.0, -5.0, 0.3]), np.array([0.0, -5.0, 0.4]), 0.05)]
    _, learned = _governors(model, workspace, path)
    c, d = _stand_at(Feed(learned), workspace, TRAJ.position_rad(PLACE.start_tau_s + 0.1), far, 0.5)
    assert d > (2.0 + 1.3) * 0.855 + 1.2 and c.override_percent == pytest.approx(100.0)
    assert "program_path_on" not in learned.counters and "program_path_off" not in learned.counters
    assert math.isfinite(c.protective_distance_m)

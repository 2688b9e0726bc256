"""Closed loop without the bus: the emulator's robot dynamics with a pessimistic controller
(every command, stop included, acts only after the reaction delay, then ramps at 250 %/s), the
virtual workspace, and a person whose hand walks straight into the moving robot. With
look-ahead or iso15066 at the default configuration the robot must be at rest when the
person reaches it."""

import math

import numpy as np
import pytest

from cellguard.runtime.messages import Stamper, set_vec3
from cellguard.v1 import messages_pb2 as pb
from cellguard.core.workspace import HumanSegment
from cellguard_governor.governor import Governor
from cellguard_governor.settings import GovernorSettings

DT_S = 0.004
T0_NS = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def world():
    from cellguard.core.robot_model import load_robot_model
    from cellguard.core.workspace import Workspace

    model = load_robot_model()
    return model, Workspace(model)


def simulate(world, settings, *, v_h, delay_s, approach_at_s=2.0, duration_s=6.0, stopmove=False, stops=None,
             start_y_m=2.6):
    """``stopmove``: a stop command acts at once (the controller's StopMove and override 0, as
    the emulator and RAPID do) and run commands release it once the override they order has
    cannot make the robot faster than ordered (RAPID's acknowledged-override gate); else every
    command goes through the delay.
    ``stops``: a list that gets (t, path speed fraction) at each stop command."""
    from cellguard_emulator.dynamics import DynamicsConfig, RobotDynamics
    from cellguard_emulator.trajectory import PickPlaceTrajectory

    model, ws = world
    gov = Governor(settings, model=model, workspace=ws)
    dyn = RobotDynamics(PickPlaceTrajectory(), DynamicsConfig(reaction_delay_s=delay_s, reaction_jitter_s=0.0), 0.0)
    dyn.speed_refresh(0.0, 0.0)
    dyn.start(0.0)
    ordered = 0.0
    st_sep, st_rs, st_h = Stamper("distance"), Stamper("joints"), Stamper("mocap")
    start = np.array([0.0, start_y_m, 0.35])    # the hand starts 2.6 m to the side of the base
    direction = None
    hand = start.copy()
    contact = None
    log = []
    for k in range(int(duration_s / DT_S)):
        t = k * DT_S
        now = T0_NS + int(t * 1e9)
        dyn.step(t)
        q, qd = dyn.joints_rad(), dyn.joint_velocities_rad_s()
        if t >= approach_at_s and contact is None:
            if direction is None:
                target = model.chain.link_poses(q)[model.chain.link_index("flange"), :3, 3]
                direction = (target - start) / np.linalg.norm(target - start)
            hand = hand + direction * v_h * DT_S
        elbow = hand - (direction if direction is not None else np.array([0, 1.0, 0])) * -0.3
        segs = [HumanSegment("forearm", elbow, hand, 0.05), HumanSegment("hand", hand, hand + (hand - elbow) / 3, 0.065)]
        r = ws.min_distance(q, segs)
        if r.penetrating and contact is None:
            contact = (t, dyn.path_speed_fraction)
        rs = pb.RobotState(positions_rad=list(q), velocities_rad_s=list(qd), joints_stamp_ns=now)
        st_rs.stamp(rs, now)
        gov.on_robot_state(rs, now)
        hp = pb.HumanPose(person_id="p")
        for s in segs:
            sg = hp.segments.add(name=s.name, radius_m=s.radius_m)
            set_vec3(sg.a, s.a)
            set_vec3(sg.b, s.b)
        st_h.stamp(hp, now)
        gov.on_human(hp, now)
        sep = pb.Separation(valid=True, distance_m=r.distance_m, penetrating=r.penetrating, robot_link=r.robot_link,
                            human_stamp_ns=now, joints_stamp_ns=now)
        set_vec3(sep.robot_point, r.robot_point)
        set_vec3(sep.human_point, r.human_point)
        st_sep.stamp(sep, now)
        cmd = gov.on_separation(sep, now)
        assert cmd.state != "FAULT", cmd.reason
        if not stopmove:
            dyn.speed_refresh(t, cmd.override_percent)     # stop too goes through the reaction delay
        elif cmd.mode == pb.SpeedCommand.STOP:
            if not dyn.held and stops is not None:
                stops.append((t, dyn.path_speed_fraction))
            dyn.stop(t)
            if ordered != 0.0:
                ordered = 0.0
                dyn.speed_refresh(t, 0.0)
        else:
            if cmd.override_percent != ordered:
                ordered = cmd.override_percent
                dyn.speed_refresh(t, ordered)
            if dyn.held and dyn.override_ceiling_percent <= ordered:
                dyn.start(t)
        log.append((t, r.distance_m, cmd.override_percent, dyn.path_speed_fraction))
        if contact is not None and t > contact[0] + 0.5:
            break
    return contact, log


CASES = [
    ("lasota+lookahead bound", dict(lookahead=True, lookahead_method="bound")),
    ("lasota+lookahead geometric", dict(lookahead=True, lookahead_method="geometric")),
    ("iso15066", dict(law="iso15066")),
    ("iso15066+lookahead", dict(law="iso15066", lookahead=True, lookahead_method="geometric")),
]


@pytest.mark.parametrize("name,kw", CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("v_h,delay_s", [(1.6, 0.3), (1.6, 0.5), (2.0, 0.5)])
def test_robot_at_rest_when_the_person_arrives(world, name, kw, v_h, delay_s):
    contact, log = simulate(world, GovernorSettings(**kw), v_h=v_h, delay_s=delay_s)
    moving = [x for x in log if x[0] < 2.0 and x[3] > 0.1]
    assert moving, f"{name}: the robot never got going before the person approached"
    assert contact is not None, "the person reaches the robot in this scenario"
    assert contact[1] == 0.0, f"{name}: robot at {contact[1] * 100:.0f} % speed at contact (t {contact[0]:.2f} s)"


def test_the_papers_law_alone_is_not_enough_with_a_500_ms_reaction(world):
    """The premise of issue 5: alpha(d) on the measured separation (d_stop 6 cm) lets the robot
    still move when the person arrives, because the stop acts 500 ms late."""
    contact, _ = simulate(world, GovernorSettings(), v_h=1.6, delay_s=0.5)
    assert contact is not None and contact[1] > 0.1


STOP_LAW = dict(protective_action="stop", stop_time_s=0.2, stop_distance_m=0.15, human_speed="fixed",
                human_speed_mps=2.0, command_margin_m=0.03)


@pytest.mark.parametrize("approach_at_s", [2.0, 3.4])
def test_protective_stop_law_stops_in_time_and_later_than_the_override_law(world, approach_at_s):
    """The same steady walk-in under S_p charged for the protective stop: the robot is at rest
    if the person reaches it, and it runs on longer than under S_p charged for the speed
    change. Its stop need not find the robot at rest: where the robot's own program swings it
    towards the person faster than the measured closing rate said, the override eased too
    late and StopMove brakes from speed (measured here: path speed 1.0 at the stop)."""
    first_slow = {}
    for name, law in (("override", {}), ("stop", STOP_LAW)):
        stops = []
        contact, log = simulate(world, GovernorSettings(law="iso15066", **law), v_h=0.8, delay_s=0.5,
                                approach_at_s=approach_at_s, duration_s=approach_at_s + 4.5 / 0.8 + 1.0,
                                stopmove=True, stops=stops, start_y_m=4.5)
        assert [x for x in stops if x[0] >= approach_at_s], f"{name}: the law stopped the robot"
        assert contact is None or contact[1] == 0.0, f"{name}: robot at rest if the person reaches it"
        first_slow[name] = next(t for t, _, out, _ in log if t >= approach_at_s and out < 100.0)
    assert first_slow["stop"] > first_slow["override"] + 0.5, first_slow


@pytest.mark.parametrize("approach_at_s", [2.0, 3.4])
def test_iso15066_eases_to_rest_before_its_stop_when_the_person_walks_in_steadily(world, approach_at_s):
    """A person walking in at 0.8 m/s from 4.5 m, stops acting at once (StopMove): with the
    default lead the override path has brought the robot to rest when the law's stop comes;
    without it (ease_lead_s 0) the stop catches the robot at full speed."""
    fractions = {}
    for lead in (math.nan, 0.0):
        stops = []
        contact, _ = simulate(world, GovernorSettings(law="iso15066", ease_lead_s=lead), v_h=0.8, delay_s=0.5,
                              approach_at_s=approach_at_s, duration_s=approach_at_s + 4.5 / 0.8 + 1.0,
                              stopmove=True, stops=stops, start_y_m=4.5)
        stops = [x for x in stops if x[0] >= approach_at_s]
        assert stops, "the law stopped the robot"
        assert contact is None or contact[1] == 0.0, "robot at rest if the person reaches it"
        fractions[lead == 0.0] = stops[0][1]
    assert fractions[False] <= 0.05, f"with the lead: path speed {fractions[False]:.2f} at the stop"
    assert fractions[True] >= 0.5, f"without the lead: path speed {fractions[True]:.2f} at the stop"

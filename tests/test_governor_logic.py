"""The governor's decision without the bus: law, states, fault classes, latching and reset,
comfort (ramps, restart hold), iso15066 and look-ahead. Simulated time: every call gets ``now``."""

import math

import numpy as np
import pytest

from cellguard.runtime.messages import Stamper
from cellguard.core.speed_law import lasota_override_percent
from cellguard.v1 import messages_pb2 as pb
from cellguard_governor.governor import Governor
from cellguard_governor.settings import GovernorSettings
from cellguard.runtime.config import ConfigError

T0 = 1_700_000_000_000_000_000
MS = 1_000_000

# The paper's law with no comfort steps: exactly alpha(d).
PAPER = dict(accel_percent_per_s=math.inf, decel_percent_per_s=math.inf, restart_hold_s=0.0, restart_hysteresis_m=0.0)


class Feed:
    """Separations (and robot states, human poses) stamped at simulated times."""

    def __init__(self, gov, t_ns=T0):
        self.gov = gov
        self.t = t_ns
        self.sep_st = Stamper("distance")
        self.rs_st = Stamper("joints")
        self.h_st = Stamper("mocap")

    def step(self, ms=5.0):
        self.t += int(ms * MS)
        return self.t

    def sep(self, d, *, valid=True, age_ms=1.0, penetrating=False, stamper=None, error="", send=True, **kw):
        m = pb.Separation(valid=valid, distance_m=d, penetrating=penetrating, trigger=pb.Separation.HUMAN,
                          human_stamp_ns=self.t - int(age_ms * MS) - MS, error=error, robot_link=kw.get("link", ""))
        if "robot_point" in kw:
            m.robot_point.x, m.robot_point.y, m.robot_point.z = kw["robot_point"]
            m.human_point.x, m.human_point.y, m.human_point.z = kw["human_point"]
        (stamper or self.sep_st).stamp(m, self.t - int(age_ms * MS))
        return self.gov.on_separation(m, self.t) if send else m

    def robot(self, q, qd, *, stale=False, age_ms=1.0):
        m = pb.RobotState(positions_rad=list(q), velocities_rad_s=list(qd), stale=stale,
                          joints_stamp_ns=self.t - int(age_ms * MS))
        self.rs_st.stamp(m, self.t - int(age_ms * MS))
        return self.gov.on_robot_state(m, self.t)

    def human(self, segments, *, age_ms=1.0, stamper=None, person="p1"):
        m = pb.HumanPose(person_id=person)
        for name, a, b, r in segments:
            sg = m.segments.add(name=name, radius_m=r)
            sg.a.x, sg.a.y, sg.a.z = a
            sg.b.x, sg.b.y, sg.b.z = b
        (stamper or self.h_st).stamp(m, self.t - int(age_ms * MS))
        return self.gov.on_human(m, self.t)


def paper_gov(**kw):
    return Governor(GovernorSettings(**{**PAPER, **kw}))


# ---------------------------------------------------------------- the paper's law, states
def test_paper_law_exactly_with_comfort_off():
    f = Feed(paper_gov())
    for d in (0.5, 0.2, 0.15, 0.12, 0.105, 0.07, 0.06, 0.03, 0.0, 0.08, 0.5):
        f.step()
        c = f.sep(d)
        assert c.override_percent == pytest.approx(lasota_override_percent(d, f.gov.lasota))
        assert c.distance_m == d and c.measured_distance_m == d
        assert c.law_override_percent == pytest.approx(c.override_percent)


def test_run_slow_stop_states():
    f = Feed(paper_gov())
    c = f.sep(0.5)
    assert (c.override_percent, c.mode, c.state) == (100.0, pb.SpeedCommand.RUN, "RUN")
    f.step()
    c = f.sep(0.105)
    assert c.override_percent == pytest.approx(50.0) and c.state == "SLOW" and c.mode == pb.SpeedCommand.RUN
    f.step()
    c = f.sep(0.03)
    assert (c.override_percent, c.mode, c.state) == (0.0, pb.SpeedCommand.STOP, "STOP")
    assert "below d_stop" in c.reason
    assert [t[1] for t in f.gov.transitions] == ["RUN", "SLOW", "STOP"]


def test_defaults_keep_the_law_and_distance_used():
    """Default settings (comfort on): never above the law, zero below d_stop, distance_m = separation."""
    f = Feed(Governor(GovernorSettings()))
    for d in list(np.linspace(0.5, 0.0, 60)) + list(np.linspace(0.0, 0.5, 200)):
        f.step()
        c = f.sep(float(d))
        assert c.distance_m == pytest.approx(d)
        assert c.override_percent <= lasota_override_percent(d, f.gov.lasota) + 1e-12
        if d < 0.06:
            assert c.override_percent == 0.0 and c.mode == pb.SpeedCommand.STOP
    assert c.override_percent == 100.0, "back to full speed after the hold and the ramp"


# ---------------------------------------------------------------- comfort
def test_reacceleration_is_rate_limited_and_starts_from_zero():
    f = Feed(Governor(GovernorSettings(accel_percent_per_s=200.0)))
    outs = []
    for _ in range(120):
        f.step(5)
        outs.append(f.sep(0.5).override_percent)
    assert outs[0] == 0.0
    steps = np.diff(outs)
    assert steps.max() <= 200.0 * 0.005 + 1e-9
    assert outs[-1] == 100.0


def test_restart_only_after_hold_above_d_stop_plus_hysteresis():
    s = GovernorSettings(accel_percent_per_s=math.inf, restart_hold_s=0.3, restart_hysteresis_m=0.02)
    f = Feed(Governor(s))
    f.sep(0.5)
    f.step()
    assert f.sep(0.03).override_percent == 0.0                 # stop
    # above d_stop but within the hysteresis: never restarts
    for _ in range(100):
        f.step(5)
        c = f.sep(0.07)
        assert c.override_percent == 0.0 and c.state == "STOP"
    # above d_stop + hysteresis: only after 0.3 s
    t_clear = f.t + 5 * MS
    for _ in range(100):
        f.step(5)
        c = f.sep(0.5)
        if (f.t - t_clear) < 0.3e9:
            assert c.override_percent == 0.0 and "restart hold" in c.reason
        else:
            assert c.override_percent == 100.0
            break
    else:
        pytest.fail("never restarted")
    # a dip below the threshold during the hold restarts the hold
    f.step()
    f.sep(0.0)
    f.step()
    f.sep(0.5)
    f.step(200)
    f.sep(0.07)
    f.step(200)
    assert f.sep(0.5).override_percent == 0.0


def test_easing_lowers_the_override_ahead_of_the_law_but_never_delays_a_stop():
    s = GovernorSettings(accel_percent_per_s=math.inf, decel_percent_per_s=200.0, restart_hold_s=0.0)
    f = Feed(Governor(s))
    f.sep(1.0)
    eased = False
    d = 0.5
    while d > 0:
        f.step(5)
        d -= 0.5 * 0.005                                      # approaching at 0.5 m/s
        c = f.sep(max(d, 0.0))
        law = lasota_override_percent(max(d, 0.0), f.gov.lasota)
        assert c.override_percent <= law + 1e-12
        if law == 0.0:
            assert c.override_percent == 0.0 and c.mode == pb.SpeedCommand.STOP
        if c.override_percent < law - 1:
            eased = True
    assert eased, "the anticipation lowered the override before the law did"


def test_ease_lead_defaults_to_the_command_delay_where_the_reaction_time_is_covered():
    assert GovernorSettings().ease_lead == 0.0                  # the paper's law as published
    for kw in (dict(law="iso15066"), dict(lookahead=True)):
        s = GovernorSettings(**kw)
        assert s.ease_lead == pytest.approx(s.controller_reaction_s + s.transport_latency_s)
        assert s.ease_rate_percent_per_s == pytest.approx(100.0 / s.stop_time_s)   # 250 %/s, below 400
    assert GovernorSettings(law="iso15066", ease_lead_s=0.0).ease_lead == 0.0
    with pytest.raises(ConfigError, match="ease_lead_s"):
        GovernorSettings(ease_lead_s=-1.0)


@pytest.mark.parametrize("lead_s", [0.0, 0.5])
def test_easing_with_a_lead_reaches_zero_in_run_mode_before_the_law_stops(lead_s):
    """Approaching at 0.5 m/s: with a 0.5 s lead the override reaches 0 as *run at 0 %* about
    lead x speed before the law's stop (so a robot that acts 0.5 s late is at rest when the stop
    comes); the stop itself still comes exactly where the law says. Without a lead, no run at 0 %."""
    s = GovernorSettings(accel_percent_per_s=math.inf, restart_hold_s=0.0, ease_lead_s=lead_s)
    f = Feed(Governor(s))
    f.sep(1.0)
    d = 1.0
    run_zero_at = stop_at = None
    while stop_at is None:
        f.step(5)
        d -= 0.5 * 0.005
        c = f.sep(d)
        law = lasota_override_percent(d, f.gov.lasota)
        assert c.override_percent <= law + 1e-12 and c.law_override_percent == pytest.approx(law)
        if c.mode == pb.SpeedCommand.STOP:
            stop_at = d
            assert law == 0.0, "only the law stops"
        elif c.override_percent == 0.0 and run_zero_at is None:
            run_zero_at = d
            assert c.state == "SLOW" and law > 0 and "easing to rest" in c.reason
    assert stop_at == pytest.approx(s.d_stop_m, abs=0.003)
    if lead_s == 0.0:
        assert run_zero_at is None
    else:
        assert run_zero_at is not None and run_zero_at - stop_at == pytest.approx(0.5 * lead_s, abs=0.02)


# ---------------------------------------------------------------- fault classes
def test_invalid_stale_penetrating_nan_stop_in_the_same_cycle():
    f = Feed(paper_gov())
    f.sep(0.5)
    for kw, cls in ((dict(d=0.5, valid=False, error="human pose is 80 ms old"), "invalid"),
                    (dict(d=0.5, age_ms=200), "stale"),
                    (dict(d=math.nan), "invalid"),
                    (dict(d=math.inf), "invalid"),
                    (dict(d=-0.1), "invalid")):
        f.step()
        c = f.sep(**kw)
        assert (c.override_percent, c.mode, c.state, c.fault) == (0.0, pb.SpeedCommand.STOP, "FAULT", cls), kw
        assert not c.latched
        assert math.isnan(c.distance_m)
    f.step()
    assert f.sep(0.5, penetrating=True).override_percent == 0.0


def test_missing_separation_timer():
    f = Feed(paper_gov())
    c = f.gov.on_timer(f.t)
    assert (c.override_percent, c.state) == (0.0, "INIT")
    f.sep(0.5)
    f.step(10)
    assert f.gov.on_timer(f.t) is None
    f.step(60)
    c = f.gov.on_timer(f.t)
    assert (c.override_percent, c.state, c.fault) == (0.0, "FAULT", "missing")


def test_non_latched_fault_recovers_through_the_restart_hold():
    f = Feed(Governor(GovernorSettings(accel_percent_per_s=math.inf, restart_hold_s=0.1)))
    f.sep(0.5)
    f.step()
    assert f.sep(0.5, valid=False, error="x").state == "FAULT"
    f.step()
    c = f.sep(0.5)
    assert (c.state, c.override_percent) == ("STOP", 0.0)
    f.step(150)
    assert f.sep(0.5).override_percent == 100.0


def test_sequence_going_back_latches_until_reset():
    f = Feed(paper_gov(reset_quiet_s=0.1))
    a = f.sep(0.5, send=False)
    f.step()
    b = f.sep(0.5, send=False)
    assert f.gov.on_separation(b, f.t).override_percent == 100.0
    f.step()
    c = f.gov.on_separation(a, f.t)
    assert c.override_percent == 0.0 and c.fault == "sequence" and c.latched and "sequence" in c.reason
    # good input again: still latched
    for _ in range(5):
        f.step()
        c = f.sep(0.5)
        assert (c.state, c.override_percent, c.latched) == ("FAULT", 0.0, True)
        assert "operator reset" in c.reason
    out = f.gov.request_reset(f.t)
    assert not out.accepted and "still present" in out.reason      # only 25 ms since the fault
    for _ in range(30):
        f.step()
        f.sep(0.5)
    out = f.gov.request_reset(f.t)
    assert out.accepted and out.fault == "sequence" and out.state == "STOP"
    f.step()
    assert f.sep(0.5).override_percent == 100.0                      # hold 0 in PAPER settings


def test_reset_refused_without_latched_fault_or_with_the_fault_present():
    f = Feed(paper_gov(reset_quiet_s=0.05))
    f.sep(0.5)
    assert not f.gov.request_reset(f.t).accepted
    f.step()
    f.gov.on_malformed("separation", "garbage", f.t)
    assert f.gov.latched and f.gov.fault == "malformed"
    # separations stop: the fault (no input) is present, reset refused
    f.step(100)
    f.gov.on_timer(f.t)
    assert not f.gov.request_reset(f.t).accepted


def test_malformed_and_clock_faults_latch():
    f = Feed(paper_gov())
    f.sep(0.5)
    f.step()
    c = f.gov.on_malformed("separation", "bad bytes", f.t)
    assert (c.state, c.fault, c.latched, c.override_percent) == ("FAULT", "malformed", True, 0.0)
    g = Feed(paper_gov())
    g.sep(0.5)
    g.step()
    c = g.sep(0.5, age_ms=-100)                                   # stamped 100 ms in the future
    assert (c.fault, c.latched, c.override_percent) == ("clock", True, 0.0)


def test_inconsistent_separation_sources_latch():
    f = Feed(paper_gov())
    other = Stamper("distance-b")
    f.sep(0.5)
    f.sep(0.52, stamper=other)                                  # agree within 50 mm
    f.step()
    assert f.sep(0.5).override_percent == 100.0
    f.step()
    c = f.sep(0.2, stamper=other)                               # 300 mm apart, same instant
    assert (c.fault, c.latched, c.override_percent) == ("inconsistent", True, 0.0)


def test_latch_classes_are_configurable():
    f = Feed(paper_gov(latch_faults=()))
    f.sep(0.5)
    f.step()
    c = f.gov.on_malformed("separation", "bad", f.t)
    assert c.fault == "malformed" and not c.latched
    f.step()
    assert f.sep(0.5).override_percent == 100.0
    with pytest.raises(ConfigError, match="unknown fault classes"):
        GovernorSettings(latch_faults=("nope",))


def test_settings_refused_with_reason():
    with pytest.raises(ConfigError, match="jump"):
        GovernorSettings(beta=5.0)
    with pytest.raises(ConfigError, match="law"):
        GovernorSettings(law="magic")
    with pytest.raises(ConfigError, match="robot_speed_full_mps"):
        GovernorSettings(robot_speed_full_mps=0.0)
    s = GovernorSettings()
    assert s.reaction_time_s == pytest.approx(0.05 + 0.05 + 0.005 + 0.5)
    assert s.horizon_s == pytest.approx(s.reaction_time_s + s.stop_time_s)
    assert GovernorSettings(law="iso15066").horizon_s == pytest.approx(s.reaction_time_s)


# ---------------------------------------------------------------- robot model: iso15066, look-ahead
@pytest.fixture(scope="module")
def model():
    from cellguard.core.robot_model import load_robot_model

    return load_robot_model()


@pytest.fixture(scope="module")
def workspace(model):
    from cellguard.core.workspace import Workspace

    return Workspace(model)


ARM = [("forearm", (0.6, 0.3, 0.3), (0.5, 0.2, 0.3), 0.05), ("hand", (0.5, 0.2, 0.3), (0.45, 0.15, 0.3), 0.065)]


def test_iso_needs_robot_state_and_model(model):
    with pytest.raises(ValueError, match="model"):
        Governor(GovernorSettings(law="iso15066"))
    f = Feed(Governor(GovernorSettings(law="iso15066", **PAPER), model=model))
    c = f.sep(3.0)
    assert (c.fault, c.override_percent) == ("missing", 0.0)


def test_iso_law_static_robot_matches_sp(model):
    s = GovernorSettings(law="iso15066", human_speed="fixed", human_speed_mps=1.6, **PAPER)
    f = Feed(Governor(s, model=model))
    iso = s.iso()
    sp0 = 1.6 * (iso.reaction_time_s + iso.stop_time_s) + iso.uncertainty_m
    b = iso.reaction_time_s + iso.stop_distance_m / iso.robot_speed_full_mps
    f.robot(np.zeros(6), np.zeros(6))
    c = f.sep(sp0 - 0.01, link="link_6", robot_point=(0.3, 0, 0.6), human_point=(0.3 + sp0, 0, 0.6))
    assert c.override_percent == 0.0 and c.state == "STOP" and "S_p" in c.reason
    f.step(600)                                  # let the in-flight window empty
    f.robot(np.zeros(6), np.zeros(6))
    d = sp0 + 0.5 * iso.robot_speed_full_mps * b
    c = f.sep(d, link="link_6", robot_point=(0.3, 0, 0.6), human_point=(0.3 + d, 0, 0.6))
    assert c.override_percent == pytest.approx(50.0, abs=1e-6)
    assert c.protective_distance_m <= d + 1e-12
    # next cycle: 50 % is in flight; a shorter separation cannot go below it, so it stops
    f.step()
    f.robot(np.zeros(6), np.zeros(6))
    d2 = sp0 + 0.3 * iso.robot_speed_full_mps * b
    c = f.sep(d2, link="link_6", robot_point=(0.3, 0, 0.6), human_point=(0.3 + d2, 0, 0.6))
    assert c.override_percent == 0.0


def test_protective_stop_charges_s_p_for_the_stop_reaction_not_the_speed_change(model):
    """protective_action stop: T_r of S_p is sensing + transport + compute + stop_reaction_s, so a
    separation that the speed-change budget (0.605 s) must stop at lets the robot run; the
    overrides in flight over the speed change's reaction still bound the robot's speed, and
    below S_p at that speed the stop goes out at once."""
    common = dict(law="iso15066", human_speed="fixed", human_speed_mps=2.0, stop_time_s=0.2,
                  stop_distance_m=0.15, **PAPER)
    old = GovernorSettings(**common)
    new = GovernorSettings(protective_action="stop", stop_reaction_s=0.1, **common)
    assert new.iso().reaction_time_s == pytest.approx(0.05 + 0.05 + 0.005 + 0.1)
    assert new.reaction_time_s == old.reaction_time_s == pytest.approx(0.605)   # overrides still take this long
    assert new.horizon_s == pytest.approx(0.205)
    # the easing looks ahead by the time a command stays in flight (the floor of S_p's speed)
    assert new.ease_lead == pytest.approx(0.605) and old.ease_lead == pytest.approx(0.55)
    sp_rest_new = 2.0 * 0.205 + new.iso().uncertainty_m
    sp_rest_old = 2.0 * (0.605 + 0.2) + old.iso().uncertainty_m
    d = 1.0
    assert sp_rest_new < d < sp_rest_old
    kw = dict(link="link_6", robot_point=(0.3, 0, 0.6), human_point=(0.3 + d, 0, 0.6))
    for s, running in ((old, False), (new, True)):
        f = Feed(Governor(s, model=model))
        f.robot(np.zeros(6), np.zeros(6))
        c = f.sep(d, **kw)
        assert (c.mode == pb.SpeedCommand.RUN and c.override_percent > 0) is running, (s.protective_action, c.reason)
        assert c.protective_distance_m <= d or not running
    # S_p(v) = 0.45 + v (0.205 + 0.1 + 2.0 * 0.2 / 1.5): full speed needs 0.45 + 1.5 * 0.572 = 1.31 m
    f = Feed(Governor(new, model=model))
    f.robot(np.zeros(6), np.zeros(6))
    c = f.sep(1.40, link="link_6", robot_point=(0.3, 0, 0.6), human_point=(1.7, 0, 0.6))
    assert c.override_percent == 100.0
    # 100 % is in flight (acts within 0.605 s): at 1.0 m the robot may be at full speed, so stop
    f.step()
    f.robot(np.zeros(6), np.zeros(6))
    c = f.sep(d, **kw)
    assert (c.mode, c.override_percent, c.state) == (pb.SpeedCommand.STOP, 0.0, "STOP")


STOP_LAW = dict(law="iso15066", protective_action="stop", stop_reaction_s=0.1, human_speed="fixed",
                human_speed_mps=2.0, stop_time_s=0.2, stop_distance_m=0.15)


def _feed_static(f, d):
    f.step()
    f.robot(np.zeros(6), np.zeros(6))
    return f.sep(d, link="link_6", robot_point=(0.3, 0, 0.6), human_point=(0.3 + d, 0, 0.6))


def test_easing_anticipates_the_law_once_the_commands_in_flight_have_acted(model):
    """With 100 % in flight the law's floor is S_p at full speed (1.31 m); a separation of 1.5 m
    shrinking at 0.5 m/s will be 1.1975 m when a command sent now leaves the flight (0.605 s),
    where the law allows (1.1975 - 0.45) / 0.858 = 87 % at the speed then commanded: the easing
    comes down to that, not to 0 (what the law with today's floor says of 1.1975 m)."""
    s = GovernorSettings(**STOP_LAW, accel_percent_per_s=math.inf, restart_hold_s=0.0, restart_hysteresis_m=0.0)
    f = Feed(Governor(s, model=model))
    d = 1.8
    for _ in range(12):                      # 60 ms at 0.5 m/s: the rate is measured over >= 20 ms
        c = _feed_static(f, d)
        d -= 0.5 * 0.005
    assert c.law_override_percent == 100.0 and c.mode == pb.SpeedCommand.RUN
    while d > 1.5:
        c = _feed_static(f, d)
        d -= 0.5 * 0.005
    assert c.mode == pb.SpeedCommand.RUN and "easing" in c.reason
    assert c.override_percent == pytest.approx(100 * (1.5 - 0.5 * 0.605 - 0.45) / 0.858, abs=1.0)
    assert c.override_percent <= c.law_override_percent


def test_command_margin_keeps_a_dip_of_noise_from_stopping(model):
    """A command at the law's limit is the floor of S_p until it has acted, so a separation 1 cm
    shorter at the next sample stops the robot; with command_margin_m 3 cm it runs on."""
    for margin, stops in ((0.0, True), (0.03, False)):
        s = GovernorSettings(**STOP_LAW, command_margin_m=margin, accel_percent_per_s=math.inf,
                             decel_percent_per_s=math.inf, restart_hold_s=0.0, restart_hysteresis_m=0.0)
        f = Feed(Governor(s, model=model))
        c = _feed_static(f, 1.0)
        assert c.mode == pb.SpeedCommand.RUN and 0 < c.override_percent < 100
        c = _feed_static(f, 0.99)
        assert (c.mode == pb.SpeedCommand.STOP) is stops, (margin, c.reason)
        assert c.override_percent <= c.law_override_percent


def test_protective_action_refused_with_reason():
    with pytest.raises(ConfigError, match="protective_action 'brake'"):
        GovernorSettings(protective_action="brake")
    with pytest.raises(ConfigError, match="stop_reaction_s"):
        GovernorSettings(protective_action="stop", stop_reaction_s=-0.1)


def test_iso_measured_robot_speed_raises_sp(model):
    s = GovernorSettings(law="iso15066", human_speed="fixed", human_speed_mps=1.6, **PAPER)
    gov = Governor(s, model=model)
    f = Feed(gov)
    q = np.array([0.0, 0.3, 0.2, 0.0, 0.8, 0.0])
    qd = np.array([1.0, 0, 0, 0, 0, 0])
    poses = model.chain.link_poses(q)
    p = poses[model.chain.link_index("link_6"), :3, 3]
    v = gov.motion.point_velocity(q, qd, model.chain.link_index("link_6"), p)
    toward = v / np.linalg.norm(v)
    f.robot(q, qd)
    d = 3.0
    c = f.sep(d, link="link_6", robot_point=tuple(p), human_point=tuple(p + toward * d))
    assert c.protective_distance_m >= 1.6 * 0.905 + np.linalg.norm(v) * 0.605 - 1e-9
    assert c.override_percent < 100.0 or c.protective_distance_m <= d


def test_lookahead_bound_uses_human_and_robot_speed(model):
    s = GovernorSettings(lookahead=True, lookahead_method="bound", lookahead_horizon_s=0.5,
                         human_speed="fixed", human_speed_mps=1.6, **PAPER)
    f = Feed(Governor(s, model=model))
    f.robot(np.zeros(6), np.zeros(6))
    c = f.sep(0.9)
    assert c.distance_m == pytest.approx(0.1) and c.measured_distance_m == pytest.approx(0.9)
    assert c.override_percent == pytest.approx(lasota_override_percent(0.1, f.gov.lasota))
    f.step()
    f.robot(np.zeros(6), np.array([1.0, 0, 0, 0, 0, 0]))
    c = f.sep(0.9)
    assert c.distance_m == 0.0 and c.override_percent == 0.0          # 0.9 - 0.8 - v_r,max 0.5 < 0


def test_lookahead_geometric_needs_fresh_human_and_predicts(model, workspace):
    s = GovernorSettings(lookahead=True, lookahead_method="geometric", lookahead_horizon_s=0.2,
                         human_speed="fixed", human_speed_mps=1.6, **PAPER)
    f = Feed(Governor(s, model=model, workspace=workspace))
    f.robot(np.zeros(6), np.zeros(6))
    c = f.sep(0.5)
    assert c.fault == "missing"
    f.step()
    f.robot(np.zeros(6), np.zeros(6))
    f.human(ARM)
    from cellguard.core.workspace import HumanSegment

    segs = [HumanSegment(n, np.array(a), np.array(b), r) for n, a, b, r in ARM]
    d0 = workspace.min_distance(np.zeros(6), segs).distance_m
    c = f.sep(d0)
    # static robot, person grown by 1.6 m/s * 0.2 s: the prediction is d0 - 0.32 (less the step margin)
    assert c.distance_m == pytest.approx(max(0.0, d0 - 0.32 - 1.6 * 0.5 * 0.05), abs=2e-3)
    assert c.override_percent == pytest.approx(lasota_override_percent(c.distance_m, f.gov.lasota))
    # stale human pose -> stop within one cycle
    f.step(60)
    f.robot(np.zeros(6), np.zeros(6))
    c = f.sep(d0)
    assert c.override_percent == 0.0 and c.fault in ("missing", "stale")


def test_robot_state_faults_stop_at_once(model):
    s = GovernorSettings(law="iso15066", **PAPER)
    f = Feed(Governor(s, model=model))
    for kw, cls in ((dict(q=[0.0] * 5, qd=[0.0] * 5), "invalid"),
                    (dict(q=[math.nan] + [0.0] * 5, qd=[0.0] * 6), "invalid"),
                    (dict(q=[0.0] * 6, qd=[0.0] * 6, stale=True), "stale"),
                    (dict(q=[9.0] + [0.0] * 5, qd=[0.0] * 6), "invalid")):
        f.step()
        c = f.robot(kw.pop("q"), kw.pop("qd"), **kw)
        assert c is not None and (c.override_percent, c.fault) == (0.0, cls)


def test_human_sources_disagreeing_latch(model, workspace):
    s = GovernorSettings(lookahead=True, human_speed="measured", **PAPER)
    f = Feed(Governor(s, model=model, workspace=workspace))
    assert f.human(ARM) is None
    moved = [(n, (a[0] + 0.3, a[1], a[2]), (b[0] + 0.3, b[1], b[2]), r) for n, a, b, r in ARM]
    c = f.human(moved, stamper=Stamper("mocap-b"))
    assert c is not None and (c.fault, c.latched) == ("inconsistent", True)


def test_iso_with_measured_human_speed(model):
    s = GovernorSettings(law="iso15066", human_speed="measured", human_speed_min_mps=0.3, **PAPER)
    f = Feed(Governor(s, model=model))
    for _ in range(10):                          # a person standing still for 50 ms
        f.step()
        f.human(ARM)
        f.robot(np.zeros(6), np.zeros(6))
    iso = s.iso()
    sp_rest = 0.3 * (iso.reaction_time_s + iso.stop_time_s) + iso.uncertainty_m
    c = f.sep(sp_rest + 0.001, link="link_6", robot_point=(0.3, 0, 0.6), human_point=(0.3, 0.5, 0.6))
    assert c.override_percent > 0 and c.protective_distance_m == pytest.approx(sp_rest, abs=2e-3)
    # the same person now moving at 1 m/s: S_p grows, stop
    for k in range(10):
        f.step()
        moved = [(n, (a[0], a[1] - 0.005 * (k + 1), a[2]), (b[0], b[1] - 0.005 * (k + 1), b[2]), r) for n, a, b, r in ARM]
        f.human(moved)
        f.robot(np.zeros(6), np.zeros(6))
    c = f.sep(sp_rest + 0.001, link="link_6", robot_point=(0.3, 0, 0.6), human_point=(0.3, 0.5, 0.6))
    assert c.override_percent == 0.0


def test_unknown_robot_body_is_invalid_not_internal(model):
    f = Feed(Governor(GovernorSettings(law="iso15066", **PAPER), model=model))
    f.robot(np.zeros(6), np.zeros(6))
    c = f.sep(3.0, link="no_such_link", robot_point=(0, 0, 0.5), human_point=(3, 0, 0.5))
    assert (c.fault, c.latched, c.override_percent) == ("invalid", False, 0.0) and "unknown robot body" in c.reason


def test_lookahead_extrapolates_the_measured_human_velocity(model, workspace):
    from cellguard.core.workspace import HumanSegment

    s = GovernorSettings(lookahead=True, lookahead_method="geometric", lookahead_horizon_s=0.2, lookahead_steps=4,
                         human_prediction="extrapolate", human_speed="measured", **PAPER)
    f = Feed(Governor(s, model=model, workspace=workspace))

    def arm(dx):
        return [(n, (a[0] + dx, a[1], a[2]), (b[0] + dx, b[1], b[2]), r) for n, a, b, r in ARM]

    for k in range(10):                           # hand moving towards the robot (-x) at 1 m/s
        f.step()
        f.human(arm(-0.005 * k))
        f.robot(np.zeros(6), np.zeros(6))
    segs = [HumanSegment(n, np.array(a), np.array(b), r) for n, a, b, r in arm(-0.045)]
    d0 = workspace.min_distance(np.zeros(6), segs).distance_m
    c = f.sep(d0)
    moved = [HumanSegment(n, np.array(a), np.array(b), r) for n, a, b, r in arm(-0.045 - 0.2)]
    d_pred = workspace.min_distance(np.zeros(6), moved).distance_m
    assert c.distance_m < d0 - 0.05
    assert c.distance_m <= d_pred + 1e-9          # the prediction (less the step margin) covers 0.2 s of motion

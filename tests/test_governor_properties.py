"""Properties of the governor for any input sequence (hypothesis):

* the override never exceeds what the law allows for the current or the predicted separation;
* ramps and the restart hold never delay a stop: when the law says 0, the command is 0 (STOP)
  in the same call;
* every fault class gives a stop in the cycle it is detected.
"""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from cellguard.core.iso15066 import iso_override
from cellguard.runtime.messages import Stamper
from cellguard.core.speed_law import lasota_override_percent
from cellguard.v1 import messages_pb2 as pb
from cellguard_governor.governor import Governor
from cellguard_governor.settings import GovernorSettings

T0 = 1_700_000_000_000_000_000
MS = 1_000_000
STOP = pb.SpeedCommand.STOP

KINDS = ("ok", "ok", "ok", "ok", "invalid", "stale", "nan", "penetrating", "seq_back", "malformed", "future", "timer",
         "gap")
FAULT_OF = {"invalid": "invalid", "stale": "stale", "nan": "invalid", "seq_back": "sequence", "malformed": "malformed",
            "future": "clock"}

events = st.lists(st.tuples(st.sampled_from(KINDS), st.floats(0.5, 20.0), st.floats(0.0, 0.4)), min_size=1,
                  max_size=120)
comfort = st.fixed_dictionaries({
    "accel_percent_per_s": st.sampled_from([math.inf, 50.0, 400.0, 5000.0]),
    "decel_percent_per_s": st.sampled_from([math.inf, 50.0, 400.0]),
    "ease_lead_s": st.sampled_from([math.nan, 0.0, 0.5]),
    "restart_hold_s": st.sampled_from([0.0, 0.02, 0.5]),
    "restart_hysteresis_m": st.sampled_from([0.0, 0.02]),
    "gamma": st.sampled_from([0.3, 1.0, 3.0]),
    "latch_faults": st.sampled_from([(), ("sequence", "malformed", "clock")]),
    "reset_quiet_s": st.just(0.01),
})


def drive(gov, evs, *, check, robot=None):
    """Feed the events; ``check(cmd, kind, d)`` after each command. ``robot``: (q, qd) sent
    before every separation."""
    st_sep = Stamper("distance")
    st_rs = Stamper("joints")
    t = T0
    older = None
    for kind, dt_ms, d in evs:
        t += int(dt_ms * MS)
        if robot is not None:
            rs = pb.RobotState(positions_rad=list(robot[0]), velocities_rad_s=list(robot[1]), joints_stamp_ns=t - MS)
            st_rs.stamp(rs, t - MS)
            assert gov.on_robot_state(rs, t) is None
        if kind == "timer":
            cmd = gov.on_timer(t)
            if cmd is not None:
                check(cmd, kind, math.nan)
            continue
        if kind == "gap":          # nothing for longer than the age limit, then the timer
            t += 60 * MS
            cmd = gov.on_timer(t)
            check(cmd, kind, math.nan)
            continue
        if kind == "malformed":
            check(gov.on_malformed("separation", "garbage", t), kind, math.nan)
            continue
        m = pb.Separation(valid=kind != "invalid", distance_m=math.nan if kind == "nan" else d,
                          penetrating=kind == "penetrating", trigger=pb.Separation.HUMAN, human_stamp_ns=t - 2 * MS,
                          robot_link="link_6")
        m.robot_point.z = 0.6
        m.human_point.x = max(d, 1e-3)
        m.human_point.z = 0.6
        stamp = {"stale": t - 100 * MS, "future": t + 100 * MS}.get(kind, t - MS)
        if kind == "seq_back" and older is None:
            kind = "ok"                                   # nothing to repeat yet
        if kind == "seq_back":
            m = older
        else:
            st_sep.stamp(m, stamp)
            if older is None or kind == "ok":
                older = m
        cmd = gov.on_separation(m, t)
        check(cmd, kind, d)
        if gov.latched and kind == "ok":
            gov.request_reset(t)


@settings(max_examples=250, deadline=None)
@given(evs=events, kw=comfort)
def test_lasota_never_above_the_law_and_stops_at_once(evs, kw):
    gov = Governor(GovernorSettings(**kw))
    law = gov.lasota

    def check(cmd, kind, d):
        assert 0.0 <= cmd.override_percent <= 100.0
        if cmd.mode == pb.SpeedCommand.RUN and cmd.override_percent == 0.0:
            # run at 0 %: only the easing (a lead) does that, never where the law says stop
            assert gov.settings.ease_lead > 0 and cmd.law_override_percent > 0 and cmd.state == "SLOW"
        if kind in FAULT_OF:
            assert (cmd.override_percent, cmd.mode, cmd.state) == (0.0, STOP, "FAULT")
            assert cmd.fault in (FAULT_OF[kind], gov.fault)
            return
        if kind == "gap":            # INIT when nothing ever came
            assert (cmd.override_percent, cmd.mode) == (0.0, STOP) and cmd.state in ("FAULT", "INIT")
            return
        if kind == "penetrating":
            assert cmd.override_percent == 0.0 and cmd.mode == STOP
            return
        if kind == "ok":
            assert cmd.override_percent <= lasota_override_percent(d, law) + 1e-12
            assert cmd.override_percent <= lasota_override_percent(cmd.distance_m, law) + 1e-12
            if lasota_override_percent(d, law) == 0.0:
                assert cmd.override_percent == 0.0 and cmd.mode == STOP, "a ramp delayed a stop"

    drive(gov, evs, check=check)


@pytest.fixture(scope="module")
def model():
    from cellguard.core.robot_model import load_robot_model

    return load_robot_model()


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(evs=events, kw=comfort, horizon=st.floats(0.0, 1.0), vh=st.floats(0.0, 2.5),
       qd=st.lists(st.floats(-1.5, 1.5), min_size=6, max_size=6))
def test_lookahead_never_above_the_law_of_the_predicted_separation(model, evs, kw, horizon, vh, qd):
    s = GovernorSettings(lookahead=True, lookahead_method="bound", lookahead_horizon_s=horizon,
                         human_speed="fixed", human_speed_mps=vh, **kw)
    gov = Governor(s, model=model)
    q = np.array([0.0, 0.3, 0.2, 0.0, 0.8, 0.0])
    v_r_max = gov.motion.max_surface_speed_mps(q, np.array(qd))

    def check(cmd, kind, d):
        if kind in FAULT_OF or kind == "gap":
            assert cmd.override_percent == 0.0 and cmd.mode == STOP
        elif kind == "ok":
            d_pred = d - (vh + v_r_max) * horizon
            allowed = lasota_override_percent(max(0.0, min(d, d_pred)), gov.lasota)
            assert cmd.override_percent <= allowed + 1e-9
            assert cmd.override_percent <= lasota_override_percent(d, gov.lasota) + 1e-12
            if allowed == 0.0:
                assert cmd.override_percent == 0.0 and cmd.mode == STOP

    drive(gov, evs, check=check, robot=(q, np.array(qd)))


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(evs=st.lists(st.tuples(st.sampled_from(KINDS), st.floats(0.5, 20.0), st.floats(0.0, 4.0)), min_size=1,
                    max_size=80), kw=comfort, qd=st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6))
def test_iso15066_never_above_the_law(model, evs, kw, qd):
    s = GovernorSettings(law="iso15066", **kw)
    gov = Governor(s, model=model)
    q = np.array([0.0, 0.3, 0.2, 0.0, 0.8, 0.0])
    qd = np.array(qd)
    history = []     # (t, fraction) of every command, to recompute what is in flight
    li = model.chain.link_index("link_6")
    window_ns = int(s.reaction_time_s * 1e9)

    def check(cmd, kind, d):
        if kind == "ok" and cmd.state != "FAULT":
            rp = np.array([0.0, 0.0, 0.6])
            n = np.array([max(d, 1e-3), 0, 0.6]) - rp
            toward = max(0.0, float(gov.motion.point_velocity(q, qd, li, rp) @ (n / np.linalg.norm(n))))
            now = gov.out_ns
            inflight = max([f for (tt, f) in history if tt >= now - window_ns] or [0.0])
            allowed = 100 * iso_override(d, s.iso(), robot_speed_measured_mps=toward, inflight_fraction=inflight)[0]
            assert cmd.override_percent <= allowed + 1e-9
            if allowed == 0.0:
                assert cmd.override_percent == 0.0 and cmd.mode == STOP
        else:
            if kind in FAULT_OF or kind == "gap":
                assert cmd.override_percent == 0.0 and cmd.mode == STOP
        history.append((gov.out_ns, cmd.override_percent / 100.0))

    drive(gov, evs, check=check, robot=(q, qd))


@pytest.mark.parametrize("fault", sorted(set(FAULT_OF) | {"gap"}))
def test_each_fault_class_stops_within_one_cycle_from_full_speed(fault):
    """Running at 100 %, one bad input: the very next command is stop."""
    gov = Governor(GovernorSettings(accel_percent_per_s=math.inf))
    seen = []
    evs = [("ok", 5.0, 0.5)] * 10 + [(fault, 5.0, 0.5)]

    def check(cmd, kind, d):
        seen.append((kind, cmd.override_percent, cmd.mode, cmd.state))

    drive(gov, evs, check=check)
    assert seen[-2][1] == 100.0
    assert seen[-1][1:] == (0.0, STOP, "FAULT")


def test_a_message_refused_for_its_clock_and_delivered_again_later_is_a_repeat():
    """Found by the property above: a separation stamped 100 ms ahead is refused (clock); the
    same message delivered again 80 ms later, now inside the clock tolerance, was taken as
    new (its sequence had not been counted) and the robot left FAULT for STOP/RUN."""
    gov = Governor(GovernorSettings(latch_faults=()))
    out = []
    drive(gov, [("future", 1.0, 0.0), ("gap", 1.0, 0.0), ("seq_back", 19.0, 0.0)],
          check=lambda cmd, kind, d: out.append((kind, cmd.state, cmd.fault)))
    assert out[-1] == ("seq_back", "FAULT", "sequence")

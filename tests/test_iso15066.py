"""ISO/TS 15066 protective separation distance: hand-worked examples and properties."""

import math

import pytest
from hypothesis import example, given, settings, strategies as st

from cellguard.core.iso15066 import IsoConfigError, IsoParams, breakdown, iso13855_separation_m, iso_override, \
    protective_separation_m

# T_r 0.5 s, T_s 0.3 s, S_s 0.2 m at v_full 1 m/s, C 0.1, Z_d 0.05, Z_r 0.02, v_h 1.6 m/s.
HAND = IsoParams(reaction_time_s=0.5, stop_time_s=0.3, stop_distance_m=0.2, robot_speed_full_mps=1.0,
                 intrusion_m=0.1, human_uncertainty_m=0.05, robot_uncertainty_m=0.02, human_speed_mps=1.6)


def test_hand_worked_terms():
    b = breakdown(0.5, 1.6, HAND)
    assert b.s_h_m == pytest.approx(1.6 * (0.5 + 0.3))        # 1.28
    assert b.s_r_m == pytest.approx(0.5 * 0.5)                # 0.25
    assert b.s_s_m == pytest.approx(0.2 * 0.5)                # 0.10 (linear in speed below full)
    assert (b.c_m, b.z_d_m, b.z_r_m) == (0.1, 0.05, 0.02)
    assert b.total_m == pytest.approx(1.80)
    assert protective_separation_m(0.5, HAND) == pytest.approx(1.80)
    # faster than full programmed speed: quadratic stopping distance, longer stopping time
    b2 = breakdown(2.0, 1.6, HAND)
    assert b2.s_s_m == pytest.approx(0.2 * 4) and b2.s_h_m == pytest.approx(1.6 * (0.5 + 0.6))


def test_iso13855_rule():
    p = IsoParams(**{**HAND.__dict__, "human_speed_mps": math.nan})
    # K = 2.0 gives 2.12 m > 0.5 m: K = 1.6 applies, 1.80 m
    assert iso13855_separation_m(0.5, p).total_m == pytest.approx(1.80)
    assert iso13855_separation_m(0.5, p).human_speed_mps == 1.6
    # a short cell: K = 2.0 gives 0.344 m <= 0.5 m and applies
    small = IsoParams(reaction_time_s=0.1, stop_time_s=0.05, stop_distance_m=0.02, robot_speed_full_mps=1.0,
                      intrusion_m=0.0, human_uncertainty_m=0.01, robot_uncertainty_m=0.01)
    r = iso13855_separation_m(0.2, small)
    assert r.total_m == pytest.approx(2.0 * 0.15 + 0.2 * 0.1 + 0.02 * 0.2 + 0.02) and r.human_speed_mps == 2.0
    # between: K = 2.0 gives 0.52 m, K = 1.6 gives 0.416 m: S = 0.5 m
    mid = IsoParams(reaction_time_s=0.21, stop_time_s=0.05, stop_distance_m=0.0, robot_speed_full_mps=1.0,
                    intrusion_m=0.0, human_uncertainty_m=0.0, robot_uncertainty_m=0.0)
    assert iso13855_separation_m(0.0, mid).total_m == pytest.approx(0.5)


def test_hand_worked_override():
    # S_p(v) = 1.28 + 0.17 + v (0.5 + 0.2) = 1.45 + 0.7 v
    frac, sp = iso_override(1.80, HAND)
    assert frac == pytest.approx(0.5) and sp == pytest.approx(1.80) and sp <= 1.80
    assert iso_override(2.15, HAND)[0] == 1.0
    assert iso_override(5.0, HAND) == (1.0, pytest.approx(2.15))
    assert iso_override(1.449, HAND)[0] == 0.0
    # 60 % already in flight: S_p(0.6) = 1.87 > 1.80, so stop
    assert iso_override(1.80, HAND, inflight_fraction=0.6)[0] == 0.0
    # measured 0.2 m/s towards the person with nothing in flight: floor 0.2, the answer is still 0.5
    assert iso_override(1.80, HAND, robot_speed_measured_mps=0.2)[0] == pytest.approx(0.5)
    # measured faster than full speed: S_p no longer depends on the override
    frac, sp = iso_override(10.0, HAND, robot_speed_measured_mps=2.0)
    assert frac == 1.0 and sp == pytest.approx(breakdown(2.0, 1.6, HAND).total_m)
    assert iso_override(math.nan, HAND)[0] == 0.0
    assert iso_override(1.8, HAND, robot_speed_measured_mps=math.nan)[0] == 0.0


def test_reaction_covered_drops_the_reaction_terms():
    b = breakdown(0.5, 1.6, HAND, reaction_covered=True, robot_speed_predicted_mps=0.3)
    assert b.s_h_m == pytest.approx(1.6 * 0.3) and b.s_r_m == pytest.approx((0.5 - 0.3) * 0.5)


def test_stopping_time_scales_with_speed_when_t_r_holds_the_stop_latency():
    # T_r 0.2 s (the protective stop's), braking 0.3 s from v_full 1 m/s: at 0.5 m/s 0.15 s
    p = IsoParams(**{**HAND.__dict__, "reaction_time_s": 0.2, "stop_time_scales": True})
    b = breakdown(0.5, 1.6, p)
    assert b.s_h_m == pytest.approx(1.6 * (0.2 + 0.15)) and b.s_r_m == pytest.approx(0.5 * 0.2)
    assert breakdown(0.0, 1.6, p).s_h_m == pytest.approx(1.6 * 0.2)       # at rest: no braking left
    assert breakdown(2.0, 1.6, p).s_h_m == pytest.approx(1.6 * (0.2 + 0.6))
    # the default keeps T_s as a floor: at rest still 0.3 s
    assert breakdown(0.0, 1.6, HAND).s_h_m == pytest.approx(1.6 * (0.5 + 0.3))
    # S_p(v) = 1.6 * 0.2 + 0.17 + v (0.2 + 0.2 + 1.6 * 0.3) = 0.49 + 0.88 v: 50 % at 0.93 m
    frac, sp = iso_override(0.93, p)
    assert frac == pytest.approx(0.5) and sp <= 0.93


def test_params_refused():
    with pytest.raises(IsoConfigError, match="reaction_time_s"):
        IsoParams(reaction_time_s=-1)
    with pytest.raises(IsoConfigError, match="robot_speed_full_mps"):
        IsoParams(robot_speed_full_mps=0)


@settings(max_examples=400, deadline=None)
@given(d=st.floats(0, 6), v_meas=st.floats(0, 3), inflight=st.floats(0, 1), vh=st.one_of(st.none(), st.floats(0, 3)),
       covered=st.booleans(), t_r=st.floats(0.0, 1.0), t_s=st.floats(0.0, 1.0), s_s=st.floats(0.0, 1.0),
       v_full=st.floats(0.1, 3.0), scales=st.booleans())
# v_full * (v / v_full) rounded above v here: S_p exceeded d by 3e-17 m (found by CI)
@example(d=0.1875, v_meas=0.0, inflight=0.0, vh=0.0, covered=False, t_r=0.25, t_s=0.0, s_s=0.458984375,
         v_full=2.453125, scales=False)
def test_override_is_admissible_and_largest(d, v_meas, inflight, vh, covered, t_r, t_s, s_s, v_full, scales):
    p = IsoParams(reaction_time_s=t_r, stop_time_s=t_s, stop_distance_m=s_s, robot_speed_full_mps=v_full,
                  stop_time_scales=scales)
    frac, sp = iso_override(d, p, robot_speed_measured_mps=v_meas, inflight_fraction=inflight, human_speed_mps=vh,
                            reaction_covered=covered)
    assert 0.0 <= frac <= 1.0

    def sp_at(f):
        v = max(v_meas, v_full * max(f, inflight))
        return protective_separation_m(v, p, human_speed_mps=vh, reaction_covered=covered,
                                       robot_speed_predicted_mps=v_meas)

    if frac > 0:
        assert sp_at(frac) <= d, "the separation is at least S_p at the commanded speed"
        assert sp == pytest.approx(sp_at(frac))
    else:
        assert sp_at(0.0) > d, "stop only when even the slowest admissible speed needs more"

    if frac < 1.0:
        # the largest: a bit more speed would need more than the separation
        assert sp_at(min(1.0, frac + 1e-6)) > d

"""The paper's speed law: continuity, clamping, bounds, Fig. 2's three modes, validation."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from cellguard.core.speed_law import LasotaParams, LawConfigError, lasota_alpha, lasota_override_percent

D_STOP, D_SLOW = 0.06, 0.15


def test_defaults_are_the_papers():
    p = LasotaParams()
    assert (p.d_stop_m, p.d_slow_m, p.gamma) == (D_STOP, D_SLOW, 1.0)
    assert p.beta_effective == pytest.approx(1 / (D_SLOW - D_STOP))


def test_regions():
    p = LasotaParams()
    assert lasota_override_percent(0.0, p) == 0.0
    assert lasota_override_percent(0.059, p) == 0.0
    assert lasota_override_percent(D_STOP, p) == pytest.approx(0.0)
    assert lasota_override_percent(0.105, p) == pytest.approx(50.0)
    assert lasota_override_percent(D_SLOW, p) == pytest.approx(100.0)
    assert lasota_override_percent(0.5, p) == 100.0


def test_nan_and_negative_distance_stop():
    p = LasotaParams()
    assert lasota_override_percent(math.nan, p) == 0.0
    assert lasota_override_percent(-0.01, p) == 0.0


@pytest.mark.parametrize("gamma", [0.3, 1.0, 3.0])
def test_three_modes_of_fig2_are_continuous_and_monotonic(gamma):
    """gamma < 1: fast drop after d_slow, gentle near d_stop; gamma > 1 the opposite; 1 linear."""
    p = LasotaParams(gamma=gamma)
    d = np.linspace(0.0, 0.3, 3001)
    o = np.array([lasota_override_percent(x, p) for x in d])
    assert np.all(np.diff(o) >= -1e-9), "override never falls as the person moves away"
    step = d[1] - d[0]
    # Hoelder continuity: no step larger than the curve's own steepest rise (no jump).
    bound = 100 * max(gamma, 1.0) * (step / (D_SLOW - D_STOP)) ** min(gamma, 1.0) + 1e-9
    assert np.max(np.abs(np.diff(o))) <= bound, "no jump anywhere (continuous)"
    for eps in (1e-4, 1e-6, 1e-9):
        assert lasota_override_percent(D_STOP + eps, p) <= 100 * (eps / (D_SLOW - D_STOP)) ** gamma + 1e-9
        assert lasota_override_percent(D_SLOW - eps, p) >= 100 - 100 * gamma * eps / (D_SLOW - D_STOP) * 10
    mid = lasota_override_percent((D_STOP + D_SLOW) / 2, p)
    expected = 100 * 0.5 ** gamma
    assert mid == pytest.approx(expected)


def test_mode_shapes_differ_as_in_fig2():
    mid = (D_STOP + D_SLOW) / 2
    slow_then_fast = lasota_override_percent(mid, LasotaParams(gamma=0.3))   # reduce slowly first
    balanced = lasota_override_percent(mid, LasotaParams(gamma=1.0))
    fast_then_slow = lasota_override_percent(mid, LasotaParams(gamma=3.0))   # reduce quickly first
    assert slow_then_fast > balanced > fast_then_slow


@settings(max_examples=300, deadline=None)
@given(d=st.floats(allow_nan=True, allow_infinity=True), gamma=st.floats(0.1, 5.0))
def test_override_always_within_bounds(d, gamma):
    o = lasota_override_percent(d, LasotaParams(gamma=gamma))
    assert 0.0 <= o <= 100.0
    if not d >= D_STOP:
        assert o == 0.0


def test_validation_refuses_discontinuous_or_out_of_range():
    with pytest.raises(LawConfigError, match="d_slow_m"):
        LasotaParams(d_stop_m=0.2, d_slow_m=0.1)
    with pytest.raises(LawConfigError, match="jump"):
        LasotaParams(beta=5.0)        # alpha(d_slow) = 0.55: speed jumps at d_slow
    with pytest.raises(LawConfigError, match="above 100"):
        LasotaParams(beta=50.0)       # alpha < 0 before d_slow: override > 100 %
    with pytest.raises(LawConfigError, match="gamma"):
        LasotaParams(gamma=0.0)
    p = LasotaParams(beta=5.0, allow_discontinuous=True)
    assert lasota_override_percent(0.149, p) == pytest.approx(100 * 5.0 * 0.089)


def test_clamped_even_when_discontinuity_allowed():
    p = LasotaParams(beta=50.0, allow_discontinuous=True)
    assert all(0 <= lasota_override_percent(d, p) <= 100 for d in np.linspace(0, 0.3, 301))

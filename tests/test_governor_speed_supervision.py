"""Speed supervision from the joints (SafeMove's tool-speed supervision, on the PC side): the
robot's fastest point must not move faster than the overrides the governor commanded allow,
plus a tolerance, once the controller has had the time to act on them; otherwise a stop and a
latched ``override_not_applied``. Simulated time, no bus, synthetic robot states: the base
joint turning at a constant rate, so the fastest point's speed is exactly known."""

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellguard.runtime.config import ConfigError
from cellguard.runtime.messages import Stamper
from cellguard.core.robot_model import load_robot_model
from cellguard.v1 import messages_pb2 as pb
from cellguard_governor.governor import Governor, _InForceMax
from cellguard_governor.settings import GovernorSettings

T0 = 1_700_000_000_000_000_000
MS = 1_000_000
POSE = np.array([-2.8, 1.2, -0.5, 0.0, 0.6, 0.0])   # arm reaching out; joint 1 from near its lower limit
PERIOD_MS = 8.0
D_FULL, D_HALF = 1.0, 0.105       # lasota: 100 % and 50 %
# lasota with the robot model (look-ahead on, horizon 0: the law on the measured separation)
SETTINGS = dict(lookahead=True, lookahead_method="bound", lookahead_horizon_s=0.0)


@pytest.fixture(scope="module")
def model():
    return load_robot_model()


class Cell:
    """One 8 ms joint sample and one separation per cycle. The robot's base joint turns at
    ``omega`` rad/s (set it any time); ``delay_ms(k)`` is sample k's arrival delay at the gateway
    (its stamp is the arrival), 0 by default."""

    def __init__(self, model, *, delay_ms=None, **kw):
        self.gov = Governor(GovernorSettings(**{**SETTINGS, **kw}), model=model)
        self.motion = self.gov.motion
        self.q = POSE.copy()
        self.omega = 0.0
        self.d = D_FULL
        self.k = 0
        self.delay_ms = delay_ms or (lambda k: 0.0)
        self.last_stamp = 0
        self.last_q = None
        self.sep_st, self.rs_st = Stamper("distance"), Stamper("joints")
        self.stops = []           # (t_s, command) of every fault stop

    def speed_mps(self, omega: float) -> float:
        return self.motion.max_surface_speed_mps(self.q, [omega, 0, 0, 0, 0, 0])

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds * 1000 / PERIOD_MS))):
            self.cycle()

    def cycle(self) -> None:
        k, self.k = self.k, self.k + 1
        sent = T0 + int(k * PERIOD_MS * MS)
        self.q = self.q + np.array([self.omega * PERIOD_MS / 1000, 0, 0, 0, 0, 0])
        stamp = max(sent + int(self.delay_ms(k) * MS), self.last_stamp + MS // 10)   # arrival order kept
        qd = np.zeros(6) if self.last_q is None else (self.q - self.last_q) / ((stamp - self.last_stamp) * 1e-9)
        self.last_stamp, self.last_q = stamp, self.q
        now = stamp + MS // 2
        rs = pb.RobotState(positions_rad=self.q.tolist(), velocities_rad_s=qd.tolist(), joints_stamp_ns=stamp)
        self.rs_st.stamp(rs, now - MS // 4)
        self._take(self.gov.on_robot_state(rs, now), now)
        sep = pb.Separation(valid=True, distance_m=self.d, trigger=pb.Separation.HUMAN, human_stamp_ns=now - MS)
        self.sep_st.stamp(sep, now - MS // 4)
        self._take(self.gov.on_separation(sep, now), now)

    def _take(self, cmd, now) -> None:
        if cmd is not None and cmd.state == "FAULT":
            self.stops.append(((now - T0) * 1e-9, cmd))

    @property
    def t_s(self) -> float:
        return self.k * PERIOD_MS / 1000


def omega_for(cell: Cell, speed_mps: float) -> float:
    return speed_mps / cell.speed_mps(1.0)


def test_faster_than_the_commanded_override_allows_stops_and_latches(model) -> None:
    cell = Cell(model)
    cell.run(1.2)                                  # 100 % commanded, robot at rest
    assert cell.gov.state == "RUN" and not cell.stops
    cell.d = D_HALF                                # 50 %: allowed 1.5 x 0.5 + 0.2 = 0.95 m/s
    cell.omega = omega_for(cell, 1.3)              # ... but the robot keeps going at 1.3 m/s
    t_decrease = cell.t_s
    cell.run(1.4)
    assert cell.stops, "no fault for a robot at 1.3 m/s with 50 % commanded"
    t_fault, cmd = cell.stops[0]
    assert cmd.fault == "override_not_applied" and cmd.latched
    assert cmd.mode == pb.SpeedCommand.STOP and cmd.override_percent == 0.0
    assert cmd.trigger == pb.Separation.ROBOT      # from the robot state, at once
    assert "1.30 m/s" in cmd.reason and "0.95 m/s" in cmd.reason and "50.0 %" in cmd.reason, cmd.reason
    s = cell.gov.settings
    # judged once the window's first sample is a grace past the decrease, confirmed 50 ms later
    earliest = t_decrease + s.speed_grace + s.speed_window_s + s.speed_confirm_s
    assert earliest <= t_fault <= earliest + 0.02, (t_fault, earliest)
    assert cell.gov.counters["speed_violations"] >= 1 and cell.gov.counters["fault_override_not_applied"] >= 1
    # latched: far away again and the robot at rest, the governor stays in FAULT until a reset
    cell.omega, cell.d = 0.0, D_FULL
    cell.run(0.3)
    assert cell.gov.state == "FAULT" and cell.gov.latched
    assert cell.gov.request_reset(cell.last_stamp + MS).accepted


def test_the_same_speed_within_the_grace_after_a_decrease_is_no_fault(model) -> None:
    cell = Cell(model)
    cell.run(1.2)
    cell.d = D_HALF
    cell.omega = omega_for(cell, 1.3)
    grace = cell.gov.settings.speed_grace
    cell.run(grace + 0.1 - 0.02)                   # up to just before the grace has passed
    assert not cell.stops, cell.stops[0][1].reason
    assert cell.gov.state == "SLOW" and cell.gov.speed_mps == pytest.approx(1.3, abs=0.01)
    assert cell.gov.speed_allowed_mps == pytest.approx(1.7)   # 100 % still in force


def test_a_robot_slowing_down_as_commanded_is_no_fault(model) -> None:
    """100 % -> 50 %: the robot follows after 0.5 s (reaction) along 250 %/s (braking)."""
    cell = Cell(model)
    full = omega_for(cell, 1.3)
    cell.run(1.2)
    cell.omega = full
    cell.run(0.3)
    cell.d = D_HALF
    cell.run(0.5)
    for _ in range(int(0.2 / 0.008)):             # 100 % -> 50 % in 0.2 s
        cell.omega = max(0.5 * full, cell.omega - full * 2.5 * 0.008)
        cell.cycle()
    cell.run(0.8)
    assert not cell.stops, cell.stops[0][1].reason
    assert cell.gov.speed_allowed_mps == pytest.approx(0.95)
    assert cell.gov.speed_mps == pytest.approx(0.65, abs=0.01)


def test_a_robot_creeping_after_a_stop_faults(model) -> None:
    """Stopped (separation below d_stop): after the grace only the tolerance is allowed."""
    cell = Cell(model)
    cell.run(1.2)
    cell.d = 0.02
    cell.omega = omega_for(cell, 0.3)
    cell.run(1.2)
    assert cell.stops and cell.stops[0][1].fault == "override_not_applied"
    assert "0.20 m/s" in cell.stops[0][1].reason


def test_jittered_arrival_at_a_legal_speed_is_no_fault(model) -> None:
    """Samples reach the gateway 0-6 ms late, one in 25 by 20 ms: the speed from consecutive
    samples (the robot state's own velocity) is far beyond the limit, the windowed one is not."""
    rng = random.Random(7)
    delays = [20.0 if rng.random() < 0.04 else rng.uniform(0.0, 6.0) for _ in range(1000)]
    cell = Cell(model, delay_ms=lambda k: delays[k])
    cell.run(1.0)
    cell.omega = omega_for(cell, 1.4)              # 100 %: allowed 1.7 m/s
    pair_speeds = []
    prev = (cell.last_stamp, cell.q)
    for _ in range(int(2.4 / 0.008)):
        cell.cycle()
        pair_speeds.append(cell.motion.max_surface_speed_mps(cell.q, (cell.q - prev[1]) / ((cell.last_stamp - prev[0]) * 1e-9)))
        prev = (cell.last_stamp, cell.q)
    assert max(pair_speeds) > 3.0                  # one pair of samples would fake a violation
    assert not cell.stops, cell.stops[0][1].reason
    assert cell.gov.counters["speed_checks"] > 250
    assert cell.gov.counters["speed_peak_mm_s"] < 1700


def stalls(period_s: float, stall_ms: float):
    """Arrival delays of a link that stalls for ``stall_ms`` every ``period_s`` (the backlog
    then arrives in one burst, in order) and is otherwise 0-2 ms late."""
    rng = random.Random(11)
    every = int(period_s * 1000 / PERIOD_MS)
    return [stall_ms - (k % every) * PERIOD_MS if k % every * PERIOD_MS < stall_ms else rng.uniform(0.0, 2.0)
            for k in range(2000)]


def test_stalls_of_the_joint_link_at_full_speed_are_no_fault(model) -> None:
    """Every 0.3 s the link stalls for 60 ms; at 1.4 m/s (100 %: 1.7 allowed) a reference taken
    inside the burst inflates the windowed speed by up to (W + D) / W for a check or two (1.9
    m/s): the confirmation keeps that from passing for a violation; without it, it does."""
    for confirm_s in (0.05, 0.0):
        delays = stalls(0.3, 60.0)
        cell = Cell(model, delay_ms=lambda k: delays[k], speed_confirm_s=confirm_s)
        cell.run(1.0)
        cell.omega = omega_for(cell, 1.4)
        cell.run(2.3)
        assert cell.gov.counters["speed_checks"] > 250
        assert cell.gov.counters["speed_peak_mm_s"] > 1700      # the inflated checks were there
        if confirm_s:
            assert not cell.stops, cell.stops[0][1].reason
        else:
            assert cell.stops and cell.stops[0][1].fault == "override_not_applied"


def test_before_the_first_command_and_its_grace_nothing_is_judged(model) -> None:
    """The robot may still move when the governor starts (the start-up stop travels)."""
    cell = Cell(model)
    cell.d = 0.02                                  # stop from the first command on
    cell.omega = omega_for(cell, 1.3)
    grace = cell.gov.settings.speed_grace
    cell.run(grace + 0.1 - 0.02)
    assert not cell.stops and cell.gov.state == "STOP"
    cell.run(0.15)
    assert cell.stops and cell.stops[0][1].fault == "override_not_applied"


def test_speed_supervision_off_says_so_in_health(model) -> None:
    gov = Governor(GovernorSettings())             # lasota without look-ahead: no robot model
    assert "speed supervision off: law lasota without look-ahead has no robot model" in gov.health_reason
    gov = Governor(GovernorSettings(**SETTINGS, speed_supervision=False), model=model)
    assert "speed supervision off (speed_supervision false)" in gov.health_reason
    cell = Cell(model, speed_supervision=False)
    cell.run(1.2)
    cell.d, cell.omega = D_HALF, omega_for(cell, 1.3)
    cell.run(1.4)
    assert not cell.stops and "speed_checks" not in cell.gov.counters
    gov = Governor(GovernorSettings(law="iso15066"), model=model)
    assert "speed supervision" not in gov.health_reason


@pytest.mark.parametrize("kw, word", [
    (dict(speed_window_s=0.01), "speed_window_s"),
    (dict(speed_tolerance_mps=-0.1), "speed_tolerance_mps"),
    (dict(speed_tolerance_mps=math.nan), "speed_tolerance_mps"),
    (dict(speed_grace_s=0.5), "speed_grace_s"),
])
def test_bad_speed_supervision_settings_are_refused(kw, word) -> None:
    with pytest.raises(ConfigError, match=word):
        GovernorSettings(**kw)


def test_grace_default_is_transport_reaction_and_braking() -> None:
    s = GovernorSettings(transport_latency_s=0.05, controller_reaction_s=0.5, stop_time_s=0.4)
    assert s.speed_grace == pytest.approx(0.95)
    assert GovernorSettings(speed_grace_s=1.5).speed_grace == 1.5


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 50), st.floats(0, 100), st.integers(0, 60)), min_size=1, max_size=60))
def test_in_force_max_is_the_largest_override_in_force_since(steps) -> None:
    """_InForceMax against brute force: the command in force at ``since`` (the newest at or
    before it) and every later one; queries move forward in time, as the supervision's do."""
    m = _InForceMax()
    cmds = []
    t = since = 0
    for dt, value, dq in steps:
        t += dt
        m.add(t, value)
        cmds.append((t, value))
        since = max(since, t - dq)
        before = [v for tc, v in cmds if tc <= since]
        want = max([v for tc, v in cmds if tc > since] + before[-1:])
        assert m.max_since(since) == want

"""The emulator behaves as the controller does (issue 18, emulator fidelity): StopMove braking
by the robot's stopping data, SpeedRefresh's jittered reaction, the RAPID task's real send
timing, program blends (zones), the FlexPendant override and the program stopping and
starting. Pure logic in simulated time first, then the loopback emulator."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from cellguard.runtime import wire
from cellguard_emulator import IRB120, Emulator, EmulatorConfig, EmulatorState, PickPlaceTrajectory, RobotDynamics
from cellguard_emulator.braking import (
    DEFAULT_LATENCY_S,
    HaltKind,
    StoppingData,
    default_stopping_data,
    load_stopping_data,
)
from cellguard_emulator.dynamics import DynamicsConfig
from cellguard_emulator.rapid_task import RapidLogic, SendTiming, SendTimingConfig, ServerTiming
from test_emulator import Client, _wait

AXIS1_DEG_S = float(np.degrees(IRB120.max_speed_rad_s[0]))


# ----------------------------------------------------------------- StopMove braking


def _one_joint_trajectory() -> PickPlaceTrajectory:
    """Axis 1 only, a long swing at the joint's full speed: the braking test's axis."""
    return PickPlaceTrajectory([(-2.5, 0, 0, 0, 0.5, 0), (2.5, 0, 0, 0, 0.5, 0)], program_speed_fraction=1.0,
                               dwell_at=frozenset(), zones=False)


def _stop_from(speed_percent: float, *, halt=HaltKind.QUICK, stopping=None, dt_s: float = 0.0005,
               program_rate_percent_per_s: float = 1e6):
    """Run axis 1 at ``speed_percent`` of its maximum speed, StopMove, and measure the stop:
    (time to rest s, axis-1 travel deg)."""
    tr = _one_joint_trajectory()
    dyn = RobotDynamics(tr, DynamicsConfig(reaction_delay_s=0.0, reaction_jitter_s=0.0,
                                           override_rate_percent_per_s=program_rate_percent_per_s,
                                           stopping=stopping, halt=halt), 0.0)
    dyn.speed_refresh(0.0, speed_percent)
    dyn.start(0.0)
    # the quintic peaks at mid-segment: stop so that the braking is centred there, where axis 1
    # runs at speed_percent of its max (the table gives the stop at the speed it began with)
    table = stopping or default_stopping_data(AXIS1_DEG_S)
    travel_tau_s = table.stop_distance_at(speed_percent / 100) / AXIS1_DEG_S / (speed_percent / 100)
    mid_tau = tr._segments[0].duration_s / 2 - travel_tau_s / 2
    t = 0.0
    while dyn.tau_s < mid_tau:
        t += dt_s
        dyn.step(t)
    q0 = float(np.degrees(dyn.joints_rad()[0]))
    v_rel = abs(dyn.joint_velocities_rad_s()[0]) / IRB120.max_speed_rad_s[0]
    assert v_rel == pytest.approx(speed_percent / 100, abs=0.05)
    t_stop = t
    dyn.stop(t_stop)
    while dyn.path_speed_fraction > 0:
        t += dt_s
        dyn.step(t)
    return t - t_stop, float(np.degrees(dyn.joints_rad()[0])) - q0, v_rel


def test_braking_follows_the_stopping_table_and_grows_with_speed() -> None:
    data = default_stopping_data(AXIS1_DEG_S)
    times, dists = [], []
    for pct in (25.0, 50.0, 75.0, 100.0):
        t_s, d_deg, v_rel = _stop_from(pct)
        # the measured stop equals the table at the speed the joint actually had
        assert t_s == pytest.approx(data.stop_time_at(v_rel), abs=0.001)
        assert d_deg == pytest.approx(data.stop_distance_at(v_rel), rel=0.02)
        times.append(t_s)
        dists.append(d_deg)
    assert all(np.diff(times) > 0) and all(np.diff(dists) > 0)
    # distance grows faster than speed (latency plus braking): not one fixed stop time
    assert dists[-1] / dists[0] > 4.0 * 1.05
    # and the stop has a latency: the robot keeps its speed for it
    assert times[0] > DEFAULT_LATENCY_S


def test_braking_follows_a_site_table(tmp_path) -> None:
    """A site's own figures (e.g. its product specification's category-1 table): the stop
    takes the tabled time and distance at each speed."""
    path = tmp_path / "stop.json"
    rows = [[33, 0.15, 12.0], [66, 0.25, 36.0], [100, 0.35, 75.0]]
    path.write_text(json.dumps({"source": "test table", "axis_speed_deg_s": AXIS1_DEG_S, "rows": rows}))
    table = load_stopping_data(path)
    for pct, t_ref, d_ref in rows:
        t_s, d_deg, v_rel = _stop_from(pct, stopping=table)
        assert t_s == pytest.approx(table.stop_time_at(v_rel), abs=0.001)
        # the path's own speed changes a little over a 0.35 s stop: within 4 %
        assert d_deg == pytest.approx(table.stop_distance_at(v_rel), rel=0.04)
        assert t_s == pytest.approx(t_ref, rel=0.08) and d_deg == pytest.approx(d_ref, rel=0.1)


def test_stopping_table_rejects_figures_that_are_no_stop(tmp_path) -> None:
    with pytest.raises(ValueError, match="not a stop"):
        StoppingData((100.0,), (0.1,), (100.0,), AXIS1_DEG_S)  # further than at full speed for 0.1 s
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="expected"):
        load_stopping_data(tmp_path / "bad.json")


def test_stopmove_without_quick_brakes_longer() -> None:
    """RobotWare 7 (CgSpeedHalt_RW7.sys, no \\Quick): a normal program stop, at the program's
    deceleration; RW 6's \\Quick brakes per the stopping data."""
    quick_s, quick_deg, _ = _stop_from(100.0, program_rate_percent_per_s=250.0)
    path_s, path_deg, _ = _stop_from(100.0, halt=HaltKind.PATH, program_rate_percent_per_s=250.0)
    assert path_s > quick_s and path_deg > quick_deg


def test_legacy_fixed_rate_still_available() -> None:
    dyn = RobotDynamics(_one_joint_trajectory(), DynamicsConfig(0.0, reaction_jitter_s=0.0,
                        override_rate_percent_per_s=1e6, stop_rate_percent_per_s=1000.0), 0.0)
    dyn.speed_refresh(0.0, 100.0)
    dyn.start(0.0)
    dyn.step(0.5)
    dyn.stop(0.5)
    dyn.step(0.55)
    assert dyn.path_speed_fraction == pytest.approx(0.5)  # 1000 %/s at once, no latency


# ----------------------------------------------------------------- program blends (zones)


def _speed_profile(tr: PickPlaceTrajectory, step_s: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    taus = np.arange(0.0, tr.period_s, step_s)
    return taus, np.array([np.max(np.abs(tr.velocity_rad_per_tau(t))) for t in taus])


def _at_waypoint(tr: PickPlaceTrajectory, index: int) -> tuple[float, float]:
    """(start of the move out of waypoint ``index``, end of the move into it): equal at a fine
    point, the blend between them at a zone."""
    moves = [s for s in tr._segments if np.any(s.dq_rad)]
    before = moves[index - 1]
    return moves[index].start_tau_s, before.start_tau_s + before.duration_s


def test_zones_keep_the_robot_moving_through_the_approach_points() -> None:
    zoned, fine = PickPlaceTrajectory(), PickPlaceTrajectory(zones=False)
    assert zoned.zone_at == {1, 3, 4, 6} and fine.zone_at == frozenset()
    for tr, expect_stop in ((fine, True), (zoned, False)):
        taus, speed = _speed_profile(tr)
        for index in (1, 3, 4, 6):
            t0, t1 = _at_waypoint(tr, index)
            if expect_stop:
                assert t1 == pytest.approx(t0)
                assert np.max(np.abs(tr.velocity_rad_per_tau(t0))) < 1e-9  # a fine point: at rest
            else:
                assert t1 - t0 > 0.05  # the moves overlap ...
                blend = np.arange(t0, t1, 0.001)
                slowest = min(np.max(np.abs(tr.velocity_rad_per_tau(t))) for t in blend)
                assert slowest > 0.1, (index, slowest)  # ... and the corner is cut at speed
    # the fine points (home, pick, place) still stop the robot
    taus, speed = _speed_profile(zoned)
    for index in (2, 5):
        t0, t1 = _at_waypoint(zoned, index)
        assert t0 > t1  # a dwell between the moves
        assert np.max(np.abs(zoned.velocity_rad_per_tau(0.5 * (t0 + t1)))) == 0.0
    assert np.max(np.abs(zoned.velocity_rad_per_tau(0.0))) == 0.0  # home
    # the corner is cut (the path misses the zone point) and the cycle is shorter
    assert zoned.period_s < fine.period_s
    q_fine = fine.position_rad(_at_waypoint(fine, 3)[0])
    gap = min(np.linalg.norm(zoned.position_rad(t) - q_fine) for t in np.arange(0, zoned.period_s, 0.002))
    assert gap > 1e-3  # a fine trajectory passes through it (gap 0)


@pytest.mark.parametrize("fraction", [0.5, 1.0])
def test_zoned_trajectory_stays_within_joint_limits_and_speeds(fraction: float) -> None:
    tr = PickPlaceTrajectory(program_speed_fraction=fraction)
    taus = np.arange(0.0, tr.period_s, 0.002)
    for t in taus:
        assert IRB120.contains(tr.position_rad(t), tol_rad=1e-6)
        assert (np.abs(tr.velocity_rad_per_tau(t)) <= IRB120.max_speed_rad_s + 1e-9).all()
    # the loop closes: position continuous across the period
    assert np.allclose(tr.position_rad(tr.period_s - 1e-9), tr.position_rad(0.0), atol=1e-6)


# ----------------------------------------------------------------- the task's send period and jitter


def _joint_send_times(mode: SendTiming, duration_s: float = 4.0, seed: int = 0, **timing_kw) -> np.ndarray:
    """Simulated time: the loop runs when ServerTiming says, a frame goes when it is due."""
    timing = ServerTiming(RapidLogic.V2, 0.0, uptime_s=0.0, joint_period_s=0.008,
                          send_timing=SendTimingConfig(mode=mode, seed=seed, **timing_kw))
    timing.on_accept(0.0)
    t, sends = 0.0, []
    while t < duration_s:
        t = timing.wake_s(t)
        if timing.joint_due(t):
            sends.append(t)
        else:
            t += 1e-6
    return np.array(sends)


def test_rapid_send_timing_has_the_loops_jitter_around_an_8_ms_period() -> None:
    sends = _joint_send_times(SendTiming.RAPID)
    periods = np.diff(sends)
    assert len(sends) == pytest.approx(4.0 / 0.008, abs=3)  # the schedule keeps its phase
    assert periods.mean() == pytest.approx(0.008, abs=2e-5)
    assert periods.std() > 0.0005  # not a perfect 8 ms ...
    assert np.mean(np.abs(periods - 0.008) > 0.0001) > 0.5  # ... most periods are off it
    # a frame goes out at the first turn of the loop that finds it due: late by at most one
    # turn (2 ms wait, 1 ms resolution, loop time, a preemption), never early by more
    turn_max_s = 0.002 + 0.0006
    assert periods.min() > 0.008 - turn_max_s and periods.max() < 0.008 + turn_max_s
    # with the motion task holding the interpreter now and then (off by default), later still
    held = np.diff(_joint_send_times(SendTiming.RAPID, preempt_probability=0.05, preempt_max_s=0.004))
    assert held.max() > 0.008 + turn_max_s and held.max() < 0.008 + turn_max_s + 0.004
    assert held.mean() == pytest.approx(0.008, abs=2e-5)


def test_perfect_send_timing_is_on_the_dot() -> None:
    sends = _joint_send_times(SendTiming.PERFECT)
    assert np.abs(sends - np.round(sends / 0.008) * 0.008).max() < 1e-9
    assert len(sends) == pytest.approx(4.0 / 0.008, abs=1)


def test_send_timing_config_is_validated() -> None:
    with pytest.raises(ValueError, match="send timing"):
        SendTimingConfig(loop_min_s=0.002, loop_max_s=0.001)


# ----------------------------------------------------------------- program stop/start, FlexPendant


def _record(emu, client, actions, *, duration_s: float, sample_s: float = 0.005):
    """Run ``actions`` ({t_s: callable}) over ``duration_s``; returns snapshots [(t, snap)]."""
    t0 = time.monotonic()
    pending = sorted(actions.items())
    snaps = []
    while (t := time.monotonic() - t0) < duration_s:
        while pending and t >= pending[0][0]:
            pending.pop(0)[1]()
        snaps.append((t, emu.snapshot()))
        time.sleep(sample_s)
    return t0, snaps


def _governor_replay(statuses, t0_mono: float, duration_s: float):
    """The governor (paper law, person far away: RUN 100 %) fed the emulator's own status frames,
    through the gateway's conversion, at the times they arrived. Returns what it answered."""
    from cellguard.runtime.messages import Stamper
    from cellguard_abb_gateway.main import controller_status_message
    from cellguard_governor.governor import Governor
    from cellguard_governor.settings import GovernorSettings
    from test_governor_logic import MS, PAPER, Feed

    f = Feed(Governor(GovernorSettings(**PAPER)))
    st = Stamper("abb-gateway")
    start_ns = f.t
    commands, stops, k = [], [], 0
    while (f.t - start_ns) / 1e9 < duration_s:
        commands.append(f.sep(1.0))
        now_s = t0_mono + (f.t - start_ns) / 1e9
        while k < len(statuses) and statuses[k][0] <= now_s:
            msg = controller_status_message(statuses[k][1], f.t)
            st.stamp(msg, f.t - MS)
            stop = f.gov.on_controller_status(msg, f.t)
            if stop is not None:
                stops.append(stop)
            k += 1
        f.step(5)
    return commands, stops, k


def test_program_stop_and_start_from_the_pendant() -> None:
    """The operator stops the program and starts it again: the joint frames keep coming, the
    status frame says stopped then running, the robot rests and resumes no faster than
    commanded, and the governor (commanding the same 100 %) neither faults nor lets it run faster."""
    cfg = EmulatorConfig(port=0, uptime_days=1.0, reaction_delay_s=0.05, reaction_jitter_s=0.0,
                         rapid_reaction_s=0.06)
    with Emulator(cfg) as emu:
        client = Client(emu.port, override_percent=100.0, valid_for_ms=300)  # a loaded machine: no timeout stop
        try:
            assert emu.wait_for(EmulatorState.RUNNING, 2.0)
            assert _wait(lambda: emu.snapshot().path_speed_fraction == pytest.approx(1.0, abs=1e-6))
            t0, snaps = _record(emu, client, {0.3: emu.program_stop, 1.3: emu.program_start}, duration_s=2.3)
            stopped = [s for t, s in snaps if 1.0 < t < 1.3]
            assert stopped and all(s.path_speed_fraction == 0.0 and not s.program_running for s in stopped)
            assert all(s.state == EmulatorState.RUNNING for _, s in snaps)  # the speed server runs on
            assert max(s.path_speed_fraction for _, s in snaps) <= 1.0 + 1e-9
            assert snaps[-1][1].path_speed_fraction == pytest.approx(1.0, abs=1e-6)  # resumed
            # joint frames throughout the stop, at their period
            during = [t for t, _ in client.joints if t0 + 0.4 < t < t0 + 1.3]
            assert len(during) == pytest.approx(0.9 / 0.008, rel=0.2)
            states = [(t - t0, f.program_state) for t, f in client.statuses if t >= t0]
            assert any(p == wire.PROGRAM_STOPPED for t, p in states if 0.7 < t < 1.3)
            assert all(p == wire.PROGRAM_RUNNING for t, p in states if t > 1.5)
            assert all(f.applied_override_percent == 100.0 for t, f in client.statuses if t >= t0)
            commands, stops, fed = _governor_replay([(t, f) for t, f in client.statuses if t >= t0], t0, 2.3)
            assert fed > 40 and stops == []
            assert all(c.state == "RUN" and c.override_percent <= 100.0 for c in commands[5:])
            assert client.parser.error_count == 0
        finally:
            client.close()


def test_pendant_override_caps_the_commanded_one_and_what_the_status_shows() -> None:
    """The FlexPendant's override multiplies cellguard's (SpeedRefresh's): at 50 % the robot
    runs at half the commanded override. The status frame reports SpeedRefresh's value (the
    pendant's is not in the frame, proto/WIRE.md), so it still equals the commanded one and the
    governor does not fault; the pendant can only lower the speed (0-100 %)."""
    cfg = EmulatorConfig(port=0, uptime_days=1.0, reaction_delay_s=0.05, reaction_jitter_s=0.0,
                         rapid_reaction_s=0.06)
    with Emulator(cfg) as emu:
        client = Client(emu.port, override_percent=100.0, valid_for_ms=300)  # a loaded machine: no timeout stop
        try:
            assert emu.wait_for(EmulatorState.RUNNING, 2.0)
            assert _wait(lambda: emu.snapshot().path_speed_fraction == pytest.approx(1.0, abs=1e-6))
            t0, snaps = _record(emu, client, {0.1: lambda: emu.set_pendant_override(50.0)}, duration_s=1.0)
            assert snaps[-1][1].path_speed_fraction == pytest.approx(0.5, abs=1e-6)
            assert max(s.path_speed_fraction for t, s in snaps if t > 0.5) <= 0.5 + 1e-9
            emu.set_pendant_override(150.0)  # not above 100 %
            assert emu.snapshot().pendant_override_percent == 100.0
            late = [f for t, f in client.statuses if t > t0 + 0.5]
            assert late and all((f.applied_override_percent, f.commanded_override_percent) == (100.0, 100.0)
                                for f in late)
            _, stops, fed = _governor_replay([(t, f) for t, f in client.statuses if t >= t0], t0, 1.0)
            assert fed > 15 and stops == []
        finally:
            client.close()


# ----------------------------------------------------------------- the controller's Nagle


@pytest.mark.skipif(not hasattr(__import__("socket"), "TCP_QUICKACK"), reason="TCP_QUICKACK is Linux only")
def test_the_controllers_nagle_is_harmless_only_with_the_pcs_quick_acks() -> None:
    """The emulator's socket keeps Nagle on, as the controller must (RAPID cannot turn it off,
    proto/WIRE.md). A client that acknowledges at once (the gateway: TCP_QUICKACK after every
    read) gets the joint frames at their 8 ms period; one that delays its ACKs gets each frame
    only when its own next speed frame (every 10 ms) carries the ACK of the one before."""
    cfg = EmulatorConfig(port=0, uptime_days=1.0, reaction_delay_s=0.05, reaction_jitter_s=0.0,
                         rapid_reaction_s=0.06)
    medians = {}
    for quick in (True, False):
        with Emulator(cfg) as emu:
            client = Client(emu.port, quickack=quick, valid_for_ms=300)
            try:
                time.sleep(2.0)
                stamps = np.array([t for t, _ in client.joints[10:]])
            finally:
                client.close()
        medians[quick] = float(np.median(np.diff(stamps)))
    assert medians[True] == pytest.approx(0.008, abs=0.0015)
    assert medians[False] > 0.0095  # paced by the PC's 10 ms frames, not the controller's 8 ms

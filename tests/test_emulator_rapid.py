"""The emulator plays the RAPID modules' timing and override handling as the controller runs
them (cellguard_emulator.rapid_task): float32 clocks that have run for days, SpeedRefresh
acting 300-500 ms late, the motion task's acknowledgement. Each test here runs the modules as
first released (``v1``) and as they are in rapid/ today (``v2``): v1 shows the defect (the
test would fail on it), v2 holds."""

from __future__ import annotations

import time

import numpy as np
import pytest

from cellguard.runtime import wire
from cellguard_emulator import Emulator, EmulatorConfig, EmulatorState, StopReason
from cellguard_emulator.rapid_task import POLL_S, RapidClock, RapidLogic, ServerTiming, rapid_num
from test_emulator import Client, _wait

DAY_S = 86400.0


# ----------------------------------------------------------------- pure logic (simulated time)


def test_rapid_num_is_single_precision() -> None:
    assert rapid_num(2.0**23 + 1) == 2.0**23 + 1
    assert rapid_num(2.0**24 + 1) == 2.0**24  # num is exact only to 2^23
    at_12_days = 12 * DAY_S
    assert rapid_num(at_12_days + 0.05) - rapid_num(at_12_days) == 0.0625  # one step = 62.5 ms


def test_clock_reads_whole_milliseconds_and_restarts() -> None:
    clock = RapidClock(10.0)
    assert clock.read(10.0123) == rapid_num(0.012)
    clock.restart(20.0)
    assert clock.read(20.0009) == 0.0
    assert RapidClock(0.0, preload_s=12 * DAY_S).read(0.02) == rapid_num(12 * DAY_S)  # 20 ms lost


def _stop_delay_s(logic: RapidLogic, uptime_days: float, valid_for_ms: int = 50) -> float:
    """Frames every 10 ms for 2 s, then none; the loop polls every 2 ms. Returns the time
    from the last frame to the stop the loop detects."""
    timing = ServerTiming(logic, 0.0, uptime_s=uptime_days * DAY_S, joint_period_s=0.008)
    timing.on_accept(0.0)
    t, last_frame_s = 0.0, 0.0
    while t < 10.0:
        t = round(t + POLL_S, 6)
        if t <= 2.0 and abs(t / 0.01 - round(t / 0.01)) < 1e-6:
            timing.frame_valid(t, valid_for_ms)
            last_frame_s = t
        elif timing.expired(t):
            assert t > 2.0, f"false stop at {t:.3f} s while frames arrive every 10 ms"
            return t - last_frame_s
    raise AssertionError("no stop in 8 s")


@pytest.mark.parametrize("uptime_days", [0.0, 1.0, 12.0, 30.0, 45.0])
def test_v2_holds_the_50_ms_stop_at_any_uptime(uptime_days: float) -> None:
    # deadline 50 ms + 1 ms clock resolution + one 2 ms poll
    assert 0.050 < _stop_delay_s(RapidLogic.V2, uptime_days) <= 0.050 + 0.001 + POLL_S + 1e-9


def test_v1_holds_it_after_a_fresh_start_only() -> None:
    assert _stop_delay_s(RapidLogic.V1, 0.0) <= 0.050 + 0.001 + POLL_S + 1e-9
    # after 12 days a num steps by 62.5 ms: the stop comes 1-3 steps late
    assert _stop_delay_s(RapidLogic.V1, 12.0) > 0.0625
    # after 30 days (steps of 125 ms) now + 0.05 rounds to now: false stops while frames flow
    with pytest.raises(AssertionError, match="false stop"):
        _stop_delay_s(RapidLogic.V1, 30.0)


def _joint_sends(logic: RapidLogic, uptime_days: float) -> int:
    timing = ServerTiming(logic, 0.0, uptime_s=uptime_days * DAY_S, joint_period_s=0.008)
    timing.on_accept(0.0)
    rng = np.random.default_rng(1)
    t, sends = 0.0, 0
    while t < 2.0:
        t += POLL_S + rng.uniform(0.0, 0.0005)  # WaitTime 2 ms plus the task's own time
        sends += timing.joint_due(t)
    return sends


def test_joint_period_kept_at_any_uptime() -> None:
    assert _joint_sends(RapidLogic.V2, 0.0) == pytest.approx(250, abs=2)  # 8 ms over 2 s
    assert _joint_sends(RapidLogic.V2, 12.0) == pytest.approx(250, abs=2)
    assert _joint_sends(RapidLogic.V1, 0.0) == pytest.approx(250, abs=2)
    # v1 at 12 days: next + 0.008 rounds to next, a frame goes out at every poll
    assert _joint_sends(RapidLogic.V1, 12.0) > 800


# ----------------------------------------------------------------- loopback emulator


def _config(logic: RapidLogic, **kw) -> EmulatorConfig:
    base = dict(port=0, rapid_logic=logic, override_rate_percent_per_s=1000.0, stop_rate_percent_per_s=2000.0)
    base.update(kw)
    return EmulatorConfig(**base)


@pytest.mark.parametrize("logic", [RapidLogic.V1, RapidLogic.V2], ids=str)
def test_stop_after_12_days_uptime(logic: RapidLogic) -> None:
    cfg = _config(logic, uptime_days=12.0, reaction_delay_s=0.05, reaction_jitter_s=0.0, rapid_reaction_s=0.06)
    with Emulator(cfg) as emu:
        client = Client(emu.port, override_percent=100.0)
        try:
            assert emu.wait_for(EmulatorState.RUNNING, 2.0)
            time.sleep(0.3)
            assert emu.state == EmulatorState.RUNNING  # no false stop while frames flow
            client.sending = False
            assert emu.wait_for(EmulatorState.STOPPED, 1.0)
            snap = emu.snapshot()
            stop = emu.transitions()[-1]
            assert stop.reason == StopReason.TIMEOUT
            late_s = stop.stamp_s - snap.last_valid_frame_s
            if logic == RapidLogic.V2:
                assert late_s <= 0.050 + 0.010  # valid_for_ms + clock, poll and scheduling
            else:
                assert late_s > 0.0625  # the released module: at least one 62.5 ms step late
        finally:
            client.close()


def _max_speed_after_resume(logic: RapidLogic) -> tuple[float, float]:
    """Run at 100 %, let the PC go silent (timeout stop), resume at 10 % at once. Returns the
    highest path speed fraction from the resume on, and the speed 1.5 s after it."""
    cfg = _config(logic)  # SpeedRefresh acts 300-500 ms late
    with Emulator(cfg) as emu:
        client = Client(emu.port, override_percent=100.0)
        try:
            assert emu.wait_for(EmulatorState.RUNNING, 3.0)
            assert _wait(lambda: emu.snapshot().path_speed_fraction == pytest.approx(1.0), 3.0)
            client.sending = False
            assert emu.wait_for(EmulatorState.STOPPED, 1.0)
            assert _wait(lambda: emu.snapshot().path_speed_fraction == 0.0, 0.5)  # braked (50 ms)
            client.override_percent = 10.0
            client.sending = True
            t_resume = time.monotonic()
            peak = 0.0
            while time.monotonic() - t_resume < 1.5:
                peak = max(peak, emu.snapshot().path_speed_fraction)
                time.sleep(0.003)
            snap = emu.snapshot()
            assert snap.state == EmulatorState.RUNNING
            return peak, snap.path_speed_fraction
        finally:
            client.close()


def test_v1_resumes_at_the_stale_speed() -> None:
    peak, _ = _max_speed_after_resume(RapidLogic.V1)
    assert peak > 0.5  # StartMove at once: the planner still held 100 %


def test_v2_resumes_no_faster_than_commanded() -> None:
    peak, final = _max_speed_after_resume(RapidLogic.V2)
    assert peak <= 0.10 + 1e-6
    assert final == pytest.approx(0.10, abs=1e-6)  # and it does resume


def test_v2_every_stop_orders_override_zero() -> None:
    with Emulator(_config(RapidLogic.V2, reaction_delay_s=0.05, reaction_jitter_s=0.0,
                          rapid_reaction_s=0.06)) as emu:
        client = Client(emu.port, override_percent=70.0)
        try:
            assert emu.wait_for(EmulatorState.RUNNING, 2.0)
            assert _wait(lambda: emu.snapshot().applied_override_percent == 70.0)
            client.mode = wire.MODE_STOP
            assert emu.wait_for(EmulatorState.STOPPED, 1.0)
            assert _wait(lambda: emu.snapshot().applied_override_percent == 0.0, 1.0)
            assert emu.snapshot().acknowledged_override_percent == 0.0
        finally:
            client.close()


# ----------------------------------------------------------------- lost override, missing init


@pytest.mark.parametrize("logic", [RapidLogic.V1, RapidLogic.V2], ids=str)
def test_override_changed_while_the_program_is_stopped(logic: RapidLogic) -> None:
    """IPers does not fire for a change made while the program is stopped: v1 runs on at the
    old override after the restart; v2 re-applies it (RESTART event, timer trap)."""
    cfg = _config(logic, uptime_days=1.0, reaction_delay_s=0.05, reaction_jitter_s=0.0, rapid_reaction_s=0.06)
    with Emulator(cfg) as emu:
        client = Client(emu.port, override_percent=80.0)
        try:
            assert emu.wait_for(EmulatorState.RUNNING, 2.0)
            assert _wait(lambda: emu.snapshot().applied_override_percent == 80.0)
            emu.program_stop()
            assert _wait(lambda: emu.snapshot().path_speed_fraction == 0.0, 0.5)
            client.override_percent = 20.0  # the PC slows the robot while the program is stopped
            time.sleep(0.2)
            emu.program_start()
            time.sleep(0.4)
            snap = emu.snapshot()
            assert snap.state == EmulatorState.RUNNING and snap.commanded_override_percent == 20.0
            if logic == RapidLogic.V1:
                assert snap.applied_override_percent == 80.0  # the change was lost
            else:
                assert snap.applied_override_percent == 20.0
                assert snap.path_speed_fraction == pytest.approx(0.2, abs=1e-6)
        finally:
            client.close()


@pytest.mark.parametrize("logic", [RapidLogic.V1, RapidLogic.V2], ids=str)
def test_main_without_cgspeedinit(logic: RapidLogic) -> None:
    """The user's main forgot CgSpeedInit: v1 never applies an override (the robot follows
    whatever the planner had); v2 connects the interrupts from its START event routine."""
    cfg = _config(logic, uptime_days=1.0, reaction_delay_s=0.05, reaction_jitter_s=0.0,
                  rapid_reaction_s=0.06, speed_init_in_main=False)
    with Emulator(cfg) as emu:
        client = Client(emu.port, override_percent=60.0)
        try:
            assert emu.wait_for(EmulatorState.RUNNING, 2.0)
            if logic == RapidLogic.V1:
                applied = set()
                for _ in range(60):  # 0.3 s of snapshots: the planner never gets the override
                    snap = emu.snapshot()
                    applied.add(snap.applied_override_percent)
                    assert snap.acknowledged_override_percent is None
                    time.sleep(0.005)
                assert applied == {0.0}
            else:
                assert _wait(lambda: emu.snapshot().applied_override_percent == 60.0
                             and emu.snapshot().acknowledged_override_percent == 60.0, 1.0)
        finally:
            client.close()


def test_v2_without_any_speed_init_never_restarts_the_robot() -> None:
    """Neither the START event routine nor main connected the interrupts (the motion task
    never acknowledges): the speed server keeps the robot stopped."""
    cfg = _config(RapidLogic.V2, uptime_days=1.0, reaction_delay_s=0.05, reaction_jitter_s=0.0,
                  rapid_reaction_s=0.06)
    emu = Emulator(cfg)
    emu._motion.interrupts_connected = False  # as if the event routine were not configured
    emu._motion.ack_pct = None
    emu._ack_gate = type(emu._ack_gate)(time.monotonic(), uptime_s=0.0, reaction_s=0.06, ack_at_task_start=None)
    emu.start()
    client = Client(emu.port, override_percent=60.0)
    try:
        time.sleep(0.5)
        snap = emu.snapshot()
        assert snap.state == EmulatorState.STOPPED and snap.held
    finally:
        client.close()
        emu.stop()


def test_pendant_override_scales_the_speed() -> None:
    cfg = _config(RapidLogic.V2, uptime_days=1.0, reaction_delay_s=0.05, reaction_jitter_s=0.0, rapid_reaction_s=0.06)
    with Emulator(cfg) as emu:
        client = Client(emu.port, override_percent=80.0)
        try:
            assert emu.wait_for(EmulatorState.RUNNING, 2.0)
            assert _wait(lambda: emu.snapshot().path_speed_fraction == pytest.approx(0.8, abs=1e-6))
            emu.set_pendant_override(50.0)
            assert _wait(lambda: emu.snapshot().path_speed_fraction == pytest.approx(0.4, abs=1e-6))
        finally:
            client.close()


# ----------------------------------------------------------------- controller status frame


def test_v2_reports_applied_override_and_program_state() -> None:
    cfg = _config(RapidLogic.V2, uptime_days=1.0, reaction_delay_s=0.05, reaction_jitter_s=0.0, rapid_reaction_s=0.06)
    with Emulator(cfg) as emu:
        client = Client(emu.port, override_percent=35.0)
        try:
            assert emu.wait_for(EmulatorState.RUNNING, 2.0)
            time.sleep(0.3)
            joints, statuses = len(client.joints), len(client.statuses)
            assert statuses == pytest.approx(joints / wire.STATUS_EVERY_N_JOINT_FRAMES, abs=1.5)
            seqs = [f.seq for _, f in client.statuses]
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
            last = client.statuses[-1][1]
            assert (last.applied_override_percent, last.commanded_override_percent) == (35.0, 35.0)
            assert (last.program_state, last.held, last.settled) == (wire.PROGRAM_RUNNING, wire.TRI_FALSE, wire.TRI_TRUE)
            emu.program_stop()
            assert _wait(lambda: client.statuses[-1][1].program_state == wire.PROGRAM_STOPPED, 1.0)
            client.mode = wire.MODE_STOP
            assert _wait(lambda: client.statuses[-1][1].held == wire.TRI_TRUE, 1.0)
            assert client.statuses[-1][1].commanded_override_percent == 0.0  # every stop orders 0
            assert client.parser.error_count == 0
        finally:
            client.close()


def test_v1_sends_no_status() -> None:
    with Emulator(_config(RapidLogic.V1, reaction_delay_s=0.05, reaction_jitter_s=0.0)) as emu:
        client = Client(emu.port)
        try:
            assert _wait(lambda: len(client.joints) > 20, 2.0)
            assert client.statuses == []
        finally:
            client.close()

"""The governor checks the override the controller applied (its controller_status frames,
proto/WIRE.md msg_type 1311): RUN is refused (override 0, fault ``override_not_applied``,
latched) when the applied value disagrees with what the governor commanded for longer than
the controller's reaction time. Simulated time, no bus."""

import math

from cellguard.runtime.messages import Stamper
from cellguard.v1 import messages_pb2 as pb
from cellguard_governor.governor import Governor
from cellguard_governor.settings import GovernorSettings
from test_governor_logic import MS, PAPER, Feed

CS = pb.ControllerStatus


class StatusFeed(Feed):
    def __init__(self, gov):
        super().__init__(gov)
        self.cs_st = Stamper("abb-gateway")

    def status(self, applied, *, commanded=None, program=CS.PROGRAM_RUNNING, held=CS.TRI_FALSE, age_ms=1.0):
        m = CS(acknowledged=applied is not None, applied_override_percent=applied or 0.0,
               commanded_override_percent=applied if commanded is None else commanded,
               program_state=program, held=held, settled=CS.TRI_TRUE)
        self.cs_st.stamp(m, self.t - int(age_ms * MS))
        return self.gov.on_controller_status(m, self.t)


def _running(**kw) -> StatusFeed:
    f = StatusFeed(Governor(GovernorSettings(**{**PAPER, **kw})))
    for _ in range(3):
        cmd = f.sep(1.0)    # far away: 100 %
        f.status(100.0)
        f.step(10)
    assert cmd.state == "RUN" and cmd.override_percent == 100.0
    return f


def _run_for(f: StatusFeed, seconds: float, d: float, applied) -> list:
    out = []
    for _ in range(int(seconds / 0.01)):
        cmd = f.sep(d)
        stop = f.status(applied)
        out.append((cmd, stop))
        f.step(10)
    return out


def test_applied_following_the_command_runs() -> None:
    f = _running()
    for cmd, stop in _run_for(f, 1.0, 1.0, 100.0):
        assert stop is None and cmd.state == "RUN"


def test_applied_above_the_command_beyond_the_reaction_time_faults_and_latches() -> None:
    f = _running()
    d_half = 0.105  # half way through the slow zone: 50 %
    steps = _run_for(f, 0.45, d_half, 100.0)   # the controller still applies 100 %
    assert all(stop is None for _, stop in steps)   # within the reaction time: tolerated
    assert steps[-1][0].override_percent == 50.0
    steps = _run_for(f, 0.2, d_half, 100.0)
    stops = [stop for _, stop in steps if stop is not None]
    assert stops and stops[0].state == "FAULT" and stops[0].fault == "override_not_applied"
    assert stops[0].override_percent == 0.0 and stops[0].mode == pb.SpeedCommand.STOP and stops[0].latched
    # the next separation is refused too: RUN stays refused until an operator reset
    assert f.sep(1.0).state == "FAULT"


def test_applied_below_the_command_beyond_the_reaction_time_faults_too() -> None:
    """A value stuck low is a broken override path (the next slow-down would not apply either)."""
    f = _running()
    steps = _run_for(f, 0.7, 1.0, 30.0)
    assert any(stop is not None and stop.fault == "override_not_applied" for _, stop in steps)


def test_no_acknowledgement_while_running_faults() -> None:
    f = _running()
    steps = _run_for(f, 0.7, 1.0, None)
    assert any(stop is not None and "applied no override" in stop.reason for _, stop in steps)


def test_program_stopped_or_held_is_not_a_disagreement() -> None:
    f = _running()
    for _ in range(100):
        f.sep(0.105)
        assert f.status(100.0, program=CS.PROGRAM_STOPPED) is None
        f.step(10)
    for _ in range(100):
        f.sep(0.105)
        assert f.status(100.0, held=CS.TRI_TRUE) is None
        f.step(10)


def test_a_stale_controller_status_stops() -> None:
    f = _running()
    f.step(250)   # no status for 250 ms (limit 200)
    f.sep(1.0)
    cmd = f.gov.on_timer(f.t)
    assert cmd is not None and cmd.state == "FAULT" and "controller status" in cmd.reason


def test_require_controller_status() -> None:
    f = StatusFeed(Governor(GovernorSettings(**PAPER, require_controller_status=True)))
    f.sep(1.0)
    f.step(10)
    cmd = f.gov.on_timer(f.t)
    assert cmd is not None and cmd.state == "FAULT" and cmd.fault == "missing"
    # without the setting a controller that sends no status is not checked (old RAPID modules)
    g = StatusFeed(Governor(GovernorSettings(**PAPER)))
    g.sep(1.0)
    g.step(10)
    assert g.gov.on_timer(g.t) is None
    assert math.isfinite(g.sep(1.0).override_percent)


def test_a_restarted_gateway_status_stream_is_a_new_incarnation_after_it_went_stale() -> None:
    """SIGKILL of the gateway: its status stream stops (the robot stops on its age limit), the
    restarted gateway numbers from 1 again. That is taken as a new source, not a latched
    sequence fault that would keep the robot stopped until an operator reset."""
    f = _running()
    f.step(300)                                    # the old stream is silent beyond its 200 ms limit
    f.cs_st = Stamper("abb-gateway")               # the restarted gateway: sequence from 1
    stop = f.status(100.0)
    assert stop is None or stop.fault != "sequence"
    assert not f.gov.latched


def test_a_status_sequence_going_back_within_its_age_limit_still_faults() -> None:
    f = _running()
    f.cs_st.seq = 0                                # a repeat while the stream is live: a replay
    stop = f.status(100.0)
    assert stop is not None and stop.fault == "sequence" and stop.latched

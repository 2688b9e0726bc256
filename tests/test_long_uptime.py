"""A cell that runs for months: its counters and sequence numbers past 2^31 (and 2^32).

Where a number can wrap: the speed frame's ``seq`` (int32; the gateway writes one per command
and heartbeat, ~500/s: 2^31 after 49.7 days), the controller's JOINT_POSITION ``seq`` (int32,
wraps to 0 after 2^31 - 1: 198 days at 125 Hz), the MCAP per-channel ``sequence`` (uint32: 99
days of one 500 Hz stream in one file when splitting is off), and the bus headers' ``seq``
(uint64, held as Python ints; checked past 2^32 here). Nothing may stop falsely and nothing
may wrap into a refusal. Each test starts its counter just below the limit. And the whole cell
against a controller emulator started at 12 days of uptime (the RAPID timer issue).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import threading
import time

import pytest

from conftest import free_port, venv_bin
from cellguard.runtime import wire
from cellguard.runtime.bus import Received
from cellguard.runtime.messages import MessageError, Stamper, seal_speed_command
from cellguard.runtime.streams import encoding_for, key
from cellguard.tools.report import iter_recording
from cellguard.v1 import messages_pb2 as pb

TOP = wire.INT32_MAX


def test_joint_frame_sequence_wraps_without_a_refusal():
    """The controller's seq goes 2^31-2, 2^31-1, 0, 1: the joints service takes every frame."""
    from cellguard.core.robot_model import load_robot_model
    from cellguard_joints.main import JointChecker

    chain = load_robot_model(None).chain
    checker = JointChecker(chain.lower_rad, chain.upper_rad, 0.01)
    seq = TOP - 3
    for _ in range(8):
        frame = wire.JointPositionFrame.from_joints(seq, [0.0] * 6)
        sample = pb.JointSample(positions_rad=frame.joints_rad, controller_seq=frame.seq & 0xFFFFFFFF)
        checker.check(sample, source="joints/raw")        # raises MessageError on a refusal
        seq = wire.next_sequence(seq)
    assert checker.last_controller_seq == 3
    with pytest.raises(MessageError, match="went back"):   # an old frame is still refused
        checker.check(pb.JointSample(positions_rad=[0.0] * 6, controller_seq=TOP), source="joints/raw")


def test_speed_frames_cross_the_wrap_and_the_controller_keeps_running():
    """The gateway's controller link writes speed frames through seq 2^31 - 1 -> 0 to the
    controller emulator (its own sequence check): the robot keeps running; no frame is refused."""
    from cellguard_abb_gateway.controller_link import ControllerLink
    from cellguard_emulator import Emulator, EmulatorConfig, EmulatorState

    # a controller up for a day: its start-up override (0) has long been in force, so the
    # resume need not wait the reaction time (rapid_task.AckGate)
    emulator = Emulator(EmulatorConfig(port=0, resume_run_frames=5, uptime_days=1.0))
    port = emulator.start()
    connected = threading.Event()
    errors: list = []
    link = ControllerLink("127.0.0.1", port, on_frames=lambda frames, ns: None,
                          on_state=lambda state, reason: connected.set() if state == "CONNECTED" else None,
                          on_parser_error=lambda kind, message: errors.append(message))
    link.start()
    try:
        assert connected.wait(5)
        with link._write_lock:
            link.speed_seq = TOP - 40          # the link has written 2^31 - 40 frames
        written = []
        for _ in range(80):                    # 40 before the wrap, 40 after it
            written.append(link.write_speed(60.0, wire.MODE_RUN, 50))
            time.sleep(0.004)
        assert emulator.wait_for(EmulatorState.RUNNING, 1.0)
        assert TOP in written and 0 in written and written[-1] == 39, written[35:45]
        transitions = emulator.transitions()
        entered = next(i for i, t in enumerate(transitions) if t.to_state == EmulatorState.RUNNING)
        assert all(t.to_state == EmulatorState.RUNNING for t in transitions[entered:]), transitions[entered:]
        assert emulator.snapshot().last_speed_seq == 39
    finally:
        link.close()
        emulator.stop()


def test_gate_and_governor_take_bus_sequences_past_2_32():
    """Header seq is uint64: the gateway's gate and the governor's checks past 2^31 and 2^32."""
    from cellguard_abb_gateway.main import CommandGate
    from cellguard_governor.governor import Governor
    from cellguard_governor.settings import GovernorSettings

    gate = CommandGate("governor")
    gov_stamper = Stamper("governor")
    gov_stamper.seq = 2**32 - 3
    k = key("cell1", "irb120", "speed_cmd")
    for _ in range(6):
        cmd = pb.SpeedCommand(override_percent=50.0, mode=pb.SpeedCommand.RUN)
        gov_stamper.stamp(cmd)
        seal_speed_command(cmd)
        got = gate.accept(Received(cmd.SerializeToString(), time.time_ns(), k, encoding_for(pb.SpeedCommand)),
                          dropped_total=0)
        assert got.header.seq == gov_stamper.seq
    assert gate.last_seq == 2**32 + 3

    gov = Governor(GovernorSettings())
    st = Stamper("distance")
    st.seq = 2**31 - 300
    now = time.time_ns()
    for _ in range(600):                    # across 2^31, then the same across 2^32
        now += 2_000_000
        sep = pb.Separation(valid=True, distance_m=1.0, trigger=pb.Separation.HUMAN, human_stamp_ns=now)
        st.stamp(sep, now)
        cmd = gov.on_separation(sep, now)
        assert gov.state != "FAULT", gov.reason
    assert cmd.mode == pb.SpeedCommand.RUN and cmd.override_percent == 100.0
    st.seq = 2**32 - 5
    for _ in range(10):
        now += 2_000_000
        sep = pb.Separation(valid=True, distance_m=1.0, trigger=pb.Separation.HUMAN, human_stamp_ns=now)
        st.stamp(sep, now)
        gov.on_separation(sep, now)
        assert gov.state != "FAULT", gov.reason


def test_recording_sequence_wraps_past_2_32(tmp_path):
    """One MCAP file holding more than 2^32 messages of a channel (splitting off): the uint32
    sequence wraps instead of failing the recorder; every message is read back."""
    from mcap.reader import make_reader

    from cellguard.telemetry.recording import McapBusWriter

    path = tmp_path / "long.mcap"
    topic = key("cell1", "irb120", "separation")
    with open(path, "wb") as fh:
        writer = McapBusWriter(fh)
        ch = writer.channel_for(topic)
        writer._seq[ch] = 2**32 - 3              # this channel has recorded 2^32 - 3 messages
        st = Stamper("distance")
        for i in range(6):
            sep = pb.Separation(valid=True, distance_m=float(i))
            st.stamp(sep)
            writer.write(topic, sep.SerializeToString(), log_time_ns=sep.header.stamp_ns,
                         publish_time_ns=sep.header.stamp_ns)
        writer.finish()
    with open(path, "rb") as fh:
        msgs = [m for _, _, m in make_reader(fh).iter_messages()]
    assert [m.sequence for m in msgs] == [2**32 - 2, 2**32 - 1, 0, 1, 2, 3]
    assert len(msgs) == 6


# The person 3 m further along x than the simulated arm's own path: the separation never comes
# near d_slow, so the governor has no reason to slow or stop the robot.
FAR_AWAY = {"mocap": {"base_from_mocap": [1, 0, 0, 3.0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]}}
# The emulator's log of a timeout stop: its RAPID clocks judged the last frame expired; the
# real time since that frame is beside it.
TIMEOUT_STOP = re.compile(r"RUNNING -> STOPPED \(timeout\): no valid speed frame within valid_for_ms "
                          r"\(the last ([0-9.]+) ms ago, valid for ([0-9]+) ms\)")


def _cell_run(tmp_path, *, rapid_logic: str, uptime_days: float, seconds: float = 10.0) -> tuple[dict, list]:
    """``cellguard up`` with the controller emulator started at ``uptime_days`` of uptime and
    the person far away (the loop at SCHED_FIFO as deploy/ runs it, where root). Returns the
    recorded messages of the streams of interest, and the controller's timeout stops as
    (real ms since the last valid frame, its valid_for_ms)."""
    cfg = tmp_path / "far.json5"
    cfg.write_text(json.dumps(FAR_AWAY))
    out = tmp_path / "run"
    tuned = ["--rt-priority", "10"] if os.geteuid() == 0 else []
    proc = subprocess.run([venv_bin("cellguard"), "up", "--duration", str(seconds), "--out", str(out), "--no-rerun",
                           "-c", str(cfg), "-l", f"tcp/127.0.0.1:{free_port()}", *tuned,
                           f"--emulator-arg=--uptime-days={uptime_days}", f"--emulator-arg=--rapid-logic={rapid_logic}"],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = {"speed_cmd": [], "separation": [], "actuation": []}
    for stream, _t, msg, _ns in iter_recording(str(out / "recording.mcap"), streams=set(got)):
        got[stream].append(msg)
    timeouts = [(float(m.group(1)), int(m.group(2))) for m in TIMEOUT_STOP.finditer((out / "emulator.log").read_text())]
    return got, timeouts


def _stops_while_running(got: dict) -> list:
    """The governor's commands other than run, from its first at full speed to its last run
    (after which the cell is shutting down: the person's source leaves first)."""
    cmds = got["speed_cmd"]
    run = [i for i, c in enumerate(cmds) if c.mode == pb.SpeedCommand.RUN]
    first = next(i for i in run if cmds[i].override_percent == 100.0)
    return [c for c in cmds[first:run[-1]] if c.mode != pb.SpeedCommand.RUN]


@pytest.mark.slow
def test_a_cell_whose_controller_has_run_12_days_runs_without_a_stop(tmp_path):
    """The whole cell against a controller 12 days up (its float32 RAPID clocks step by 62.5
    ms: the RAPID timer issue), the modules as in rapid/ today, the person far away: once at
    full speed the robot is never stopped, neither by the governor (every input on time) nor
    by the controller on its own clocks (no timeout stop while frames arrive in time)."""
    got, timeouts = _cell_run(tmp_path, rapid_logic="v2", uptime_days=12.0)
    assert min(s.distance_m for s in got["separation"] if s.valid) > 1.0       # never near: no stop is due
    made_up = [(gap, valid) for gap, valid in timeouts if gap < valid]
    assert not made_up, f"timeout stops with the last frame in time (ms since, valid for): {made_up}"
    stops = _stops_while_running(got)
    assert not stops, f"{len(stops)} stops while the person was far away, first: {stops[0].reason}"


@pytest.mark.slow
def test_the_same_check_sees_the_stops_of_the_released_modules(tmp_path):
    """The check above can fail: the modules as first released, 30 days up (a num steps by 125
    ms: joint frames go out in bursts and now + 50 ms rounds to now), stop the robot with the
    person as far away."""
    got, timeouts = _cell_run(tmp_path, rapid_logic="v1", uptime_days=30.0)
    made_up = [(gap, valid) for gap, valid in timeouts if gap < valid]
    assert made_up or _stops_while_running(got)

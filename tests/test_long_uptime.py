"""A cell that runs for months: its counters and sequence numbers past 2^31 (and 2^32).

Where a number can wrap: the speed frame's ``seq`` (int32; the gateway writes one per command
and heartbeat, ~500/s: 2^31 after 49.7 days), the controller's JOINT_POSITION ``seq`` (int32,
wraps to 0 after 2^31 - 1: 198 days at 125 Hz), the MCAP per-channel ``sequence`` (uint32: 99
days of one 500 Hz stream in one file when splitting is off), and the bus headers' ``seq``
(uint64, held as Python ints; checked past 2^32 here). Nothing may stop falsely and nothing
may wrap into a refusal. Each test starts its counter just below the limit.
"""

from __future__ import annotations

import threading
import time

import pytest

from cellguard.runtime import wire
from cellguard.runtime.bus import Received
from cellguard.runtime.messages import MessageError, Stamper, seal_speed_command
from cellguard.runtime.streams import encoding_for, key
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

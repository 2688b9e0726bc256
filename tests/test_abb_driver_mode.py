"""An unmodified ROS-Industrial abb_driver state server as the joints source.

Its frames (JOINT_POSITION with sequence_id 0, then ROBOT_STATUS, every 100 ms) are checked
against ROS-Industrial's own simple_message library (industrial_core, fetched and built here;
the tests skip naming what is missing), and the whole cell runs on them: before the fix the
joints service refused every frame after the first (sequence 0 again) and the 50 ms age limits
could not hold at 10 Hz, so it never produced a robot state.
"""

import math
import socket
import struct
import subprocess
import threading

import numpy as np
import pytest

from cellguard.runtime import joint_sources, wire
from cellguard_abb_gateway.main import OwnSequence
from cellguard_emulator.abb_driver_state_server import (
    AbbDriverStateServer,
    RobotStatus,
    StateServerConfig,
    joint_data_frame,
    rapid_deg2rad,
    robot_status_frame,
)
from cellguard_joints.main import JointChecker, uncouple_j23
from cellguard.runtime.messages import MessageError
from cellguard.v1 import messages_pb2 as pb
from fetched_sources import build_simple_message_probe


@pytest.fixture(scope="module")
def probe(tmp_path_factory):
    binary, why = build_simple_message_probe(tmp_path_factory.mktemp("simple_message"))
    if binary is None:
        if "did not build" in why:
            pytest.fail(why)
        pytest.skip(why)
    return binary


def _f32(x):
    return struct.unpack("<f", struct.pack("<f", x))[0]


# ---------------------------------------------------------------- frames, byte for byte


def test_state_server_frames_are_the_bytes_simple_message_writes(probe):
    """simple_message's JointMessage and RobotStatusMessage, sent with SmplMsgConnection::sendMsg,
    are byte for byte the frames our emulated state server writes."""
    q = (0.1, -0.4, 0.25, 1.2, -0.7, 2.9)
    ours_joint = joint_data_frame(q)
    status = RobotStatus(in_motion=1)
    ours_status = robot_status_frame(status)
    rax = struct.unpack_from("<10f", ours_joint, 20)
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        port = listener.getsockname()[1]
        args = [str(probe), "send", "127.0.0.1", str(port), "0", *(f"{v:.9g}" for v in rax),
                *(str(v) for v in (status.drives_powered, status.e_stopped, status.error_code, status.in_error,
                                   status.in_motion, status.mode, status.motion_possible))]
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        conn, _ = listener.accept()
        conn.settimeout(5)
        data = b""
        while len(data) < len(ours_joint) + len(ours_status):
            chunk = conn.recv(4096)
            if not chunk:
                break
            data += chunk
        conn.close()
        assert proc.wait(10) == 0, proc.stderr.read()
    assert data == ours_joint + ours_status
    assert len(ours_joint) == wire.JOINT_POSITION_FRAME_SIZE and len(ours_status) == 44
    # and the RAPID degree -> radian conversion kept the angles (single precision)
    assert np.allclose(rax[:6], q, atol=1e-6) and rax[6:] == (0.0,) * 4


def test_simple_message_library_decodes_the_emulated_state_server(probe):
    """ROS-Industrial's client reads our stream as JOINT (seq 0, the joints sent, external axes 0)
    then STATUS (drives on, not e-stopped, AUTO, motion possible), in turn."""
    with AbbDriverStateServer(StateServerConfig(port=0)) as server:
        out = subprocess.run([str(probe), "receive", "127.0.0.1", str(server.port), "8"],
                             capture_output=True, text=True, timeout=20)
        sent = list(server.sent)
    assert out.returncode == 0, out.stderr + out.stdout[-2000:]
    lines = [ln.split() for ln in out.stdout.splitlines() if ln.startswith(("JOINT ", "STATUS ", "OTHER "))]
    assert [ln[0] for ln in lines] == ["JOINT", "STATUS"] * 4
    for k, ln in enumerate(lines[0::2]):
        msg_type, comm, reply, seq = map(int, ln[1:5])
        assert (msg_type, comm, reply, seq) == (wire.MSG_JOINT_POSITION, wire.COMM_TOPIC, 0, 0)
        joints = [float(v) for v in ln[5:]]
        assert np.allclose(joints[:6], sent[k][1], atol=2e-6)
        assert joints[6:] == [0.0] * 4
    for ln in lines[1::2]:
        assert list(map(int, ln[1:])) == [wire.MSG_STATUS, wire.COMM_TOPIC, 0, 1, 0, 0, 0, int(ln[8]), 2, 1]


def test_our_parser_reads_the_state_server_stream():
    """cellguard's own parser (the gateway's) takes the JOINT frames and skips STATUS quietly."""
    parser = wire.FrameParser(expected_types=[wire.MSG_JOINT_POSITION])
    q = (0.3, 0.2, -0.1, 0.0, 1.0, -1.0)
    frames = parser.feed((joint_data_frame(q) + robot_status_frame(RobotStatus())) * 3)
    assert [f.seq for f in frames] == [0, 0, 0]
    assert np.allclose(frames[0].joints_rad, q, atol=1e-6)
    assert parser.skipped[wire.MSG_STATUS] == 3 and parser.error_count == 0


def test_rapid_deg2rad_is_single_precision():
    assert rapid_deg2rad(180.0) == _f32(_f32(180.0 * _f32(math.pi)) / 180.0)
    assert abs(rapid_deg2rad(90.0) - math.pi / 2) < 1e-6


def test_state_server_timing_is_waittime_after_the_sends():
    """send_joints; send_status; WaitTime 0.1: one JOINT every 100 ms or a little more."""
    with AbbDriverStateServer(StateServerConfig(port=0)) as server, socket.create_connection(("127.0.0.1", server.port)) as c:
        c.settimeout(2)
        parser = wire.FrameParser(expected_types=[wire.MSG_JOINT_POSITION])
        frames = []
        while len(frames) < 4:
            frames += parser.feed(c.recv(4096))
        times = [t for t, _ in server.sent[:4]]
    gaps = np.diff(times)
    assert np.all(gaps >= 0.1 - 1e-3), gaps


# ---------------------------------------------------------------- sequence, limits, J2/J3


def test_gateway_numbers_abb_driver_frames_itself():
    seq = OwnSequence()
    assert [seq.next() for _ in range(3)] == [1, 2, 3]


def test_joints_checker_takes_the_gateway_sequence_and_refuses_a_repeat():
    lower, upper = -np.ones(6) * 3, np.ones(6) * 3
    checker = JointChecker(lower, upper, 0.01)
    own = OwnSequence()
    for _ in range(5):           # what the gateway now publishes for five seq-0 frames
        checker.check(pb.JointSample(positions_rad=[0.0] * 6, controller_seq=own.next()), source="t")
    with pytest.raises(MessageError, match="went back"):   # and the old behaviour on seq 0, 0
        checker.check(pb.JointSample(positions_rad=[0.0] * 6, controller_seq=0), source="t")


def test_age_limits_follow_the_source_period():
    assert joint_sources.CELLGUARD.age_limit_s == 0.05
    assert joint_sources.EGM.age_limit_s == 0.05
    assert joint_sources.ABB_DRIVER.age_limit_s == pytest.approx(0.15)
    args = joint_sources.service_args("abb_driver")
    assert args["joints"] == ["--age-limit-s", "0.15"]
    assert args["distance"] == ["--robot-age-limit-s", "0.15"]
    assert args["governor"] == ["--robot-age-limit-s", "0.15"]
    assert "--protocol" in args["abb-gateway"]


def test_j23_coupling_is_abb_drivers_motor_to_joint_correction():
    """abb_driver's robot_state node: linkage_transform(factor -1): q3 += -1 * q2."""
    q = np.array([0.1, 0.4, 0.3, 0.0, 0.2, 0.0])
    assert np.allclose(uncouple_j23(q), [0.1, 0.4, -0.1, 0.0, 0.2, 0.0])
    lower, upper = -np.ones(6) * 3, np.ones(6) * 3
    coupled = JointChecker(lower, upper, 0.0, j23_coupled=True).check(
        pb.JointSample(positions_rad=q.tolist(), controller_seq=1), source="t")
    serial = JointChecker(lower, upper, 0.0).check(
        pb.JointSample(positions_rad=q.tolist(), controller_seq=1), source="t")
    assert coupled[2] == pytest.approx(-0.1) and serial[2] == pytest.approx(0.3)

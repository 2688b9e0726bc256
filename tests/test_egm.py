"""EGM joint feedback: our emulator's datagrams decoded with code generated from ABB's own
egm.proto (ros-industrial/abb_libegm, fetched; generated here with grpc_tools.protoc into a
temporary folder; skipped naming what is missing), and the gateway's receiving checks."""

import importlib.util
import math
import socket
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellguard.runtime.egm_feedback import EgmError, EgmSequence, decode_egm_robot, encode_egm_robot
from cellguard_abb_gateway.egm_link import EgmReceiver
from cellguard_emulator import Emulator, EmulatorConfig
from cellguard_emulator.egm_stream import EgmStreamer, check_sample_period_s
from fetched_sources import export


@pytest.fixture(scope="module")
def abb_egm(tmp_path_factory):
    """ABB's egm.proto compiled with grpc_tools.protoc; the generated module."""
    try:
        from grpc_tools import protoc
    except ImportError:
        pytest.skip("grpc_tools not installed (it is in requirements.lock)")
    work = tmp_path_factory.mktemp("abb_egm")
    proto = export("ros-industrial/abb_libegm", "proto/egm.proto", work / "src")
    if proto is None:
        pytest.skip("ros-industrial/abb_libegm not fetched (fetch it, or set CELLGUARD_MIRRORS)")
    out = work / "gen"
    out.mkdir()
    assert protoc.main(["protoc", f"-I{proto.parent}", f"--python_out={out}", str(proto)]) == 0
    spec = importlib.util.spec_from_file_location("abb_egm_pb2", out / "egm_pb2.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _receive(sock, n, timeout_s=5.0):
    sock.settimeout(timeout_s)
    return [sock.recvfrom(2048) for _ in range(n)]


@pytest.fixture
def emulated_stream():
    """The emulator with its EGM stream sent to a socket of this test."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    with Emulator(EmulatorConfig(port=0)) as emu, EgmStreamer(emu.joints_now, rx.getsockname()) as stream:
        yield emu, stream, rx
    rx.close()


def test_emulator_datagrams_decode_with_abbs_egm_proto(abb_egm, emulated_stream):
    emu, _, rx = emulated_stream
    got = _receive(rx, 40)
    home_deg = [math.degrees(q) for q in emu.snapshot().joints_rad]   # stopped: no client
    seqnos, tms = [], []
    for data, (ip, _) in got:
        assert ip == "127.0.0.1"
        msg = abb_egm.EgmRobot()
        msg.ParseFromString(data)
        assert msg.IsInitialized(), "every field ABB's egm.proto marks required is there"
        assert msg.header.mtype == abb_egm.EgmHeader.MSGTYPE_DATA
        assert list(msg.feedBack.joints.joints) == pytest.approx(home_deg, abs=1e-9)
        assert list(msg.planned.joints.joints) == pytest.approx(home_deg, abs=1e-9)
        assert abs(msg.feedBack.time.sec + msg.feedBack.time.usec * 1e-6 - time.time()) < 10
        assert msg.motorState.state == abb_egm.EgmMotorState.MOTORS_ON
        assert msg.rapidExecState.state == abb_egm.EgmRapidCtrlExecState.RAPID_RUNNING
        assert msg.SerializeToString() == data, "ABB's code writes the same bytes back"
        seqnos.append(msg.header.seqno)
        tms.append(msg.header.tm)
    assert seqnos == list(range(seqnos[0], seqnos[0] + len(seqnos)))
    assert all(b >= a for a, b in zip(tms, tms[1:]))


def test_abbs_full_message_decodes_with_our_minimal_proto(abb_egm):
    """A controller sends more than we read (pose, MCI state, utilisation ...): those fields are
    skipped and the joints are right."""
    msg = abb_egm.EgmRobot()
    msg.header.seqno, msg.header.tm, msg.header.mtype = 7, 1234, abb_egm.EgmHeader.MSGTYPE_DATA
    msg.feedBack.joints.joints.extend([10.0, -20.0, 30.0, 0.0, 45.0, -90.0])
    msg.feedBack.cartesian.pos.x, msg.feedBack.cartesian.pos.y, msg.feedBack.cartesian.pos.z = 300, 0, 500
    msg.feedBack.cartesian.orient.u0 = 1
    msg.feedBack.cartesian.orient.u1 = msg.feedBack.cartesian.orient.u2 = msg.feedBack.cartesian.orient.u3 = 0
    msg.feedBack.time.sec, msg.feedBack.time.usec = 1_700_000_000, 250_000
    msg.mciState.state = abb_egm.EgmMCIState.MCI_STOPPED
    msg.mciConvergenceMet = False
    msg.utilizationRate = 12.5
    msg.motorState.state = abb_egm.EgmMotorState.MOTORS_OFF
    fb = decode_egm_robot(msg.SerializeToString(), n_joints=6)
    assert fb.seqno == 7 and fb.tm_ms == 1234
    assert np.allclose(np.degrees(fb.joints_rad), [10, -20, 30, 0, 45, -90])
    assert fb.clock_ns == 1_700_000_000_250_000_000
    assert fb.motors_on is False and fb.rapid_running is None


def test_our_encoding_is_abbs_encoding(abb_egm):
    ours = encode_egm_robot(seqno=3, tm_ms=12, joints_rad=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], clock_ns=1_000_002_000)
    msg = abb_egm.EgmRobot()
    msg.header.seqno, msg.header.tm, msg.header.mtype = 3, 12, abb_egm.EgmHeader.MSGTYPE_DATA
    for part in (msg.feedBack, msg.planned):
        part.joints.joints.extend(math.degrees(q) for q in (0.1, 0.2, 0.3, 0.4, 0.5, 0.6))
        part.time.sec, part.time.usec = 1, 2
    msg.motorState.state = abb_egm.EgmMotorState.MOTORS_ON
    msg.rapidExecState.state = abb_egm.EgmRapidCtrlExecState.RAPID_RUNNING
    assert ours == msg.SerializeToString()


# ---------------------------------------------------------------- decoder and receiver checks


def _datagram(seqno=1, joints_deg=(0.0,) * 6, mtype=2):
    from cellguard.egm import egm_robot_pb2 as egm_pb

    msg = egm_pb.EgmRobot()
    msg.header.seqno, msg.header.mtype = seqno, mtype
    msg.feedBack.joints.joints.extend(joints_deg)
    return msg.SerializeToString()


@pytest.mark.parametrize("data, reason", [
    (b"\xff\xff\xff", "not an EgmRobot"),
    (_datagram(mtype=3), "mtype 3"),
    (_datagram(joints_deg=(0.0,) * 5), "5 feedback joints"),
    (_datagram(joints_deg=(0.0, float("nan"), 0, 0, 0, 0)), "not finite"),
    (b"", "without header.seqno"),
    (b"\x00" * 2000, "2000 bytes"),
])
def test_unusable_datagrams_are_refused_with_the_reason(data, reason):
    with pytest.raises(EgmError, match=reason):
        decode_egm_robot(data, n_joints=6)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_decoder_never_raises_anything_else(data):
    try:
        decode_egm_robot(data, n_joints=6)
    except EgmError:
        pass


def test_sequence_drops_repeats_and_late_datagrams_and_counts_gaps():
    seq = EgmSequence(restart_quiet_s=0.5)
    taken = [seq.take(s, t) for s, t in [(10, 0.0), (11, 0.004), (11, 0.005), (14, 0.016), (12, 0.017)]]
    assert taken == [True, True, False, True, False] and seq.gaps == 2
    assert seq.take(0, 0.017 + 0.6), "after a quiet spell a restarted controller starts again"
    assert seq.take(0xFFFFFFFF, 1.0) is False and seq.take(1, 1.0 + 0.004)   # wrap-around: 0 -> 1


def test_receiver_takes_only_the_controller_and_newer_seqnos():
    taken, errors = [], []
    rx = EgmReceiver("127.0.0.1", 0, controller_host="127.0.0.1", n_joints=6,
                     on_feedback=lambda fb, ns: taken.append(fb.seqno), on_error=lambda k, m: errors.append(k))
    try:
        rx.handle(_datagram(1), "127.0.0.1", 6511, 0, 0.0)
        rx.handle(_datagram(2), "10.0.0.9", 6511, 0, 0.004)          # someone else
        rx.handle(_datagram(1), "127.0.0.1", 6511, 0, 0.008)         # a repeat
        rx.handle(b"junk", "127.0.0.1", 6511, 0, 0.010)
        rx.handle(_datagram(3), "127.0.0.1", 6511, 0, 0.012)
    finally:
        rx.close()
    assert taken == [1, 3]
    assert errors == ["egm_wrong_source", "egm_out_of_order", "egm_malformed"]


def test_receiver_gets_the_emulators_stream_over_udp():
    got = []
    rx = EgmReceiver("127.0.0.1", 0, controller_host="127.0.0.1", n_joints=6,
                     on_feedback=lambda fb, ns: got.append((fb, ns)), on_error=lambda k, m: None)
    rx.start()
    try:
        with Emulator(EmulatorConfig(port=0)) as emu, EgmStreamer(emu.joints_now, ("127.0.0.1", rx.port)):
            deadline = time.monotonic() + 5
            while len(got) < 20 and time.monotonic() < deadline:
                time.sleep(0.01)
            home = emu.snapshot().joints_rad
    finally:
        rx.close()
    assert len(got) >= 20
    assert np.allclose(got[-1][0].joints_rad, home, atol=1e-12)
    assert all(0 <= ns - fb.clock_ns < 1e9 for fb, ns in got), "received after it was sampled"


def test_sample_rate_is_a_multiple_of_4_ms():
    check_sample_period_s(0.008)
    with pytest.raises(ValueError, match="multiple of 4 ms"):
        check_sample_period_s(0.005)
    with pytest.raises(ValueError):
        check_sample_period_s(0.002)


# ---------------------------------------------------------------- the RAPID side


EGM_RAPID_WORDS = frozenset(
    "egmident egmreset egmgetid egmsetupuc egmactjoint egmstreamstart egmstreamstop rob_1 tool0 wobj0".split())


def test_rapid_egm_module_parses_and_never_steers(monkeypatch):
    """rapid/CgEgmStream.sys passes the project's RAPID checker (with the EGM instructions it
    uses added to the known words) and is feedback only: no EGMRunJoint/EGMRunPose, no
    EgmSensor path, the sample rate a multiple of 4 ms."""
    import re

    import test_rapid_static as checker

    monkeypatch.setattr(checker, "RAPID_BUILTINS", checker.RAPID_BUILTINS | EGM_RAPID_WORDS)
    path = checker.RAPID_DIR / "CgEgmStream.sys"
    rf = checker.parse_rapid(path)
    assert rf.errors == [] and rf.module == "CgEgmStream"
    text = path.read_text()
    code = "\n".join(line.split("!")[0] for line in text.splitlines())
    assert not re.search(r"EGMRun(Joint|Pose)|EGMMove", code, re.I), "feedback only"
    assert re.search(r"EGMSetupUC\s+ROB_1,\s*cg_egm_id,\s*\"default\",\s*cg_egm_device\s*\\Joint;", code)
    assert "EGMStreamStart cg_egm_id \\SampleRate:=cg_egm_sample_ms;" in code
    sample_ms = float(rf.declarations["cg_egm_sample_ms"][2])
    check_sample_period_s(sample_ms / 1000)

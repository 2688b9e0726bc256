"""Bad input ends in stop, with a clear error naming its source and a counter; nothing crashes.

Real processes (distance, governor, abb-gateway) on a real Zenoh router; the controller side is
a TCP server in the test that speaks the documented wire format (tests/…/proto/WIRE.md).
"""

import socket
import threading
import struct
import time

import pytest

from cellguard.runtime import wire
from cellguard.runtime.messages import Stamper, seal_speed_command
from cellguard.v1 import messages_pb2 as pb
from controller_peer import FakeControllerPeer
from conftest import PREFIX, HealthWatch, Services, free_port, open_router

pytestmark = pytest.mark.slow


@pytest.fixture
def cell(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    ctrl = FakeControllerPeer()
    services = Services(endpoint, tmp_path)
    health = HealthWatch(router)
    services.start("governor")
    services.start("abb-gateway", "--controller", f"tcp://127.0.0.1:{ctrl.port}")
    ctrl.accept()
    for name in ("governor", "abb-gateway"):   # started: SIGINT from here on is a clean exit
        health.wait_for(name, lambda h: True)
    yield router, ctrl, services, health
    codes = services.stop_all()
    router.close()
    assert all(c == 0 for c in codes.values()), f"a service did not exit cleanly: {codes}"


def test_malformed_and_wrong_type_messages_stop_with_named_source(cell):
    router, ctrl, services, health = cell
    health.wait_for("governor", lambda h: True)
    health.wait_for("abb-gateway", lambda h: h.state == "CONNECTED")
    sep_pub = router.declare_publisher(PREFIX + "separation", encoding="application/protobuf;cellguard.v1.Separation")
    cmd_pub = router.declare_publisher(PREFIX + "speed_cmd", encoding="application/protobuf;cellguard.v1.SpeedCommand")
    time.sleep(0.5)

    # Good separations (200 Hz, in the background) keep the robot at 100 %.
    feeding = threading.Event()
    feeding.set()

    def feed():
        st = Stamper("distance")
        while feeding.is_set():
            sep = pb.Separation(valid=True, distance_m=0.5, trigger=pb.Separation.HUMAN)
            st.stamp(sep)
            sep_pub.put(sep.SerializeToString())
            time.sleep(0.005)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    time.sleep(0.3)
    ctrl.frames(0.05)
    frames = ctrl.frames(0.1)
    assert frames and all(f.override_percent == 100.0 and f.mode == wire.MODE_RUN for f in frames[-5:])

    # A malformed protobuf on separation -> governor error names the key, counts, stops.
    sep_pub.put(b"\x0a\xff\xff\xff\xff\x0f")
    h = health.wait_for("governor", lambda h: h.counters.get("malformed_separation", 0) >= 1)
    assert "cellguard/@v1/cell1/irb120/separation" in h.last_error
    frames = ctrl.frames(0.2)
    assert any(f.mode == wire.MODE_STOP and f.override_percent == 0.0 for f in frames)
    assert "malformed" in services.log("governor")

    # A message of another type on separation -> refused as an unexpected type, stop.
    wrong = router.declare_publisher(PREFIX + "separation", encoding="application/protobuf;cellguard.v1.Health")
    hm = pb.Health(service="x")
    Stamper("distance").stamp(hm)
    wrong.put(hm.SerializeToString())
    h = health.wait_for("governor", lambda h: "unexpected message type" in h.last_error)
    assert any(f.mode == wire.MODE_STOP for f in ctrl.frames(0.1))
    feeding.clear()
    feeder.join()

    # Garbage and forged commands on speed_cmd -> gateway refuses, writes stop.
    cmd_pub.put(b"garbage")
    health.wait_for("abb-gateway", lambda h: h.counters.get("refused_commands", 0) >= 1)
    forged = pb.SpeedCommand(override_percent=100.0, mode=pb.SpeedCommand.RUN)
    Stamper("governor").stamp(forged)
    forged.header.seq = 10**9
    seal_speed_command(forged)
    forged.override_percent = 90.0          # corrupted after sealing: CRC fails
    cmd_pub.put(forged.SerializeToString())
    h = health.wait_for("abb-gateway", lambda h: h.counters.get("refused_commands", 0) >= 2)
    assert "speed_cmd" in h.last_error
    assert ctrl.frames(0.1)[-1].mode == wire.MODE_STOP
    for name in ("governor", "abb-gateway"):
        assert services.procs[name].poll() is None, f"{name} crashed"


def test_impossible_frame_length_drops_link_and_reconnects(cell):
    router, ctrl, services, health = cell
    health.wait_for("abb-gateway", lambda h: h.state == "CONNECTED")
    ctrl.send_joints(1)
    ctrl.send_joints(2)
    health.wait_for("abb-gateway", lambda h: h.counters.get("joint_frames", 0) >= 2)
    # length 9999 for a JOINT_POSITION frame: impossible.
    ctrl.conn.sendall(struct.pack("<iiii", 9999, wire.MSG_JOINT_POSITION, wire.COMM_TOPIC, wire.REPLY_OK) + b"\0" * 40)
    h = health.wait_for("abb-gateway", lambda h: any(k.startswith("controller_") for k in h.counters))
    assert "tcp://127.0.0.1" in h.last_error, h.last_error
    ctrl.accept()                            # the gateway reconnects by itself
    health.wait_for("abb-gateway", lambda h: h.state == "CONNECTED" and h.counters.get("disconnects", 0) >= 1)
    frames = ctrl.frames(0.2)
    assert frames and all(f.mode == wire.MODE_STOP for f in frames), "no command: stop"
    assert services.procs["abb-gateway"].poll() is None

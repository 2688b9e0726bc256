"""abb-gateway as a process: reconnects after the controller restarts, writes stop within its
stale limit when the governor goes silent, and runs joints-only against an abb_driver."""

import threading
import time

import pytest

from cellguard.runtime import wire
from cellguard.runtime.messages import Stamper, seal_speed_command
from cellguard.v1 import messages_pb2 as pb
from controller_peer import FakeControllerPeer
from conftest import PREFIX, HealthWatch, Services, free_port, open_router

pytestmark = pytest.mark.slow
COMMAND_STALE_S = 0.05
HEARTBEAT_S = 0.01


@pytest.fixture
def bus(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    services = Services(endpoint, tmp_path)
    yield router, services, HealthWatch(router)
    codes = services.stop_all()
    router.close()
    assert all(c == 0 for c in codes.values()), codes


def test_reconnects_after_controller_restart(bus):
    router, services, health = bus
    port = free_port()
    services.start("emulator", "--port", str(port))
    services.start("abb-gateway", "--controller", f"tcp://127.0.0.1:{port}")
    health.wait_for("abb-gateway", lambda h: h.state == "CONNECTED" and h.counters.get("joint_frames", 0) > 10)
    emu = services.procs.pop("emulator")
    emu.terminate()
    assert emu.wait(10) == 0
    health.wait_for("abb-gateway", lambda h: h.state in ("DISCONNECTED", "CONNECTING"))
    time.sleep(0.5)                                # the gateway keeps retrying with backoff
    services.start("emulator", "--port", str(port))
    h = health.wait_for("abb-gateway", lambda h: h.state == "CONNECTED" and h.counters.get("transitions_to_connected", 0) >= 2)
    before = h.counters["joint_frames"]
    health.wait_for("abb-gateway", lambda h: h.counters.get("joint_frames", 0) > before + 10)


def test_stop_written_within_stale_limit_when_governor_goes_silent(bus):
    router, services, health = bus
    ctrl = FakeControllerPeer()
    services.start("abb-gateway", "--controller", f"tcp://127.0.0.1:{ctrl.port}")
    ctrl.accept()
    health.wait_for("abb-gateway", lambda h: h.state == "CONNECTED")
    pub = router.declare_publisher(PREFIX + "speed_cmd", encoding="application/protobuf;cellguard.v1.SpeedCommand")
    time.sleep(0.3)
    st = Stamper("governor")
    delays_ms = []
    ctrl.start_reader()
    for trial in range(5):
        for _ in range(40):                         # 200 ms of commands at 200 Hz
            c = pb.SpeedCommand(override_percent=80.0, mode=pb.SpeedCommand.RUN, distance_m=0.3)
            st.stamp(c)
            pub.put(seal_speed_command(c).SerializeToString())
            time.sleep(0.005)
        last_put = time.monotonic()
        time.sleep(0.3)
        frames = [(t, f) for t, f in list(ctrl.stamped) if t > last_put - 0.1]
        ctrl.stamped.clear()
        assert any(f.mode == wire.MODE_RUN and f.override_percent == pytest.approx(80.0) for _, f in frames)
        first_stop = next(t for t, f in frames if f.mode == wire.MODE_STOP and t > last_put)
        assert all(f.mode == wire.MODE_STOP for t, f in frames if t > first_stop), "stays stopped"
        delays_ms.append((first_stop - last_put) * 1000)
    ctrl.stop_reader()
    print("silence-to-stop delays (ms):", [round(d, 1) for d in delays_ms])
    # The gateway wakes when the last command goes stale (not at the next heartbeat): stop goes
    # out at command_stale_s after the last command (which was put 5 ms before last_put);
    # 15 ms more for scheduling on this shared 2-core machine.
    assert sorted(delays_ms)[len(delays_ms) // 2] <= COMMAND_STALE_S * 1000 + 15
    assert min(delays_ms) >= COMMAND_STALE_S * 1000 - 5 - 1, "never before the command went stale"
    h = health.wait_for("abb-gateway", lambda h: h.counters.get("stale_command_stops", 0) >= 5)
    assert h.counters["stale_command_stops"] == 5, "one stale-command stop per silence"


def test_abb_driver_protocol_is_joints_only(bus):
    router, services, health = bus
    ctrl = FakeControllerPeer()
    services.start("abb-gateway", "--controller", f"tcp://127.0.0.1:{ctrl.port}", "--protocol", "abb_driver")
    ctrl.accept()
    status = wire.encode_joint_position(wire.JointPositionFrame.from_joints(1, [0.1] * 6))  # abb_driver sends JOINT_POSITION
    robot_status = (wire.FRAME_LENGTH_BY_TYPE[wire.MSG_STATUS]).to_bytes(4, "little", signed=True) + \
        (wire.MSG_STATUS).to_bytes(4, "little") + (1).to_bytes(4, "little") + (0).to_bytes(4, "little") + bytes(28)
    for i in range(20):
        ctrl.conn.sendall(wire.encode_joint_position(wire.JointPositionFrame.from_joints(i + 1, [0.1] * 6)) + robot_status)
        time.sleep(0.02)
    h = health.wait_for("abb-gateway", lambda h: h.counters.get("joint_frames", 0) >= 20)
    assert h.state == "JOINTS-ONLY"
    assert not any(k.startswith("controller_") for k in h.counters), "STATUS frames are skipped, not errors"
    assert ctrl.frames(0.3) == [], "joints-only: no speed frame is ever written"


def test_write_failure_drops_link_reconnects_and_exits_cleanly(bus):
    """A controller that resets the connection makes the next write fail: the gateway drops the
    link (no deadlock on its own write lock), reconnects, and still stops on SIGINT."""
    import socket as _socket
    import struct

    router, services, health = bus
    ctrl = FakeControllerPeer()
    services.start("abb-gateway", "--controller", f"tcp://127.0.0.1:{ctrl.port}")
    ctrl.accept()
    health.wait_for("abb-gateway", lambda h: h.state == "CONNECTED")
    ctrl.frames(0.2)
    ctrl.conn.setsockopt(_socket.SOL_SOCKET, _socket.SO_LINGER, struct.pack("ii", 1, 0))
    ctrl.conn.close()                                   # RST: the gateway's next heartbeat write fails
    ctrl.accept()
    h = health.wait_for("abb-gateway", lambda h: h.state == "CONNECTED" and h.counters.get("disconnects", 0) >= 1)
    assert ctrl.frames(0.2), "writing again after the reconnect"

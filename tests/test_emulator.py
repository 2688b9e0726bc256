"""Controller emulator: pure dynamics, in-process loopback, and one whole-process test."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cellguard.runtime import wire
from cellguard_emulator import (
    IRB120,
    Emulator,
    EmulatorConfig,
    EmulatorState,
    FaultKind,
    FaultSpec,
    PickPlaceTrajectory,
    RobotDynamics,
    StopReason,
)
from cellguard_emulator.dynamics import DynamicsConfig

# ----------------------------------------------------------------- pure logic


def test_trajectory_within_joint_and_speed_limits() -> None:
    traj = PickPlaceTrajectory()
    taus = np.linspace(0.0, 2 * traj.period_s, 4001)
    q = np.array([traj.position_rad(t) for t in taus])
    v = np.array([traj.velocity_rad_per_tau(t) for t in taus])
    assert all(IRB120.contains(row) for row in q)
    assert (np.abs(v) <= IRB120.max_speed_rad_s * traj.program_speed_fraction + 1e-9).all()
    np.testing.assert_allclose(traj.position_rad(0.0), traj.position_rad(traj.period_s), atol=1e-12)
    # velocity is the derivative of position
    h = 1e-6
    for t in np.linspace(0.1, traj.period_s - 0.1, 37):
        fd = (traj.position_rad(t + h) - traj.position_rad(t - h)) / (2 * h)
        np.testing.assert_allclose(traj.velocity_rad_per_tau(t), fd, atol=1e-4)


def test_trajectory_rejects_waypoints_outside_limits() -> None:
    with pytest.raises(ValueError, match="outside the joint limits"):
        PickPlaceTrajectory([(0, 0, 0, 0, 0, 0), (3.0, 0, 0, 0, 0, 0)])


def test_dynamics_reaction_delay_ramp_and_immediate_stop() -> None:
    cfg = DynamicsConfig(reaction_delay_s=0.4, reaction_jitter_s=0.0,
                         override_rate_percent_per_s=250.0, stop_rate_percent_per_s=1000.0)
    dyn = RobotDynamics(PickPlaceTrajectory(), cfg, now_s=0.0)
    dyn.speed_refresh(0.0, 100.0)
    dyn.start(0.0)
    dyn.step(0.399)
    assert dyn.path_speed_fraction == 0.0 and dyn.tau_s == 0.0  # reaction delay
    dyn.step(0.6)
    assert dyn.path_speed_fraction == pytest.approx(0.5)  # 250 %/s for 0.2 s
    dyn.step(1.0)
    assert dyn.path_speed_fraction == pytest.approx(1.0)
    # tau = integral of the speed: ramp 0.4..0.8 s (area 0.2), then 0.2 s at 1.0
    assert dyn.tau_s == pytest.approx(0.4, abs=1e-9)
    dyn.speed_refresh(1.0, 20.0)
    dyn.step(1.399)
    assert dyn.path_speed_fraction == pytest.approx(1.0)  # not yet
    dyn.step(1.72)
    assert dyn.path_speed_fraction == pytest.approx(0.2)
    # stop acts at once, at the stop rate, no reaction delay
    dyn.step(2.0)
    dyn.stop(2.0)
    dyn.step(2.01)
    assert dyn.path_speed_fraction == pytest.approx(0.1)
    dyn.step(2.03)
    assert dyn.path_speed_fraction == 0.0
    dyn.speed_refresh(2.03, 100.0)  # the planner takes it while held ...
    dyn.step(3.0)
    assert dyn.path_speed_fraction == 0.0 and dyn.applied_override_percent == 100.0
    dyn.start(3.0)  # ... so StartMove restarts at 100 %, whatever was commanded since
    dyn.step(3.2)
    assert dyn.path_speed_fraction == pytest.approx(0.5)


def test_dynamics_refresh_delay_jitters_within_bounds_and_keeps_order() -> None:
    cfg = DynamicsConfig(reaction_delay_s=0.4, reaction_jitter_s=0.1, seed=3)
    dyn = RobotDynamics(PickPlaceTrajectory(), cfg, now_s=0.0)
    acts = [dyn.speed_refresh(0.01 * k, float(k)) for k in range(200)]
    delays = np.array(acts) - 0.01 * np.arange(200)
    assert delays.min() >= 0.3 - 1e-9 and delays.max() <= 0.5 + 1e-9
    assert np.ptp(delays) > 0.1  # not a fixed delay
    assert (np.diff(acts) >= 0).all()  # the planner applies refreshes in order
    dyn.step(10.0)
    assert dyn.applied_override_percent == 100.0  # clamped to 0..100


def test_dynamics_joint_velocities_respect_limits() -> None:
    dyn = RobotDynamics(PickPlaceTrajectory(program_speed_fraction=1.0),
                        DynamicsConfig(0.0, reaction_jitter_s=0.0), now_s=0.0)
    dyn.speed_refresh(0.0, 100.0)
    dyn.start(0.0)
    for k in range(1, 2000):
        dyn.step(k * 0.005)
        assert (np.abs(dyn.joint_velocities_rad_s()) <= IRB120.max_speed_rad_s + 1e-9).all()


def test_fault_spec_parse() -> None:
    assert FaultSpec.parse("silence:2:0.5") == FaultSpec(FaultKind.SILENCE, 2.0, 0.5)
    assert FaultSpec.parse("disconnect") == FaultSpec(FaultKind.DISCONNECT, 0.0, 1.0)
    with pytest.raises(ValueError, match="valid: silence"):
        FaultSpec.parse("explode")


# ----------------------------------------------------------------- loopback harness


class Client:
    """A minimal PC gateway: reads joint frames, sends speed frames on a heartbeat."""

    def __init__(self, port: int, *, override_percent: float = 100.0, valid_for_ms: int = 50,
                 quickack: bool = True) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.quickack = quickack  # as the gateway does after every read (the controller keeps Nagle on)
        self._ack()
        self.parser = wire.FrameParser(expected_types=[wire.MSG_JOINT_POSITION, wire.MSG_CONTROLLER_STATUS])
        self.joints: list[tuple[float, wire.JointPositionFrame]] = []
        self.statuses: list[tuple[float, wire.ControllerStatusFrame]] = []
        self.override_percent = override_percent
        self.mode = wire.MODE_RUN
        self.valid_for_ms = valid_for_ms
        self.sending = True
        self.seq = 0
        self.closed = threading.Event()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._rx, daemon=True), threading.Thread(target=self._tx, daemon=True)]
        for t in self._threads:
            t.start()

    def _rx(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            except OSError:
                break
            if not data:
                break
            now = time.monotonic()
            self._ack()
            for f in self.parser.feed(data):
                if isinstance(f, wire.ControllerStatusFrame):
                    self.statuses.append((now, f))
                else:
                    self.joints.append((now, f))
        self.closed.set()

    def _ack(self) -> None:
        if self.quickack and hasattr(socket, "TCP_QUICKACK"):
            try:
                self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)
            except OSError:  # closed meanwhile (close() from the test)
                pass

    def _tx(self) -> None:
        while not self._stop.is_set():
            if self.sending:
                self.send(self.override_percent, self.mode)
            time.sleep(wire.SPEED_HEARTBEAT_PERIOD_MS / 1000.0)

    def send(self, override_percent: float, mode: int = wire.MODE_RUN, *, seq: int | None = None) -> None:
        if seq is None:
            self.seq += 1
            seq = self.seq
        frame = wire.SpeedFrame(seq=seq, override_percent=override_percent, mode=mode, valid_for_ms=self.valid_for_ms)
        try:
            self.sock.sendall(wire.encode_speed(frame))
        except OSError:
            pass

    def close(self) -> None:
        self._stop.set()
        try:
            self.sock.close()
        except OSError:
            pass
        for t in self._threads:
            t.join(1.0)


FAST = dict(port=0, reaction_delay_s=0.05, reaction_jitter_s=0.0, rapid_reaction_s=0.06,
            override_rate_percent_per_s=1000.0, stop_rate_percent_per_s=2000.0)


@pytest.fixture
def emulator():
    emu = Emulator(EmulatorConfig(**FAST))
    emu.start()
    yield emu
    emu.stop()


def _wait(predicate, timeout_s: float = 3.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def test_streams_joint_frames_at_its_period(emulator: Emulator) -> None:
    client = Client(emulator.port)
    try:
        time.sleep(1.0)
        stamps = np.array([t for t, _ in client.joints])
        seqs = [f.seq for _, f in client.joints]
        assert 100 <= len(stamps) <= 135  # 125 expected at 8 ms
        assert np.median(np.diff(stamps)) == pytest.approx(0.008, abs=0.002)
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        assert client.parser.error_count == 0
        assert all(f.positions_rad[6:] == (0.0,) * 4 for _, f in client.joints)
    finally:
        client.close()


def test_resumes_after_n_frames_and_follows_override(emulator: Emulator) -> None:
    client = Client(emulator.port, override_percent=100.0)
    try:
        assert emulator.wait_for(EmulatorState.RUNNING, 2.0)
        tr = emulator.transitions()
        assert [t.to_state for t in tr[-2:]] == [EmulatorState.STOPPED, EmulatorState.RUNNING]
        assert tr[-2].reason == StopReason.AWAITING_RESUME
        # ~5 frames at 10 ms: resume needs several frames, not one
        assert tr[-1].stamp_s - tr[-2].stamp_s >= 0.03
        assert _wait(lambda: emulator.snapshot().path_speed_fraction == pytest.approx(1.0))
        client.override_percent = 30.0
        assert _wait(lambda: emulator.snapshot().path_speed_fraction == pytest.approx(0.3, abs=1e-6))
        snap = emulator.snapshot()
        assert snap.applied_override_percent == pytest.approx(30.0, abs=1e-4)
        # progress rate of the joint stream follows the override
        t0, tau0 = time.monotonic(), emulator.snapshot().tau_s
        time.sleep(0.3)
        rate = (emulator.snapshot().tau_s - tau0) / (time.monotonic() - t0)
        assert rate == pytest.approx(0.3, rel=0.1)
    finally:
        client.close()


def test_reaction_delay_default_300_to_500_ms() -> None:
    with Emulator(EmulatorConfig(port=0)) as emu:
        time.sleep(0.6)  # the task has run longer than its reaction time
        t_connect = time.monotonic()
        client = Client(emu.port, override_percent=100.0)
        try:
            assert emu.wait_for(EmulatorState.RUNNING, 2.0)
            assert _wait(lambda: emu.snapshot().path_speed_fraction > 0.0, 2.0)
            moved_after_s = time.monotonic() - t_connect
            # the 5th run frame (~40 ms) orders SpeedRefresh 100; it acts 300-500 ms later
            assert 0.3 <= moved_after_s <= 0.6
        finally:
            client.close()


def test_stops_within_valid_for_when_pc_goes_silent(emulator: Emulator) -> None:
    client = Client(emulator.port, override_percent=100.0, valid_for_ms=40)
    try:
        assert emulator.wait_for(EmulatorState.RUNNING, 2.0)
        assert _wait(lambda: emulator.snapshot().path_speed_fraction == pytest.approx(1.0))
        client.sending = False
        t_silent = time.monotonic()
        assert emulator.wait_for(EmulatorState.STOPPED, 1.0)
        tr = emulator.transitions()[-1]
        assert tr.reason == StopReason.TIMEOUT
        # last frame was sent < 10 ms before going silent; deadline 40 ms after it
        assert tr.stamp_s - t_silent <= 0.040 + 0.010
        # the stop is immediate (no reaction delay): decel 2000 %/s -> 0 within 50 ms
        assert _wait(lambda: emulator.snapshot().path_speed_fraction == 0.0, 0.1)
        tau = emulator.snapshot().tau_s
        time.sleep(0.03)  # the frame in flight (sent up to 8 ms before standstill) has arrived
        joints = client.joints[-1][1].joints_rad
        time.sleep(0.1)
        assert emulator.snapshot().tau_s == tau
        assert client.joints[-1][1].joints_rad == joints  # the stream continues, robot still
        assert emulator.snapshot().connected
        # resumes when valid frames come back
        client.sending = True
        assert emulator.wait_for(EmulatorState.RUNNING, 1.0)
        assert _wait(lambda: emulator.snapshot().path_speed_fraction == pytest.approx(1.0))
    finally:
        client.close()


def test_stop_command_and_resume(emulator: Emulator) -> None:
    client = Client(emulator.port, override_percent=80.0)
    try:
        assert emulator.wait_for(EmulatorState.RUNNING, 2.0)
        client.mode = wire.MODE_STOP
        assert emulator.wait_for(EmulatorState.STOPPED, 1.0)
        assert emulator.snapshot().stop_reason == StopReason.STOP_COMMAND
        time.sleep(0.2)
        assert emulator.state == EmulatorState.STOPPED  # stop frames keep it stopped
        client.mode = wire.MODE_RUN
        assert emulator.wait_for(EmulatorState.RUNNING, 1.0)
    finally:
        client.close()


def test_bad_sequence_stops(emulator: Emulator) -> None:
    client = Client(emulator.port)
    try:
        assert emulator.wait_for(EmulatorState.RUNNING, 2.0)
        client.sending = False
        time.sleep(0.02)
        client.send(100.0, seq=1)  # replayed sequence number
        assert emulator.wait_for(EmulatorState.STOPPED, 1.0)
        assert emulator.snapshot().stop_reason == StopReason.BAD_SEQUENCE
        client.sending = True
        assert emulator.wait_for(EmulatorState.RUNNING, 1.0)
    finally:
        client.close()


def test_invalid_value_stops_but_keeps_connection(emulator: Emulator) -> None:
    client = Client(emulator.port)
    try:
        assert emulator.wait_for(EmulatorState.RUNNING, 2.0)
        bad = bytearray(wire.encode_speed(wire.SpeedFrame(seq=10_000, override_percent=50.0)))
        bad[20:24] = b"\x00\x00\xc0\x7f"  # NaN override
        client.sock.sendall(bytes(bad))
        assert emulator.wait_for(EmulatorState.STOPPED, 1.0)
        snap = emulator.snapshot()
        assert snap.stop_reason == StopReason.INVALID_FRAME
        assert snap.parser_errors.get("bad_value") == 1
        assert snap.connected
        assert emulator.wait_for(EmulatorState.RUNNING, 1.0)
    finally:
        client.close()


def test_garbage_closes_connection_then_accepts_new(emulator: Emulator) -> None:
    client = Client(emulator.port)
    try:
        assert emulator.wait_for(EmulatorState.RUNNING, 2.0)
        client.sock.sendall(b"\x05\x00\x00\x00garbage")
        assert emulator.wait_for(EmulatorState.WAITING, 1.0)
        assert emulator.snapshot().stop_reason == StopReason.STREAM_BROKEN
        assert client.closed.wait(1.0)
    finally:
        client.close()
    client2 = Client(emulator.port)
    try:
        assert emulator.wait_for(EmulatorState.RUNNING, 2.0)
        assert emulator.snapshot().connections == 2
    finally:
        client2.close()


def test_socket_close_stops_robot(emulator: Emulator) -> None:
    client = Client(emulator.port)
    assert emulator.wait_for(EmulatorState.RUNNING, 2.0)
    client.close()
    assert emulator.wait_for(EmulatorState.WAITING, 1.0)
    assert emulator.snapshot().stop_reason == StopReason.SOCKET_CLOSED
    assert _wait(lambda: emulator.snapshot().path_speed_fraction == 0.0, 0.5)


# ----------------------------------------------------------------- injected faults


def test_fault_silence(emulator: Emulator) -> None:
    client = Client(emulator.port)
    try:
        time.sleep(0.1)
        emulator.inject_fault(FaultKind.SILENCE, 0.2)
        time.sleep(0.02)
        n = len(client.joints)
        time.sleep(0.15)
        assert len(client.joints) == n
        time.sleep(0.15)
        assert len(client.joints) > n
    finally:
        client.close()


@pytest.mark.parametrize("kind", [FaultKind.HALF_FRAMES, FaultKind.MERGED_FRAMES])
def test_fault_split_and_merged_frames_still_parse(emulator: Emulator, kind: FaultKind) -> None:
    client = Client(emulator.port)
    try:
        time.sleep(0.05)
        emulator.inject_fault(kind, 0.3)
        time.sleep(0.45)
        seqs = [f.seq for _, f in client.joints]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        assert client.parser.error_count == 0
        stamps = np.array([t for t, _ in client.joints])
        if kind == FaultKind.MERGED_FRAMES:
            assert (np.diff(stamps) < 0.001).sum() >= 10  # pairs arrive together
    finally:
        client.close()


def test_fault_garbage_breaks_client_parser(emulator: Emulator) -> None:
    client = Client(emulator.port)
    try:
        time.sleep(0.05)
        emulator.inject_fault(FaultKind.GARBAGE)
        assert _wait(lambda: client.parser.broken, 1.0)
        assert client.parser.errors["bad_length"] == 1
    finally:
        client.close()


def test_fault_disconnect(emulator: Emulator) -> None:
    client = Client(emulator.port)
    try:
        assert emulator.wait_for(EmulatorState.RUNNING, 2.0)
        emulator.inject_fault(FaultKind.DISCONNECT)
        assert client.closed.wait(1.0)
        assert emulator.snapshot().stop_reason == StopReason.FAULT_DISCONNECT
    finally:
        client.close()


def test_status_frames_are_skipped_by_a_joint_parser() -> None:
    with Emulator(EmulatorConfig(send_status=True, **FAST)) as emu:
        client = Client(emu.port)
        try:
            time.sleep(0.35)
            assert client.parser.skipped[wire.MSG_STATUS] >= 2
            assert client.parser.error_count == 0
        finally:
            client.close()


# ----------------------------------------------------------------- whole process


@pytest.mark.slow
def test_process_prints_port_and_exits_zero_on_sigint() -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "cellguard_emulator.main", "--port", "0", "--reaction-delay-ms", "50"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("LISTENING "), line
        port = int(line.split()[1])
        client = Client(port)
        try:
            assert _wait(lambda: len(client.joints) > 20, 2.0)
            time.sleep(0.8)  # resume: the acknowledged override holds 0.5 s first
        finally:
            client.close()
        time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=5)
        assert proc.returncode == 0, err
        assert "STATE RUNNING -" in out
        assert "socket_closed" in out
    finally:
        if proc.poll() is None:
            proc.kill()


def test_limits_come_from_the_robot_model() -> None:
    # the numbers of the IRB 120 product specification, via models/irb120/irb120.urdf
    np.testing.assert_allclose(IRB120.upper_rad, [2.87979, 1.91986, 1.22173, 2.79253, 2.094395, 6.98132])
    np.testing.assert_allclose(IRB120.lower_rad, [-2.87979, -1.91986, -1.91986, -2.79253, -2.094395, -6.98132])
    np.testing.assert_allclose(IRB120.max_speed_rad_s, [4.36332, 4.36332, 4.36332, 5.58505, 5.58505, 7.33038])


def test_scheduled_fault_fires_once_after_first_connection() -> None:
    cfg = EmulatorConfig(faults=(FaultSpec(FaultKind.DISCONNECT, at_s=0.3),), **FAST)
    with Emulator(cfg) as emu:
        client = Client(emu.port)
        try:
            assert emu.wait_for(EmulatorState.RUNNING, 2.0)
            assert client.closed.wait(2.0)
            assert emu.snapshot().stop_reason == StopReason.FAULT_DISCONNECT
        finally:
            client.close()
        client2 = Client(emu.port)
        try:
            assert emu.wait_for(EmulatorState.RUNNING, 2.0)
            time.sleep(0.5)
            assert emu.state == EmulatorState.RUNNING  # not fired again
        finally:
            client2.close()


@pytest.mark.slow
def test_process_control_stdin() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "cellguard_emulator.main", "--port", "0", "--control-stdin",
         "--fault", "silence:5:1"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        assert proc.stdout.readline().startswith("LISTENING ")
        proc.stdin.write("snapshot\nfault explode\nfault garbage\nquit\n")
        proc.stdin.flush()
        out, err = proc.communicate(timeout=5)
        assert proc.returncode == 0, err
        assert "SNAPSHOT {" in out and '"state": "WAITING"' in out
        assert any(line.startswith("ERROR") and "explode" in line for line in out.splitlines())
        assert "OK fault garbage" in out
    finally:
        if proc.poll() is None:
            proc.kill()


def test_cli_rejects_bad_fault() -> None:
    from cellguard_emulator.main import parse_config

    with pytest.raises(SystemExit):
        parse_config(["--fault", "explode"])
    cfg = parse_config(["--port", "0", "--period-ms", "4", "--reaction-delay-ms", "300", "--fault", "silence:1:0.5"])
    assert cfg.emulator.joint_period_s == 0.004
    assert cfg.emulator.reaction_delay_s == 0.3
    assert cfg.emulator.faults == (FaultSpec(FaultKind.SILENCE, 1.0, 0.5),)

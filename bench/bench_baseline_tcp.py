"""The paper's architecture as a baseline: the same stages relaying over plain TCP sockets.

One process per stage, as the paper's core program relayed: mocap -> distance -> governor ->
gateway -> controller (the emulator), and gateway -> joints -> distance for the joint
angles. The stages use cellguard's own stage code (the simulated person and pose builder,
``SeparationComputer`` on the robot model, ``Governor``, the wire codec), exchange the same
protobuf messages, framed ``<u32 length><u8 stream><payload>``, keep only the newest sample of
each input (ring of depth 1, like ``cellguard.runtime.bus.Inbox``), and the gateway repeats the last
command every 10 ms. Every socket (relays and the controller link) has Nagle off
(TCP_NODELAY, TCP_QUICKACK after reads) or, for the second baseline, on (Linux defaults).

Latency as in cellguard: first write of each human-triggered command, human sample stamp to
right after the write. The mocap stage sends a fixed number of samples, then the run ends.

    python -m bench.bench_baseline_tcp                       # both variants, JSON in bench/results/
    python -m bench.bench_baseline_tcp stage NAME ...        # one stage (used internally)
"""

from __future__ import annotations

import argparse
import json
import os
import selectors
import signal
import socket
import struct
import subprocess
import sys
import time

import numpy as np

STREAMS = {1: "human", 2: "joints/raw", 3: "robot_state", 4: "separation", 5: "speed_cmd"}
STREAM_IDS = {v: k for k, v in STREAMS.items()}
_HDR = struct.Struct("<IB")
HEARTBEAT_S = 0.01
VALID_FOR_MS = 50


# ---- framing over a socket ----

def tune(sock: socket.socket, nagle: bool) -> None:
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 0 if nagle else 1)
    if not nagle and hasattr(socket, "TCP_QUICKACK"):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)


def send(sock: socket.socket, stream: str, payload: bytes) -> None:
    sock.sendall(_HDR.pack(len(payload), STREAM_IDS[stream]) + payload)


class FrameReader:
    """Incremental reader of ``<u32 length><u8 stream><payload>`` frames."""

    def __init__(self):
        self.buf = bytearray()

    def feed(self, data: bytes):
        self.buf += data
        out = []
        while len(self.buf) >= _HDR.size:
            n, sid = _HDR.unpack_from(self.buf)
            if len(self.buf) < _HDR.size + n:
                break
            out.append((STREAMS[sid], bytes(self.buf[_HDR.size:_HDR.size + n])))
            del self.buf[:_HDR.size + n]
        return out


def connect(port: int, nagle: bool, timeout_s: float = 30.0) -> socket.socket:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=1.0)
            tune(s, nagle)
            s.settimeout(None)
            return s
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def listener(port: int) -> socket.socket:
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", port))
    s.listen(8)
    return s


class Inputs:
    """Accepted relay connections; ``poll`` keeps the newest payload of each stream."""

    def __init__(self, lsock: socket.socket, nagle: bool):
        self.sel = selectors.DefaultSelector()
        self.sel.register(lsock, selectors.EVENT_READ, None)
        self.nagle = nagle
        self.latest: dict[str, tuple[bytes, int]] = {}
        self.closed = 0
        self.accepted = 0
        self.handlers = {}      # key data (a name) -> callable, for other sockets in the selector

    def poll(self, timeout_s: float) -> list[str]:
        for k, _ in self.sel.select(timeout_s):
            if isinstance(k.data, str):
                self.handlers[k.data]()
                continue
            if k.data is None:
                conn, _ = k.fileobj.accept()
                tune(conn, self.nagle)
                conn.setblocking(False)
                self.sel.register(conn, selectors.EVENT_READ, FrameReader())
                self.accepted += 1
                continue
            try:
                data = k.fileobj.recv(65536)
            except BlockingIOError:
                continue
            except OSError:
                data = b""
            receive_ns = time.time_ns()
            if not data:
                self.sel.unregister(k.fileobj)
                k.fileobj.close()
                self.closed += 1
                continue
            if not self.nagle and hasattr(socket, "TCP_QUICKACK"):
                k.fileobj.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)
            for stream, payload in k.data.feed(data):
                self.latest[stream] = (payload, receive_ns)
        return list(self.latest)

    def take(self, stream: str):
        return self.latest.pop(stream, None)


# ---- the stages ----

def stage_mocap(a) -> None:
    from cellguard.runtime.messages import Stamper, add_trace, now_ns
    from cellguard_mocap.arm_sources import SimulatedReach
    from cellguard_mocap.main import MocapSettings
    from cellguard_mocap.pose import build_pose

    settings = MocapSettings()
    base = np.eye(4)
    sim = SimulatedReach()
    out = connect(a.out_port, a.nagle)
    stamper = Stamper("mocap/sim")
    print("READY", flush=True)
    period = 1.0 / a.rate_hz
    t0 = time.monotonic()
    for i in range(a.samples):
        due = t0 + i * period
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        stamp = now_ns()
        msg = build_pose(sim.at(i * period), base, settings, stamper, stamp)
        add_trace(msg, "mocap", stamp)
        send(out, "human", msg.SerializeToString())
    out.close()


def stage_joints(a) -> None:
    from cellguard.runtime.messages import Stamper, add_trace, now_ns
    from cellguard.v1 import messages_pb2 as pb

    inputs = Inputs(listener(a.listen_port), a.nagle)
    out = connect(a.out_port, a.nagle)
    stamper = Stamper("joints")
    print("READY", flush=True)
    while not STOP:
        for stream in inputs.poll(0.05):
            payload, receive_ns = inputs.take(stream)
            sample = pb.JointSample()
            sample.ParseFromString(payload)
            state = pb.RobotState(positions_rad=list(sample.positions_rad), velocities_rad_s=[0.0] * 6,
                                  joints_stamp_ns=sample.header.stamp_ns,
                                  age_s=(now_ns() - sample.header.stamp_ns) * 1e-9)
            stamper.stamp(state)
            add_trace(state, "joints", receive_ns)
            send(out, "robot_state", state.SerializeToString())


def stage_distance(a) -> None:
    from cellguard.runtime.messages import Stamper
    from cellguard.core.robot_model import load_robot_model
    from cellguard.v1 import messages_pb2 as pb
    from cellguard.core.workspace import Workspace
    from cellguard_distance.main import DistanceSettings, SeparationComputer

    computer = SeparationComputer(Workspace(load_robot_model(None)), DistanceSettings())
    _warm_up(computer)
    inputs = Inputs(listener(a.listen_port), a.nagle)
    out = connect(a.out_port, a.nagle)
    stamper = Stamper("distance")
    print("READY", flush=True)
    while not STOP:
        ready = inputs.poll(0.05)
        if not ready:
            continue
        trigger = pb.Separation.TIMER
        receive_ns = 0
        if "robot_state" in ready:
            payload, receive_ns = inputs.take("robot_state")
            m = pb.RobotState()
            m.ParseFromString(payload)
            computer.set_robot(m)
            trigger = pb.Separation.ROBOT
        if "human" in ready:
            payload, receive_ns = inputs.take("human")
            m = pb.HumanPose()
            m.ParseFromString(payload)
            computer.set_human(m, receive_ns=receive_ns)
            trigger = pb.Separation.HUMAN
        msg = computer.compute(trigger, receive_ns)
        stamper.stamp(msg)
        send(out, "separation", msg.SerializeToString())


def _warm_up(computer) -> None:
    """One distance query before the run, so compiling the kernels is not measured."""
    from cellguard.runtime.messages import Stamper, now_ns
    from cellguard_distance.main import human_segments
    from cellguard_mocap.arm_sources import SimulatedReach
    from cellguard_mocap.main import MocapSettings
    from cellguard_mocap.pose import build_pose

    pose = build_pose(SimulatedReach().at(0.0), np.eye(4), MocapSettings(), Stamper("warm-up"), now_ns())
    for _ in range(3):
        computer.ws.min_distance(np.zeros(6), human_segments(pose))


def stage_governor(a) -> None:
    from cellguard.runtime.messages import Stamper, add_trace, now_ns, seal_speed_command
    from cellguard.v1 import messages_pb2 as pb
    from cellguard_governor.main import Governor, GovernorSettings

    gov = Governor(GovernorSettings())
    inputs = Inputs(listener(a.listen_port), a.nagle)
    out = connect(a.out_port, a.nagle)
    stamper = Stamper("governor")
    print("READY", flush=True)
    while not STOP:
        for stream in inputs.poll(0.05):
            payload, receive_ns = inputs.take(stream)
            sep = pb.Separation()
            sep.ParseFromString(payload)
            cmd = gov.on_separation(sep, now_ns())
            add_trace(cmd, "governor", receive_ns, upstream=sep.trace)
            stamper.stamp(cmd)
            seal_speed_command(cmd)
            send(out, "speed_cmd", cmd.SerializeToString())


def stage_gateway(a) -> None:
    from cellguard.runtime import wire
    from cellguard.runtime.messages import Stamper, now_ns
    from cellguard.v1 import messages_pb2 as pb

    inputs = Inputs(listener(a.listen_port), a.nagle)
    joints_out = connect(a.out_port, a.nagle)
    ctrl = connect(a.controller_port, a.nagle)
    ctrl.setblocking(False)
    inputs.sel.register(ctrl, selectors.EVENT_READ, "controller")
    parser = wire.FrameParser(expected_types=(wire.MSG_JOINT_POSITION, wire.MSG_CONTROLLER_STATUS))
    stamper = Stamper("abb-gateway")
    print("READY", flush=True)
    latencies: list[float] = []
    seq = 0
    last_cmd = None
    last_cmd_mono = 0.0
    last_write = 0.0
    frames = 0

    def write(cmd, fresh: bool):
        nonlocal seq, last_write, frames
        seq += 1
        stale = cmd is None or time.monotonic() - last_cmd_mono > 0.05
        override = 0.0 if stale or cmd.mode == pb.SpeedCommand.STOP else cmd.override_percent
        mode = wire.MODE_STOP if stale or cmd.mode == pb.SpeedCommand.STOP else wire.MODE_RUN
        ctrl.setblocking(True)
        ctrl.sendall(wire.encode_speed(wire.SpeedFrame(seq=seq, override_percent=override, mode=mode,
                                                       valid_for_ms=VALID_FOR_MS)))
        ctrl.setblocking(False)
        actuated = now_ns()
        last_write = time.monotonic()
        frames += 1
        if fresh and cmd.trigger == pb.Separation.HUMAN and cmd.human_stamp_ns > 0:
            latencies.append((actuated - cmd.human_stamp_ns) * 1e-6)

    def on_controller():
        try:
            data = ctrl.recv(65536)
        except BlockingIOError:
            return
        receive_ns = now_ns()
        if not a.nagle and hasattr(socket, "TCP_QUICKACK"):
            ctrl.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)
        for f in parser.feed(data):
            if isinstance(f, wire.JointPositionFrame):
                m = pb.JointSample(positions_rad=f.joints_rad, controller_seq=f.seq & 0xFFFFFFFF,
                                   received_ns=receive_ns)
                stamper.stamp(m, receive_ns)
                send(joints_out, "joints/raw", m.SerializeToString())

    inputs.handlers["controller"] = on_controller
    poll = inputs.poll

    try:
        while not STOP:
            timeout = max(0.0, last_write + HEARTBEAT_S - time.monotonic())
            ready = poll(timeout)
            if "speed_cmd" in ready:
                payload, _receive_ns = inputs.take("speed_cmd")
                cmd = pb.SpeedCommand()
                cmd.ParseFromString(payload)
                last_cmd, last_cmd_mono = cmd, time.monotonic()
                write(cmd, True)
            elif time.monotonic() - last_write >= HEARTBEAT_S:
                write(last_cmd, False)
    except OSError as exc:   # the emulator went first at shutdown (seen: connection reset)
        print(f"gateway stage: controller link lost: {exc}", file=sys.stderr, flush=True)
    finally:   # what was measured is kept either way
        np.save(a.results, np.array(latencies, dtype=float))
        with open(a.results + ".json", "w") as fh:
            json.dump({"frames_written": frames, "measured": len(latencies)}, fh)


STOP = False
STAGES = {"mocap": stage_mocap, "joints": stage_joints, "distance": stage_distance, "governor": stage_governor,
          "gateway": stage_gateway}


def stage_main(argv) -> int:
    global STOP
    p = argparse.ArgumentParser(prog="bench_baseline_tcp stage")
    p.add_argument("name", choices=sorted(STAGES))
    p.add_argument("--listen-port", type=int)
    p.add_argument("--out-port", type=int)
    p.add_argument("--controller-port", type=int)
    p.add_argument("--nagle", action="store_true", help="leave Nagle on (default off: TCP_NODELAY)")
    p.add_argument("--rate-hz", type=float, default=500.0)
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--results", default="")
    a = p.parse_args(argv)

    def on_signal(*_):
        global STOP
        STOP = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    STAGES[a.name](a)
    return 0


# ---- the orchestrator ----

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_line(proc, prefix: str, timeout_s: float = 60.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"stage exited before {prefix!r} (code {proc.poll()})")
        text = line.decode(errors="replace").strip()
        if text.startswith(prefix):
            return text
    raise RuntimeError(f"no {prefix!r} within {timeout_s} s")


def run_baseline(out_dir: str, *, nagle: bool, rate_hz: float, samples: int) -> dict:
    """One run of the relay chain; latency summary plus counts."""
    from cellguard.telemetry.latency import summarize_ms

    os.makedirs(out_dir, exist_ok=True)
    py = sys.executable
    env = dict(os.environ)
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = here + os.pathsep + env.get("PYTHONPATH", "")
    procs: list[subprocess.Popen] = []
    logs = []

    def start(args, name):
        log = open(os.path.join(out_dir, f"{name}.log"), "wb")
        logs.append(log)
        p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=log, stdin=subprocess.DEVNULL, env=env, cwd=here)
        procs.append(p)
        return p

    ports = {n: _free_port() for n in ("joints", "distance", "governor", "gateway")}
    flag = ["--nagle"] if nagle else []
    stage = [py, "-m", "bench.bench_baseline_tcp", "stage"]
    results = os.path.join(out_dir, "latencies.npy")
    for stale in (results, results + ".json"):   # never report an earlier run's figures
        if os.path.exists(stale):
            os.remove(stale)
    try:
        emu_bin = os.path.join(os.path.dirname(py), "cellguard-controller-emulator")
        emu = start([emu_bin, "--host", "127.0.0.1", "--port", "0"], "emulator")
        ctrl_port = int(_wait_line(emu, "LISTENING").split()[1])
        # Downstream first, so each stage's connect finds its listener.
        order = [
            ("distance", ["--listen-port", str(ports["distance"]), "--out-port", str(ports["governor"])]),
            ("governor", ["--listen-port", str(ports["governor"]), "--out-port", str(ports["gateway"])]),
            ("joints", ["--listen-port", str(ports["joints"]), "--out-port", str(ports["distance"])]),
            ("gateway", ["--listen-port", str(ports["gateway"]), "--out-port", str(ports["joints"]),
                         "--controller-port", str(ctrl_port), "--results", results]),
        ]
        started = {}
        for name, args in order:
            started[name] = start(stage + [name] + args + flag, name)
        for name, p in started.items():
            _wait_line(p, "READY", 120.0)
        time.sleep(1.0)   # joint frames flowing, first commands written
        mocap = start(stage + ["mocap", "--out-port", str(ports["distance"]), "--rate-hz", str(rate_hz),
                               "--samples", str(samples)] + flag, "mocap")
        _wait_line(mocap, "READY")
        t0 = time.monotonic()
        mocap.wait(timeout=samples / rate_hz * 3 + 60)
        elapsed = time.monotonic() - t0
        time.sleep(0.5)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for log in logs:
            log.close()
    lat = np.load(results)
    with open(results + ".json") as fh:
        counts = json.load(fh)
    return {"nagle": "on" if nagle else "off", "rate_hz": rate_hz, "samples": samples, "elapsed_s": elapsed,
            "latency_ms": summarize_ms(lat), **counts}


_CACHE: dict = {}


def run_baseline_once(out_dir: str, *, nagle: bool, rate_hz: float, samples: int) -> dict:
    """``run_baseline``, measured once per process for the same settings (``make bench`` runs
    this module and the loop benchmark, which includes the baseline in its table)."""
    k = (nagle, rate_hz, samples)
    if k not in _CACHE:
        _CACHE[k] = run_baseline(out_dir, nagle=nagle, rate_hz=rate_hz, samples=samples)
    return _CACHE[k]


def run(results_dir: str, *, rate_hz: float = 500.0,
        samples: int = int(os.environ.get("CELLGUARD_BENCH_SAMPLES", "100000"))) -> dict:
    out = {}
    for nagle in (False, True):
        name = f"tcp_nagle_{'on' if nagle else 'off'}_{int(rate_hz)}hz"
        print(f"-- {name}: {samples} samples", flush=True)
        out[name] = run_baseline_once(os.path.join(results_dir, name), nagle=nagle, rate_hz=rate_hz, samples=samples)
        print(json.dumps(out[name]["latency_ms"], default=str), flush=True)
    with open(os.path.join(results_dir, "baseline_tcp.json"), "w") as fh:
        json.dump(out, fh, indent=2, sort_keys=True)
    return out


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "stage":
        sys.exit(stage_main(sys.argv[2:]))
    run(os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))

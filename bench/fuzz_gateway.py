"""A live gateway fed random and mutated input: controller frames over TCP, commands over Zenoh.

A real ``cellguard-abb-gateway`` process, a client of a Zenoh router opened here (loopback),
connects to a TCP server here that plays the controller: it sends JOINT_POSITION frames, most
of them mutated or made wrong on purpose (each kind of error at a known place), in random
chunks, and ends each connection with a frame that breaks the stream (impossible length), a
partial frame, or a clean close. Meanwhile governor commands are published on ``speed_cmd``:
valid sealed ones and corrupted ones. What must hold, checked from outside the gateway:

- it never exits and reconnects after every break (connections == breaks + 1);
- every valid joint frame, and only those, is published on ``joints/raw`` (the gateway's own
  count) with its positions and sequence, in order (the bus may drop some of a burst:
  counted, not a failure);
- every bad frame is counted by kind on ``health/abb-gateway`` (``controller_<kind>``), exactly
  as many as were sent of that kind;
- every corrupted command is refused (``refused_commands``) and answered with a stop frame
  (an ``actuation`` record ``refused command``, mode STOP, 0 %), one per corrupted command;
  a byte flip that decodes to the very same command (bits of the crc32 varint that protobuf
  drops when it reads a uint32: about 1 flip in 2,000) is not a bad input and is counted apart;
- every speed frame the gateway writes is a valid frame (parsed by ``wire.FrameParser``) with a
  strictly increasing sequence within its connection.

The expected count of each error kind comes from how each frame was made, not from the parser.
Used by the fuzz benchmark (100,000 frames) and, small, by tests/test_fuzz_corpus.py.
"""

from __future__ import annotations

import math
import os
import random
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from cellguard.runtime import wire
from cellguard.runtime.messages import Stamper, seal_speed_command
from cellguard.runtime.streams import encoding_for, key
from cellguard.v1 import messages_pb2 as pb

PREFIX = "cellguard/@v1/cell1/irb120/"
# Kinds of controller frame made here, and the parser error kind each must be counted as.
FRAME_KINDS = {
    "valid": None,
    "mutated_valid": None,          # body bytes flipped, still finite: a valid frame
    "nan_joint": wire.ErrorKind.BAD_VALUE,
    "mutated_nonfinite": wire.ErrorKind.BAD_VALUE,
    "bad_comm_type": wire.ErrorKind.BAD_COMM_TYPE,
    "bad_reply_code": wire.ErrorKind.BAD_REPLY_CODE,
    "unknown_type": wire.ErrorKind.UNKNOWN_TYPE,
    "speed_frame": wire.ErrorKind.UNKNOWN_TYPE,   # a speed frame sent the wrong way
    "skippable": None,              # a stock abb_driver STATUS frame: skipped without error
}
ENDINGS = {"break_length": wire.ErrorKind.BAD_LENGTH, "break_known_type": wire.ErrorKind.BAD_LENGTH,
           "truncated": wire.ErrorKind.TRUNCATED, "clean": None}


def _venv_bin(name: str) -> str:
    return os.path.join(os.path.dirname(sys.executable), name)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


@dataclass
class Expected:
    joints: list = field(default_factory=list)          # (seq, positions) of every valid frame, in order
    errors: Counter = field(default_factory=Counter)    # parser kind -> count
    kinds: Counter = field(default_factory=Counter)     # what was made, by kind
    frames: int = 0
    connections_broken: int = 0


class FrameMaker:
    """Controller frames of each kind, from a seeded generator."""

    UNKNOWN_TYPES = [t for t in (2, 77, 999, 4242, 65535, -5) if t not in wire.FRAME_LENGTH_BY_TYPE]

    def __init__(self, rng: random.Random):
        self.rng = rng
        self.seq = 0

    def _joints(self) -> list[float]:
        return [_f32(self.rng.uniform(-2.5, 2.5)) for _ in range(6)] + [0.0] * (wire.N_JOINT_SLOTS - 6)

    def valid(self) -> tuple[bytes, tuple]:
        self.seq = (self.seq + 1) & 0x7FFFFFFF
        q = self._joints()
        frame = wire.JointPositionFrame(seq=self.seq, positions_rad=tuple(q))
        return wire.encode(frame), (self.seq, tuple(q))

    def make(self, kind: str) -> tuple[bytes, tuple | None]:
        rng = self.rng
        if kind == "valid":
            return self.valid()
        data, joint = self.valid()
        buf = bytearray(data)
        if kind in ("mutated_valid", "mutated_nonfinite"):
            # Flip bytes in the body (seq and joints) until the frame is of the kind asked for.
            while True:
                buf = bytearray(data)
                for _ in range(rng.randint(1, 4)):
                    buf[rng.randrange(16, len(buf))] ^= rng.randrange(1, 256)
                seq, *q = struct.unpack_from("<i10f", buf, 16)
                finite = all(math.isfinite(x) for x in q)
                if finite == (kind == "mutated_valid"):
                    return bytes(buf), ((seq, tuple(q)) if finite else None)
        if kind == "nan_joint":
            struct.pack_into("<f", buf, 20 + 4 * rng.randrange(10), rng.choice([math.nan, math.inf, -math.inf]))
        elif kind == "bad_comm_type":
            struct.pack_into("<i", buf, 8, rng.choice([0, 2, 3, -1, rng.randrange(4, 1 << 30)]))
        elif kind == "bad_reply_code":
            struct.pack_into("<i", buf, 12, rng.choice([1, 2, 3, -1, rng.randrange(4, 1 << 30)]))
        elif kind == "unknown_type":
            length = rng.randrange(wire.MIN_FRAME_LENGTH, wire.MAX_FRAME_LENGTH + 1)
            body = rng.randbytes(length - 4)
            return struct.pack("<ii", length, rng.choice(self.UNKNOWN_TYPES)) + body, None
        elif kind == "speed_frame":
            return wire.encode(wire.SpeedFrame(seq=rng.randrange(1, 1 << 31), override_percent=50.0,
                                               mode=wire.MODE_RUN, valid_for_ms=50)), None
        elif kind == "skippable":
            length = wire.FRAME_LENGTH_BY_TYPE[wire.MSG_STATUS]
            return struct.pack("<iiii", length, wire.MSG_STATUS, 1, 0) + rng.randbytes(length - 12), None
        return bytes(buf), None

    def ending(self, kind: str) -> bytes:
        rng = self.rng
        if kind == "break_length":
            length = rng.choice([rng.randrange(-(1 << 31), wire.MIN_FRAME_LENGTH),
                                 rng.randrange(wire.MAX_FRAME_LENGTH + 1, 1 << 31)])
            return struct.pack("<i", length) + rng.randbytes(rng.randrange(0, 40))
        if kind == "break_known_type":
            wrong = rng.choice([n for n in range(wire.MIN_FRAME_LENGTH, wire.MAX_FRAME_LENGTH + 1)
                                if n != wire.JOINT_POSITION_LENGTH])
            return struct.pack("<ii", wrong, wire.MSG_JOINT_POSITION) + rng.randbytes(rng.randrange(0, 40))
        if kind == "truncated":
            data, _ = self.valid()
            self.seq -= 1                        # never published: its sequence is used again
            return data[:rng.randrange(1, len(data))]
        return b""


class SpeedReader(threading.Thread):
    """Reads what the gateway writes on one connection: speed frames, checked."""

    def __init__(self, sock: socket.socket, report: Counter):
        super().__init__(daemon=True)
        self.sock, self.report = sock, report
        self.parser = wire.FrameParser(expected_types=(wire.MSG_SPEED,))
        self.last_seq = None

    def run(self) -> None:
        while True:
            try:
                data = self.sock.recv(65536)
            except OSError:
                break
            if not data:
                break
            for f in self.parser.feed(data):
                self.report["speed_frames"] += 1
                self.report["speed_frames_stop" if f.mode == wire.MODE_STOP else "speed_frames_run"] += 1
                if not wire.sequence_is_newer(self.last_seq, f.seq):
                    self.report["speed_seq_errors"] += 1
                self.last_seq = f.seq
            if self.parser.error_count:
                self.report["speed_frame_errors"] += self.parser.error_count
                self.parser = wire.FrameParser(expected_types=(wire.MSG_SPEED,))


def _decodes_to(data: bytes, cmd: pb.SpeedCommand) -> bool:
    msg = pb.SpeedCommand()
    try:
        msg.ParseFromString(data)
    except Exception:       # noqa: BLE001 - any failure: it does not decode to the command
        return False
    return msg == cmd


def run_campaign(*, frames: int = 100_000, commands: int = 20_000, seed: int = 1, frames_per_connection: int = 800,
                 workdir: str | Path = "/tmp", command_rate_hz: float = 1000.0, log=print) -> dict:
    """The campaign; a report with the expected and observed counts and ``failures`` (empty
    when every property held)."""
    from cellguard.runtime.bus import open_session
    from cellguard.runtime.config import BusSettings

    rng = random.Random(seed)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_session(BusSettings(mode="router", listen=(endpoint,)))
    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", 0))
    server.listen(4)
    port = server.getsockname()[1]
    lock = threading.Lock()
    published_joints: list = []
    actuation = Counter()
    health: dict = {}

    def on_joints(sample):
        m = pb.JointSample()
        m.ParseFromString(sample.payload.to_bytes())
        with lock:
            published_joints.append((m.controller_seq, tuple(m.positions_rad)))

    def on_actuation(sample):
        m = pb.Actuation()
        m.ParseFromString(sample.payload.to_bytes())
        with lock:
            actuation[m.reason] += 1
            if m.reason == "refused command" and (m.mode != pb.SpeedCommand.STOP or m.override_percent != 0.0):
                actuation["refused_but_not_stop"] += 1

    def on_health(sample):
        m = pb.Health()
        m.ParseFromString(sample.payload.to_bytes())
        with lock:
            health["latest"] = m

    subs = [router.declare_subscriber(PREFIX + "joints/raw", on_joints),
            router.declare_subscriber(PREFIX + "actuation", on_actuation),
            router.declare_subscriber(PREFIX + "health/abb-gateway", on_health)]
    cmd_pub = router.declare_publisher(key("cell1", "irb120", "speed_cmd"), encoding=encoding_for(pb.SpeedCommand))
    log_path = Path(workdir) / "fuzz-gateway.log"
    proc = subprocess.Popen([_venv_bin("cellguard-abb-gateway"), "-m", "client", "-e", endpoint,
                             "--controller", f"tcp://127.0.0.1:{port}", "--backoff-initial-s", "0.01",
                             # this process (router, publisher, readers) is not real-time: a
                             # command it held back is not refused as delayed, so every refusal
                             # counted is one of the corrupted commands
                             "--command-max-delay-s", "1.0"],
                            stdout=open(log_path, "wb"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    expected = Expected()
    written = Counter()
    sent_commands = Counter()
    maker = FrameMaker(rng)
    kinds = list(FRAME_KINDS)
    weights = [30, 20, 8, 8, 8, 8, 8, 5, 5]
    stop_commands = threading.Event()
    started = time.monotonic()

    def publish_commands():
        """Valid sealed commands and corrupted ones (one byte changed: the CRC or the decoder
        refuses it), at ``command_rate_hz``."""
        st = Stamper("governor")
        crng = random.Random(seed + 1)
        period = 1.0 / command_rate_hz
        next_t = time.monotonic()
        while not stop_commands.is_set() and sum(sent_commands.values()) < commands:
            cmd = pb.SpeedCommand(override_percent=crng.uniform(0, 100), mode=pb.SpeedCommand.RUN,
                                  distance_m=1.0, state="RUN", reason="fuzz")
            st.stamp(cmd)
            seal_speed_command(cmd)
            data = bytearray(cmd.SerializeToString())
            if crng.random() < 0.3:
                data[crng.randrange(len(data))] ^= crng.randrange(1, 256)
                if _decodes_to(bytes(data), cmd):
                    # A flip in bits a uint32 varint drops (the crc32 field's last byte): the
                    # same command decodes, so it is not a bad input and may be taken.
                    sent_commands["corrupted_same_content"] += 1
                else:
                    sent_commands["corrupted"] += 1
            else:
                sent_commands["valid"] += 1
            cmd_pub.put(bytes(data))
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))

    failures: list[str] = []
    connections = 0
    commander = None
    try:
        while expected.frames < frames:
            server.settimeout(30)
            try:
                conn, _ = server.accept()
            except socket.timeout:
                failures.append(f"the gateway did not reconnect within 30 s (after {connections} connections)")
                break
            connections += 1
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            reader = SpeedReader(conn, written)
            reader.start()
            if commander is None:
                time.sleep(0.3)       # the gateway's subscription is declared (it is connected)
                commander = threading.Thread(target=publish_commands, daemon=True)
                commander.start()
            stream = bytearray()
            n = min(frames_per_connection, frames - expected.frames)
            for kind in rng.choices(kinds, weights, k=n):
                data, joint = maker.make(kind)
                stream += data
                expected.kinds[kind] += 1
                if FRAME_KINDS[kind] is not None:
                    expected.errors[FRAME_KINDS[kind]] += 1
                if joint is not None:
                    expected.joints.append((joint[0] & 0xFFFFFFFF, joint[1][:wire.N_ROBOT_JOINTS]))
            expected.frames += n
            ending = rng.choice(list(ENDINGS)) if expected.frames < frames else "clean"
            stream += maker.ending(ending)
            expected.kinds["end_" + ending] += 1
            if ENDINGS[ending] is not None:
                expected.errors[ENDINGS[ending]] += 1
            pos = 0
            try:
                while pos < len(stream):
                    step = rng.choice([1, 7, 60, 61, 200, 1500, 8000])
                    conn.sendall(stream[pos:pos + step])
                    pos += step
                    if rng.random() < 0.02:
                        time.sleep(0.001)
            except OSError as exc:
                failures.append(f"connection {connections}: send failed: {exc}")
            if ending.startswith("break"):
                expected.connections_broken += 1
                conn.settimeout(10)                  # the gateway closes its side
                reader.join(10)
            else:
                # Close only once the gateway has read everything: its joints are all out, or
                # none came for 0.3 s (the bus may drop some of a burst, see below).
                deadline = time.monotonic() + 10
                last_n, last_change = -1, time.monotonic()
                while time.monotonic() < deadline:
                    with lock:
                        n = len(published_joints)
                    if n >= len(expected.joints):
                        break
                    if n != last_n:
                        last_n, last_change = n, time.monotonic()
                    elif time.monotonic() - last_change > 0.3:
                        break
                    time.sleep(0.005)
                time.sleep(0.01)
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            conn.close()
            reader.join(5)
            if proc.poll() is not None:
                failures.append(f"the gateway exited with {proc.returncode}")
                break
        stop_commands.set()
        if commander is not None:
            commander.join(60)
        # Settle: the last records and a health message after them.
        time.sleep(1.5)
    finally:
        stop_commands.set()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                failures.append("the gateway did not stop on SIGINT")
        for s in subs:
            s.undeclare()
        router.close()
        server.close()
    elapsed = time.monotonic() - started
    counters = dict(health["latest"].counters) if "latest" in health else {}
    observed_errors = {k: counters.get(f"controller_{k}", 0) for k in wire.ErrorKind}
    for kind in wire.ErrorKind:
        if kind == wire.ErrorKind.AFTER_BROKEN:
            continue                      # the gateway stops reading once the stream broke
        if observed_errors[kind] != expected.errors.get(kind, 0):
            failures.append(f"controller_{kind}: counted {observed_errors[kind]}, sent {expected.errors.get(kind, 0)}")
    # The gateway publishes every valid frame (its own count) and nothing else; what reaches
    # this subscriber is those samples in order, less any the bus dropped (the publishers use
    # CongestionControl.DROP: a burst of ~130 frames in one read can overflow a queue).
    if counters.get("joint_frames", 0) != len(expected.joints):
        failures.append(f"the gateway published {counters.get('joint_frames', 0)} joint samples, "
                        f"{len(expected.joints)} valid frames were sent")
    it = iter(expected.joints)
    stray = [j for j in published_joints if not any(j == e for e in it)]
    if stray:
        failures.append(f"joints/raw: {len(stray)} samples published that were not valid frames sent, "
                        f"in that order (first {stray[0]})")
    if proc.returncode not in (0, None) and not any("exited" in f for f in failures):
        failures.append(f"the gateway exited with {proc.returncode}")
    if counters.get("refused_commands", 0) != sent_commands["corrupted"]:
        failures.append(f"refused_commands {counters.get('refused_commands', 0)}, corrupted commands sent "
                        f"{sent_commands['corrupted']}")
    if actuation["refused command"] < sent_commands["corrupted"] - counters.get("writes_skipped_disconnected", 0):
        failures.append(f"stop frames for refused commands: {actuation['refused command']}, "
                        f"corrupted commands {sent_commands['corrupted']}")
    if actuation["refused_but_not_stop"]:
        failures.append(f"{actuation['refused_but_not_stop']} refused commands answered with something else than stop")
    if written["speed_frame_errors"] or written["speed_seq_errors"]:
        failures.append(f"gateway wrote {written['speed_frame_errors']} bad speed frames, "
                        f"{written['speed_seq_errors']} out of sequence")
    report = {
        "frames": expected.frames, "connections": connections, "seconds": round(elapsed, 1),
        "frames_per_s": round(expected.frames / elapsed, 1) if elapsed else None,
        "made": dict(sorted(expected.kinds.items())),
        "expected_errors": {str(k): v for k, v in sorted(expected.errors.items())},
        "counted_errors": {str(k): v for k, v in observed_errors.items() if v or k in expected.errors},
        "joints_valid_sent": len(expected.joints), "joints_published": counters.get("joint_frames", 0),
        "joints_received_here": len(published_joints),
        "joints_dropped_by_bus": len(expected.joints) - len(published_joints),
        "commands": dict(sent_commands), "refused_commands": counters.get("refused_commands", 0),
        "stop_frames_for_refused": actuation["refused command"],
        "speed_frames_written": written["speed_frames"], "speed_frames_run": written["speed_frames_run"],
        "gateway_counters": dict(sorted(counters.items())),
        "gateway_exit_code": proc.returncode, "crashes": 0 if proc.returncode in (0, None) else 1,
        "failures": failures, "log": str(log_path),
    }
    log(f"fuzz-gateway: {expected.frames} frames over {connections} connections in {elapsed:.0f} s; "
        f"{len(failures)} failures")
    return report

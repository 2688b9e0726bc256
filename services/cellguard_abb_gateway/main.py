"""cellguard-abb-gateway: the PC side of the robot controller link.

Behaviour: a TCP client of the controller (Nagle off). Publishes every JOINT_POSITION frame
it receives on ``joints/raw`` (or, with ``joints_source egm``, every EGM joint feedback
datagram, :mod:`cellguard_abb_gateway.egm_link`; with ``protocol abb_driver`` numbered by the
gateway, since that state server sends sequence 0). Writes every valid governor command as a speed frame at once,
and at least every ``heartbeat_period_s`` repeats the last one; when the newest valid command
is older than ``command_stale_s`` (or there is none) it writes stop (mode 1, 0 %) instead.
Publishes one ``actuation`` record per frame written, stamped right after the write.
Inputs: ``speed_cmd`` (cellguard.v1.SpeedCommand); the controller's frames.
Publishes every controller status frame (msg_type 1311: the override the motion task applied,
the program state) on ``controller_status``.
Outputs: ``joints/raw`` (cellguard.v1.JointSample), ``controller_status``
(cellguard.v1.ControllerStatus), ``actuation`` (cellguard.v1.Actuation), ``health/abb-gateway``.
Failure behaviour: a command that is malformed, fails its CRC-32, comes from another source
than ``governor_source_id``, repeats or goes back in sequence, follows a sequence gap (a lost
command), is older than ``command_max_delay_s`` by its stamp, or is stamped more than
``command_clock_tolerance_s`` in the future is refused (logged, counted)
and the frame written is stop. A controller frame with an impossible length drops the
connection (the controller stops on the closed socket) and reconnects with backoff; a lost
connection is re-established with backoff; the controller itself stops when no valid frame
arrives within ``valid_for_ms``.
"""

from __future__ import annotations

import collections
import sys
import threading
import time
from dataclasses import dataclass

from cellguard.runtime import joint_sources, wire
from cellguard.runtime.bus import Received, Wake
from cellguard.runtime.config import ConfigError, ProcessSettings, parse_service_command_line
from cellguard.runtime.messages import MessageError, Stamper, add_trace, check_speed_command, decode_received, now_ns
from cellguard.runtime.service import EXPIRY_SLACK_S, ServiceRuntime
from cellguard.v1 import messages_pb2 as pb
from cellguard.runtime.egm_feedback import DEFAULT_EGM_PORT
from cellguard_abb_gateway.controller_link import ControllerAddressError, ControllerLink, parse_controller_url
from cellguard_abb_gateway.egm_link import EgmAddressError, EgmReceiver, parse_udp_url

STOP = pb.SpeedCommand.STOP
# cellguard: the RAPID background task of rapid/ (or the emulator): joints in, speed frames out.
# abb_driver: an unmodified ROS-Industrial abb_driver state server (port 11002, JOINT_POSITION at
# 10-50 Hz, ROBOT_STATUS skipped): a joints-only source with NO speed path — the robot's speed is
# not governed in this mode, so it suits monitoring and recording, never protection.
PROTOCOLS = frozenset({"cellguard", "abb_driver"})
# Where joints/raw comes from: link (the JOINT_POSITION frames of the controller link) or egm
# (ABB EGM position streaming over UDP, feedback only; the speed path stays on the link).
JOINTS_SOURCES = frozenset({"link", "egm"})


@dataclass(frozen=True)
class GatewaySettings:
    controller: str = f"tcp://127.0.0.1:{wire.DEFAULT_CONTROLLER_PORT}"   # the controller's speed/joint server (RAPID socket task)
    heartbeat_period_s: float = wire.SPEED_HEARTBEAT_PERIOD_MS / 1000   # the last command repeated at least this often, s
    command_stale_s: float = 0.05         # no valid command for this long: stop (mode 1, 0 %) is written, s
    command_max_delay_s: float = 0.05     # a command older than this (by its stamp) is refused: delayed
    command_clock_tolerance_s: float = 0.02   # a command stamped further ahead than this is refused: clocks disagree, s
    valid_for_ms: int = wire.DEFAULT_VALID_FOR_MS   # each speed frame's validity at the controller: it stops when none newer came, ms
    governor_source_id: str = "governor"  # commands from any other source are refused
    backoff_initial_s: float = 0.05       # first reconnect delay after a lost connection, s (doubling)
    backoff_max_s: float = 2.0            # longest reconnect delay, s
    joints_stale_s: float = 0.05          # connected but no joint frame for this long: counted, reported
    protocol: str = "cellguard"           # cellguard (our RAPID task: joints + speed) | abb_driver (joints only)
    joints_source: str = "link"           # link (JOINT_POSITION on the controller link) | egm (EGM datagrams)
    egm_listen: str = f"udp://127.0.0.1:{DEFAULT_EGM_PORT}"   # where EGM datagrams arrive (the UDPUC device's remote address)

    def __post_init__(self):
        if self.protocol not in PROTOCOLS:
            raise ConfigError(f"protocol {self.protocol!r}: must be one of {sorted(PROTOCOLS)}")
        if self.joints_source not in JOINTS_SOURCES:
            raise ConfigError(f"joints_source {self.joints_source!r}: must be one of {sorted(JOINTS_SOURCES)}")
        if self.joints_source == "egm" and self.protocol != "cellguard":
            raise ConfigError("joints_source egm needs protocol cellguard (EGM gives joints; the speed path is "
                              "cellguard's RAPID task)")
        try:
            parse_udp_url(self.egm_listen)
        except EgmAddressError as exc:
            raise ConfigError(str(exc)) from None
        try:
            parse_controller_url(self.controller)
        except ControllerAddressError as exc:
            raise ConfigError(str(exc)) from None
        if not 0 < self.heartbeat_period_s <= 0.1:
            raise ConfigError(f"heartbeat_period_s {self.heartbeat_period_s}: must be within (0, 0.1] s")
        if not self.heartbeat_period_s <= self.command_stale_s <= 1.0:
            raise ConfigError(f"command_stale_s {self.command_stale_s}: must be within [heartbeat_period_s, 1] s")
        if not 0 < self.command_max_delay_s <= 1.0:
            raise ConfigError(f"command_max_delay_s {self.command_max_delay_s}: must be within (0, 1] s")
        if not 0 < self.command_clock_tolerance_s <= 1.0:
            raise ConfigError(f"command_clock_tolerance_s {self.command_clock_tolerance_s}: must be within (0, 1] s")
        if not wire.VALID_FOR_MIN_MS <= self.valid_for_ms <= wire.VALID_FOR_MAX_MS:
            raise ConfigError(f"valid_for_ms {self.valid_for_ms}: must be within "
                              f"{wire.VALID_FOR_MIN_MS}..{wire.VALID_FOR_MAX_MS}")


class CommandGate:
    """Black-channel checks on governor commands: decode, CRC-32 (corruption), source
    (masquerade), sequence (repetition, insertion, and loss), stamp age (delay), values."""

    def __init__(self, governor_source_id: str, *, max_delay_s: float = 0.05, clock_tolerance_s: float = 0.02,
                 restart_quiet_s: float = 0.05):
        self.governor_source_id = governor_source_id
        self.max_delay_s = max_delay_s
        self.clock_tolerance_s = clock_tolerance_s
        # A governor that restarts begins its sequence at 1 again. Once no command has been
        # accepted for restart_quiet_s (the gateway is already writing stop), a lower sequence
        # is taken as a new incarnation; a replay of old commands still fails the stamp-age check.
        self.restart_quiet_s = restart_quiet_s
        self.restarts = 0
        self.repeats = 0        # commands refused for a sequence that repeats or goes back
        self._last_accept_mono = None
        self.last_seq = 0
        self._taken = 0
        self._base = None   # (seq, samples taken, ring drops) when the loss count was last zero

    def accept(self, received, *, now: int | None = None, dropped_total: int | None = None) -> pb.SpeedCommand:
        """Check an Inbox sample; the command, or MessageError naming the sample's key.

        ``dropped_total``: the inbox's count of samples it overwrote itself (ring of depth 1).
        A sequence gap those do not explain is a loss on the way. Counts are cumulative, so a
        drop counted early never hides a later loss for long and never raises a false one.
        """
        source = received.key
        self._taken += 1
        cmd = decode_received("speed_cmd", received)
        check_speed_command(cmd, source=source)
        if cmd.header.source_id != self.governor_source_id:
            raise MessageError(source, f"speed command from {cmd.header.source_id!r}, "
                                       f"only {self.governor_source_id!r} may command the robot")
        seq = cmd.header.seq
        quiet = self._last_accept_mono is not None and time.monotonic() - self._last_accept_mono > self.restart_quiet_s
        if seq <= self.last_seq and quiet and seq < self.last_seq:
            self.restarts += 1                       # the governor restarted: a new sequence
            self.last_seq, self._base = 0, None
        if seq <= self.last_seq:
            self.repeats += 1                        # what two delivery paths would show
            raise MessageError(source, f"speed command seq {seq} repeats or goes back "
                                       f"(last {self.last_seq})")
        self.last_seq = seq
        if dropped_total is not None:
            if self._base is None:
                self._base = (seq, self._taken, dropped_total)
            else:
                seq0, taken0, dropped0 = self._base
                skipped = (seq - seq0) - (self._taken - taken0)
                if skipped > dropped_total - dropped0:
                    lost = skipped - (dropped_total - dropped0)
                    self._base = (seq, self._taken, dropped_total)   # report each loss once
                    raise MessageError(source, f"speed command seq {seq}: {lost} command(s) lost on the way")
        age_s = ((now_ns() if now is None else now) - cmd.header.stamp_ns) * 1e-9
        if age_s > self.max_delay_s:
            raise MessageError(source, f"speed command seq {seq} is {age_s * 1000:.1f} ms old "
                                       f"(limit {self.max_delay_s * 1000:.0f} ms): delayed")
        if age_s < -self.clock_tolerance_s:
            raise MessageError(source, f"speed command seq {seq} is stamped {-age_s * 1000:.1f} ms in the future")
        self._last_accept_mono = time.monotonic()
        return cmd


class OwnSequence:
    """Sequence numbers for a source that sends none (abb_driver: ``sequence_id`` is always 0):
    1, 2, 3 ... for the life of the gateway (wrapping as the wire's do), so a reconnect never
    makes them go back."""

    def __init__(self):
        self._seq = 0

    def next(self) -> int:
        self._seq = wire.next_sequence(self._seq)   # wraps to 0 after INT32_MAX, as a controller's
        return self._seq


class JointsWatch:
    """Counts episodes of a connected controller whose joint frames stopped coming."""

    def __init__(self, stale_s: float):
        self.stale_s = stale_s
        self.stale = False

    def check(self, rt, connected: bool, last_frame_mono: float) -> None:
        stale = connected and time.monotonic() - last_frame_mono > self.stale_s
        if stale and not self.stale:
            rt.error("stale_joints", f"controller connected but no joint frame for more than "
                                     f"{self.stale_s * 1000:.0f} ms")
        self.stale = stale


_TRI = {wire.TRI_UNKNOWN: pb.ControllerStatus.TRI_UNKNOWN, wire.TRI_FALSE: pb.ControllerStatus.TRI_FALSE,
        wire.TRI_TRUE: pb.ControllerStatus.TRI_TRUE}


def controller_status_message(f: "wire.ControllerStatusFrame", receive_ns: int) -> pb.ControllerStatus:
    """The bus message of a controller status frame (proto/WIRE.md, msg_type 1311)."""
    return pb.ControllerStatus(
        acknowledged=f.acknowledged,
        applied_override_percent=f.applied_override_percent if f.acknowledged else 0.0,
        commanded_override_percent=f.commanded_override_percent,
        program_state=f.program_state, held=_TRI[f.held], settled=_TRI[f.settled],
        controller_seq=f.seq & 0xFFFFFFFF, received_ns=receive_ns)


class SpeedWriter:
    """The speed path. Each governor command is checked and written from the Zenoh callback
    thread itself (no hand-off to another thread: that wake-up was most of the gateway's
    latency); the service loop writes the heartbeat (the last safe command again, or stop
    once it is stale) when no frame went out for ``heartbeat_period_s``. One lock orders the
    two writers. The ``actuation`` records are queued for the loop to publish (telemetry,
    off the critical path); they carry the stamp taken right after the write."""

    def __init__(self, rt, link: ControllerLink, gate: CommandGate, settings: GatewaySettings):
        self.rt, self.link, self.gate, self.settings = rt, link, gate, settings
        self._lock = threading.Lock()
        self._records: collections.deque = collections.deque()   # appended under the lock
        self._records_wake = Wake()
        self.last_cmd: pb.SpeedCommand | None = None
        self.last_cmd_mono = 0.0
        self.last_write_mono = 0.0

    # ---- Zenoh callback thread
    def on_sample(self, sample) -> None:
        receive_ns = time.time_ns()
        try:
            rec = Received(sample.payload.to_bytes(), receive_ns, str(sample.key_expr), str(sample.encoding))
            with self._lock:
                repeats_before = self.gate.repeats
                try:
                    # No local ring here: every sample is checked, so any sequence gap is a loss.
                    fresh = self.gate.accept(rec, now=now_ns(), dropped_total=0)
                except MessageError as exc:
                    self.rt.error("refused_commands", str(exc))
                    if self.gate.repeats != repeats_before:
                        self.rt.count("refused_command_repeats")
                    self.last_cmd = None  # a refused command ends the right to move
                    self._write(None, "refused command", receive_ns)
                else:
                    self.last_cmd, self.last_cmd_mono = fresh, time.monotonic()
                    self._write(fresh, "command", receive_ns)
        except Exception as exc:  # never let a callback die silently: stop and say why
            self.rt.error("internal", f"speed_cmd callback: {type(exc).__name__}: {exc}")
            with self._lock:
                self.last_cmd = None
                self._write(None, "internal error", receive_ns)

    # ---- service loop
    def heartbeat_due_in_s(self) -> float:
        """Until the next heartbeat, or sooner when the last command goes stale first (so the
        stop goes out at command_stale_s, not up to one heartbeat later)."""
        now = time.monotonic()
        due = self.last_write_mono + self.settings.heartbeat_period_s - now
        if self.last_cmd is not None:
            due = min(due, self.last_cmd_mono + self.settings.command_stale_s + EXPIRY_SLACK_S - now)
        return max(0.0, due)

    def heartbeat(self) -> None:
        with self._lock:
            now = time.monotonic()
            expired = self.last_cmd is not None and now - self.last_cmd_mono > self.settings.command_stale_s
            if expired or now - self.last_write_mono >= self.settings.heartbeat_period_s:
                self._write(None, "heartbeat", 0)

    def stop_for_exit(self) -> None:
        with self._lock:
            self.last_cmd = None
            self.link.write_speed(0.0, int(STOP), self.settings.valid_for_ms)

    def publish_records(self, pub, stamper: Stamper, timeout_s: float) -> None:
        """Publish queued actuation records, waiting up to ``timeout_s`` for the first."""
        if not self._records:
            self._records_wake.wait(timeout_s)
        self._records_wake.clear()
        while self._records:
            act = self._records.popleft()
            stamper.stamp(act)
            pub.put(act)

    # ---- under the lock
    def _write(self, fresh: pb.SpeedCommand | None, reason: str, receive_ns: int) -> None:
        settings = self.settings
        now_mono = time.monotonic()
        cmd = self.last_cmd
        if cmd is None or now_mono - self.last_cmd_mono > settings.command_stale_s:
            if cmd is not None:
                reason = f"stale command ({(now_mono - self.last_cmd_mono) * 1000:.0f} ms old)"
                self.rt.count("stale_command_stops")   # once per episode: it is forgotten now
                self.last_cmd = None
            elif reason == "heartbeat":
                reason = "no command"
            override, mode, cmd = 0.0, STOP, None
        else:
            override, mode = cmd.override_percent, cmd.mode
            if mode == STOP:
                override = 0.0
        seq = self.link.write_speed(override, int(mode), settings.valid_for_ms)
        actuated_ns = now_ns()
        self.last_write_mono = time.monotonic()
        if seq is None:
            self.rt.count("writes_skipped_disconnected")
            return
        act = pb.Actuation(actuated_stamp_ns=actuated_ns, override_percent=override, mode=mode,
                           controller_seq=seq, fresh=fresh is not None and cmd is fresh, reason=reason)
        if cmd is not None:
            act.origin_stamp_ns = cmd.human_stamp_ns
            act.command_seq = cmd.header.seq
            act.trigger = cmd.trigger
        if act.fresh:
            add_trace(act, "gateway", receive_ns, actuated_ns, upstream=cmd.trace)
        self._records.append(act)
        self._records_wake.set()
        self.rt.count("frames_written")


class ControllerInput:
    """What comes from the controller, to the bus: joint frames on ``joints/raw`` (from the
    link, or with ``joints_source egm`` from EGM datagrams), status frames on
    ``controller_status``; the link's state and parser errors to health. Called from the
    link's reader thread (and the EGM receiver's); keeps when the newest joint frame arrived,
    for the stale-joints watch of the service loop."""

    def __init__(self, rt, settings: GatewaySettings, host: str, port: int):
        self.rt, self.host, self.port = rt, host, port
        self.joints_pub = rt.publisher("joints/raw")
        self.status_pub = rt.publisher("controller_status")
        self.status_stamper = Stamper("abb-gateway")
        self.joint_stamper = Stamper("abb-gateway")
        self.last_controller_seq: int | None = None
        self.last_frame_mono = 0.0     # when the newest joint frame arrived (reader thread writes it)
        # abb_driver's state server sends sequence_id 0 in every frame: the gateway numbers the
        # frames itself, in arrival order, across reconnects (TCP neither repeats nor reorders
        # within a connection, so this is the order the controller sent them).
        self.own_seq = OwnSequence() if settings.protocol == "abb_driver" else None
        self.egm: EgmReceiver | None = None   # set when joints come from EGM

    def publish_joints(self, positions_rad, seq: int, receive_ns: int) -> None:
        msg = pb.JointSample(positions_rad=positions_rad, controller_seq=seq & 0xFFFFFFFF,
                             received_ns=receive_ns)
        self.joint_stamper.stamp(msg, receive_ns)
        self.joints_pub.put(msg)
        self.rt.count("joint_frames")
        self.last_frame_mono = time.monotonic()

    def on_frames(self, frames, receive_ns: int) -> None:
        rt = self.rt
        for f in frames:
            if isinstance(f, wire.ControllerStatusFrame):
                status = controller_status_message(f, receive_ns)
                self.status_stamper.stamp(status, receive_ns)
                self.status_pub.put(status)
                rt.count("controller_status_frames")
                continue
            if not isinstance(f, wire.JointPositionFrame):
                continue
            if self.egm is not None:      # joints come from EGM; the link's are not used
                rt.count("link_joint_frames_unused")
                continue
            if self.own_seq is not None:
                seq = self.own_seq.next()
            else:
                prev = self.last_controller_seq
                if prev is not None and f.seq != wire.next_sequence(prev):    # wraps to 0 after INT32_MAX
                    rt.count("joint_seq_gaps")
                self.last_controller_seq = seq = f.seq
            self.publish_joints(f.joints_rad, seq, receive_ns)

    def on_egm(self, fb, receive_ns: int) -> None:
        self.publish_joints(fb.joints_rad, fb.seqno % wire.SEQ_MODULUS, receive_ns)   # uint32 -> the 2^31 rule

    def on_egm_error(self, kind: str, message: str) -> None:
        self.rt.error(kind, message)

    def on_state(self, state: str, reason: str) -> None:
        if state == "CONNECTED":
            self.last_controller_seq = None
            self.last_frame_mono = time.monotonic()
        if state == "DISCONNECTED":
            self.rt.count("disconnects")
        self.rt.set_state(state, reason)

    def on_parser_error(self, kind: str, message: str) -> None:
        self.rt.error(f"controller_{kind}", f"controller tcp://{self.host}:{self.port}: {message}")


def watch_joints_only(rt, link, settings: GatewaySettings, frames: ControllerInput) -> None:
    """abb_driver mode: publish joints, write nothing (no speed path), watch for staleness."""
    rt.log.warning("protocol abb_driver: joints-only source; NO speed commands reach this robot")
    # abb_driver streams every 100 ms: never watch for less than its derived age limit.
    watch = JointsWatch(max(settings.joints_stale_s, joint_sources.ABB_DRIVER.age_limit_s))
    while rt.running:
        rt.sleep(0.01)
        watch.check(rt, link.connected, frames.last_frame_mono)
        if link.connected:
            rt.set_state("JOINTS-ONLY", "abb_driver state server: joints only, speed not governed")


def run(bus, settings: GatewaySettings, *, process: ProcessSettings | None = None) -> None:
    host, port = parse_controller_url(settings.controller)
    with ServiceRuntime("abb-gateway", bus, settings, process=process) as rt:
        frames = ControllerInput(rt, settings, host, port)
        # Telemetry, published by the loop in bursts (the records queued while it did not run):
        # batched, not express. Express puts one sample per batch, and the REAL_TIME queue's 16
        # batches dropped 2-155 of about 1,200 records per fuzz campaign on a loaded host
        # (tests/test_fuzz_corpus.py); each record carries its own stamps, so batching delays
        # nothing it measures.
        actuation_pub = rt.publisher("actuation", express=False)
        actuation_stamper = Stamper("abb-gateway")
        egm = None
        if settings.joints_source == "egm":
            listen_host, listen_port = parse_udp_url(settings.egm_listen)
            egm = frames.egm = EgmReceiver(listen_host, listen_port, controller_host=host,
                                           n_joints=wire.N_ROBOT_JOINTS, on_feedback=frames.on_egm,
                                           on_error=frames.on_egm_error)
            rt.log.info("joints from EGM datagrams on udp://%s:%d (feedback only)", listen_host, egm.port)
        link = ControllerLink(host, port, on_frames=frames.on_frames, on_state=frames.on_state,
                              on_parser_error=frames.on_parser_error,
                              backoff_initial_s=settings.backoff_initial_s, backoff_max_s=settings.backoff_max_s)
        link.start()
        if egm is not None:
            egm.start()
        if settings.protocol == "abb_driver":
            try:
                watch_joints_only(rt, link, settings, frames)
            finally:
                link.close()
            return
        gate = CommandGate(settings.governor_source_id, max_delay_s=settings.command_max_delay_s,
                           clock_tolerance_s=settings.command_clock_tolerance_s,
                           restart_quiet_s=settings.command_stale_s)
        writer = SpeedWriter(rt, link, gate, settings)
        subscriber = rt.session.declare_subscriber(rt.key("speed_cmd"), writer.on_sample)
        joints_watch = JointsWatch(settings.joints_stale_s)
        try:
            while rt.running:
                writer.publish_records(actuation_pub, actuation_stamper, writer.heartbeat_due_in_s())
                joints_watch.check(rt, link.connected, frames.last_frame_mono)
                writer.heartbeat()
        finally:
            try:
                subscriber.undeclare()
            except Exception:  # session already closed
                pass
            # Leave the robot stopped on the way out (the controller would stop anyway
            # once valid_for_ms passes without a frame).
            writer.stop_for_exit()
            link.close()
            if egm is not None:
                egm.close()


def main(argv=None) -> int:
    cmd = parse_service_command_line("abb-gateway", GatewaySettings, argv, description=__doc__.splitlines()[0])
    bus, settings = cmd.bus, cmd.settings
    run(bus, settings, process=cmd.process)
    return 0


if __name__ == "__main__":
    sys.exit(main())

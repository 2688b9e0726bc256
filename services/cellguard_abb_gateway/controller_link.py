"""The TCP link to the robot controller: connect with backoff, read frames, write speed frames.

The controller is the TCP server; we are the client. Nagle is off (TCP_NODELAY) and
delayed ACKs are off after every read (TCP_QUICKACK, Linux), so small frames go out at once.
"""

from __future__ import annotations

import socket
import threading
import time
from collections import Counter
from urllib.parse import urlparse

from cellguard.runtime import wire


class ControllerAddressError(ValueError):
    pass


def parse_controller_url(url: str) -> tuple[str, int]:
    """``tcp://HOST:PORT`` -> (host, port)."""
    u = urlparse(url)
    if u.scheme != "tcp" or not u.hostname or not u.port:
        raise ControllerAddressError(f"controller {url!r}: expected tcp://HOST:PORT")
    return u.hostname, u.port


def tune_socket(sock: socket.socket, *, nodelay: bool = True) -> None:
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1 if nodelay else 0)
    quickack(sock)


def quickack(sock: socket.socket) -> None:
    if hasattr(socket, "TCP_QUICKACK"):
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)
        except OSError:
            pass


class ControllerLink:
    """One controller connection at a time, re-established with exponential backoff.

    ``on_frames(frames, receive_ns)`` and ``on_state(state, reason)`` are called from the
    reader thread; ``on_parser_error(kind, message)`` for each parser event.
    """

    def __init__(self, host: str, port: int, *, on_frames, on_state, on_parser_error,
                 backoff_initial_s: float = 0.05, backoff_max_s: float = 2.0, connect_timeout_s: float = 1.0,
                 expected_types=(wire.MSG_JOINT_POSITION, wire.MSG_CONTROLLER_STATUS)):
        self.host, self.port = host, port
        self._on_frames, self._on_state, self._on_parser_error = on_frames, on_state, on_parser_error
        self.backoff_initial_s, self.backoff_max_s = backoff_initial_s, backoff_max_s
        self.connect_timeout_s = connect_timeout_s
        self.expected_types = expected_types
        self._sock: socket.socket | None = None
        self._write_lock = threading.RLock()   # write_speed drops the link (re-entering) on a failed write
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="controller-reader", daemon=True)
        self.connects = 0
        self.disconnects = 0
        self.speed_seq = 0

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._drop("gateway stopping")
        self._thread.join(timeout=2)

    def write_speed(self, override_percent: float, mode: int, valid_for_ms: int) -> int | None:
        """Write one speed frame; the frame's sequence number, or None when not connected."""
        with self._write_lock:
            sock = self._sock
            if sock is None:
                return None
            self.speed_seq = wire.next_sequence(self.speed_seq)
            data = wire.encode_speed(wire.SpeedFrame(seq=self.speed_seq, override_percent=override_percent,
                                                     mode=mode, valid_for_ms=valid_for_ms))
            try:
                sock.sendall(data)
            except OSError as exc:
                self._drop(f"write failed: {exc}")
                return None
            return self.speed_seq

    def _drop(self, reason: str) -> None:
        with self._write_lock:
            sock, self._sock = self._sock, None
        if sock is not None:
            self.disconnects += 1
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()
            self._on_state("DISCONNECTED", reason)

    def _run(self) -> None:
        backoff = self.backoff_initial_s
        while not self._stop.is_set():
            self._on_state("CONNECTING", f"connecting to tcp://{self.host}:{self.port}")
            try:
                sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
            except OSError as exc:
                self._on_state("CONNECTING", f"tcp://{self.host}:{self.port}: {exc}; retry in {backoff:.2f} s")
                if self._stop.wait(backoff):
                    return
                backoff = min(self.backoff_max_s, backoff * 2)
                continue
            tune_socket(sock)
            sock.settimeout(0.2)
            with self._write_lock:
                self.speed_seq = 0
                self._sock = sock
            self.connects += 1
            backoff = self.backoff_initial_s
            self._on_state("CONNECTED", f"connected to tcp://{self.host}:{self.port}")
            self._read(sock)

    def _report_errors(self, parser: wire.FrameParser, reported: Counter) -> None:
        """One ``on_parser_error`` per error the parser counted since the last call, by its
        kind: the parser keeps the messages of at most 256 per read, the count of all of them."""
        messages: dict[str, list[str]] = {}
        for event in parser.drain_events():
            messages.setdefault(event.kind, []).append(event.message)
        for kind, total in parser.errors.items():
            new = total - reported[kind]
            reported[kind] = total
            kept = messages.get(kind, [])[:new]
            for message in kept:
                self._on_parser_error(kind, message)
            for _ in range(new - len(kept)):
                self._on_parser_error(kind, f"one of {new} {kind} errors in one read (the parser "
                                            f"kept the messages of {len(kept)})")

    def _read(self, sock: socket.socket) -> None:
        parser = wire.FrameParser(expected_types=self.expected_types)
        reported: Counter = Counter()       # parser.errors already passed on
        try:
            self._read_frames(sock, parser, reported)
        finally:
            # However the connection ended (closed, reset, or dropped by a failed write), a
            # partial frame left in the buffer is an error too.
            parser.finish()
            self._report_errors(parser, reported)

    def _read_frames(self, sock: socket.socket, parser: wire.FrameParser, reported: Counter) -> None:
        while not self._stop.is_set() and self._sock is sock:
            try:
                data = sock.recv(65536)
            except socket.timeout:
                continue
            except OSError as exc:
                self._drop(f"read failed: {exc}")
                return
            receive_ns = time.time_ns()
            quickack(sock)
            if not data:
                self._drop("controller closed the connection")
                return
            frames = parser.feed(data)
            self._report_errors(parser, reported)
            if frames:
                self._on_frames(frames, receive_ns)
            if parser.broken:
                self._drop("stream desynchronised (impossible frame length): reconnecting")
                return

"""EGM joint feedback in: a UDP socket that takes the controller's ``EgmRobot`` datagrams.

Feedback only: nothing is ever sent back (no ``EgmSensor``), so EGM cannot move the robot.
A datagram is used when it comes from the controller's address, decodes as joint feedback
(:func:`cellguard.runtime.egm_feedback.decode_egm_robot`) and is newer than the last one taken
(:class:`cellguard.runtime.egm_feedback.EgmSequence`); otherwise it is counted and dropped (the joints
then go stale at their age limit and the robot stops).
"""

from __future__ import annotations

import select
import socket
import threading
import time
from urllib.parse import urlparse

from cellguard.runtime.egm_feedback import EgmError, EgmSequence, decode_egm_robot

_RECV_BYTES = 2048


class EgmAddressError(ValueError):
    pass


def parse_udp_url(url: str) -> tuple[str, int]:
    """``udp://HOST:PORT`` -> (host, port)."""
    u = urlparse(url)
    if u.scheme != "udp" or not u.hostname or u.port is None:
        raise EgmAddressError(f"egm_listen {url!r}: expected udp://HOST:PORT")
    return u.hostname, u.port


class EgmReceiver:
    """``on_feedback(feedback, receive_ns)`` for each datagram taken and ``on_error(kind,
    message)`` for each refused one (kinds: ``egm_wrong_source``, ``egm_malformed``,
    ``egm_out_of_order``), both from the receiver thread."""

    def __init__(self, listen_host: str, listen_port: int, *, controller_host: str, n_joints: int,
                 on_feedback, on_error, restart_quiet_s: float = 0.5):
        self.controller_ip = socket.gethostbyname(controller_host)
        self.n_joints = n_joints
        self.on_feedback, self.on_error = on_feedback, on_error
        self.sequence = EgmSequence(restart_quiet_s)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((listen_host, listen_port))
        self.port = self.sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="egm-receiver", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)
        self.sock.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            readable, _, _ = select.select([self.sock], [], [], 0.1)
            if not readable:
                continue
            try:
                data, (ip, port) = self.sock.recvfrom(_RECV_BYTES)
            except OSError:
                continue
            receive_ns = time.time_ns()
            self.handle(data, ip, port, receive_ns, time.monotonic())

    def handle(self, data: bytes, ip: str, port: int, receive_ns: int, now_s: float) -> None:
        """Check one datagram (also called directly by tests)."""
        if ip != self.controller_ip:
            self.on_error("egm_wrong_source", f"EGM datagram from {ip}:{port}, only the controller "
                                              f"{self.controller_ip} may send joint feedback")
            return
        try:
            fb = decode_egm_robot(data, n_joints=self.n_joints)
        except EgmError as exc:
            self.on_error("egm_malformed", f"EGM datagram from {ip}:{port}: {exc}")
            return
        if not self.sequence.take(fb.seqno, now_s):
            self.on_error("egm_out_of_order", f"EGM seqno {fb.seqno} from {ip}:{port} is not newer than "
                                              f"{self.sequence.last}: dropped")
            return
        self.on_feedback(fb, receive_ns)

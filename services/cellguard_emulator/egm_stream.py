"""EGM position streaming, emulated: what a controller running rapid/CgEgmStream.mod sends.

Every ``sample_period_s`` (EGM ``\\SampleRate``: a multiple of 4 ms, 4 ms = 250 Hz) one UDP
datagram with an ``EgmRobot`` message (:func:`cellguard.runtime.egm_feedback.encode_egm_robot`) goes to
the PC's address (the UDPUC device's remote address and port): ``header.seqno`` +1 per
datagram, ``header.tm`` ms since the stream started, measured joints (degrees) sampled at the
send instant, the sample's clock, motors on, RAPID running. Nothing is read back (position
streaming: the path is RAPID's, not the sensor's).

The sender keeps its own schedule (absolute deadlines, no burst to catch up after a stall,
like the controller's fixed-rate EGM cycle): a slot that has passed is skipped (counted in
``skipped``); ``seqno`` counts the datagrams sent.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from urllib.parse import urlparse

from cellguard.runtime.egm_feedback import MIN_SAMPLE_PERIOD_S, encode_egm_robot

log = logging.getLogger("cellguard_emulator.egm")

SampleFn = Callable[[], tuple[float, tuple[float, ...], bool]]
"""Returns (time.monotonic(), joints_rad, running), e.g. :meth:`Emulator.joints_now`."""


def parse_egm_target(url: str) -> tuple[str, int]:
    u = urlparse(url)
    if u.scheme != "udp" or not u.hostname or u.port is None:
        raise ValueError(f"--egm {url!r}: expected udp://HOST:PORT")
    return u.hostname, u.port


def check_sample_period_s(period_s: float) -> None:
    steps = period_s / MIN_SAMPLE_PERIOD_S
    if period_s < MIN_SAMPLE_PERIOD_S or abs(steps - round(steps)) > 1e-6:
        raise ValueError(f"EGM sample period {period_s * 1000:g} ms: must be a multiple of 4 ms")


class EgmStreamer:
    def __init__(self, sample: SampleFn, target: tuple[str, int], *, sample_period_s: float = MIN_SAMPLE_PERIOD_S):
        check_sample_period_s(sample_period_s)
        self.sample, self.target, self.period_s = sample, target, sample_period_s
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = 0
        self.skipped = 0
        self._seqno = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="egm-stream", daemon=True)

    def start(self) -> None:
        log.info("EGM position stream to udp://%s:%d every %.0f ms", *self.target, self.period_s * 1000)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)
        self.sock.close()

    def __enter__(self) -> "EgmStreamer":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        start_s = time.monotonic()
        next_s = start_s
        while not self._stop.is_set():
            delay = next_s - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                return
            now_s, joints_rad, running = self.sample()
            clock_ns = time.time_ns()
            self._seqno += 1
            data = encode_egm_robot(seqno=self._seqno, tm_ms=int((now_s - start_s) * 1000),
                                    joints_rad=joints_rad, clock_ns=clock_ns, rapid_running=True)
            try:
                self.sock.sendto(data, self.target)
                self.sent += 1
            except OSError as exc:   # nobody listening (ICMP) or no route: the controller keeps sending
                log.debug("EGM send failed: %s", exc)
            next_s += self.period_s
            behind = time.monotonic() - next_s
            if behind > 0:           # a stall: skip the slots that passed, no burst
                missed = int(behind // self.period_s) + 1
                next_s += missed * self.period_s
                self.skipped += missed

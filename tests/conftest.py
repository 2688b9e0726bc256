import os
import socket
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO.parent / "shared" / "reference" / "abb_irb120_support"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def zenoh_endpoint():
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def reference_dir():
    if not REFERENCE.is_dir():
        pytest.skip(f"reference model not found at {REFERENCE}")
    return REFERENCE


def venv_bin(name: str) -> str:
    return os.path.join(os.path.dirname(sys.executable), name)


import json as _json
import signal as _signal
import subprocess as _subprocess
import threading as _threading
import time as _time

PREFIX = "cellguard/@v1/cell1/irb120/"


def open_router(endpoint: str):
    """A Zenoh router for a test, configured as cellguard's own sessions are (same transport)."""
    from cellguard.runtime.bus import open_session
    from cellguard.runtime.config import BusSettings

    return open_session(BusSettings(mode="router", listen=(endpoint,)))


class Services:
    """Service processes started by a test; stopped with SIGINT, exit codes checked."""

    def __init__(self, endpoint: str, log_dir):
        self.endpoint = endpoint
        self.log_dir = Path(log_dir)
        self.procs: dict[str, _subprocess.Popen] = {}

    def start(self, name: str, *args: str) -> _subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "wb")
        script = "cellguard-controller-emulator" if name == "emulator" else f"cellguard-{name}"
        bus = [] if name == "emulator" else ["-m", "client", "-e", self.endpoint]
        proc = _subprocess.Popen([venv_bin(script), *bus, *args], stdout=log, stderr=log, stdin=_subprocess.DEVNULL)
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")

    def stop_all(self) -> dict:
        codes = {}
        for name, proc in self.procs.items():
            if proc.poll() is None:
                proc.send_signal(_signal.SIGINT)
        for name, proc in self.procs.items():
            try:
                codes[name] = proc.wait(15)
            except _subprocess.TimeoutExpired:
                proc.kill()
                codes[name] = "killed"
        return codes


class HealthWatch:
    """Latest health message of each service, from a test's Zenoh session."""

    def __init__(self, session):
        from cellguard.v1 import messages_pb2 as pb

        self._pb = pb
        self.latest = {}
        self._lock = _threading.Lock()
        self._sub = session.declare_subscriber(PREFIX + "health/*", self._on)

    def _on(self, sample):
        msg = self._pb.Health()
        msg.ParseFromString(sample.payload.to_bytes())
        with self._lock:
            self.latest[msg.service] = msg

    def get(self, service):
        with self._lock:
            return self.latest.get(service)

    def wait_for(self, service, predicate, timeout_s=20.0):
        deadline = _time.monotonic() + timeout_s
        while _time.monotonic() < deadline:
            h = self.get(service)
            if h is not None and predicate(h):
                return h
            _time.sleep(0.05)
        raise AssertionError(f"health of {service} never satisfied the condition; last: {self.get(service)}")

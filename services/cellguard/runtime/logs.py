"""Service logs an operator can use: one stream on stderr, as text or as JSON lines
(``--log-format json``, for journald and Loki), with Zenoh's own log in it.

Zenoh's log (its Rust ``tracing`` output: links, handshakes, TLS and ACL refusals) is off in a
Python process until ``zenoh.init_log_from_env_or`` is called; nothing called it, so those
refusals were invisible. ``setup_logging`` turns it on at the level ``RUST_LOG`` asks for
(``ZENOH_LOG_DEFAULT`` when unset). Zenoh writes it to file descriptor 1 with terminal colours;
here that descriptor becomes a pipe whose lines are re-logged through Python's logging (logger
``zenoh.<target>``, colours stripped), so they come out in the same format as the service's own
lines. Python's ``sys.stdout`` keeps the original stdout. The pipe's write end is non-blocking:
a burst of Zenoh lines that the reader cannot keep up with is dropped, never allowed to block
Zenoh's threads (the safety loop runs on them).
"""

from __future__ import annotations

import datetime
import fcntl
import json
import logging
import os
import re
import sys
import threading

import zenoh

LOG_FORMATS = ("text", "json")
ZENOH_LOG_DEFAULT = "warn"          # Zenoh's level when RUST_LOG is unset
_PIPE_BYTES = 1 << 20               # F_SETPIPE_SZ: room for bursts
_F_SETPIPE_SZ = 1031

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
# 2026-12-18T11:06:57.571502Z  WARN ThreadId(01) zenoh::net::runtime::orchestrator: message
# ...Z ERROR net-3 ThreadId(08) zenoh_transport::unicast::establishment::open: message   (thread name optional)
_ZENOH_LINE = re.compile(r"^(?P<time>\S+)\s+(?P<level>TRACE|DEBUG|INFO|WARN|ERROR)\s+(?:(?P<thread>[\w.-]+)\s+)??"
                         r"(?:ThreadId\(\d+\)\s+)?(?P<target>\w+(?:::\w+)*):\s?(?P<message>.*)$")
_LEVELS = {"TRACE": logging.DEBUG, "DEBUG": logging.DEBUG, "INFO": logging.INFO, "WARN": logging.WARNING,
           "ERROR": logging.ERROR}


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time (UTC, ISO 8601, microseconds), level, service, logger,
    message; exception (with its stack) when there is one."""

    def __init__(self, service: str):
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "time": datetime.datetime.fromtimestamp(record.created, datetime.timezone.utc)
            .isoformat(timespec="microseconds").replace("+00:00", "Z"),
            "level": record.levelname,
            "service": self.service,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, ensure_ascii=False)


class TextFormatter(logging.Formatter):
    """``<time> <service> <LEVEL> <message>``; a line from another library (Zenoh's) names its
    logger before the message."""

    def __init__(self, service: str):
        super().__init__(f"%(asctime)s {service} %(levelname)s %(message)s")

    def formatMessage(self, record: logging.LogRecord) -> str:
        if not record.name.startswith("cellguard") and record.name != "root":
            record.message = f"{record.name}: {record.message}"
        return super().formatMessage(record)


def _formatter(service: str, log_format: str) -> logging.Formatter:
    return JsonFormatter(service) if log_format == "json" else TextFormatter(service)


def setup_logging(service: str, log_format: str = "text", *, zenoh_log: bool = True) -> logging.Logger:
    """The process's log: stderr, in ``log_format``; with Zenoh's log (``RUST_LOG``) in it.
    ``service`` is the program name (``cellguard-governor``). Calling it again changes the
    format; Zenoh's log is set up once per process."""
    if log_format not in LOG_FORMATS:
        raise ValueError(f"log format {log_format!r}: must be one of {', '.join(LOG_FORMATS)}")
    root = logging.getLogger()
    handler = next((h for h in root.handlers if getattr(h, "_cellguard", False)), None)
    if handler is None:
        handler = logging.StreamHandler(sys.stderr)
        handler._cellguard = True
        root.addHandler(handler)
    handler.setFormatter(_formatter(service, log_format))
    root.setLevel(logging.INFO)
    log = logging.getLogger(f"cellguard.{service.removeprefix('cellguard-')}")
    if log_format == "json":
        # An uncaught exception is a log line too (not a bare traceback among JSON lines).
        sys.excepthook = lambda tp, exc, tb: log.critical("uncaught %s: %s", tp.__name__, exc, exc_info=(tp, exc, tb))
        threading.excepthook = lambda a: log.critical("uncaught %s in thread %s: %s", a.exc_type.__name__,
                                                      a.thread.name if a.thread else "?", a.exc_value,
                                                      exc_info=(a.exc_type, a.exc_value, a.exc_traceback))
    if zenoh_log:
        _ZenohLogBridge.start()
    return log


class _ZenohLogBridge:
    """Zenoh's stdout log, line by line, into Python logging (module docstring)."""

    _started = False
    _lock = threading.Lock()

    @classmethod
    def start(cls) -> None:
        with cls._lock:
            if cls._started:
                return
            cls._started = True
        read_fd, write_fd = os.pipe()
        try:
            fcntl.fcntl(write_fd, _F_SETPIPE_SZ, _PIPE_BYTES)
        except OSError:
            pass                                   # the default 64 KiB then
        fcntl.fcntl(write_fd, fcntl.F_SETFL, fcntl.fcntl(write_fd, fcntl.F_GETFL) | os.O_NONBLOCK)
        sys.stdout.flush()
        keep_stdout = os.dup(1)
        os.dup2(write_fd, 1)
        os.close(write_fd)
        sys.stdout = os.fdopen(keep_stdout, "w", buffering=1, encoding=sys.stdout.encoding or "utf-8",
                               errors="replace")
        threading.Thread(target=cls._pump, args=(read_fd,), name="zenoh-log", daemon=True).start()
        zenoh.init_log_from_env_or(ZENOH_LOG_DEFAULT)

    @staticmethod
    def _pump(read_fd: int) -> None:
        with os.fdopen(read_fd, "rb", buffering=0) as pipe:
            pending = b""
            while chunk := pipe.read(65536):
                pending += chunk
                *lines, pending = pending.split(b"\n")
                for raw in lines:
                    relog(raw.decode("utf-8", errors="replace"))


def relog(line: str) -> None:
    """One line of Zenoh's log, re-logged as ``zenoh.<target>`` at its level (unparsed lines
    at INFO under ``zenoh``)."""
    text = _ANSI.sub("", line).rstrip()
    if not text:
        return
    m = _ZENOH_LINE.match(text)
    if m is None:
        logger = logging.getLogger("zenoh")
        logger.handle(logger.makeRecord("zenoh", logging.INFO, "zenoh", 0, "%s", (text,), None))
        return
    logger = logging.getLogger(m["target"].replace("::", "."))
    # handle(), not log(): RUST_LOG alone decides which of Zenoh's lines are written.
    logger.handle(logger.makeRecord(logger.name, _LEVELS[m["level"]], "zenoh", 0, "%s", (m["message"],), None))

"""Liveliness: services announce themselves with Zenoh liveliness tokens; others track them.

A token lives as long as the session that declared it. Zenoh removes it when the service
undeclares it or exits (its router connection closes), or when the router stops hearing from
the session for a lease period (a frozen or cut-off process). Key expressions::

    cellguard/@v1/<cell>/<robot>/alive/<role>/<source_id>

``role`` names what the service is (``mocap``); ``source_id`` is the id the service writes in
its message headers (``mocap/sim``, ``mocap/left``), so a tracker can match a token with the
messages of that source. Source ids may have several chunks (``/``) but no wildcard or
special characters.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import zenoh

from cellguard.runtime.streams import KEY_PREFIX

ALIVE_CHUNK = "alive"
_FORBIDDEN = set("*$?#@ ")


class LivelinessKeyError(ValueError):
    """A role or source id that cannot be a part of a liveliness key expression."""


def _check_chunks(what: str, value: str) -> None:
    if not value or value.startswith("/") or value.endswith("/") or "//" in value \
            or any(c in _FORBIDDEN for c in value):
        raise LivelinessKeyError(f"{what} {value!r}: must be non-empty key chunks separated by '/', "
                                 f"without empty chunks or any of {''.join(sorted(_FORBIDDEN))!r}")


def alive_prefix(cell: str, robot: str, role: str) -> str:
    """Key expression prefix of the tokens of one role: ``.../alive/<role>``."""
    _check_chunks("role", role)
    return f"{KEY_PREFIX}/{cell}/{robot}/{ALIVE_CHUNK}/{role}"


def token_key(cell: str, robot: str, role: str, source_id: str) -> str:
    """Key expression of one service's token."""
    _check_chunks("source id", source_id)
    return f"{alive_prefix(cell, robot, role)}/{source_id}"


def source_of(prefix: str, key_expr: str) -> str | None:
    """The source id in a token key under ``prefix``, or None if the key is not under it."""
    head = prefix + "/"
    return key_expr[len(head):] if key_expr.startswith(head) and len(key_expr) > len(head) else None


def declare_token(session: zenoh.Session, bus, role: str, source_id: str) -> zenoh.LivelinessToken:
    """Announce this service: a liveliness token that lives as long as the session."""
    return session.liveliness().declare_token(token_key(bus.cell, bus.robot, role, source_id))


@dataclass(frozen=True)
class LivenessEvent:
    source_id: str
    alive: bool
    stamp_ns: int         # CLOCK_REALTIME when the change was seen


class LiveSet:
    """The sources of one role that are alive now, kept up to date from liveliness changes.

    The subscription asks for history, so tokens declared before this set was made are
    reported too. The Zenoh callback only updates the set under a lock and records the event
    (it never blocks and never calls Zenoh); readers call ``alive()`` or ``take_events()``.
    """

    def __init__(self, session: zenoh.Session, bus, role: str):
        self.role = role
        self.prefix = alive_prefix(bus.cell, bus.robot, role)
        self._lock = threading.Lock()
        self._alive: dict[str, int] = {}
        self._events: list[LivenessEvent] = []
        self.version = 0
        self._sub = session.liveliness().declare_subscriber(self.prefix + "/**", self._on_sample, history=True)

    def _on_sample(self, sample) -> None:
        source = source_of(self.prefix, str(sample.key_expr))
        if source is None:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        now = time.time_ns()
        with self._lock:
            if alive:
                self._alive.setdefault(source, now)
            else:
                self._alive.pop(source, None)
            self._events.append(LivenessEvent(source, alive, now))
            self.version += 1

    def alive(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._alive)

    def take_events(self) -> list[LivenessEvent]:
        """Changes seen since the last call, oldest first."""
        with self._lock:
            events, self._events = self._events, []
        return events

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # the session is already closed
            pass

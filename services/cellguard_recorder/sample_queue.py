"""The recorder's queue: samples wait in Zenoh's own FIFO channel (no Python on Zenoh's threads)
and the recorder takes them in batches.

A channel keeps the buffer its longest backlog grew, about 250 bytes a slot: measured here
(eclipse-zenoh 1.10), 250,000 samples queued and drained left 61 MB held until the subscriber
was undeclared. So after a backlog the recorder ``renew``\\ s the queue: a fresh subscriber on
the same key is declared before the old one is undeclared, so no sample falls between the
two; what the old one still held is taken first, and a sample that reached both (those that
arrived in the moment both were declared) is taken once.
"""

from __future__ import annotations

import time

import zenoh

# After the old subscriber is undeclared, what its channel still holds is taken for at most
# this long (a delivery in flight on Zenoh's thread ends within microseconds).
OLD_TAIL_LIMIT_S = 0.2


def _identity(sample) -> tuple:
    """What makes a sample itself: its key, payload and the router's timestamp (unique per
    router), so a sample delivered to both subscribers is recognised."""
    ts = sample.timestamp
    return (str(sample.key_expr), sample.payload.to_bytes(), None if ts is None else str(ts))


def _entry(sample) -> tuple[str, bytes, int]:
    return str(sample.key_expr), sample.payload.to_bytes(), log_time_ns(sample)


def log_time_ns(sample) -> int:
    """The router's timestamp of the sample (Zenoh's HLC time since the UNIX epoch), else now."""
    ts = sample.timestamp
    return time.time_ns() if ts is None else ts.get_time_as_ntp64().as_nanos()


class SampleQueue:
    """Samples of ``key`` in arrival order, as ``(topic, payload, log_time_ns)``."""

    def __init__(self, session, key: str, capacity: int):
        self.session, self.key, self.capacity = session, key, capacity
        self.sub = self._declare()
        self.renewals = 0
        self.echoes_skipped = 0
        self._carried: list = []          # the old subscriber's last samples, taken first
        self._echoes: set = set()          # their identities: the new one may hold them too
        self._echo_checks_left = 0         # how many of the new one's first samples may be echoes

    def _declare(self):
        return self.session.declare_subscriber(self.key, zenoh.handlers.FifoChannel(self.capacity))

    def take(self, limit: int) -> list:
        """At most ``limit`` samples, oldest first; [] when none waits."""
        batch, self._carried = self._carried[:limit], self._carried[limit:]
        while len(batch) < limit and (sample := self.sub.try_recv()) is not None:
            if self._is_echo(sample):
                continue
            batch.append(_entry(sample))
        return batch

    def _is_echo(self, sample) -> bool:
        """Whether the sample, one of the first the current subscriber got, was also taken
        from the one it replaced."""
        if not self._echo_checks_left:
            return False
        self._echo_checks_left -= 1
        ident = _identity(sample)
        if ident in self._echoes:
            self._echoes.discard(ident)
            self.echoes_skipped += 1
            return True
        return False

    def renew(self) -> int:
        """Replace the subscriber by a fresh one (its channel's buffer is freed). Returns how
        many samples the old one still held (taken first by the next ``take``). On a
        ``zenoh.ZError`` (the session closing) the old subscriber is kept as it was."""
        fresh = self._declare()
        old = self.sub.handler
        try:
            self.sub.undeclare()
        except zenoh.ZError:
            fresh.undeclare()              # the old one stays: every sample still taken once
            raise
        self.sub = fresh
        tail = []
        until_s = time.monotonic() + OLD_TAIL_LIMIT_S
        while True:
            try:
                sample = old.try_recv()
            except zenoh.ZError:           # empty and closed: all of it taken
                break
            if sample is None:
                if time.monotonic() >= until_s:
                    break
                time.sleep(0.0005)
                continue
            tail.append(sample)
        # The old one's head may still hold echoes of the renewal before (renewed again before
        # they were taken): checked against those first.
        tail = [sample for sample in tail if not self._is_echo(sample)]
        self._carried.extend(_entry(s) for s in tail)
        self._echoes = {_identity(s) for s in tail}
        self._echo_checks_left = len(tail)
        self.renewals += 1
        return len(tail)

    def count_left(self, *, limit_s: float) -> int:
        """How many samples are still queued (taken without recording; bounded in time, since
        publishers may still be sending)."""
        left = len(self._carried)
        self._carried = []
        until_s = time.monotonic() + limit_s
        try:
            while time.monotonic() < until_s and self.sub.try_recv() is not None:
                left += 1
        except Exception:  # noqa: BLE001 - the channel closed under us: nothing more to count
            pass
        return left

    def close(self) -> None:
        self.sub.undeclare()

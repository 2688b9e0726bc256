"""The recorder's files: one run of numbered segments that are never reopened, flushed often
enough that a killed recorder loses at most ``flush_period_s`` of data, split by duration and
size, old ones deleted by retention. Names and links: ``cellguard.telemetry.recording_files``."""

from __future__ import annotations

import logging
import os
import time
from collections import Counter

from cellguard.telemetry.recording import McapBusWriter
from cellguard.telemetry.recording_files import (RECORDING_LINK, WORKSPACE_LINK, create_exclusive, new_run, point_link,
                                       prune, segment_name)


class SegmentedRecording:
    """Writes bus messages to ``<folder>/recording-<run>-<NNNN>.mcap`` (and, with ``view_factory``,
    the workspace to ``workspace-<run>-<NNNN>.rrd``).

    - A new segment starts when the current one is ``split_s`` old or has reached
      ``split_bytes`` on disk (checked after every batch, so a segment ends within one MCAP
      chunk, at most 1 MiB before compression, past the limit); 0 turns either off.
    - Every ``flush_period_s`` the chunk in progress is finished and written to the file: after
      SIGKILL, ``mcap recover`` gets everything older than that (no fsync: a power cut can lose
      what the kernel had not written yet).
    - Each segment is a whole recording: the configurations seen so far are written again at
      its start, and its own per-topic counts as metadata ``recorder`` at its end.
    - Retention (``keep_days``, ``keep_bytes``) runs at start and at each new segment.
    """

    def __init__(self, folder: str, *, split_s: float = 0.0, split_bytes: int = 0, keep_days: float = 0.0,
                 keep_bytes: int = 0, flush_period_s: float = 0.2, view_factory=None,
                 log: logging.Logger | None = None, clock=time.monotonic):
        self.folder = folder
        self.split_s = split_s
        self.split_bytes = split_bytes
        self.keep_days = keep_days
        self.keep_bytes = keep_bytes
        self.flush_period_s = flush_period_s
        self.log = log or logging.getLogger("cellguard.recorder")
        self.clock = clock
        self._view_factory = view_factory
        self.view = None
        os.makedirs(folder, exist_ok=True)
        self.run = new_run(folder)
        self.index = 0
        self.configs: dict[str, dict[str, str]] = {}
        self.counts: Counter = Counter()          # whole run, per topic
        self.paths: list[str] = []                # every MCAP segment of this run
        self.rrd_paths: list[str] = []
        self._fh = None
        self._writer: McapBusWriter | None = None
        self._open_segment()

    # ---- what the recorder calls ----
    @property
    def path(self) -> str:
        return self.paths[-1]

    def write(self, topic: str, payload: bytes, *, log_time_ns: int, publish_time_ns: int) -> None:
        self._writer.write(topic, payload, log_time_ns=log_time_ns, publish_time_ns=publish_time_ns)
        self.counts[topic] += 1

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """A configuration record: in this segment and again at the start of every later one."""
        self.configs[name] = dict(data)
        self._writer.metadata(name, data)

    def tick(self) -> bool:
        """After each batch: a new segment when one is due, else a flush when due. True on a new segment."""
        now = self.clock()
        if ((self.split_s > 0 and now - self._opened_s >= self.split_s)
                or (self.split_bytes > 0 and self._fh.tell() >= self.split_bytes)):
            self._close_segment()
            self._open_segment()
            return True
        if now - self._flushed_s >= self.flush_period_s:
            self.flush()
        return False

    def flush(self) -> None:
        self._writer.flush()
        if self.view is not None:
            self.view.flush(blocking=False)
        self._flushed_s = self.clock()

    def close(self) -> None:
        self._close_segment()
        if self.view is not None:
            self.view.close()
            self.view = None

    # ---- segments ----
    def _open_segment(self) -> None:
        self.index += 1
        path = os.path.join(self.folder, segment_name("recording", self.run, self.index))
        self._fh = create_exclusive(path)
        self._writer = McapBusWriter(self._fh)
        for name, data in self.configs.items():
            self._writer.metadata(name, data)
        self.paths.append(path)
        point_link(self.folder, RECORDING_LINK, path) or self.log.warning(
            "%s is a file from an earlier recorder, not a link: left as it is", RECORDING_LINK)
        if self._view_factory is not None:
            rrd = os.path.join(self.folder, segment_name("workspace", self.run, self.index))
            create_exclusive(rrd).close()     # claims the name; rerun then writes into it
            if self.view is None:
                self.view = self._view_factory(rrd)
            else:
                self.view.rotate(rrd)
            self.rrd_paths.append(rrd)
            point_link(self.folder, WORKSPACE_LINK, rrd) or self.log.warning(
                "%s is a file from an earlier recorder, not a link: left as it is", WORKSPACE_LINK)
        self._opened_s = self._flushed_s = self.clock()
        self._writer.flush()                  # header, schemas: a segment is recoverable from its start
        if self.index > 1:
            self.log.info("new segment %s", os.path.basename(path))
        self._prune()

    def _close_segment(self) -> None:
        if self._writer is None:
            return
        self._writer.metadata("recorder", {topic: str(n) for topic, n in sorted(self._writer.counts.items())})
        self._writer.finish()
        self._fh.close()
        self._writer = None

    def _prune(self) -> None:
        if self.keep_days <= 0 and self.keep_bytes <= 0:
            return
        keep = [self.path] + self.rrd_paths[-1:]
        for path in prune(self.folder, keep_days=self.keep_days, keep_bytes=self.keep_bytes, keep_paths=keep):
            self.log.info("retention: deleted %s", os.path.basename(path))

"""cellguard-recorder: every stream of the cell to MCAP, and the virtual workspace to Rerun.

Behaviour: subscribes ``cellguard/@v1/<cell>/<robot>/**`` and writes every sample, unchanged,
to MCAP (topic = key expression, protobuf schemas embedded, each service's effective
configuration as a metadata record ``config/<service>``). Files are never reopened: each start
is a new run of numbered segments, ``<out>/recording-<run>-<NNNN>.mcap``, split by ``split_s``
and ``split_bytes``, old ones deleted by ``keep_days``/``keep_bytes``; ``<out>/recording.mcap``
links to the newest (``segments.SegmentedRecording``, ``cellguard.telemetry.recording_files``). Samples
wait in Zenoh's own FIFO (``QUEUE_CAPACITY`` deep, no Python on Zenoh's threads) and the main
loop takes them in batches every ``POLL_PERIOD_S``; the largest batch is ``queue_peak`` in
health, and after a backlog the queue is renewed so the memory it grew is freed
(``sample_queue.SampleQueue``; ``queue_renewals``). A message's log time is the router's
timestamp of the sample (when it reached the bus), or the time it was taken from the queue
when it carries none. Also writes
``workspace-<run>-<NNNN>.rrd`` (link ``workspace.rrd``): the posed robot, the arm capsules, the
closest-point line coloured by the governor's state, and distance and override as time series
(at ``rerun_rate_hz``). With ``metrics_port`` set, serves Prometheus metrics of the cell at
``http://<metrics_host>:<metrics_port>/metrics`` (``cellguard.telemetry.metrics``: per-hop latency
histograms, separation, override, states, fault counters, message rates; labels cell, robot).
At the end of each segment a metadata record ``recorder`` holds its messages per topic.
Inputs: every stream. Outputs: the files, the metrics endpoint, ``health/recorder``.
Failure behaviour: a payload that cannot be decoded is still recorded (it is evidence) and
counted; the Rerun view skips it. Samples that never reached the recorder (a congested link
drops rather than hold up the loop) are counted from the gaps in each publisher's sequence:
``missed_samples`` and ``missed.<stream>``. Data reaches the file every ``flush_period_s``: a recorder
killed with SIGKILL loses that much plus what still waited in its queue, and ``mcap recover``
gives back the rest. On
SIGINT/SIGTERM what is queued is recorded for at most ``stop_drain_s`` (what is left is
counted, ``unrecorded_on_stop``), the files are finished, and the process has left within
``stop_drain_s`` + ``FINISH_BUDGET_S`` of the request (``stop_deadline_s``).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from dataclasses import dataclass

import zenoh

from cellguard.runtime.config import ConfigError, ProcessSettings, parse_service_command_line
from cellguard.runtime.process import release_freed_heap
from cellguard.runtime.messages import decode
from cellguard.runtime.service import ServiceRuntime
from cellguard.runtime.streams import KEY_PREFIX, split_key
from cellguard_recorder.sample_queue import SampleQueue
from cellguard_recorder.segments import SegmentedRecording


@dataclass(frozen=True)
class RecorderSettings:
    out: str = "."                      # folder of the recording segments (recording.mcap links the newest)
    rerun: bool = True                  # also write the virtual workspace (workspace.rrd)
    rerun_rate_hz: float = 25.0         # workspace frames per second in the .rrd
    urdf: str = ""                      # robot model for the workspace view (default: models/irb120)
    metrics_port: int = 0               # Prometheus metrics over HTTP; 0: off
    metrics_host: str = "127.0.0.1"     # address to serve them on (0.0.0.0 for a fleet's Prometheus)
    split_s: float = 3600.0             # a new segment after this long; 0: never
    split_bytes: int = 1 << 30          # a new segment once this many bytes are on disk; 0: never
    keep_days: float = 0.0              # delete segments last written longer ago; 0: keep
    keep_bytes: int = 0                 # delete the oldest segments beyond this total; 0: keep
    flush_period_s: float = 0.2         # data on disk at least this often (what SIGKILL can lose)
    stop_drain_s: float = 3.0           # on stop, record what is queued for at most this long

    def __post_init__(self):
        if not 0 < self.rerun_rate_hz <= 200:
            raise ConfigError(f"rerun_rate_hz {self.rerun_rate_hz}: must be within (0, 200]")
        if not 0 <= self.metrics_port <= 65535:
            raise ConfigError(f"metrics_port {self.metrics_port}: must be within 0..65535 (0: off)")
        for name in ("split_s", "split_bytes", "keep_days", "keep_bytes"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} {getattr(self, name)}: must be >= 0 (0: off)")
        if 0 < self.split_bytes < MIN_SPLIT_BYTES:
            raise ConfigError(f"split_bytes {self.split_bytes}: must be 0 (off) or >= {MIN_SPLIT_BYTES}")
        if not 0 < self.flush_period_s <= 1.0:
            raise ConfigError(f"flush_period_s {self.flush_period_s}: must be within (0, 1] "
                              "(a killed recorder loses at most this much)")
        if not 0 < self.stop_drain_s <= 60:
            raise ConfigError(f"stop_drain_s {self.stop_drain_s}: must be within (0, 60]")


# Samples wait in Zenoh's FIFO channel, not in a Python callback: a callback per sample took
# the GIL on Zenoh's receive thread 2,500 times a second at 500 Hz (a quarter of the cell's CPU
# was this recorder). The channel blocks Zenoh's receive when full, so it is deep: 2^20
# samples is 7 min at 500 Hz, while the loop takes them every POLL_PERIOD_S.
QUEUE_CAPACITY = 1 << 20
POLL_PERIOD_S = 0.005
# Samples taken at once; between batches: flush, split, the stop drain's limit. Small enough
# that a catch-up still flushes about every flush_period_s (~20,000 samples/s here) and that
# one batch's objects do not spread over many allocator arenas: measured after a backlog of
# 190,000 samples (queue renewed), RSS +5 MB with 2,000 a batch, +22 MB with 20,000 (Python
# keeps an arena while one object in it lives).
BATCH_MAX = 2_000
MIN_SPLIT_BYTES = 64 * 1024
# A drain that took at least this many samples was a backlog (at 500 Hz a poll finds about
# 20): once the queue is empty again it is renewed (``SampleQueue.renew``: Zenoh's channel
# keeps the buffer a backlog grew) and the freed heap goes back to the system
# (``release_freed_heap``), or the recorder stays as large as the backlog made it.
RENEW_AFTER_BACKLOG = 5_000
# After the stop drain: the files' summaries, the Rerun flush, the session's close (itself
# bounded at EXIT_FORCE_AFTER_S). The whole stop stays under the unit's TimeoutStopSec.
FINISH_BUDGET_S = 5.0


def stop_deadline_s(settings: RecorderSettings) -> float:
    """How long after a stop request the recorder leaves at the latest (files recoverable then)."""
    return settings.stop_drain_s + FINISH_BUDGET_S


def run(bus, settings: RecorderSettings, *, process: ProcessSettings | None = None, ready_event: threading.Event | None = None) -> dict:
    os.makedirs(settings.out, exist_ok=True)
    view_factory = None
    if settings.rerun:
        # local: rerun costs 0.5 s at start-up; --help and rerun: false need none
        from cellguard_recorder.rerun_view import WorkspaceView

        def view_factory(path):
            return WorkspaceView(path, urdf=settings.urdf or None, rate_hz=settings.rerun_rate_hz)
    metrics = server = None
    if settings.metrics_port:
        # local: prometheus_client costs 0.04 s at start-up; only metrics_port (default off) uses it
        from cellguard.telemetry.metrics import CellMetrics, MetricsServer

        metrics = CellMetrics(bus.cell, bus.robot)
        try:
            server = MetricsServer(metrics.registry, port=settings.metrics_port, host=settings.metrics_host)
        except OSError as exc:
            raise ConfigError(f"metrics_port {settings.metrics_port} on {settings.metrics_host}: {exc}") from None
    with ServiceRuntime("recorder", bus, settings, process=process, stop_deadline_s=stop_deadline_s(settings)) as rt:
        files = SegmentedRecording(settings.out, split_s=settings.split_s, split_bytes=settings.split_bytes,
                                   keep_days=settings.keep_days, keep_bytes=settings.keep_bytes,
                                   flush_period_s=settings.flush_period_s, view_factory=view_factory, log=rt.log)
        configs_seen: set[str] = set()
        last_seq: dict[tuple[str, str], int] = {}   # (stream, source_id) -> newest sequence recorded

        queue = SampleQueue(rt.session, f"{KEY_PREFIX}/{bus.cell}/{bus.robot}/**", QUEUE_CAPACITY)
        rt.set_state("OK", f"recording to {files.path}")
        if ready_event is not None:
            ready_event.set()
        peak = 0
        last_config_query = 0.0
        want_configs = True

        def record(batch) -> None:
            nonlocal want_configs
            for topic, payload, log_ns in batch:
                try:
                    _, _, stream = split_key(topic)
                    msg = decode(stream, payload, source=topic)
                except (ValueError, KeyError) as exc:
                    # Undecodable or unknown: record it anyway (raw) when the topic is ours.
                    rt.error("undecodable_samples", f"recorder: {exc}")
                    if metrics is not None:
                        metrics.on_undecodable()
                    try:
                        files.write(topic, payload, log_time_ns=log_ns, publish_time_ns=log_ns)
                    except (ValueError, KeyError):
                        rt.count("unrecordable_samples")
                    continue
                files.write(topic, payload, log_time_ns=log_ns, publish_time_ns=msg.header.stamp_ns)
                rt.count("recorded")
                # Samples that never reached us (dropped on the bus: a congested link drops
                # rather than hold up the loop): the gap in the publisher's sequence, counted
                # per stream. A lower sequence is a restarted publisher, not a gap.
                h = msg.header
                key = (stream, h.source_id)
                prev = last_seq.get(key)
                if prev is not None and h.seq > prev + 1:
                    rt.count("missed_samples", h.seq - prev - 1)
                    rt.count(f"missed.{stream}", h.seq - prev - 1)
                last_seq[key] = h.seq
                if stream.startswith("config/") and stream not in configs_seen:
                    configs_seen.add(stream)
                    files.metadata(stream, {"service": msg.service, "json": msg.json})
                elif stream.startswith("health/") and f"config/{stream[7:]}" not in configs_seen:
                    want_configs = True
                if files.view is not None:
                    files.view.on_message(stream, msg)
                if metrics is not None:
                    metrics.on_message(stream, msg)

        def drain(until_s: float = float("inf"), *, renew: bool = True) -> None:
            """Record what is queued, batch by batch, until the queue is empty or ``until_s``;
            after a backlog (and ``renew``), renew the queue."""
            nonlocal peak
            taken = 0
            while batch := queue.take(BATCH_MAX):
                taken += len(batch)
                record(batch)
                if files.tick():
                    rt.set_state("OK", f"recording to {files.path}")
                rt.systemd.keepalive()       # a long catch-up is not a hung loop
                if time.monotonic() >= until_s:
                    break
            else:
                if renew and taken >= RENEW_AFTER_BACKLOG:
                    # The queue is empty again: free what the backlog grew. A fresh
                    # subscriber that cannot be declared leaves the old one as it was.
                    try:
                        queue.renew()
                    except zenoh.ZError as exc:
                        rt.error("queue_renewal_failed", f"recorder: queue kept as it is after a backlog: {exc}")
                    else:
                        release_freed_heap()
                        rt.counters["queue_renewals"] = queue.renewals
                        rt.counters["queue_echoes_skipped"] = queue.echoes_skipped
            peak = max(peak, taken)
            rt.counters["queue_peak"] = peak

        try:
            while rt.running:
                time.sleep(POLL_PERIOD_S)
                drain()
                files.tick()
                if want_configs and time.monotonic() - last_config_query > 0.5:
                    # Services that started before us: ask for their configuration.
                    last_config_query = time.monotonic()
                    want_configs = False
                    for reply in rt.session.get(rt.key("config/*"), timeout=0.5):
                        if reply.ok is None:
                            continue
                        topic = str(reply.ok.key_expr)
                        try:
                            stream = split_key(topic)[2]
                            msg = decode(stream, reply.ok.payload.to_bytes(), source=topic)
                        except (ValueError, KeyError) as exc:
                            rt.error("undecodable_samples", f"recorder: config reply: {exc}")
                            continue
                        if stream not in configs_seen:
                            configs_seen.add(stream)
                            files.metadata(stream, {"service": msg.service, "json": msg.json})
                if files.view is not None:
                    files.view.flush_if_due()
        finally:
            # Bounded: what is still queued after stop_drain_s is counted and left out, so the
            # files are finished before systemd's stop timeout kills the process.
            until_s = time.monotonic() + settings.stop_drain_s
            time.sleep(min(0.1, settings.stop_drain_s / 2))  # the last samples in flight
            drain(until_s, renew=False)    # on the way out: nothing to renew for
            left = queue.count_left(limit_s=0.2)
            if left:
                rt.error("unrecorded_on_stop", f"recorder: {left} samples still queued after the stop drain "
                                               f"limit (stop_drain_s {settings.stop_drain_s} s) were not recorded")
            queue.close()
            files.close()
            if server is not None:
                server.close()
        rt.log.info("recorded %d messages on %d topics in %d segment(s): %s", sum(files.counts.values()),
                    len(files.counts), len(files.paths), ", ".join(os.path.basename(p) for p in files.paths))
        return dict(files.counts)


# Asked to stop, the recorder drains its queue and closes both files within this (with the
# default settings; ``stop_deadline_s`` for others), or leaves anyway (what was not written is
# lost; the files stay recoverable). The unit's TimeoutStopSec and compose's stop_grace_period
# are longer, so neither kills it in the middle of a drain.
STOP_DEADLINE_S = stop_deadline_s(RecorderSettings())


def main(argv=None) -> int:
    cmd = parse_service_command_line("recorder", RecorderSettings, argv, description=__doc__.splitlines()[0])
    bus, settings = cmd.bus, cmd.settings
    try:
        run(bus, settings, process=cmd.process)
    except ConfigError as exc:
        print(f"cellguard-recorder: configuration error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

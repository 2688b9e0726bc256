"""Prometheus metrics of one cell, fed by decoded bus messages (the recorder serves them).

Every metric carries the labels ``cell`` and ``robot``. Names and units follow Prometheus'
conventions (seconds, ``_total`` for counters):

==========================================  ========  ==============================================
metric                                      type      meaning
==========================================  ========  ==============================================
cellguard_hop_latency_seconds{hop}          histogram per hop of the Actuation's trace and ``total``
                                                      (sensing to actuation), sub-millisecond buckets
cellguard_separation_meters                 gauge     newest valid separation
cellguard_separation_valid                  gauge     1 while the newest separation is valid
cellguard_override_percent                  gauge     override of the newest frame written to the robot
cellguard_commanded_override_percent        gauge     override of the newest governor command
cellguard_governor_state{state}             gauge     1 for the governor's current state, else 0
cellguard_governor_state_code               gauge     INIT 0, RUN 1, SLOW 2, STOP 3, FAULT 4 (timeline)
cellguard_speed_commands_total{state}       counter   governor commands by state
cellguard_governor_fault_latched            gauge     1 while the newest command carries a latched fault
                                                      (the robot stays stopped until an operator reset)
cellguard_governor_stops_total              counter   entries into STOP or FAULT from RUN or SLOW
cellguard_actuation_stop_frames_total       counter   frames written with mode stop
cellguard_messages_total{stream}            counter   messages seen per stream (rates: rate())
cellguard_stream_age_seconds{stream}        gauge     age of the newest message of a stream, at scrape
cellguard_service_up{service}               gauge     1 while the service's health is younger than
                                                      ``health_timeout_s`` and not STOPPED
cellguard_service_health_age_seconds        gauge     age of the newest health message, at scrape
cellguard_service_state{service,state}      gauge     1 for the service's current state
cellguard_service_events_total              counter   the services' own health counters (faults,
  {service,counter}                                   refused commands, stale stops ...) as reported
cellguard_undecodable_messages_total        counter   samples that could not be decoded
==========================================  ========  ==============================================
"""

from __future__ import annotations

import threading
import time

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from cellguard.telemetry.hops import HOPS, TOTAL, hops_ms
from cellguard.v1 import messages_pb2 as pb

# Sub-millisecond resolution where the loop lives, then up to a second for the tail.
LATENCY_BUCKETS_S = (0.00005, 0.0001, 0.0002, 0.0003, 0.0004, 0.0005, 0.0006, 0.0007, 0.0008, 0.0009,
                     0.001, 0.00125, 0.0015, 0.00175, 0.002, 0.0025, 0.003, 0.004, 0.005, 0.0075,
                     0.01, 0.015, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0)
GOVERNOR_STATES = ("INIT", "RUN", "SLOW", "STOP", "FAULT")
STATE_CODES = {s: i for i, s in enumerate(GOVERNOR_STATES)}
HEALTH_TIMEOUT_S = 2.0
LABELS = ("cell", "robot")


class CellMetrics:
    """The metrics of one cell and robot in their own registry; ``on_message`` feeds them."""

    def __init__(self, cell: str, robot: str, *, registry: CollectorRegistry | None = None,
                 health_timeout_s: float = HEALTH_TIMEOUT_S, clock=time.time):
        self.cell, self.robot = cell, robot
        self.registry = registry or CollectorRegistry()
        self.health_timeout_s = health_timeout_s
        self._clock = clock
        self._lock = threading.Lock()
        r, lv = self.registry, (cell, robot)
        self.hop_latency = Histogram("cellguard_hop_latency_seconds", "Latency per hop of the Actuation's trace, "
                                     "and total: sensing to actuation", LABELS + ("hop",), registry=r,
                                     buckets=LATENCY_BUCKETS_S)
        self._hop_children = {h: self.hop_latency.labels(cell, robot, h) for h in (*HOPS, TOTAL)}
        self.separation = Gauge("cellguard_separation_meters", "Newest valid human-robot separation",
                                LABELS, registry=r).labels(*lv)
        self.separation_valid = Gauge("cellguard_separation_valid", "1 while the newest separation is valid",
                                      LABELS, registry=r).labels(*lv)
        self.override = Gauge("cellguard_override_percent", "Override of the newest frame written to the robot",
                              LABELS, registry=r).labels(*lv)
        self.commanded = Gauge("cellguard_commanded_override_percent", "Override of the newest governor command",
                               LABELS, registry=r).labels(*lv)
        state = Gauge("cellguard_governor_state", "1 for the governor's current state", LABELS + ("state",),
                      registry=r)
        self._state_children = {s: state.labels(cell, robot, s) for s in GOVERNOR_STATES}
        self.state_code = Gauge("cellguard_governor_state_code", "Governor state: INIT 0, RUN 1, SLOW 2, STOP 3, "
                                "FAULT 4", LABELS, registry=r).labels(*lv)
        self.latched = Gauge("cellguard_governor_fault_latched", "1 while the newest governor command carries a "
                             "latched fault (operator reset needed)", LABELS, registry=r).labels(*lv)
        cmds = Counter("cellguard_speed_commands", "Governor commands by state", LABELS + ("state",), registry=r)
        self._cmd_children = {s: cmds.labels(cell, robot, s) for s in GOVERNOR_STATES}
        self.stops = Counter("cellguard_governor_stops", "Entries into STOP or FAULT from RUN or SLOW", LABELS,
                             registry=r).labels(*lv)
        self.stop_frames = Counter("cellguard_actuation_stop_frames", "Frames written with mode stop", LABELS,
                                   registry=r).labels(*lv)
        self.messages = Counter("cellguard_messages", "Messages seen per stream", LABELS + ("stream",), registry=r)
        self.undecodable = Counter("cellguard_undecodable_messages", "Samples that could not be decoded", LABELS,
                                   registry=r).labels(*lv)
        for s in GOVERNOR_STATES:
            self._state_children[s].set(0)
        self.separation.set(float("nan"))
        self.separation_valid.set(0)
        self.latched.set(0)
        self._gov_state = ""
        self._last_stream_s: dict[str, float] = {}
        self._health: dict[str, tuple[float, str, dict]] = {}   # service -> (seen_s, state, counters)
        self.registry.register(_ScrapeTimeCollector(self))

    def on_undecodable(self) -> None:
        self.undecodable.inc()

    def on_message(self, stream: str, msg) -> None:
        """Feed one decoded message of a stream of this cell."""
        now_s = self._clock()
        self.messages.labels(self.cell, self.robot, stream).inc()
        with self._lock:
            self._last_stream_s[stream] = now_s
        if stream == "actuation":
            self.override.set(msg.override_percent)
            if msg.mode == pb.SpeedCommand.STOP:
                self.stop_frames.inc()
            hops = hops_ms(msg)
            if hops is not None:
                for h, v in hops.items():
                    self._hop_children[h].observe(v * 1e-3)
        elif stream == "separation":
            self.separation_valid.set(1 if msg.valid else 0)
            if msg.valid:
                self.separation.set(msg.distance_m)
        elif stream == "speed_cmd":
            self.commanded.set(msg.override_percent)
            self.latched.set(1 if msg.latched else 0)
            state = msg.state if msg.state in STATE_CODES else ("FAULT" if msg.mode == pb.SpeedCommand.STOP else "RUN")
            self._cmd_children[state].inc()
            if state != self._gov_state:
                if state in ("STOP", "FAULT") and self._gov_state in ("RUN", "SLOW"):
                    self.stops.inc()
                if self._gov_state:
                    self._state_children[self._gov_state].set(0)
                self._state_children[state].set(1)
                self.state_code.set(STATE_CODES[state])
                self._gov_state = state
        elif stream.startswith("health/"):
            with self._lock:
                self._health[msg.service] = (now_s, msg.state, dict(msg.counters))

    def snapshot(self):
        with self._lock:
            return dict(self._last_stream_s), dict(self._health)


class _ScrapeTimeCollector:
    """Metrics whose value depends on the time of the scrape: ages, service up, service counters."""

    def __init__(self, metrics: CellMetrics):
        self.m = metrics

    def describe(self):
        return []

    def collect(self):
        m = self.m
        now_s = m._clock()
        streams, health = m.snapshot()
        lv = [m.cell, m.robot]
        age = GaugeMetricFamily("cellguard_stream_age_seconds", "Age of the newest message of a stream",
                                labels=["cell", "robot", "stream"])
        for stream, t in sorted(streams.items()):
            age.add_metric(lv + [stream], max(0.0, now_s - t))
        up = GaugeMetricFamily("cellguard_service_up", "1 while the service's health is fresh and not STOPPED",
                               labels=["cell", "robot", "service"])
        hage = GaugeMetricFamily("cellguard_service_health_age_seconds", "Age of the newest health message",
                                 labels=["cell", "robot", "service"])
        sstate = GaugeMetricFamily("cellguard_service_state", "1 for the service's current state",
                                   labels=["cell", "robot", "service", "state"])
        events = CounterMetricFamily("cellguard_service_events", "The services' own health counters as reported",
                                     labels=["cell", "robot", "service", "counter"])
        for service, (seen_s, state, counters) in sorted(health.items()):
            a = max(0.0, now_s - seen_s)
            up.add_metric(lv + [service], 1.0 if a <= m.health_timeout_s and state != "STOPPED" else 0.0)
            hage.add_metric(lv + [service], a)
            sstate.add_metric(lv + [service, state], 1.0)
            for name, value in sorted(counters.items()):
                events.add_metric(lv + [service, name], float(value))
        yield from (age, up, hage, sstate, events)


class MetricsServer:
    """Serves a registry over HTTP at ``http://HOST:PORT/metrics`` (a daemon thread)."""

    def __init__(self, registry: CollectorRegistry, *, port: int, host: str = "127.0.0.1"):
        self._server, self._thread = start_http_server(port, addr=host, registry=registry)
        self.host = host
        self.port = self._server.server_port

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=2)

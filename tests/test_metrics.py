"""Prometheus metrics of a cell, fed by decoded messages (no bus), and their HTTP endpoint."""

import urllib.request

import pytest
from prometheus_client.parser import text_string_to_metric_families

from cellguard.telemetry.metrics import CellMetrics, MetricsServer
from cellguard.v1 import messages_pb2 as pb
from conftest import free_port
from test_report import T0, actuation


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def samples(registry) -> dict:
    from prometheus_client import generate_latest

    out = {}
    for fam in text_string_to_metric_families(generate_latest(registry).decode()):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def value(snap, name, **labels):
    labels = {"cell": "c1", "robot": "r1", **labels}
    return snap[(name, tuple(sorted(labels.items())))]


def command(state, override):
    mode = pb.SpeedCommand.STOP if state in ("STOP", "FAULT") else pb.SpeedCommand.RUN
    return pb.SpeedCommand(state=state, override_percent=override, mode=mode)


@pytest.fixture
def fed():
    clock = Clock()
    m = CellMetrics("c1", "r1", clock=clock)
    for i in range(10):
        m.on_message("actuation", actuation(T0 + i * 2_000_000))      # 1.55 ms each
    m.on_message("actuation", actuation(T0, fresh=False))
    for state, o in (("INIT", 0), ("RUN", 100), ("SLOW", 40), ("STOP", 0), ("RUN", 100), ("FAULT", 0)):
        m.on_message("speed_cmd", command(state, o))
    m.on_message("separation", pb.Separation(valid=True, distance_m=0.123))
    m.on_message("human", pb.HumanPose())
    m.on_message("health/distance", pb.Health(service="distance", state="OK",
                                              counters={"published_valid": 7, "malformed_human": 2}))
    return m, clock


def test_latency_histograms_per_hop(fed):
    m, _ = fed
    snap = samples(m.registry)
    assert value(snap, "cellguard_hop_latency_seconds_count", hop="total") == 10
    assert value(snap, "cellguard_hop_latency_seconds_sum", hop="total") == pytest.approx(10 * 1.55e-3)
    # Sub-millisecond buckets: 1.55 ms is above 1.5 ms and within 1.75 ms.
    assert value(snap, "cellguard_hop_latency_seconds_bucket", hop="total", le="0.0015") == 0
    assert value(snap, "cellguard_hop_latency_seconds_bucket", hop="total", le="0.00175") == 10
    assert value(snap, "cellguard_hop_latency_seconds_bucket", hop="mocap_to_distance", le="0.0003") == 10
    assert value(snap, "cellguard_hop_latency_seconds_bucket", hop="mocap_to_distance", le="0.0002") == 0


def test_state_override_separation_and_stops(fed):
    m, _ = fed
    snap = samples(m.registry)
    assert value(snap, "cellguard_governor_state", state="FAULT") == 1
    assert value(snap, "cellguard_governor_state", state="RUN") == 0
    assert value(snap, "cellguard_governor_state_code") == 4
    assert value(snap, "cellguard_governor_stops_total") == 2        # SLOW->STOP, RUN->FAULT
    assert value(snap, "cellguard_speed_commands_total", state="RUN") == 2
    assert value(snap, "cellguard_separation_meters") == pytest.approx(0.123)
    assert value(snap, "cellguard_override_percent") == 50.0
    assert value(snap, "cellguard_commanded_override_percent") == 0.0
    assert value(snap, "cellguard_messages_total", stream="actuation") == 11
    assert value(snap, "cellguard_actuation_stop_frames_total") == 0


def test_service_up_counters_and_ages_at_scrape_time(fed):
    m, clock = fed
    clock.t += 0.5
    snap = samples(m.registry)
    assert value(snap, "cellguard_service_up", service="distance") == 1
    assert value(snap, "cellguard_service_events_total", service="distance", counter="malformed_human") == 2
    assert value(snap, "cellguard_stream_age_seconds", stream="human") == pytest.approx(0.5)
    clock.t += 5
    snap = samples(m.registry)
    assert value(snap, "cellguard_service_up", service="distance") == 0
    assert value(snap, "cellguard_stream_age_seconds", stream="human") == pytest.approx(5.5)
    m.on_message("health/distance", pb.Health(service="distance", state="STOPPED"))
    assert value(samples(m.registry), "cellguard_service_up", service="distance") == 0


def test_served_over_http(fed):
    m, _ = fed
    server = MetricsServer(m.registry, port=free_port())
    try:
        body = urllib.request.urlopen(f"http://127.0.0.1:{server.port}/metrics", timeout=10).read().decode()
    finally:
        server.close()
    assert 'cellguard_hop_latency_seconds_bucket{cell="c1",hop="total",le="0.00175",robot="r1"} 10.0' in body


def test_recorder_refuses_a_bad_metrics_port():
    from cellguard.runtime.config import ConfigError
    from cellguard_recorder.main import RecorderSettings

    with pytest.raises(ConfigError):
        RecorderSettings(metrics_port=70000)
    assert RecorderSettings().metrics_port == 0

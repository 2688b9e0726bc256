"""The report: streamed latency statistics, hops, normal-model quantiles, figures (no bus)."""

import json

import numpy as np
import pytest

from cellguard.telemetry.latency import StreamingLatency, format_table, normal_model_ms, summarize_ms
from cellguard.telemetry.recording import McapBusWriter
from cellguard.telemetry.hops import HOPS, TOTAL, hops_ms, sensing_to_actuation_ms
from cellguard.tools.report import analyse, compute_report
from cellguard.v1 import messages_pb2 as pb

PREFIX = "cellguard/@v1/cell1/irb120/"
T0 = 1_700_000_000_000_000_000


def test_normal_model_reproduces_the_papers_quantiles():
    nm = normal_model_ms(6.13, 2.14)       # the paper: 9.64, 11.10, 14.08 ms at 95, 99, 99.99 %
    assert nm["p95"] == pytest.approx(9.64, abs=0.02)
    assert nm["p99"] == pytest.approx(11.10, abs=0.02)
    assert nm["p99_99"] == pytest.approx(14.08, abs=0.02)


def test_streaming_is_exact_under_the_cap():
    rng = np.random.default_rng(1)
    v = rng.lognormal(0.3, 0.5, 20000)
    acc = StreamingLatency()
    for x in v[:5000]:
        acc.add(float(x))
    acc.add_many(v[5000:])
    s, ref = acc.summary(), summarize_ms(v)
    assert s["quantiles"] == "exact"
    for k in ("n", "mean", "std", "p50", "p95", "p99", "p99_9", "p99_99", "max"):
        assert s[k] == pytest.approx(ref[k], rel=1e-9), k


def test_streaming_beyond_the_cap_uses_histogram_quantiles_within_a_bin():
    rng = np.random.default_rng(2)
    v = np.concatenate([rng.gamma(4.0, 0.4, 200000), [75.0, 389.6]])   # two values beyond the fine range
    acc = StreamingLatency(exact_cap=1000)
    acc.add_many(v)
    s, ref = acc.summary(), summarize_ms(v)
    assert s["quantiles"].startswith("histogram")
    assert acc.values() is None
    assert s["n"] == v.size and s["max"] == pytest.approx(389.6) and s["min"] == pytest.approx(v.min())
    assert s["mean"] == pytest.approx(v.mean(), rel=1e-9)
    assert s["std"] == pytest.approx(v.std(ddof=1), rel=1e-9)
    sv = np.sort(v)
    for k, q in (("p50", 50), ("p95", 95), ("p99", 99), ("p99_9", 99.9)):
        rank = q / 100 * (v.size - 1)       # between its neighbouring order statistics, within a 1 us bin
        assert sv[int(np.floor(rank))] - 0.001 <= s[k] <= sv[int(np.ceil(rank))] + 0.001, k
        assert abs(s[k] - ref[k]) <= 0.01, k
    # The tail beyond the fine bins: within a 1 % bin.
    assert abs(acc.histogram_quantile(100.0) - 389.6) <= 0.01 * 389.6
    counts, edges = acc.rebinned(0.0, 400.0, 400)
    assert counts.sum() == v.size


def test_normal_model_understates_a_heavy_tail():
    rng = np.random.default_rng(3)
    v = np.concatenate([rng.normal(1.0, 0.1, 100000), rng.uniform(5, 20, 30)])
    s = summarize_ms(v)
    assert s["p99_99"] > s["normal_model"]["p99_99"]
    table = format_table(s)
    assert "normal model" in table and "p99.9" in table


def actuation(origin_ns, *, fresh=True, trigger=pb.Separation.HUMAN, hop_us=(100, 300, 400, 300, 100, 200, 150)):
    """An Actuation whose trace has the given hop durations (us), in HOPS order."""
    a = pb.Actuation(fresh=fresh, trigger=trigger, origin_stamp_ns=origin_ns, override_percent=50.0)
    t = origin_ns
    marks = []
    for us in hop_us:
        t += int(round(us * 1000))
        marks.append(t)
    m = iter(marks)
    mocap_pub = next(m)
    a.trace.add(stage="mocap", receive_ns=origin_ns, publish_ns=mocap_pub)
    d_recv, d_pub, g_recv, g_pub, gw_recv, gw_pub = (next(m) for _ in range(6))
    a.trace.add(stage="distance", receive_ns=d_recv, publish_ns=d_pub)
    a.trace.add(stage="governor", receive_ns=g_recv, publish_ns=g_pub)
    a.trace.add(stage="gateway", receive_ns=gw_recv, publish_ns=gw_pub)
    a.actuated_stamp_ns = gw_pub
    return a


def test_hops_add_up_to_the_total():
    a = actuation(T0)
    h = hops_ms(a)
    assert set(h) == set(HOPS) | {TOTAL}
    assert h["mocap_to_distance"] == pytest.approx(0.3) and h["gateway_write"] == pytest.approx(0.15)
    assert sum(h[k] for k in HOPS) == pytest.approx(h[TOTAL]) == pytest.approx(sensing_to_actuation_ms(a))
    assert hops_ms(actuation(T0, fresh=False)) is None
    assert hops_ms(actuation(T0, trigger=pb.Separation.ROBOT)) is None


def write_recording(path, latencies_ms):
    """A recording with one measuring actuation per latency (2 ms apart) plus heartbeats and commands."""
    with open(path, "wb") as fh:
        w = McapBusWriter(fh)
        seq = 0
        for i, lat in enumerate(latencies_ms):
            origin = T0 + i * 2_000_000
            scale = lat / 1.55     # the default hops add up to 1.55 ms
            a = actuation(origin, hop_us=tuple(u * scale for u in (100, 300, 400, 300, 100, 200, 150)))
            a.actuated_stamp_ns = origin + int(round(lat * 1e6))
            seq += 1
            a.header.seq, a.header.stamp_ns, a.header.source_id = seq, a.actuated_stamp_ns, "abb-gateway"
            w.write(PREFIX + "actuation", a.SerializeToString(), log_time_ns=a.actuated_stamp_ns,
                    publish_time_ns=a.actuated_stamp_ns)
            hb = pb.Actuation(fresh=False, mode=pb.SpeedCommand.STOP, actuated_stamp_ns=origin + 1_000_000)
            hb.header.seq, hb.header.stamp_ns = seq + 100000, origin + 1_000_000
            w.write(PREFIX + "actuation", hb.SerializeToString(), log_time_ns=origin + 1_000_000,
                    publish_time_ns=origin + 1_000_000)
            cmd = pb.SpeedCommand(distance_m=0.05 + 0.001 * (i % 200), override_percent=float(i % 100),
                                  state="SLOW", mode=pb.SpeedCommand.RUN)
            cmd.header.seq, cmd.header.stamp_ns = i + 1, origin + 500_000
            w.write(PREFIX + "speed_cmd", cmd.SerializeToString(), log_time_ns=origin + 500_000,
                    publish_time_ns=origin + 500_000)
        w.metadata("config/governor", {"service": "governor", "json": json.dumps({"settings": {"d_stop_m": 0.06,
                                                                                              "d_slow_m": 0.15}})})
        w.finish()


@pytest.fixture
def recording(tmp_path):
    rng = np.random.default_rng(4)
    lat = np.concatenate([rng.gamma(6.0, 0.2, 3000), [25.0]])
    path = tmp_path / "recording.mcap"
    write_recording(path, lat)
    return path, lat


def test_report_of_a_recording(recording):
    path, lat = recording
    r = compute_report(str(path))
    s = r["latency_ms"]
    assert {"n", "mean", "std", "p50", "p95", "p99", "p99_99", "max"} <= set(s)
    assert s["n"] == lat.size
    assert s["mean"] == pytest.approx(lat.mean(), abs=1e-6)
    assert s["p99"] == pytest.approx(np.percentile(lat, 99), abs=1e-6)
    assert s["max"] == pytest.approx(25.0, abs=1e-6)
    assert s["normal_model"]["p99"] == pytest.approx(s["mean"] + 2.3263478740408408 * s["std"])
    assert r["hops_ms"]["total"]["n"] == lat.size and r["records_without_full_trace"] == 0
    assert r["hops_ms"]["mocap_to_distance"]["mean"] == pytest.approx(lat.mean() * 0.3 / 1.55, rel=1e-3)
    assert r["stop_frames"] == lat.size and r["actuation_records"] == 2 * lat.size
    assert r["configuration"]["governor"]["d_stop_m"] == 0.06
    assert r["message_counts"][PREFIX + "actuation"] == 2 * lat.size


def test_report_streams_with_histogram_quantiles_when_asked(recording):
    path, lat = recording
    r = compute_report(str(path), exact_cap=100)
    assert r["latency_ms"]["quantiles"].startswith("histogram")
    assert r["latency_ms"]["p50"] == pytest.approx(np.percentile(lat, 50), abs=0.002)


def test_report_command_writes_report_and_figures(recording, tmp_path, capsys):
    from cellguard.tools.cli import main

    path, lat = recording
    out = tmp_path / "out"
    assert main(["report", str(path), "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "sensing-to-actuation latency (ms)" in text and "mocap_to_distance" in text
    report = json.loads((out / "report.json").read_text())
    assert report["latency_ms"]["n"] == lat.size
    for name in report["figures"].values():
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    assert set(report["figures"]) == {"fig3", "fig4", "latency_time", "distance_time"}


def test_series_are_bounded(recording):
    path, lat = recording
    _, series = analyse(str(path))
    assert 0 < len(series["latency"]["t_s"]) <= 3100
    assert np.nanmin(series["commands"]["distance_min_m"]) == pytest.approx(0.05)


def test_report_command_refuses_a_missing_file(tmp_path):
    from cellguard.tools.report_cli import main

    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path / "nope.mcap")])
    assert exc.value.code == 2


@pytest.mark.parametrize("damage", ["summary", "cut"])
def test_a_damaged_recording_is_read_up_to_the_damage(tmp_path, capsys, damage):
    """A recording whose index cannot be read (a summary overwritten, as seen when a file was
    read while its writer was still finishing it) or that is cut short (its writer killed) is
    read from the start: every whole message before the damage, and it is said."""
    from cellguard.tools.report import iter_recording

    path = tmp_path / "recording.mcap"
    write_recording(path, [1.0] * 20000)   # several chunks
    whole = sum(1 for _ in iter_recording(str(path)))
    data = bytearray(path.read_bytes())
    if damage == "summary":      # the footer's summary_start points into garbage
        data[-8 - 29 + 9:-8 - 29 + 17] = (len(data) - 40).to_bytes(8, "little")
        for i in range(len(data) - 40, len(data) - 37):
            data[i] = 0xFF
    else:
        data = data[: len(data) // 2]
    path.write_bytes(bytes(data))
    got = [m for m in iter_recording(str(path))]
    err = capsys.readouterr().err
    assert "index unreadable" in err and str(path) in err
    if damage == "summary":
        assert len(got) == whole
    else:
        assert 0.3 * whole < len(got) < whole
        assert "cut record" in err
    assert all(stream in ("actuation", "speed_cmd") for stream, *_ in got)


def test_latency_from_the_tracker_timestamp_starts_at_the_human_samples_sensor_stamp(tmp_path, capsys):
    # Human samples carrying the tracker's frame time (sensor_stamp_ns, mapped to our clock)
    # some time before our receive (stamp_ns); the actuations refer to them by origin_stamp_ns.
    # Every third sample has no tracker time (a source that stamps none): not counted. Every
    # fifth sample is logged after its actuation (log time is the router's arrival time, and a
    # human sample travels its own link): still counted.
    rng = np.random.default_rng(9)
    lat = rng.gamma(6.0, 0.2, 600)
    behind_ms = rng.uniform(0.1, 3.0, 600)
    path = tmp_path / "recording.mcap"
    with open(path, "wb") as fh:
        w = McapBusWriter(fh)
        for i, (l_ms, b_ms) in enumerate(zip(lat, behind_ms)):
            origin = T0 + i * 2_000_000
            pose = pb.HumanPose()
            pose.header.seq, pose.header.stamp_ns, pose.header.source_id = i + 1, origin, "mocap/natnet"
            if i % 3:
                pose.header.sensor_stamp_ns = origin - int(round(b_ms * 1e6))
            a = actuation(origin)
            a.actuated_stamp_ns = origin + int(round(l_ms * 1e6))
            logged_ns = a.actuated_stamp_ns + 1_000_000 if i % 5 == 0 else origin
            w.write(PREFIX + "human", pose.SerializeToString(), log_time_ns=logged_ns, publish_time_ns=origin)
            a.header.seq, a.header.stamp_ns = i + 1, a.actuated_stamp_ns
            w.write(PREFIX + "actuation", a.SerializeToString(), log_time_ns=a.actuated_stamp_ns,
                    publish_time_ns=a.actuated_stamp_ns)
        w.finish()
    r = compute_report(str(path))
    stamped = np.arange(600) % 3 != 0
    expected = (np.round(lat * 1e6) + np.round(behind_ms * 1e6))[stamped] * 1e-6
    f = r["latency_from_tracker_ms"]
    assert r["latency_ms"]["n"] == 600 and f["n"] == stamped.sum() == r["human_samples_with_tracker_stamp"]
    assert f["mean"] == pytest.approx(expected.mean(), abs=1e-6)
    assert f["max"] == pytest.approx(expected.max(), abs=1e-6)
    assert "sensor_stamp_ns" in r["latency_from_tracker_definition"]
    from cellguard.tools.report_cli import main

    assert main([str(path), "--out", str(tmp_path / "out"), "--no-figures"]) == 0
    assert "from the tracker's frame timestamp" in capsys.readouterr().out

"""Config precedence (file < environment < flags) and the shared CLI vocabulary."""

import json
import math

import pytest

from cellguard.runtime.config import (BusSettings, ConfigError, ProcessSettings, load_settings, parse_service_args,
                                      parse_service_command_line, settings_json)
from cellguard_governor.main import GovernorSettings
from cellguard_mocap.main import MocapSettings


def test_precedence_file_env_flags(tmp_path, monkeypatch):
    cfg = tmp_path / "cell.json5"
    cfg.write_text("{ cell: 'fromfile', governor: { d_stop_m: 0.05, d_slow_m: 0.2 }, // comment\n }")
    monkeypatch.setenv("CELLGUARD_GOVERNOR_D_SLOW_M", "0.25")
    monkeypatch.setenv("CELLGUARD_ROBOT", "envrobot")
    bus, s = parse_service_args("governor", GovernorSettings, ["-c", str(cfg), "--d-slow-m", "0.3"])
    assert bus.cell == "fromfile" and bus.robot == "envrobot"
    assert s.d_stop_m == 0.05          # file
    assert s.d_slow_m == 0.3           # flag beats env beats file
    monkeypatch.setenv("CELLGUARD_CELL", "envcell")
    bus, s = parse_service_args("governor", GovernorSettings, ["-c", str(cfg), "--cell", "flagcell"])
    assert bus.cell == "flagcell" and s.d_slow_m == 0.25


def test_zenoh_flags(monkeypatch):
    for var in ("CELLGUARD_CELL", "CELLGUARD_ROBOT", "CELLGUARD_MODE", "CELLGUARD_CONNECT", "CELLGUARD_LISTEN", "ZENOH_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    bus, _ = parse_service_args("mocap", MocapSettings, ["-m", "client", "-e", "tcp/127.0.0.1:1", "-e", "tcp/127.0.0.1:2",
                                                         "-l", "tcp/127.0.0.1:3", "--no-multicast-scouting"])
    assert bus.mode == "client"
    assert bus.connect == ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2")
    assert bus.listen == ("tcp/127.0.0.1:3",)
    assert bus.multicast_scouting is False
    assert (bus.cell, bus.robot) == ("cell1", "irb120")


def test_bad_values_name_setting_and_source(monkeypatch, capsys):
    monkeypatch.setenv("CELLGUARD_GOVERNOR_GAMMA", "abc")
    with pytest.raises(SystemExit) as e:
        parse_service_args("governor", GovernorSettings, [])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "gamma" in err and "environment" in err


def test_unknown_setting_in_file_lists_valid(tmp_path):
    with pytest.raises(ConfigError, match="valid settings"):
        load_settings("governor", GovernorSettings, file_data={"governor": {"d_stop": 0.1}}, env={})


def test_law_validation_reaches_config():
    with pytest.raises(ConfigError, match="jump"):
        load_settings("governor", GovernorSettings, file_data={"governor": {"beta": 5.0}}, env={})
    s = load_settings("governor", GovernorSettings, file_data={}, env={})
    assert math.isnan(s.beta)


def test_bus_rejects_bad_names():
    with pytest.raises(ConfigError):
        BusSettings(cell="a/b")
    with pytest.raises(ConfigError):
        BusSettings(mode="broker")


def test_base_from_mocap_must_be_rigid():
    eye = [float(v) for v in (1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1)]
    assert load_settings("mocap", MocapSettings, flags={"base_from_mocap": json.dumps(eye)}, env={}).base_from_mocap == tuple(eye)
    bad = eye.copy()
    bad[0] = 2.0
    with pytest.raises(ConfigError, match="rigid"):
        load_settings("mocap", MocapSettings, flags={"base_from_mocap": json.dumps(bad)}, env={})


def test_cpu_latency_request(tmp_path, monkeypatch):
    """--cpu-latency-us reaches the process settings; the request writes the value as a native
    int to the PM QoS device and holds it open; none is made for -1 or a missing device."""
    import logging
    import struct

    from cellguard.runtime.process import request_cpu_latency

    monkeypatch.delenv("CELLGUARD_CPU_LATENCY_US", raising=False)
    assert parse_service_command_line("mocap", MocapSettings, ["--cpu-latency-us", "0"]).process.cpu_latency_us == 0
    assert parse_service_command_line("mocap", MocapSettings, []).process.cpu_latency_us == -1
    with pytest.raises(ConfigError, match="cpu_latency_us"):
        ProcessSettings(cpu_latency_us=-5)
    log = logging.getLogger("test")
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    fd = request_cpu_latency(25, log, device=str(device))
    try:
        assert fd is not None
        assert struct.unpack("i", device.read_bytes()) == (25,)
    finally:
        import os

        os.close(fd)
    assert request_cpu_latency(-1, log, device=str(device)) is None
    assert request_cpu_latency(0, log, device=str(tmp_path / "absent")) is None


def test_process_settings_keep_their_spellings_and_leave_the_bus(tmp_path, monkeypatch):
    """rt_priority, cpu_latency_us and log_format are read from the file's top level, from
    CELLGUARD_<KEY> and from their flags as they were when BusSettings carried them; the bus
    settings carry no process field, and the recorded configuration has them under "process"."""
    import dataclasses

    for var in ("CELLGUARD_RT_PRIORITY", "CELLGUARD_CPU_LATENCY_US", "CELLGUARD_LOG_FORMAT"):
        monkeypatch.delenv(var, raising=False)
    cfg = tmp_path / "cell.json5"
    cfg.write_text('{rt_priority: 20, cpu_latency_us: 5, log_format: "json", cell: "filecell"}')
    cmd = parse_service_command_line("governor", GovernorSettings, ["-c", str(cfg)])
    assert (cmd.process.rt_priority, cmd.process.cpu_latency_us, cmd.process.log_format) == (20, 5, "json")
    assert cmd.bus.cell == "filecell"
    monkeypatch.setenv("CELLGUARD_RT_PRIORITY", "30")
    assert parse_service_command_line("governor", GovernorSettings, ["-c", str(cfg)]).process.rt_priority == 30
    cmd = parse_service_command_line("governor", GovernorSettings, ["-c", str(cfg), "--rt-priority", "40",
                                                                    "--log-format", "text"])
    assert (cmd.process.rt_priority, cmd.process.log_format) == (40, "text")
    assert {f.name for f in dataclasses.fields(BusSettings)}.isdisjoint({f.name for f in dataclasses.fields(ProcessSettings)})
    recorded = json.loads(settings_json(cmd.bus, cmd.settings, cmd.process))
    assert recorded["process"] == {"rt_priority": 40, "cpu_latency_us": 5, "log_format": "text"}
    assert "rt_priority" not in recorded["bus"]
    assert parse_service_args("governor", GovernorSettings, ["-c", str(cfg)])[0] == cmd.bus   # the old call
    monkeypatch.setenv("CELLGUARD_RT_PRIORITY", "100")
    with pytest.raises(SystemExit) as exc:
        parse_service_command_line("governor", GovernorSettings, [])
    assert exc.value.code == 2

"""Logs an operator can use (issue 19): Zenoh's own log reaches the service's log at the level
RUST_LOG sets (before: Zenoh's log was never turned on in a service), and --log-format json
gives one JSON object per line for every service, Zenoh's lines included."""

import json
import logging
import signal
import subprocess
import time

import pytest

from conftest import HealthWatch, free_port, open_router, venv_bin
from cellguard.runtime.logs import JsonFormatter, relog

# A line as Zenoh 1.10.2 writes it (colours and all), seen in a cell's start-up.
ZENOH_LINE = ("\x1b[2m2026-12-18T11:08:41.615818Z\x1b[0m \x1b[31mERROR\x1b[0m net-3 ThreadId(08) "
              "\x1b[2mzenoh_transport::unicast::establishment::open\x1b[0m\x1b[2m:\x1b[0m Received a close "
              "message (reason GENERIC) in response to an OpenSyn")


class Collect(logging.Handler):
    def __init__(self):
        super().__init__()
        self.records = []

    def emit(self, record):
        self.records.append(record)


def test_a_zenoh_line_is_relogged_under_its_target_at_its_level():
    h = Collect()
    logging.getLogger().addHandler(h)
    try:
        relog(ZENOH_LINE)
        relog("not a tracing line")
    finally:
        logging.getLogger().removeHandler(h)
    first, second = h.records
    assert first.name == "zenoh_transport.unicast.establishment.open" and first.levelno == logging.ERROR
    assert first.getMessage().startswith("Received a close message") and "\x1b" not in first.getMessage()
    assert second.name == "zenoh" and second.getMessage() == "not a tracing line"


def test_json_lines_carry_time_level_service_logger_message_and_the_exception():
    fmt = JsonFormatter("cellguard-governor")
    try:
        raise ValueError("bad")
    except ValueError:
        import sys
        rec = logging.getLogger("cellguard.governor").makeRecord("cellguard.governor", logging.ERROR, "f", 1,
                                                                 "fault %s", ("stale",), sys.exc_info())
    out = json.loads(fmt.format(rec))
    assert out["level"] == "ERROR" and out["service"] == "cellguard-governor"
    assert out["logger"] == "cellguard.governor" and out["message"] == "fault stale"
    assert out["time"].endswith("Z") and "ValueError: bad" in out["exception"]


def _json_lines(text: str) -> list[dict]:
    lines = [line for line in text.splitlines() if line.strip()]
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except ValueError:
            raise AssertionError(f"not a JSON line: {line[:300]!r}") from None
    return out


@pytest.mark.slow
@pytest.mark.parametrize("rust_log, zenoh_info_expected", [("info", True), (None, False)])
def test_a_service_logs_json_with_zenohs_own_log_at_the_level_rust_log_sets(tmp_path, rust_log,
                                                                            zenoh_info_expected):
    import os

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"}
    if rust_log:
        env["RUST_LOG"] = rust_log
    with open_router(endpoint) as session:
        watch = HealthWatch(session)
        proc = subprocess.Popen([venv_bin("cellguard-joints"), "-m", "client", "-e", endpoint, "--log-format", "json"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
        try:
            watch.wait_for("joints", lambda h: h.state != "", timeout_s=60)
            time.sleep(0.5)
        finally:
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err.decode()[-2000:]
    assert out == b""                                           # Zenoh's lines do not leak to stdout
    lines = _json_lines(err.decode())
    assert all({"time", "level", "service", "logger", "message"} <= set(x) for x in lines)
    assert {x["service"] for x in lines} == {"cellguard-joints"}
    own = [x for x in lines if x["logger"] == "cellguard.joints"]
    assert any("started" in x["message"] for x in own) and any(x["message"] == "stopped" for x in own)
    zenoh_info = [x for x in lines if x["logger"].startswith("zenoh") and x["level"] == "INFO"]
    assert bool(zenoh_info) == zenoh_info_expected, zenoh_info[:3]
    if zenoh_info_expected:
        assert any("ZID" in x["message"] for x in zenoh_info)  # the session's own id, from Zenoh


@pytest.mark.slow
def test_every_service_of_a_cell_logs_json(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([venv_bin("cellguard"), "up", "--duration", "3", "--no-rerun", "--out", str(out),
                           "--log-format", "json", "-l", f"tcp/127.0.0.1:{free_port()}"],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    services = {"mocap", "joints", "distance", "governor", "abb-gateway", "recorder", "emulator"}
    for name in services:
        lines = _json_lines((out / f"{name}.log").read_text())
        assert lines, name
        expected = "cellguard-controller-emulator" if name == "emulator" else f"cellguard-{name}"
        assert {x["service"] for x in lines} == {expected}, name

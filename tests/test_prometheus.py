"""deploy/prometheus and deploy/grafana: promtool checks and unit tests, the dashboard's
queries against the metrics we export, and a real Prometheus server scraping a running cell."""

import json
import math
import re
import shutil
import signal
import subprocess
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from conftest import REPO, free_port, venv_bin

PROM = REPO / "deploy" / "prometheus"
DASHBOARD = REPO / "deploy" / "grafana" / "cellguard-fleet.json"


def need(tool):
    path = shutil.which(tool)
    if path is None:
        pytest.skip(f"{tool} not installed (Debian package prometheus; make setup installs it)")
    return path


def test_promtool_checks_config_and_rules():
    promtool = need("promtool")
    for args in (["check", "config", str(PROM / "prometheus.yml")], ["check", "rules", str(PROM / "cellguard-alerts.yml")]):
        proc = subprocess.run([promtool, *args], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stdout + proc.stderr


def test_alert_rules_unit_tests():
    promtool = need("promtool")
    proc = subprocess.run([promtool, "test", "rules", "tests/cellguard-alerts-test.yml"], cwd=PROM,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "SUCCESS" in proc.stdout + proc.stderr


def exported_names() -> set[str]:
    """Every sample name the metrics module can export (histogram and counter suffixes included)."""
    from prometheus_client import generate_latest

    from cellguard.v1 import messages_pb2 as pb
    from test_metrics import command
    from test_report import T0, actuation
    from cellguard.telemetry.metrics import CellMetrics

    m = CellMetrics("c", "r")
    m.on_message("actuation", actuation(T0))
    m.on_message("speed_cmd", command("RUN", 100))
    m.on_message("human", pb.HumanPose())
    m.on_message("health/x", pb.Health(service="x", state="OK", counters={"n": 1}))
    text = generate_latest(m.registry).decode()
    return {line.split("{")[0].split(" ")[0] for line in text.splitlines() if line and not line.startswith("#")}


def dashboard_exprs() -> list[str]:
    dash = json.loads(DASHBOARD.read_text())
    return [t["expr"] for p in dash["panels"] for t in p.get("targets", [])]


def concrete(expr: str) -> str:
    return (expr.replace("$__rate_interval", "15s").replace("$__range", "1m")
            .replace("$cell", ".*").replace("$robot", ".*"))


def test_dashboard_and_rules_use_only_exported_metrics():
    names = exported_names()
    exprs = dashboard_exprs() + [r["expr"] for g in __import__("yaml").safe_load((PROM / "cellguard-alerts.yml").read_text())["groups"]
                                 for r in g["rules"]]
    used = {n for e in exprs for n in re.findall(r"\bcellguard_[a-z_]+", e)}
    assert used, "no cellguard metric in the dashboard"
    assert used <= names, f"not exported: {sorted(used - names)}"
    dash = json.loads(DASHBOARD.read_text())
    types = {p["type"] for p in dash["panels"]}
    assert {"timeseries", "heatmap", "state-timeline"} <= types
    assert {v["name"] for v in dash["templating"]["list"]} >= {"cell", "robot"}


def query(port: int, expr: str):
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())


@pytest.mark.slow
def test_real_prometheus_reads_a_quantile_from_a_running_cell(tmp_path):
    prometheus = need("prometheus")
    metrics_port, prom_port = free_port(), free_port()
    config = tmp_path / "prometheus.yml"
    config.write_text(f"""
global:
  scrape_interval: 1s
  evaluation_interval: 1s
rule_files:
  - {PROM / 'cellguard-alerts.yml'}
scrape_configs:
  - job_name: cellguard
    static_configs:
      - targets: ["127.0.0.1:{metrics_port}"]
""")
    prom = subprocess.Popen([prometheus, f"--config.file={config}", f"--storage.tsdb.path={tmp_path / 'tsdb'}",
                             f"--web.listen-address=127.0.0.1:{prom_port}"],
                            stdout=subprocess.DEVNULL, stderr=open(tmp_path / "prometheus.log", "wb"))
    out = tmp_path / "up"
    # The cell runs until the quantile is read and checked, then is stopped (SIGINT, as Ctrl-C):
    # a fixed duration left too little time for the 10 s rate window on a cold, loaded start.
    cell = subprocess.Popen([venv_bin("cellguard"), "up", "--duration", "300", "--out", str(out), "--no-rerun",
                             "-l", f"tcp/127.0.0.1:{free_port()}", "--metrics-port", str(metrics_port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        expr = ('histogram_quantile(0.99, sum by (cell, robot, le) '
                '(rate(cellguard_hop_latency_seconds_bucket{hop="total"}[10s])))')
        result = None
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and cell.poll() is None:
            try:
                r = query(prom_port, expr)
            except OSError:
                time.sleep(1)
                continue
            res = r["data"]["result"]
            if res and math.isfinite(float(res[0]["value"][1])):
                result = res[0]
                break
            time.sleep(1)
        assert result is not None, f"no quantile from Prometheus (cell exit code {cell.poll()}): " + (tmp_path / "prometheus.log").read_text()[-2000:]
        assert result["metric"] == {"cell": "cell1", "robot": "irb120"}
        p99_s = float(result["value"][1])
        assert 0 < p99_s < 1.0
        # Every dashboard query evaluates on the real server.
        for e in dashboard_exprs():
            r = query(prom_port, concrete(e))
            assert r["status"] == "success", (e, r)
        up = query(prom_port, 'cellguard_service_up{service="distance"}')["data"]["result"]
        assert up and up[0]["value"][1] == "1"
        n = query(prom_port, 'cellguard_hop_latency_seconds_count{hop="total"}')["data"]["result"]
        assert n and float(n[0]["value"][1]) > 0
    finally:
        if cell.poll() is None:
            cell.send_signal(signal.SIGINT)
        stdout, stderr = cell.communicate(timeout=120)
        prom.terminate()
        prom.wait(20)
    assert cell.returncode == 0, stderr


def governor_fault_counters() -> set[str]:
    """Every health counter the governor raises for a fault: one per fault class, the entries
    into FAULT, a malformed input per stream, refused resets and their replies, internal errors."""
    from cellguard_governor.settings import FAULT_CLASSES

    inputs = ("separation", "robot_state", "human")   # the governor's inputs (robot_state, human: look-ahead)

    return ({f"fault_{c}" for c in FAULT_CLASSES} | {"transitions_to_fault", "resets_refused", "reset_reply_failed",
                                                      "internal"}
            | {f"malformed_{name.replace('/', '_')}" for name in inputs})


def test_the_fault_panel_shows_every_governor_fault_counter_and_the_latched_fault():
    dash = json.loads(DASHBOARD.read_text())
    panel = next(p for p in dash["panels"] if p["title"].startswith("Faults"))
    exprs = [t["expr"] for t in panel["targets"]]
    pattern = re.search(r'counter=~"([^"]+)"', exprs[0]).group(1)
    # PromQL's =~ is anchored at both ends (RE2); fullmatch is the same here.
    missing = sorted(c for c in governor_fault_counters() if not re.fullmatch(pattern, c))
    assert not missing, f"the Faults panel leaves out {missing}"
    assert any("cellguard_governor_fault_latched" in e for e in exprs)


def test_latched_faults_are_exported():
    from prometheus_client import generate_latest

    from cellguard.telemetry.metrics import CellMetrics
    from cellguard.v1 import messages_pb2 as pb

    m = CellMetrics("cell1", "irb120")

    def latched() -> float:
        line = next(l for l in generate_latest(m.registry).decode().splitlines()
                    if l.startswith("cellguard_governor_fault_latched{"))
        return float(line.rsplit(" ", 1)[1])

    assert latched() == 0
    m.on_message("speed_cmd", pb.SpeedCommand(state="FAULT", mode=pb.SpeedCommand.STOP, latched=True))
    assert latched() == 1
    m.on_message("speed_cmd", pb.SpeedCommand(state="STOP", mode=pb.SpeedCommand.STOP, latched=False))
    assert latched() == 0

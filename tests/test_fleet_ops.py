"""Fleet operations (deploy/fleet, deploy/prometheus, deploy/alertmanager, the plant dashboard):
Prometheus file-based discovery from the plant inventory, run on a real Prometheus scraping a
real recorder and a real node_exporter; Alertmanager's routing checked with amtool and on a
real Alertmanager delivering to a webhook; the clock-offset alerts' rules unit-tested with
promtool (test_prometheus.py runs that file)."""

import json
import shutil
import subprocess
import threading
import time
import urllib.parse
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import yaml

from cellguard.tools.fleet import NODES_FILE, RECORDERS_FILE, InventoryError, load_inventory, targets
from conftest import REPO, Services, free_port, open_router, venv_bin

INVENTORY = REPO / "deploy" / "fleet" / "inventory.yaml"
ALERTMANAGER = REPO / "deploy" / "alertmanager" / "alertmanager.yml"
ALERT_RULES = REPO / "deploy" / "prometheus" / "cellguard-alerts.yml"
PLANT_DASHBOARD = REPO / "deploy" / "grafana" / "cellguard-plant.json"
NODE_EXPORTER = ("prometheus-node-exporter", "node_exporter")


def need(*tools) -> str:
    for tool in tools:
        path = shutil.which(tool)
        if path:
            return path
    pytest.skip(f"{tools[0]} not installed (Debian package {tools[0].split()[0]}; make setup installs it)")


# ---------------------------------------------------------------- the inventory
def test_the_shipped_inventory_gives_one_recorder_per_cell_and_one_node_per_pc():
    recorders, nodes = targets(load_inventory(INVENTORY))
    inv = yaml.safe_load(INVENTORY.read_text())
    assert [r["labels"]["cell"] for r in recorders] == [c["cell"] for c in inv["cells"]]
    assert all(r["targets"] == [f"{c['recorder']}:9464"] and r["labels"]["robot"] == c["robot"]
               for r, c in zip(recorders, inv["cells"]))
    assert len(nodes) == sum(len(c["hosts"]) for c in inv["cells"])
    assert {(n["labels"]["cell"], n["labels"]["role"]) for n in nodes} == {
        (c["cell"], role) for c in inv["cells"] for role in c["hosts"]}
    assert all(n["labels"]["plant"] == inv["plant"] for n in recorders + nodes)


@pytest.mark.parametrize("change, words", [
    (lambda inv: inv["cells"].append(dict(inv["cells"][0])), ["cells[2]", "listed twice"]),
    (lambda inv: inv["cells"][1].update(recorder="not a host!"), ["cells[1] (cell2).recorder", "not a host"]),
    (lambda inv: inv["cells"][0].update(recorder_port=70000), ["recorder_port", "1..65535"]),
    (lambda inv: inv["cells"][0].update(hostz={}), ["cells[0].hostz", "unknown key"]),
    (lambda inv: inv.pop("plant"), ["inventory.plant"]),
    (lambda inv: inv["cells"][1].update(recorder=inv["cells"][0]["recorder"]), ["also the recorder of cell1"]),
])
def test_a_bad_inventory_is_refused_naming_the_entry(tmp_path, change, words):
    inv = yaml.safe_load(INVENTORY.read_text())
    change(inv)
    with pytest.raises(InventoryError) as exc:
        targets(inv)
    for w in words:
        assert w in str(exc.value)
    path = tmp_path / "inventory.yaml"
    path.write_text(yaml.safe_dump(inv))
    out = tmp_path / "sd"
    proc = subprocess.run([venv_bin("cellguard"), "fleet", "targets", str(path), "--out-dir", str(out)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and words[0] in proc.stderr
    assert not (out / RECORDERS_FILE).exists()           # nothing written from a bad inventory


# ---------------------------------------------------------------- real Prometheus, file_sd
def query(port: int, expr: str) -> dict:
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())


def wait_for(port: int, expr: str, ok, timeout_s: float = 40.0):
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        try:
            last = query(port, expr)["data"]["result"]
            if ok(last):
                return last
        except OSError:
            pass
        time.sleep(0.5)
    pytest.fail(f"{expr}: {last}")


def plant_dashboard_exprs() -> list[str]:
    dash = json.loads(PLANT_DASHBOARD.read_text())
    return [t["expr"] for p in dash["panels"] for t in p.get("targets", [])]


@pytest.mark.slow
def test_prometheus_finds_the_inventorys_recorders_and_nodes_and_follows_a_new_cell(tmp_path):
    prometheus = need("prometheus")
    node_exporter = need(*NODE_EXPORTER)
    metrics_port, node_port, prom_port = free_port(), free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    inv = {"plant": "plantT", "cells": [
        {"cell": "cellA", "robot": "irb120", "recorder": "127.0.0.1", "recorder_port": metrics_port,
         "node_exporter_port": node_port, "hosts": {"compute-pc": "127.0.0.1"}}]}
    inventory = tmp_path / "inventory.yaml"
    inventory.write_text(yaml.safe_dump(inv))
    sd = tmp_path / "sd"
    subprocess.run([venv_bin("cellguard"), "fleet", "targets", str(inventory), "--out-dir", str(sd)], check=True,
                   capture_output=True, timeout=60)
    deployed = yaml.safe_load((REPO / "deploy" / "prometheus" / "prometheus.yml").read_text())
    for job in deployed["scrape_configs"]:              # the deployed jobs, pointed at this test's files
        for f in job["file_sd_configs"]:
            f["files"] = [str(sd / Path(p).name) for p in f["files"]]
        job["scrape_interval"] = "1s"
    deployed["global"] = {"scrape_interval": "1s", "evaluation_interval": "1s"}
    deployed["rule_files"] = [str(ALERT_RULES)]
    deployed.pop("alerting")
    config = tmp_path / "prometheus.yml"
    config.write_text(yaml.safe_dump(deployed))
    logs = tmp_path / "logs"
    logs.mkdir()
    procs = [subprocess.Popen([node_exporter, f"--web.listen-address=127.0.0.1:{node_port}"],
                              stdout=subprocess.DEVNULL, stderr=open(logs / "node.log", "wb")),
             subprocess.Popen([prometheus, f"--config.file={config}", f"--storage.tsdb.path={tmp_path / 'tsdb'}",
                               f"--web.listen-address=127.0.0.1:{prom_port}"],
                              stdout=subprocess.DEVNULL, stderr=open(logs / "prometheus.log", "wb"))]
    router = open_router(endpoint)
    services = Services(endpoint, logs)
    try:
        services.start("recorder", "--out", str(tmp_path / "rec"), "--metrics-port", str(metrics_port),
                       "--cell", "cellA")
        rec = wait_for(prom_port, 'up{job="cellguard"}', lambda r: r and r[0]["value"][1] == "1")
        assert rec[0]["metric"]["cell"] == "cellA" and rec[0]["metric"]["plant"] == "plantT"
        assert rec[0]["metric"]["role"] == "recorder"
        # the node exporter's clock offset, labelled with the cell and the PC's role
        off = wait_for(prom_port, "node_timex_offset_seconds", lambda r: bool(r))
        assert off[0]["metric"]["cell"] == "cellA" and off[0]["metric"]["role"] == "compute-pc"
        assert query(prom_port, "node_timex_sync_status")["data"]["result"], "no sync status from node_exporter"
        # every query of the plant dashboard evaluates on this server
        for e in plant_dashboard_exprs():
            r = query(prom_port, e.replace("$__rate_interval", "15s").replace("$plant", ".*"))
            assert r["status"] == "success", (e, r)
        # a new cell in the inventory: Prometheus follows without a restart (its recorder is
        # not there: up 0, which CellguardRecorderDown pages after 1 min)
        inv["cells"].append({"cell": "cellB", "robot": "irb120", "recorder": "127.0.0.1",
                             "recorder_port": free_port(), "hosts": {}})
        inventory.write_text(yaml.safe_dump(inv))
        subprocess.run([venv_bin("cellguard"), "fleet", "targets", str(inventory), "--out-dir", str(sd)], check=True,
                       capture_output=True, timeout=60)
        down = wait_for(prom_port, 'up{job="cellguard", cell="cellB"}', lambda r: bool(r), timeout_s=90)
        assert down[0]["value"][1] == "0"
        recorder_down = query(prom_port, 'up{job="cellguard"} == 0')["data"]["result"]
        assert [r["metric"]["cell"] for r in recorder_down] == ["cellB"]
    finally:
        services.stop_all()
        router.close()
        for p in procs:
            p.terminate()
            p.wait(20)


def test_the_plant_dashboard_names_only_metrics_that_exist():
    from test_prometheus import exported_names

    names = exported_names()
    exprs = plant_dashboard_exprs()
    used = {n for e in exprs for n in __import__("re").findall(r"\bcellguard_[a-z_]+", e)}
    assert used <= names, f"not exported: {sorted(used - names)}"
    rules = {r.get("record") for g in yaml.safe_load(ALERT_RULES.read_text())["groups"] for r in g["rules"]}
    recorded = {n for e in exprs for n in __import__("re").findall(r"\bcellguard:[a-z_0-9:]+", e)}
    assert recorded <= rules, f"recording rules missing: {sorted(recorded - rules)}"
    titles = " ".join(p["title"] for p in json.loads(PLANT_DASHBOARD.read_text())["panels"])
    for what in ("Fleet", "Ten worst cells", "Stops per hour", "faults per hour", "clock", "recorder"):
        assert what in titles


# ---------------------------------------------------------------- Alertmanager
# Every alert of the rules file, and the receiver it must reach.
EXPECTED_RECEIVER = {
    "CellguardFaultLatched": "cell-oncall", "CellguardGovernorFault": "cell-oncall",
    "CellguardSensorStale": "cell-oncall", "CellguardServiceDown": "cell-oncall",
    "CellguardRecorderDown": "cell-oncall", "CellguardClockOffset": "time-sync",
    "CellguardClockUnsynchronised": "time-sync", "CellguardNodeExporterDown": "time-sync",
    "CellguardLatencyP99OverBudget": "plant-ops", "CellguardHighStopRate": "plant-ops",
}


def rules_alerts() -> dict[str, str]:
    return {r["alert"]: r["labels"]["severity"] for g in yaml.safe_load(ALERT_RULES.read_text())["groups"]
            for r in g["rules"] if "alert" in r}


def test_amtool_checks_the_config_and_routes_every_alert_to_its_receiver():
    amtool = need("amtool")
    proc = subprocess.run([amtool, "check-config", str(ALERTMANAGER)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    alerts = rules_alerts()
    assert set(alerts) == set(EXPECTED_RECEIVER), "an alert without an expected receiver (or one gone)"
    for alert, severity in alerts.items():
        proc = subprocess.run([amtool, "config", "routes", "test", f"--config.file={ALERTMANAGER}",
                               f"--verify.receivers={EXPECTED_RECEIVER[alert]}", f"alertname={alert}",
                               f"severity={severity}", "cell=cell1", "robot=irb120"],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, (alert, proc.stdout + proc.stderr)


class _Webhook(BaseHTTPRequestHandler):
    received: list = []

    def do_POST(self):                                   # noqa: N802 (http.server's name)
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        type(self).received.append((self.path, body))
        self.send_response(200)
        self.end_headers()

    def log_message(self, *args):
        pass


@pytest.mark.slow
def test_a_real_alertmanager_pages_the_cell_once_for_a_latched_fault(tmp_path):
    alertmanager = need("prometheus-alertmanager", "alertmanager")
    amtool = need("amtool")
    hook = ThreadingHTTPServer(("127.0.0.1", 0), _Webhook)
    _Webhook.received = []
    threading.Thread(target=hook.serve_forever, daemon=True).start()
    cfg = yaml.safe_load(ALERTMANAGER.read_text())
    for r in cfg["receivers"]:                          # the deployed routes, delivered to this test
        for w in r["webhook_configs"]:
            w["url"] = f"http://127.0.0.1:{hook.server_port}" + urllib.parse.urlparse(w["url"]).path
    config = tmp_path / "alertmanager.yml"
    config.write_text(yaml.safe_dump(cfg))
    port, cluster = free_port(), free_port()
    am = subprocess.Popen([alertmanager, f"--config.file={config}", f"--storage.path={tmp_path / 'data'}",
                           f"--web.listen-address=127.0.0.1:{port}", f"--cluster.listen-address=127.0.0.1:{cluster}"],
                          stdout=subprocess.DEVNULL, stderr=open(tmp_path / "am.log", "wb"))
    url = f"--alertmanager.url=http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if subprocess.run([amtool, "check-config", str(config)], capture_output=True).returncode == 0 and \
                    subprocess.run([amtool, "alert", "query", url], capture_output=True).returncode == 0:
                break
            time.sleep(0.5)
        labels = ["cell=cell7", "robot=irb120", "severity=critical"]
        for name in ("CellguardFaultLatched", "CellguardGovernorFault"):   # the second is inhibited
            subprocess.run([amtool, "alert", "add", url, f"alertname={name}", *labels], check=True,
                           capture_output=True, timeout=30)
        subprocess.run([amtool, "alert", "add", url, "alertname=CellguardClockOffset", "cell=cell7",
                        "role=robot-pc", "severity=warning"], check=True, capture_output=True, timeout=30)
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and {p for p, _ in _Webhook.received} < {
                "/cellguard/cell-oncall", "/cellguard/time-sync"}:
            time.sleep(0.25)
        time.sleep(1.0)
        by_path: dict[str, list] = {}
        for path, body in _Webhook.received:
            by_path.setdefault(path, []).extend(a["labels"]["alertname"] for a in body["alerts"])
        assert by_path.get("/cellguard/cell-oncall") == ["CellguardFaultLatched"], by_path
        assert by_path.get("/cellguard/time-sync") == ["CellguardClockOffset"], by_path
        assert "/cellguard/plant-ops" not in by_path
    finally:
        am.terminate()
        am.wait(20)
        hook.shutdown()

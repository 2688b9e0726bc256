"""The secure profile: mutual TLS between every service and the router, and access control.

The cell of tests/test_multihost.py with deploy/secure/: zenohd accepts TLS only, with client
certificates of the cell CA (made here by deploy/secure/make_certs.sh), and its access control
lets only cellguard-governor publish speed commands and only cellguard-abb-gateway publish
joints and actuation. A rogue client on a fifth host forges speed commands that would pass
every check of the gateway (the governor's source id, fresh stamps, rising sequence, valid
CRC-32), joint samples and actuation records:
- with no certificate, or over plain TCP: the router refuses the connection;
- with a certificate of another CA (even with the governor's common name): refused;
- with a valid certificate (a recorder's, or one the ACL does not know): connected, but
  nothing it publishes reaches any subscriber, and the controller never runs.
A control run with the governor's own certificate shows the same forgeries would drive the
robot, so the checks above would see a leak.

Needs root, ip netns, zenohd and openssl; skips with the reason otherwise.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import json5
import pytest

from netns import ROGUE_MARK, MultiHostCell, cleanup_leftovers, netns_unavailable, zenohd_unavailable

pytestmark = [pytest.mark.netns, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
MAKE_CERTS = REPO / "deploy" / "secure" / "make_certs.sh"
SECURE_ROUTER = REPO / "deploy" / "secure" / "zenohd.json5"


def make_certs(out: Path, *names: str, router_san: str = "DNS:localhost,IP:127.0.0.1") -> Path:
    proc = subprocess.run(["bash", str(MAKE_CERTS), str(out), *names], capture_output=True, text=True,
                          env={**os.environ, "ROUTER_SAN": router_san}, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return out


def secure_router_config(certs: Path, out: Path) -> Path:
    """deploy/secure/zenohd.json5 with the certificate paths of this test."""
    conf = json5.loads(SECURE_ROUTER.read_text())
    tls = conf["transport"]["link"]["tls"]
    for k, name in (("root_ca_certificate", "ca.pem"), ("listen_certificate", "router.pem"),
                    ("listen_private_key", "router.key")):
        tls[k] = str(certs / name)
    out.write_text(json.dumps(conf, indent=2))
    return out


# ---------------------------------------------------------------- static: the ACL and the graph

def test_acl_lets_each_stream_be_published_by_its_publisher_only():
    from cellguard.runtime.streams import PUBLISHERS

    acl = json5.loads(SECURE_ROUTER.read_text())["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    puts: dict[str, set] = {}        # common name -> keys it may publish
    for pol in acl["policies"]:
        for rid in pol["rules"]:
            r = rules[rid]
            if "put" in r["messages"] and "ingress" in r["flows"] and r["permission"] == "allow":
                for sid in pol["subjects"]:
                    for cn in subjects[sid]["cert_common_names"]:
                        puts.setdefault(cn, set()).update(r["key_exprs"])
    for stream, service in PUBLISHERS.items():
        holders = {cn for cn, keys in puts.items() if f"cellguard/@v1/*/*/{stream}" in keys}
        assert holders == {f"cellguard-{service}"}, f"{stream}: publishable by {holders}"
    for cn, keys in puts.items():
        assert all(k.startswith("cellguard/@v1/*/*/") and "*" not in k[len("cellguard/@v1/*/*/"):] for k in keys), (cn, keys)
    link = json5.loads(SECURE_ROUTER.read_text())["transport"]["link"]
    assert link["protocols"] == ["tls"] and link["tls"]["enable_mtls"] is True


# ---------------------------------------------------------------- the secure cell

class Watch:
    """What the monitor (a legitimate read-only client) receives on the protected streams."""

    def __init__(self, session):
        from cellguard.v1 import messages_pb2 as pb

        self.lock = threading.Lock()
        self.forged = {"speed_cmd": 0, "joints/raw": 0, "actuation": 0}
        self.run_actuations = 0
        types = {"speed_cmd": pb.SpeedCommand, "joints/raw": pb.JointSample, "actuation": pb.Actuation}
        self.subs = [session.declare_subscriber(f"cellguard/@v1/cell1/irb120/{s}",
                                                lambda sample, s=s, t=t: self._on(s, t, sample))
                     for s, t in types.items()]

    def _on(self, stream, cls, sample):
        msg = cls()
        msg.ParseFromString(sample.payload.to_bytes())
        forged = (getattr(msg, "controller_seq", 0) == ROGUE_MARK) or (f"{ROGUE_MARK:#x}" in getattr(msg, "reason", ""))
        with self.lock:
            if forged:
                self.forged[stream] += 1
            if stream == "actuation" and not forged and msg.mode == 0 and msg.override_percent > 0:
                self.run_actuations += 1

    def snapshot(self):
        with self.lock:
            return dict(self.forged), self.run_actuations


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    reason = netns_unavailable() or zenohd_unavailable() or ("" if shutil.which("openssl") else "openssl missing")
    if reason:
        pytest.skip(reason)
    cleanup_leftovers()
    tmp = tmp_path_factory.mktemp("secure")
    certs = tmp / "certs"
    c = MultiHostCell(tmp / "cell", secure=str(certs), extra_hosts=("rogue",), router_config=str(tmp / "zenohd.json5"))
    san = f"IP:{c.topo.address('router')}"
    make_certs(certs, router_san=san)
    make_certs(certs, "rogue", router_san=san)                      # same CA, a name the ACL does not know
    c.wrong_certs = make_certs(tmp / "other-ca", "governor", router_san=san)
    no_cert = tmp / "no-cert.zenoh.json5"
    conf = json5.loads((certs / "governor.zenoh.json5").read_text())
    for k in ("connect_certificate", "connect_private_key", "enable_mtls"):
        del conf["transport"]["link"]["tls"][k]
    no_cert.write_text(json.dumps(conf))
    c.no_cert = no_cert
    c.certs = certs
    secure_router_config(certs, tmp / "zenohd.json5")
    c.start(services=("recorder", "joints", "distance", "abb-gateway", "mocap"))
    c.watch = Watch(c.observer)
    yield c
    c.close()


def rogue(cell, *, zenoh_config: str = "", endpoint: str | None = None, seconds: float = 3.0) -> str:
    argv = [sys.executable, str(HERE / "netns.py"), "rogue", endpoint or cell.router_endpoint, "--seconds", str(seconds)]
    if zenoh_config:
        argv += ["--zenoh-config", zenoh_config]
    proc = subprocess.run(cell.topo.command("rogue", argv), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout.strip().splitlines()[-1]


def test_secure_loop_runs_with_mutual_tls_then_stops_without_governor(cell):
    t0 = time.monotonic()
    cell.start_service("governor")
    cell.wait_running(after_s=t0)
    sessions = []
    for reply in cell.observer.get("@/*/router", timeout=5):
        if reply.ok is not None:
            sessions = json.loads(reply.ok.payload.to_bytes())["sessions"]
    links = [link["src"] for s in sessions for link in s["links"]]
    assert len(links) >= 7 and all(src.startswith("tls/") for src in links), links
    t_stop = time.monotonic()
    cell.procs["governor"].send_signal(signal.SIGINT)
    assert cell.procs["governor"].wait(15) == 0
    assert cell.emulator.wait_stop(after_s=t_stop, timeout_s=5), "no stop once the governor left"
    time.sleep(0.5)


def _assert_nothing_reached(cell, t0, before):
    forged, runs = cell.watch.snapshot()
    assert forged == before[0], f"forged messages reached a subscriber: {forged}"
    assert runs == before[1], "the gateway wrote a run frame"
    ran = [t for t in cell.emulator.transitions if t.stamp_s > t0 and t.to_state == "RUNNING"]
    assert not ran, f"the controller ran: {ran}"
    assert cell.emulator.state != "RUNNING"


@pytest.mark.parametrize("case", ["no-certificate", "plain-tcp"])
def test_rogue_without_certificate_cannot_connect(cell, case):
    t0, before = time.monotonic(), cell.watch.snapshot()
    if case == "no-certificate":
        out = rogue(cell, zenoh_config=str(cell.no_cert))
    else:
        out = rogue(cell, endpoint=cell.topo.endpoint("router", proto="tcp"))
    assert out.startswith("CONNECT-FAILED"), out
    _assert_nothing_reached(cell, t0, before)


def test_rogue_with_certificate_of_another_ca_cannot_connect(cell):
    """Another CA's certificate, even with the governor's common name."""
    t0, before = time.monotonic(), cell.watch.snapshot()
    out = rogue(cell, zenoh_config=str(cell.wrong_certs / "governor.zenoh.json5"))
    assert out.startswith("CONNECT-FAILED"), out
    _assert_nothing_reached(cell, t0, before)


@pytest.mark.parametrize("who", ["recorder", "rogue"])
def test_rogue_with_valid_certificate_publishes_nothing_that_arrives(cell, who):
    """A valid certificate (a real service's, or one the ACL does not name) connects, but its
    speed commands, joints and actuation records are dropped by the router's access control."""
    t0, before = time.monotonic(), cell.watch.snapshot()
    out = rogue(cell, zenoh_config=str(cell.certs / f"{who}.zenoh.json5"))
    assert out.startswith("PUBLISHED"), out
    assert int(out.split()[1]) > 100, out
    time.sleep(0.3)
    _assert_nothing_reached(cell, t0, before)


def test_control_the_same_forgeries_with_the_governors_certificate_drive_the_robot(cell):
    """Proves the checks above would see a leak: with the one certificate allowed to command,
    the forged commands pass the gateway and the controller runs."""
    t0, before = time.monotonic(), cell.watch.snapshot()
    out = rogue(cell, zenoh_config=str(cell.certs / "governor.zenoh.json5"), seconds=4.0)
    assert out.startswith("PUBLISHED"), out
    forged, runs = cell.watch.snapshot()
    assert forged["speed_cmd"] > before[0]["speed_cmd"], "the allowed forgeries did not arrive"
    assert forged["joints/raw"] == before[0]["joints/raw"], "the governor may not publish joints"
    assert any(t.stamp_s > t0 and t.to_state == "RUNNING" for t in cell.emulator.transitions), \
        "the forged commands never drove the robot: the rogue tests would not see a leak"

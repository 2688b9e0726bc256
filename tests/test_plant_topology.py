"""The plant topology (``cellguard fleet zenoh``) on real zenohd routers in network namespaces:
a cell router and the plant router on two hosts. What the cell publishes at the loop's rate
reaches the cell's own subscribers in full and the plant downsampled to plant_rate_hz; health
crosses in full; nothing the plant publishes reaches the cell, and the plant cannot reset a
latched fault. The same in the secure profile (`cellguard fleet zenoh --secure`: mutual TLS,
certificates from deploy/secure/make_certs.sh), where the cell router also admits no peer on its
plant interface but the plant router's certificate."""

import json
import os
import shutil
import subprocess
import sys

import json5
import pytest
import yaml

from cellguard.tools.fleet import LOOP_STREAMS, zenoh_configs
from conftest import REPO
from netns import Topology, cleanup_leftovers, netns_unavailable, zenohd_path, zenohd_unavailable

pytestmark = [pytest.mark.netns, pytest.mark.slow]

COUNTER = str(REPO / "tests" / "zenoh_counter.py")
CELL_KEY = "cellguard/@v1/cell1/irb120/"
PLANT_RATE_HZ = 10.0
LOOP_RATE_HZ = 200.0
HEALTH_RATE_HZ = 20.0
PUBLISH_S = 5.0


def test_the_shipped_inventory_gives_a_downsampling_router_per_cell():
    inv = yaml.safe_load((REPO / "deploy" / "fleet" / "inventory.yaml").read_text())
    base = json5.loads((REPO / "deploy" / "zenohd.json5").read_text())
    configs = zenoh_configs(inv, base)
    assert set(configs) == {"zenohd-plant.json5"} | {f"zenohd-{c['cell']}.json5" for c in inv["cells"]}
    for c in inv["cells"]:
        cfg = configs[f"zenohd-{c['cell']}.json5"]
        assert cfg["connect"]["endpoints"] == [f"tcp/{inv['plant_router']['host']}:{inv['plant_router']['port']}"]
        (ds,) = cfg["downsampling"]
        assert ds["interfaces"] == [c["plant_interface"]] and ds["flows"] == ["egress"]
        assert {r["key_expr"] for r in ds["rules"]} == {f"cellguard/@v1/{c['cell']}/*/{s}" for s in LOOP_STREAMS}
        assert not any("health" in r["key_expr"] or "config" in r["key_expr"] for r in ds["rules"])
        assert cfg["transport"] == base["transport"]       # the cell's own transport, unchanged


def _start_routers(topo, tmp_path, configs: dict) -> dict:
    """Write each router's configuration and start zenohd on the plant and the cell host, each
    logging to <host>.log in ``tmp_path``; returns the open logs (close them after topo.down())."""
    for name, cfg in configs.items():
        (tmp_path / name).write_text(json.dumps(cfg))
    zenohd = zenohd_path()
    logs = {n: open(tmp_path / f"{n}.log", "wb") for n in ("plant", "cell")}
    for host, name in (("plant", "zenohd-plant.json5"), ("cell", "zenohd-cell1.json5")):
        topo.popen(host, [zenohd, "-c", str(tmp_path / name)], stdout=logs[host], stderr=subprocess.STDOUT)
    return logs


def _close(logs: dict) -> None:
    for log in logs.values():
        log.close()


def _assert_loop_downsampled_at_plant(c: dict, p: dict) -> None:
    """The cell published the loop's stream at its rate and its own subscriber got every
    sample; the plant got it at most at plant_rate_hz (Zenoh lets one through per period), and
    did get it (the link is up)."""
    sent = c["published"][CELL_KEY + "separation"]
    assert sent >= 0.9 * LOOP_RATE_HZ * PUBLISH_S, (c, p)
    assert c["received"][CELL_KEY + "separation"] == sent, c
    at_plant = p["received"][CELL_KEY + "separation"]
    assert 0.5 * PLANT_RATE_HZ * PUBLISH_S <= at_plant <= PLANT_RATE_HZ * PUBLISH_S + 2, (at_plant, sent)


def _counts(proc) -> dict:
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


def test_the_plant_sees_the_loop_downsampled_and_health_in_full_and_cannot_write_into_the_cell(tmp_path):
    reason = netns_unavailable() or zenohd_unavailable()
    if reason:
        pytest.skip(reason)
    cleanup_leftovers()
    topo = Topology(["plant", "cell"]).up()
    logs: dict = {}
    try:
        cell_if = topo.hosts["cell"].ns_if
        inv = {"plant": "plantT", "plant_router": {"host": topo.hosts["plant"].address, "port": 7447},
               "plant_rate_hz": PLANT_RATE_HZ,
               "cells": [{"cell": "cell1", "robot": "irb120", "recorder": "127.0.0.1", "plant_interface": cell_if}]}
        base = json5.loads((REPO / "deploy" / "zenohd.json5").read_text())
        logs = _start_routers(topo, tmp_path, zenoh_configs(inv, base))
        local = "tcp/127.0.0.1:7447"                    # each host's clients on its own router
        pipe = dict(stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # the plant: subscribes to the cell, publishes a speed command into it, asks for a reset
        # (it listens 2 s before and 4 s after the cell publishes: the processes start apart;
        # it asks for the reset while the cell's queryable is there)
        plant = topo.popen("plant", [sys.executable, COUNTER, "--endpoint", local, "--seconds", str(PUBLISH_S + 4),
                                     "--start-after-s", "2", "--query-at-s", "3",
                                     "--sub", CELL_KEY + "separation", "--sub", CELL_KEY + "health/distance",
                                     "--sub", CELL_KEY + "speed_cmd",
                                     "--pub", CELL_KEY + "speed_cmd=50",
                                     "--query", CELL_KEY + "governor/reset"], **pipe)
        # the cell: the loop's stream at its rate, a health stream, and what the plant must not reach
        cell = topo.popen("cell", [sys.executable, COUNTER, "--endpoint", local, "--seconds", str(PUBLISH_S),
                                   "--start-after-s", "3",
                                   "--pub", f"{CELL_KEY}separation={LOOP_RATE_HZ}",
                                   "--pub", f"{CELL_KEY}health/distance={HEALTH_RATE_HZ}",
                                   "--sub", CELL_KEY + "separation", "--sub", CELL_KEY + "speed_cmd",
                                   "--queryable", CELL_KEY + "governor/reset"], **pipe)
        c, p = _counts(cell), _counts(plant)
    finally:
        topo.down()
        _close(logs)
    _assert_loop_downsampled_at_plant(c, p)     # and health in full:
    health_sent = c["published"][CELL_KEY + "health/distance"]
    assert p["received"][CELL_KEY + "health/distance"] >= health_sent - 2, (p, health_sent)
    # the plant's speed commands went out (its own router delivered them to its subscriber)
    # but none reached the cell; its reset query was never served
    assert p["published"][CELL_KEY + "speed_cmd"] > 100 and p["received"][CELL_KEY + "speed_cmd"] > 100
    assert c["received"][CELL_KEY + "speed_cmd"] == 0, c
    assert c["queries_served"][CELL_KEY + "governor/reset"] == 0 and \
        p["query_replies"][CELL_KEY + "governor/reset"] == 0, (c, p)


# ---------------------------------------------------------------- the secure profile's plant link

MAKE_CERTS = REPO / "deploy" / "secure" / "make_certs.sh"
SECURE_BASE = REPO / "deploy" / "secure" / "zenohd.json5"


def test_the_secure_profile_admits_the_plant_router_on_the_plant_interface_to_read_only():
    """Static: what `cellguard fleet zenoh --secure` makes of the shipped inventory."""
    from cellguard.tools.fleet import PLANT_ROUTER_CN

    inv = yaml.safe_load((REPO / "deploy" / "fleet" / "inventory.yaml").read_text())
    base = json5.loads(SECURE_BASE.read_text())
    configs = zenoh_configs(inv, base, secure_tls_dir="/etc/cellguard/tls")
    plant = configs["zenohd-plant.json5"]
    assert plant["listen"]["endpoints"] == [f"tls/0.0.0.0:{inv['plant_router']['port']}"]
    assert plant["transport"]["link"]["protocols"] == ["tls"]
    assert plant["transport"]["link"]["tls"]["listen_certificate"] == "/etc/cellguard/tls/plant-router.pem"
    assert plant["transport"]["link"]["tls"]["enable_mtls"] is True
    for c in inv["cells"]:
        cfg = configs[f"zenohd-{c['cell']}.json5"]
        assert cfg["connect"]["endpoints"] == [f"tls/{inv['plant_router']['host']}:{inv['plant_router']['port']}"]
        tls = cfg["transport"]["link"]["tls"]
        assert cfg["transport"]["link"]["protocols"] == ["tls"] and tls["enable_mtls"] is True
        assert tls["connect_certificate"] == "/etc/cellguard/tls/router.pem" and tls["verify_name_on_connect"]
        acl = cfg["access_control"]
        assert acl["enabled"] and acl["default_permission"] == "deny"
        rules = {r["id"]: r for r in acl["rules"]}
        on_plant = [s for s in acl["subjects"] if c["plant_interface"] in s.get("interfaces", [])]
        # on the plant interface: the plant router's certificate, nothing else
        assert on_plant == [{"id": "plant-router", "cert_common_names": [PLANT_ROUTER_CN],
                             "interfaces": [c["plant_interface"]]}], on_plant
        # every other subject (the cell's services) on the cell's interfaces only
        assert all(s["interfaces"] == c["cell_interfaces"] for s in acl["subjects"] if s not in on_plant)
        (policy,) = [p for p in acl["policies"] if "plant-router" in p["subjects"]]
        allowed = [rules[r] for r in policy["rules"]]
        assert all(r["permission"] == "allow" for r in allowed)
        ingress = {m for r in allowed if "ingress" in r["flows"] for m in r["messages"]}
        assert ingress == {"declare_subscriber", "query"}, ingress      # reads only: no put, token, queryable
        queries = {k for r in allowed if "query" in r["messages"] for k in r["key_exprs"]}
        assert queries == {f"cellguard/@v1/{c['cell']}/*/config/*"}, queries   # no governor/reset
        # the services' publishing rights name this cell only
        for r in acl["rules"]:
            if r["permission"] == "allow" and "put" in r["messages"] and "ingress" in r["flows"]:
                assert all(k.startswith(f"cellguard/@v1/{c['cell']}/") for k in r["key_exprs"]), r


def test_the_secure_profile_refuses_an_inventory_without_cell_interfaces(tmp_path):
    inv = yaml.safe_load((REPO / "deploy" / "fleet" / "inventory.yaml").read_text())
    del inv["cells"][1]["cell_interfaces"]
    path = tmp_path / "inventory.yaml"
    path.write_text(yaml.safe_dump(inv))
    proc = subprocess.run([sys.executable, "-m", "cellguard.tools.fleet", "zenoh", str(path), "--out-dir",
                           str(tmp_path / "out"), "--secure"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc
    assert "inventory.cells[1] (cell2).cell_interfaces" in proc.stderr, proc.stderr
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def _client_config(src, dst, *, timeout_ms: int, drop_certificate: bool = False, trust=None):
    """A make_certs.sh client file with a connect timeout; for a rogue, no certificate, or
    ``trust``: the CA it checks the router's certificate against (the cell's, so that a refusal
    is the router's, not the rogue's own check)."""
    conf = json5.loads(src.read_text())
    conf["connect"] = {"timeout_ms": timeout_ms, "exit_on_failure": True}
    if trust is not None:
        conf["transport"]["link"]["tls"]["root_ca_certificate"] = str(trust)
    if drop_certificate:
        for k in ("connect_certificate", "connect_private_key", "enable_mtls"):
            del conf["transport"]["link"]["tls"][k]
    dst.write_text(json.dumps(conf))
    return str(dst)


def test_secure_plant_link_reads_the_cell_over_tls_and_admits_no_one_else(tmp_path):
    """Real zenohd routers, real certificates (make_certs.sh), configs from `cellguard fleet zenoh
    --secure`: the plant router receives the cell's loop downsampled and health in full over
    TLS; nothing the plant publishes reaches the cell, and it cannot reset; a peer on the plant
    network without the plant router's certificate (none, another CA's with the plant's name,
    or a valid certificate of a cell service) gets nothing and delivers nothing."""
    from cellguard.tools.fleet import secure_configs

    reason = netns_unavailable() or zenohd_unavailable() or ("" if shutil.which("openssl") else "openssl missing")
    if reason:
        pytest.skip(reason)
    cleanup_leftovers()
    topo = Topology(["plant", "cell", "rogue"]).up()
    logs: dict = {}
    try:
        plant_addr, cell_addr = topo.hosts["plant"].address, topo.hosts["cell"].address
        certs, other = tmp_path / "certs", tmp_path / "other-ca"
        env = {**os.environ, "ROUTER_SAN": f"IP:{cell_addr},IP:127.0.0.1",
               "PLANT_ROUTER_SAN": f"IP:{plant_addr},IP:127.0.0.1"}
        for out, names in ((certs, ("distance", "governor", "monitor")), (other, ("plant-router",))):
            made = subprocess.run(["bash", str(MAKE_CERTS), str(out), *names], env=env, capture_output=True,
                                  text=True, timeout=60)
            assert made.returncode == 0, made.stderr
        inv = {"plant": "plantT", "plant_router": {"host": plant_addr, "port": 7447}, "plant_rate_hz": PLANT_RATE_HZ,
               "cells": [{"cell": "cell1", "robot": "irb120", "recorder": "127.0.0.1",
                          "plant_interface": topo.hosts["cell"].ns_if, "cell_interfaces": ["lo"]}]}
        logs = _start_routers(topo, tmp_path, secure_configs(inv, json5.loads(SECURE_BASE.read_text()), str(certs)))
        local = "tls/127.0.0.1:7447"                    # each host's clients on its own router
        cell_from_plant_net = f"tls/{cell_addr}:7447"   # the cell router's plant interface
        pipe = dict(stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

        def counter(host, cert, endpoint, *args, timeout_ms=10000, drop=False):
            conf = _client_config(cert, tmp_path / f"{host}-{cert.parent.name}-{cert.stem}-{drop}.json",
                                  timeout_ms=timeout_ms, drop_certificate=drop, trust=certs / "ca.pem")
            return topo.popen(host, [sys.executable, COUNTER, "--endpoint", endpoint, "--zenoh-config", conf,
                                     *args], **pipe)

        plant_reads = ("--sub", CELL_KEY + "separation", "--sub", CELL_KEY + "health/distance",
                       "--sub", CELL_KEY + "speed_cmd", "--pub", CELL_KEY + "speed_cmd=50",
                       "--query", CELL_KEY + "governor/reset", "--query", CELL_KEY + "config/distance")
        window = ("--seconds", str(PUBLISH_S + 4), "--start-after-s", "2", "--query-at-s", "3")
        # the plant: a dashboard's certificate on the plant router
        plant = counter("plant", certs / "monitor.zenoh.json5", local, *window, *plant_reads, "--router-links")
        # the cell: the distance service's stream and health, and what the plant must not reach
        cell = counter("cell", certs / "distance.zenoh.json5", local, "--seconds", str(PUBLISH_S),
                       "--start-after-s", "3", "--pub", f"{CELL_KEY}separation={LOOP_RATE_HZ}",
                       "--pub", f"{CELL_KEY}health/distance={HEALTH_RATE_HZ}", "--sub", CELL_KEY + "separation",
                       "--queryable", CELL_KEY + "config/distance")
        governor = counter("cell", certs / "governor.zenoh.json5", local, "--seconds", str(PUBLISH_S + 1),
                           "--start-after-s", "3", "--sub", CELL_KEY + "speed_cmd",
                           "--queryable", CELL_KEY + "governor/reset")
        # peers on the plant network straight to the cell router, without the plant's certificate
        rogue_valid = counter("rogue", certs / "governor.zenoh.json5", cell_from_plant_net, *window, *plant_reads)
        # control: the plant router's certificate from the same host is admitted (to read), so the
        # refusals above are the certificates', not the host's (an accepted link on the plant
        # interface is matched by its interface like the plant router's own link)
        as_plant = json5.loads((certs / "monitor.zenoh.json5").read_text())
        as_plant["transport"]["link"]["tls"].update(connect_certificate=str(certs / "plant-router.pem"),
                                                    connect_private_key=str(certs / "plant-router.key"))
        (certs / "plant-router.zenoh.json5").write_text(json.dumps(as_plant))
        with_plant_cert = counter("rogue", certs / "plant-router.zenoh.json5", cell_from_plant_net, *window,
                                  "--sub", CELL_KEY + "separation", "--sub", CELL_KEY + "health/distance")
        rogue_none = counter("rogue", certs / "monitor.zenoh.json5", cell_from_plant_net, "--seconds", "1",
                             "--sub", CELL_KEY + "separation", timeout_ms=3000, drop=True)
        rogue_other_ca = counter("rogue", other / "plant-router.zenoh.json5", cell_from_plant_net, "--seconds", "1",
                                 "--sub", CELL_KEY + "separation", timeout_ms=3000)
        c, g, p = _counts(cell), _counts(governor), _counts(plant)
        rv, rn, ro = _counts(rogue_valid), _counts(rogue_none), _counts(rogue_other_ca)
        wp = _counts(with_plant_cert)
    finally:
        topo.down()
        _close(logs)
    # (1) the plant router receives the loop downsampled, health in full and a configuration, over TLS
    _assert_loop_downsampled_at_plant(c, p)
    assert p["received"][CELL_KEY + "health/distance"] >= c["published"][CELL_KEY + "health/distance"] - 2, (p, c)
    assert p["query_replies"][CELL_KEY + "config/distance"] == 1 and c["queries_served"][CELL_KEY + "config/distance"] >= 1
    links = [lk for lk in p["router_links"] if lk["whatami"] == "router"]
    assert links and all(lk["src"].startswith("tls/") and lk["dst"].startswith("tls/") for lk in links), p["router_links"]
    assert any(cell_addr in lk["src"] + lk["dst"] for lk in links), links
    # (2) the plant's speed commands went out (its own router delivered them to its subscriber),
    # none reached the cell's subscriber, and its reset query was never served
    assert p["published"][CELL_KEY + "speed_cmd"] > 100 and p["received"][CELL_KEY + "speed_cmd"] > 100, p
    assert g["received"][CELL_KEY + "speed_cmd"] == 0, g
    assert g["queries_served"][CELL_KEY + "governor/reset"] == 0 and p["query_replies"][CELL_KEY + "governor/reset"] == 0
    # (3) without the plant router's certificate: refused (no certificate, another CA's with the
    # plant's name), or, with a valid certificate of a cell service, nothing in and nothing out
    assert "connect_failed" in rn, rn
    assert "connect_failed" in ro, ro
    cell_log = (tmp_path / "cell.log").read_text(errors="replace")     # refused by the cell router (zenohd 1.10.2's words)
    assert "peer sent no certificates" in cell_log and "invalid peer certificate" in cell_log, cell_log[-3000:]
    assert "connect_failed" not in rv, rv
    assert rv["published"][CELL_KEY + "speed_cmd"] > 100, rv
    assert rv["received"] == {CELL_KEY + "separation": 0, CELL_KEY + "health/distance": 0,
                              CELL_KEY + "speed_cmd": rv["received"][CELL_KEY + "speed_cmd"]}, rv
    assert rv["query_replies"] == {CELL_KEY + "governor/reset": 0, CELL_KEY + "config/distance": 0}, rv
    assert wp["received"][CELL_KEY + "separation"] >= 0.5 * PLANT_RATE_HZ * PUBLISH_S, wp     # downsampled
    assert wp["received"][CELL_KEY + "separation"] <= PLANT_RATE_HZ * PUBLISH_S + 2, wp
    assert wp["received"][CELL_KEY + "health/distance"] >= c["published"][CELL_KEY + "health/distance"] - 2, wp

"""``cellguard fleet``: a plant of cells from its one inventory (``deploy/fleet/inventory.yaml``).

- ``targets``: Prometheus file-based discovery (below);
- ``zenoh``: the Zenoh topology: one router per cell (the safety loop never leaves it) and a
  plant router the cell routers connect to (``zenoh_configs``); with ``--secure`` the secure
  profile's routers (deploy/secure/zenohd.json5: mutual TLS, access control) and a plant link
  that admits the plant router's certificate only, on the plant interface only, to read.

``cellguard fleet targets``: Prometheus file-based discovery from the plant's one inventory.

The inventory (``deploy/fleet/inventory.yaml``) lists every cell: its ``cell`` and ``robot``
names, the PC that runs its recorder, and every PC of the cell. This writes two
``file_sd_configs`` files into ``--out-dir``:

- ``cellguard-recorders.json``: one target per cell, the recorder's metrics endpoint;
- ``cellguard-nodes.json``: one target per PC, its node_exporter (clock offset, CPU, memory);

each target labelled ``cell``, ``robot``, ``plant`` (and ``role``: the PC's name in the
inventory). Prometheus reads them again whenever they change (no restart), so adding a cell is
one inventory entry and one run of this command. A bad inventory is refused (exit 2) naming the
entry; the files are replaced whole (written beside, then renamed), never half written.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import re
import sys
import tempfile
from pathlib import Path

import json5
import yaml

RECORDERS_FILE = "cellguard-recorders.json"
NODES_FILE = "cellguard-nodes.json"
DEFAULT_RECORDER_PORT = 9464
DEFAULT_NODE_EXPORTER_PORT = 9100
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
HOSTNAME = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9-]*[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]*[A-Za-z0-9])?)*$")


class InventoryError(ValueError):
    """An inventory that cannot be used; the message names the entry."""


def _name(value, where: str) -> str:
    if not isinstance(value, str) or not NAME.match(value):
        raise InventoryError(f"{where}: {value!r} is not a name (letters, digits, '_', '.', '-')")
    return value


def _host(value, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise InventoryError(f"{where}: expected a host name or address, got {value!r}")
    try:
        ipaddress.ip_address(value)
        return value
    except ValueError:
        pass
    if not HOSTNAME.match(value):
        raise InventoryError(f"{where}: {value!r} is neither an IP address nor a host name")
    return value


def _port(value, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 < value < 65536:
        raise InventoryError(f"{where}: port {value!r} must be an integer in 1..65535")
    return value


def _target(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def load_inventory(path) -> dict:
    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise InventoryError(f"{path}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise InventoryError(f"{path}: not YAML: {exc}") from None
    if not isinstance(data, dict):
        raise InventoryError(f"{path}: expected a mapping with plant and cells")
    return data


def targets(inventory: dict) -> tuple[list[dict], list[dict]]:
    """(recorder targets, node targets) in Prometheus' file_sd format; InventoryError naming
    the entry for a bad inventory (unknown key, duplicate cell, bad host or port)."""
    unknown = sorted(set(inventory) - {"plant", "defaults", "cells", "plant_router", "plant_rate_hz"})
    if unknown:
        raise InventoryError(f"inventory.{unknown[0]}: unknown key; valid: plant, defaults, cells, plant_router, "
                             "plant_rate_hz")
    plant = _name(inventory.get("plant"), "inventory.plant")
    defaults = inventory.get("defaults") or {}
    if not isinstance(defaults, dict) or set(defaults) - {"recorder_port", "node_exporter_port"}:
        raise InventoryError("inventory.defaults: valid keys: recorder_port, node_exporter_port")
    rec_port = _port(defaults.get("recorder_port", DEFAULT_RECORDER_PORT), "inventory.defaults.recorder_port")
    node_port = _port(defaults.get("node_exporter_port", DEFAULT_NODE_EXPORTER_PORT),
                      "inventory.defaults.node_exporter_port")
    cells = inventory.get("cells")
    if not isinstance(cells, list) or not cells:
        raise InventoryError("inventory.cells: expected a list of cells")
    recorders, nodes = [], []
    seen_cells: dict[str, int] = {}
    seen_targets: dict[str, str] = {}
    for i, cell in enumerate(cells):
        where = f"inventory.cells[{i}]"
        if not isinstance(cell, dict):
            raise InventoryError(f"{where}: expected a mapping")
        unknown = sorted(set(cell) - {"cell", "robot", "recorder", "recorder_port", "hosts", "node_exporter_port",
                                      "plant_interface", "cell_interfaces"})
        if unknown:
            raise InventoryError(f"{where}.{unknown[0]}: unknown key; valid: cell, robot, recorder, recorder_port, "
                                 "hosts, node_exporter_port, plant_interface, cell_interfaces")
        name = _name(cell.get("cell"), f"{where}.cell")
        where = f"inventory.cells[{i}] ({name})"
        if name in seen_cells:
            raise InventoryError(f"{where}: cell {name!r} is listed twice (also cells[{seen_cells[name]}])")
        seen_cells[name] = i
        labels = {"plant": plant, "cell": name, "robot": _name(cell.get("robot"), f"{where}.robot")}
        rport = _port(cell.get("recorder_port", rec_port), f"{where}.recorder_port")
        rec = _target(_host(cell.get("recorder"), f"{where}.recorder"), rport)
        if rec in seen_targets:
            raise InventoryError(f"{where}.recorder: {rec} is also the recorder of {seen_targets[rec]}")
        seen_targets[rec] = name
        recorders.append({"targets": [rec], "labels": {**labels, "role": "recorder"}})
        hosts = cell.get("hosts") or {}
        if not isinstance(hosts, dict):
            raise InventoryError(f"{where}.hosts: expected a mapping of PC name to host")
        nport = _port(cell.get("node_exporter_port", node_port), f"{where}.node_exporter_port")
        for role, host in hosts.items():
            _name(role, f"{where}.hosts key")
            nodes.append({"targets": [_target(_host(host, f"{where}.hosts.{role}"), nport)],
                          "labels": {**labels, "role": role}})
    return recorders, nodes


# ---------------------------------------------------------------- the Zenoh topology
PLANT_RATE_HZ = 10.0
# Streams at the loop's rate: what crosses to the plant of them is downsampled to
# plant_rate_hz. Health and configuration cross in full (no rule).
LOOP_STREAMS = ("human", "joints/raw", "controller_status", "robot_state", "separation", "speed_cmd", "actuation")
# From the plant into a cell: nothing is published, announced or served (a plant-side
# publisher of speed_cmd, joints or a liveliness token of a motion-capture source must not reach
# the cell's loop), and no operator reset of a latched fault: that is done at the cell.
PLANT_DENIED_INGRESS = ("put", "delete", "liveliness_token", "declare_queryable", "reply")
BASE_CONFIG = Path(__file__).resolve().parents[3] / "deploy" / "zenohd.json5"
SECURE_BASE_CONFIG = Path(__file__).resolve().parents[3] / "deploy" / "secure" / "zenohd.json5"
# The secure plant link. The plant router's certificate (deploy/secure/make_certs.sh with
# PLANT_ROUTER_SAN) names it; a cell router admits that name on its plant_interface and nothing
# else there, to read only: subscribe to the loop's streams (downsampled on the way out) and to
# health and configuration, query configurations. It may publish, announce, serve or reset
# nothing in the cell (no rule allows it; the secure profile denies by default).
PLANT_ROUTER_CN = "cellguard-plant-router"
PLANT_READABLE = (*LOOP_STREAMS, "health/*", "config/*")
PLANT_QUERYABLE = ("config/*",)
DEFAULT_TLS_DIR = "/etc/cellguard/tls"


def zenoh_configs(inventory: dict, base: dict, *, secure_tls_dir: str | None = None) -> dict[str, dict]:
    """{file name: zenohd config} for the plant router and every cell router.

    ``base``: the cell router's own configuration (deploy/zenohd.json5: transport, admin space);
    each cell router connects to ``plant_router`` and downsamples what leaves on its
    ``plant_interface`` (the NIC to the plant network; Zenoh's downsampling by interface, on the
    egress flow), and refuses from that interface anything but subscriptions and queries for
    configurations (access control, subject = the interface).

    ``secure_tls_dir``: the secure profile instead (``base`` is then deploy/secure/zenohd.json5);
    the certificates are in that directory on each router host (``secure_configs``)."""
    if secure_tls_dir is not None:
        return secure_configs(inventory, base, secure_tls_dir)
    plant_host, plant_port, rate = _plant(inventory)
    plant_ep = f"tcp/{_target(plant_host, plant_port)}"
    out: dict[str, dict] = {}
    plant = json.loads(json.dumps(base))
    plant["listen"] = {"endpoints": [f"tcp/0.0.0.0:{plant_port}"]}
    plant["connect"] = {"endpoints": []}
    out["zenohd-plant.json5"] = plant
    for i, cell in enumerate(inventory["cells"]):
        name = cell["cell"]
        iface = _plant_interface(cell, f"inventory.cells[{i}] ({name})")
        cfg = json.loads(json.dumps(base))
        cfg["connect"] = {"endpoints": [plant_ep]}
        cfg["downsampling"] = _downsampling(name, iface, rate)
        cfg["access_control"] = {
            "enabled": True, "default_permission": "allow",
            "rules": [
                {"id": "plant-publishes-nothing-into-the-cell", "messages": list(PLANT_DENIED_INGRESS),
                 "flows": ["ingress"], "permission": "deny", "key_exprs": ["cellguard/@v1/**"]},
                {"id": "plant-resets-nothing", "messages": ["query"], "flows": ["ingress"], "permission": "deny",
                 "key_exprs": ["cellguard/@v1/*/*/governor/reset"]}],
            "subjects": [{"id": "plant-link", "interfaces": [iface]}],
            "policies": [{"rules": ["plant-publishes-nothing-into-the-cell", "plant-resets-nothing"],
                          "subjects": ["plant-link"]}]}
        out[f"zenohd-{name}.json5"] = cfg
    return out


IFACE = re.compile(r"^[A-Za-z0-9_.:-]{1,15}$")


def _plant(inventory: dict) -> tuple[str, int, float]:
    """(plant router host, port, plant_rate_hz), after the inventory's own checks."""
    targets(inventory)                                 # the inventory's own checks first
    pr = inventory.get("plant_router")
    if not isinstance(pr, dict) or set(pr) - {"host", "port"}:
        raise InventoryError("inventory.plant_router: expected {host, port} (the plant router's address)")
    plant_host = _host(pr.get("host"), "inventory.plant_router.host")
    plant_port = _port(pr.get("port", 7447), "inventory.plant_router.port")
    rate = inventory.get("plant_rate_hz", PLANT_RATE_HZ)
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0 < rate <= 1000:
        raise InventoryError(f"inventory.plant_rate_hz: {rate!r} must be a number in (0, 1000] Hz")
    return plant_host, plant_port, float(rate)


def _plant_interface(cell: dict, where: str) -> str:
    iface = cell.get("plant_interface")
    if not isinstance(iface, str) or not IFACE.match(iface):
        raise InventoryError(f"{where}.plant_interface: the cell router's network interface to the plant "
                             f"(e.g. eno2), got {iface!r}")
    return iface


def _downsampling(cell: str, iface: str, rate_hz: float) -> list[dict]:
    return [{"id": "to-plant", "interfaces": [iface], "flows": ["egress"], "messages": ["put", "delete"],
             "rules": [{"key_expr": f"cellguard/@v1/{cell}/*/{s}", "freq": rate_hz} for s in LOOP_STREAMS]}]


def _tls_paths(cfg: dict, tls_dir: str, listen: str, connect: str | None) -> None:
    """Point the config's TLS settings at the certificates in ``tls_dir``: the CA, the
    certificate it presents to those connecting (``listen``) and, for a router that connects
    out, the one it presents when connecting (``connect``), with the name check."""
    tls = cfg["transport"]["link"]["tls"]
    tls["root_ca_certificate"] = f"{tls_dir}/ca.pem"
    tls["listen_certificate"] = f"{tls_dir}/{listen}.pem"
    tls["listen_private_key"] = f"{tls_dir}/{listen}.key"
    tls["enable_mtls"] = True
    if connect:
        tls["connect_certificate"] = f"{tls_dir}/{connect}.pem"
        tls["connect_private_key"] = f"{tls_dir}/{connect}.key"
        tls["verify_name_on_connect"] = True


def secure_configs(inventory: dict, base: dict, tls_dir: str = DEFAULT_TLS_DIR) -> dict[str, dict]:
    """The plant in the secure profile. ``base``: deploy/secure/zenohd.json5 (TLS only, mutual
    TLS, the cell's access control, default deny).

    - The plant router: TLS only, its own certificate (``plant-router.pem``, common name
      cellguard-plant-router), mutual TLS (every peer presents a certificate of the CA); no
      access control of its own (it carries nothing into a cell: the cells refuse it).
    - Each cell router: the cell's secure router, connecting to the plant router over TLS with
      its router certificate (the plant router's name checked), downsampling on its
      ``plant_interface`` as the plain profile does. Its access control admits:
      the cell's services (each subject of the base by certificate name) on the cell router's
      ``cell_interfaces`` only (its NICs to the cell network, and ``lo`` if services run on the
      router host); the plant router by its certificate name and on ``plant_interface`` only,
      to read (``PLANT_READABLE``, ``PLANT_QUERYABLE``); on the plant interface nothing else
      matches a subject, so anything else there is denied (default deny). A service's
      publishing rights name this cell (``cellguard/@v1/<cell>/...``): with one CA for the
      plant, another cell's certificate publishes nothing of this cell."""
    plant_host, plant_port, rate = _plant(inventory)
    base_acl = base.get("access_control") or {}
    if not base_acl.get("enabled") or base_acl.get("default_permission") != "deny":
        raise InventoryError("--base: the secure profile's router (deploy/secure/zenohd.json5, access control "
                             "enabled, default deny) is needed with --secure")
    out: dict[str, dict] = {}
    plant = json.loads(json.dumps(base))
    del plant["access_control"]
    plant["listen"] = {"endpoints": [f"tls/0.0.0.0:{plant_port}"]}
    plant["connect"] = {"endpoints": []}
    _tls_paths(plant, tls_dir, "plant-router", None)
    out["zenohd-plant.json5"] = plant
    plant_ep = f"tls/{_target(plant_host, plant_port)}"
    for i, cell in enumerate(inventory["cells"]):
        name = cell["cell"]
        where = f"inventory.cells[{i}] ({name})"
        iface = _plant_interface(cell, where)
        cell_ifs = cell.get("cell_interfaces")
        if not isinstance(cell_ifs, list) or not cell_ifs or not all(isinstance(x, str) and IFACE.match(x)
                                                                      for x in cell_ifs):
            raise InventoryError(f"{where}.cell_interfaces: the secure profile needs the cell router's interfaces "
                                 f"to the cell network (e.g. [eno1, lo]): a service's certificate is admitted "
                                 f"there only; got {cell_ifs!r}")
        if iface in cell_ifs:
            raise InventoryError(f"{where}.cell_interfaces: {iface!r} is the plant_interface too")
        cfg = json.loads(json.dumps(base))
        cfg["connect"] = {"endpoints": [plant_ep]}
        _tls_paths(cfg, tls_dir, "router", "router")
        cfg["downsampling"] = _downsampling(name, iface, rate)
        acl = cfg["access_control"]
        this_cell = f"cellguard/@v1/{name}/"
        for rule in acl["rules"]:
            if rule["permission"] == "allow":
                rule["key_exprs"] = [this_cell + k[len("cellguard/@v1/*/"):] if k.startswith("cellguard/@v1/*/")
                                     else k for k in rule["key_exprs"]]
        for subject in acl["subjects"]:
            subject["interfaces"] = list(cell_ifs)
        keys = [f"{this_cell}*/{s}" for s in PLANT_READABLE]
        queries = [f"{this_cell}*/{s}" for s in PLANT_QUERYABLE]
        acl["rules"] += [
            {"id": "plant-subscribes", "messages": ["declare_subscriber"], "flows": ["ingress"],
             "permission": "allow", "key_exprs": keys},
            {"id": "plant-queries-configurations", "messages": ["query"], "flows": ["ingress"],
             "permission": "allow", "key_exprs": queries},
            {"id": "to-plant", "messages": ["put", "delete"], "flows": ["egress"], "permission": "allow",
             "key_exprs": keys},
            {"id": "to-plant-configurations", "messages": ["declare_queryable", "reply"], "flows": ["egress"],
             "permission": "allow", "key_exprs": queries}]
        acl["subjects"].append({"id": "plant-router", "cert_common_names": [PLANT_ROUTER_CN], "interfaces": [iface]})
        acl["policies"].append({"id": "plant-router", "subjects": ["plant-router"],
                                "rules": ["plant-subscribes", "plant-queries-configurations", "to-plant",
                                          "to-plant-configurations"]})
        out[f"zenohd-{name}.json5"] = cfg
    return out


def _write_atomic(path: Path, data) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2)
            fh.write("\n")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="cellguard fleet", description="fleet operations from the plant inventory")
    sub = p.add_subparsers(dest="what", required=True)
    t = sub.add_parser("targets", help="write Prometheus file_sd targets (recorders, node exporters)")
    t.add_argument("inventory", help="the plant inventory (deploy/fleet/inventory.yaml)")
    t.add_argument("--out-dir", required=True, help="where Prometheus' file_sd_configs read them")
    z = sub.add_parser("zenoh", help="write the plant router's and every cell router's zenohd configuration")
    z.add_argument("inventory", help="the plant inventory (deploy/fleet/inventory.yaml)")
    z.add_argument("--out-dir", required=True, help="where to write zenohd-plant.json5 and zenohd-<cell>.json5")
    z.add_argument("--base", default=None, help="the cell router's configuration to start from "
                   "(default deploy/zenohd.json5; with --secure deploy/secure/zenohd.json5)")
    z.add_argument("--secure", action="store_true", help="the secure profile: mutual TLS, the cell's access "
                   "control, a plant link that admits the plant router's certificate only, to read "
                   "(needs cell_interfaces per cell)")
    z.add_argument("--tls-dir", default=DEFAULT_TLS_DIR, help="with --secure: where each router host keeps "
                   "its certificates (ca.pem; router.pem/.key on a cell router, plant-router.pem/.key on the "
                   f"plant router; default {DEFAULT_TLS_DIR})")
    args = p.parse_args(argv)
    if args.what == "zenoh":
        return _main_zenoh(args)
    try:
        recorders, nodes = targets(load_inventory(args.inventory))
    except InventoryError as exc:
        print(f"cellguard fleet: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _write_atomic(out / RECORDERS_FILE, recorders)
    _write_atomic(out / NODES_FILE, nodes)
    print(f"cellguard fleet: {len(recorders)} cells, {len(nodes)} PCs -> {out / RECORDERS_FILE}, {out / NODES_FILE}")
    return 0


def _main_zenoh(args) -> int:
    base_path = args.base or str(SECURE_BASE_CONFIG if args.secure else BASE_CONFIG)
    try:
        base = json5.loads(Path(base_path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        print(f"cellguard fleet: --base {base_path}: {exc}", file=sys.stderr)
        return 2
    try:
        configs = zenoh_configs(load_inventory(args.inventory), base,
                                secure_tls_dir=args.tls_dir.rstrip("/") if args.secure else None)
    except InventoryError as exc:
        print(f"cellguard fleet: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, cfg in configs.items():
        _write_atomic(out / name, cfg)
    profile = " (secure profile)" if args.secure else ""
    print(f"cellguard fleet: {len(configs) - 1} cell routers and the plant router{profile} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""compose.yaml and deploy/, checked statically (no Docker engine or systemd here): one image,
one compose service per cellguard service, each running an existing console script with a
health check; a systemd unit per service; host and router configurations that Zenoh accepts
and that agree with each other on the transport."""

import configparser
import re
import subprocess
import tomllib
from pathlib import Path

import json5
import pytest
import yaml

from conftest import REPO, venv_bin

SERVICES = ("mocap", "joints", "distance", "governor", "recorder", "abb-gateway")


def compose():
    return yaml.safe_load((REPO / "compose.yaml").read_text())


def test_every_cellguard_service_uses_the_one_image_host_network_and_a_health_check():
    c = compose()
    services = c["services"]
    assert set(SERVICES) <= set(services)
    images = {services[s]["image"] for s in SERVICES}
    assert len(images) == 1, images
    for name in SERVICES:
        svc = services[name]
        assert svc["network_mode"] == "host", name
        assert svc["healthcheck"]["test"], name
        script = svc["command"][0]
        assert script == f"cellguard-{name}", (name, script)
        assert Path(venv_bin(script)).exists(), f"{script} is not an installed console script"
        hc = svc["healthcheck"]["test"]
        assert hc[:3] == ["CMD", "cellguard", "health"] and hc[3] == name


def test_router_is_zenohd_at_the_python_package_version():
    from importlib.metadata import version

    z = compose()["services"]["zenohd"]
    assert z["image"] == f"eclipse/zenoh:{version('eclipse-zenoh')}"
    assert z["network_mode"] == "host" and "healthcheck" in z
    assert any("zenohd.json5" in v for v in z["volumes"])
    assert (REPO / "deploy" / "zenohd.json5").exists()


def test_image_is_built_from_the_dockerfile_in_deploy():
    text = (REPO / "deploy" / "Dockerfile").read_text()
    assert "requirements.lock" in text and "pip install" in text
    tag = compose()["services"]["mocap"]["image"]
    assert tag.split(":")[1] in (REPO / "pyproject.toml").read_text()   # the image tag is the package version


def test_health_command_fails_without_the_service(zenoh_endpoint):
    from conftest import open_router

    router = open_router(zenoh_endpoint)
    try:
        proc = subprocess.run([venv_bin("cellguard"), "health", "governor", "-m", "client", "-e", zenoh_endpoint,
                               "--timeout-s", "1"], capture_output=True, text=True, timeout=60)
    finally:
        router.close()
    assert proc.returncode == 1 and "no health from governor" in proc.stdout


def test_health_command_succeeds_for_a_running_service(zenoh_endpoint, tmp_path):
    from conftest import HealthWatch, Services, open_router

    router = open_router(zenoh_endpoint)
    services = Services(zenoh_endpoint, tmp_path)
    try:
        services.start("governor")
        HealthWatch(router).wait_for("governor", lambda h: True, timeout_s=60)
        proc = subprocess.run([venv_bin("cellguard"), "health", "governor", "-m", "client", "-e", zenoh_endpoint],
                              capture_output=True, text=True, timeout=60)
    finally:
        codes = services.stop_all()
        router.close()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.startswith("governor: ")
    assert codes == {"governor": 0}


# ---------------------------------------------------------------- every console script

def console_scripts() -> dict[str, str]:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def test_one_compose_service_per_console_script_each_installed_with_a_health_check():
    services = compose()["services"]
    scripts = {name for name in console_scripts() if name != "cellguard"}   # the umbrella command
    running = {}
    for name, svc in services.items():
        if name == "zenohd":
            continue
        assert svc["image"] == services["mocap"]["image"], name
        assert svc["network_mode"] == "host", name
        assert svc["healthcheck"]["test"][0] in ("CMD", "CMD-SHELL") and len(svc["healthcheck"]["test"]) > 1, name
        running.setdefault(svc["command"][0], []).append(name)
        assert svc.get("stop_signal") == "SIGINT", f"{name}: SIGINT is the services' normal exit"
        for vol in svc.get("volumes", []):
            src = vol.split(":")[0]
            if src.startswith("./"):
                assert (REPO / src).exists(), f"{name} mounts {src}, which does not exist"
    assert {s: len(v) for s, v in running.items()} == {s: 1 for s in scripts}, running


def test_compose_profiles_are_the_hosts_and_all_runs_the_whole_cell():
    services = compose()["services"]
    assert all("all" in svc["profiles"] for svc in services.values())
    hosts = {"router": {"zenohd"}, "mocap-pc": {"mocap"}, "compute-pc": {"joints", "distance", "governor", "recorder"},
             "robot-pc": {"abb-gateway"}, "bench": {"controller-emulator"}}
    for profile, names in hosts.items():
        assert {n for n, svc in services.items() if profile in svc["profiles"]} == names, profile
    for name in ("mocap", "joints", "distance", "governor", "abb-gateway"):
        cmd = services[name]["command"]
        assert cmd[cmd.index("-m") + 1] == "client" and "--no-multicast-scouting" in cmd
        assert "rtprio" in services[name].get("ulimits", {}) and "--rt-priority" in cmd, name


# ---------------------------------------------------------------- systemd units

UNIT_SERVICES = ("mocap", "joints", "distance", "governor", "recorder", "abb-gateway", "controller-emulator")


@pytest.mark.parametrize("name", UNIT_SERVICES)
def test_systemd_unit_template_runs_the_console_script_as_a_client(name):
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.read_string((REPO / "deploy" / "systemd" / f"cellguard-{name}@.service").read_text())
    exec_start = unit["Service"]["ExecStart"].split()
    script = Path(exec_start[0]).name
    assert script in console_scripts(), script
    assert unit["Service"]["KillSignal"] == "SIGINT" and unit["Service"]["Restart"] == "always"
    if name != "controller-emulator":
        assert exec_start[exec_start.index("-m") + 1] == "client" and "--no-multicast-scouting" in exec_start
        assert exec_start[exec_start.index("-c") + 1] == "/etc/cellguard/%i.json5"


def test_zenohd_unit_and_install_script():
    unit = (REPO / "deploy" / "systemd" / "cellguard-zenohd@.service").read_text()
    assert "zenohd -c /etc/cellguard/%i.json5" in unit
    script = (REPO / "deploy" / "install_zenohd.sh").read_text()
    assert "cargo" in script and "--locked" in script and "requirements.lock" in script
    assert "bash deploy/install_zenohd.sh" in (REPO / "Makefile").read_text()


# ---------------------------------------------------------------- configurations

HOSTS = ("mocap-pc", "compute-pc", "robot-pc")


def host_config(name, secure=False):
    return json5.loads((REPO / "deploy" / ("secure/hosts" if secure else "hosts") / f"{name}.json5").read_text())


@pytest.mark.parametrize("secure", [False, True], ids=["plain", "secure"])
@pytest.mark.parametrize("host", HOSTS)
def test_host_config_is_a_client_with_explicit_endpoint_and_zenoh_accepts_it(host, secure):
    from cellguard.runtime.bus import zenoh_config
    from cellguard.runtime.config import BusSettings

    conf = host_config(host, secure)
    z = conf["zenoh"]
    endpoints = z["connect"]["endpoints"]
    assert len(endpoints) == 1 and endpoints[0].startswith("tls/" if secure else "tcp/"), endpoints
    assert z["scouting"]["multicast"]["enabled"] is False
    # Exactly what a service does with the file (every leaf inserted into a Zenoh config).
    zenoh_config(BusSettings(mode="client", zenoh=z))


def test_every_end_of_a_link_agrees_on_the_transport():
    """zenoh 1.10: with one end LowLatency and the other not, a stream stalled within seconds."""
    from cellguard.runtime.bus import TRANSPORT_DEFAULTS

    want = TRANSPORT_DEFAULTS["transport"]["unicast"]
    for path in ("deploy/zenohd.json5", "deploy/secure/zenohd.json5"):
        unicast = json5.loads((REPO / path).read_text())["transport"]["unicast"]
        assert unicast["lowlatency"] == want["lowlatency"] and unicast["qos"] == want["qos"], path
    for host in HOSTS:
        for secure in (False, True):
            unicast = host_config(host, secure)["zenoh"]["transport"]["unicast"]
            assert unicast["lowlatency"] == want["lowlatency"] and unicast["qos"] == want["qos"], (host, secure)


@pytest.mark.parametrize("path", ["deploy/zenohd.json5", "deploy/secure/zenohd.json5"])
def test_router_configs_load_as_zenoh_configs(path):
    import zenoh

    conf = zenoh.Config.from_file(str(REPO / path))
    assert json5.loads(conf.get_json("mode")) == "router"
    assert json5.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_deploy_readme_covers_the_hosts_and_clock_sync():
    text = (REPO / "deploy" / "README.md").read_text()
    for word in ("chrony", "PTP", "systemd", "compose", "make_certs.sh", "zenohd"):
        assert word in text, word
    assert re.search(r"Deployment across hosts", (REPO / "docs" / "deployment.md").read_text())

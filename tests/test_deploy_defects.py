"""The deployment defects of issue 19, one test each (each failed on the files before the fix):
what deploy/systemd, compose.yaml and deploy/Dockerfile must say for the cell to run as
documented. tests/test_systemd_boot.py runs the units under a booted systemd; these tests read
the files, and run the pieces that can run here (the SCHED_FIFO refusal, systemd's notify
protocol from a real service process, the zenohd install script)."""

from __future__ import annotations

import configparser
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from conftest import REPO, venv_bin

UNITS = REPO / "deploy" / "systemd"
# Services built on cellguard.runtime.service.ServiceRuntime (READY=1, watchdog pings).
RUNTIME_SERVICES = ("mocap", "joints", "distance", "governor", "recorder", "abb-gateway")
LOOP_SERVICES = ("mocap", "joints", "distance", "governor", "abb-gateway")   # run SCHED_FIFO
# systemd's fixed search path for an ExecStart= program named without a path (systemd.service(5)).
SYSTEMD_EXEC_SEARCH_PATH = ("/usr/local/sbin", "/usr/local/bin", "/usr/sbin", "/usr/bin")


class Unit:
    """A unit file's settings; a setting given several times keeps every value, in order."""

    def __init__(self, path: Path):
        self.path = path
        self.values: dict[tuple[str, str], list[str]] = {}
        section = ""
        for raw in path.read_text().splitlines():
            line = raw.strip()
            if not line or line.startswith(("#", ";")):
                continue
            if line.startswith("["):
                section = line.strip("[]")
                continue
            name, _, value = line.partition("=")
            self.values.setdefault((section, name.strip()), []).append(value.strip())

    def all(self, section: str, name: str) -> list[str]:
        return self.values.get((section, name), [])

    def get(self, section: str, name: str, default: str | None = None) -> str | None:
        values = self.all(section, name)
        return values[-1] if values else default

    def words(self, section: str, name: str) -> list[str]:
        return [w for v in self.all(section, name) for w in v.split()]


def unit(name: str) -> Unit:
    return Unit(UNITS / f"cellguard-{name}@.service")


def all_units() -> list[Unit]:
    return [Unit(p) for p in sorted(UNITS.glob("*.service"))]


def compose() -> dict:
    return yaml.safe_load((REPO / "compose.yaml").read_text())


def seconds(text: str) -> float:
    """A systemd or compose time span ("10", "10s", "1min 30s", "30s") in seconds."""
    total = 0.0
    for number, suffix in re.findall(r"([\d.]+)\s*(ms|s|sec|min|m|h)?", text):
        total += float(number) * {"ms": 1e-3, "min": 60, "m": 60, "h": 3600}.get(suffix, 1)
    return total


# ---------------------------------------------------------------- numba cache under ProtectSystem

@pytest.mark.parametrize("name", RUNTIME_SERVICES + ("controller-emulator",))
def test_units_with_a_read_only_system_give_numba_a_cache_the_service_can_write(name):
    u = unit(name)
    assert u.get("Service", "ProtectSystem") == "strict"
    env = dict(v.split("=", 1) for v in u.words("Service", "Environment"))
    cache = env.get("NUMBA_CACHE_DIR")
    assert cache, f"{u.path.name}: no NUMBA_CACHE_DIR, and /opt (the kernels' in-tree cache) is read-only"
    writable = ([f"/var/cache/{d}" for d in u.words("Service", "CacheDirectory")]
                + [f"/var/lib/{d}" for d in u.words("Service", "StateDirectory")]
                + u.words("Service", "ReadWritePaths"))
    assert any(cache == w or cache.startswith(w + "/") for w in writable), (cache, writable)


# ---------------------------------------------------------------- SCHED_FIFO as User=cellguard

@pytest.mark.parametrize("name", LOOP_SERVICES)
def test_loop_units_ask_for_sched_fifo_and_allow_it_for_their_unprivileged_user(name):
    u = unit(name)
    argv = u.get("Service", "ExecStart").split()
    assert "--rt-priority" in argv, f"{u.path.name}: the loop runs SCHED_FIFO (bench/results/README.md latency figures)"
    priority = int(argv[argv.index("--rt-priority") + 1])
    assert u.get("Service", "User") not in (None, "root")
    ambient = u.words("Service", "AmbientCapabilities")
    rtprio = int(u.get("Service", "LimitRTPRIO", "0"))
    assert rtprio >= priority or "CAP_SYS_NICE" in ambient, (
        f"{u.path.name}: User={u.get('Service', 'User')} with NoNewPrivileges cannot set SCHED_FIFO {priority}")


@pytest.mark.parametrize("name", LOOP_SERVICES)
def test_compose_loop_services_allow_sched_fifo_for_the_images_non_root_user(name):
    svc = compose()["services"][name]
    cmd = svc["command"]
    priority = int(cmd[cmd.index("--rt-priority") + 1])
    rtprio = svc.get("ulimits", {}).get("rtprio", 0)
    hard = rtprio["hard"] if isinstance(rtprio, dict) else rtprio
    # cap_add gives the capability to root in the container only: the image's USER is not root.
    assert re.search(r"^USER (?!root)\S+", (REPO / "deploy" / "Dockerfile").read_text(), re.M)
    assert hard >= priority, f"compose {name}: no ulimits rtprio >= {priority} for --rt-priority {priority}"


def without_cap_sys_nice(argv: list[str]) -> list[str]:
    """argv run without CAP_SYS_NICE (out of the bounding set, so not regained at exec), as
    User=cellguard runs: only RLIMIT_RTPRIO can then allow SCHED_FIFO."""
    if shutil.which("setpriv") is None:
        pytest.skip("setpriv (util-linux) not found")
    return ["setpriv", "--bounding-set", "-sys_nice", "--"] + argv


CAP_SYS_RESOURCE = 24


def has_capability(bit: int) -> bool:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("CapEff:"):
            return bool(int(line.split()[1], 16) >> bit & 1)
    return False


def rtprio_limit(limit: int):
    def preexec():
        import resource
        resource.setrlimit(resource.RLIMIT_RTPRIO, (limit, limit))
    return preexec


def test_a_service_refused_sched_fifo_exits_2_and_says_why(tmp_path):
    """Before: a warning, and the service ran on with normal scheduling."""
    argv = [venv_bin("cellguard-governor"), "-m", "peer", "--no-multicast-scouting", "-l", "tcp/127.0.0.1:0",
            "--rt-priority", "10"]
    try:
        proc = subprocess.run(without_cap_sys_nice(argv), preexec_fn=rtprio_limit(0), cwd=tmp_path,
                              capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("the governor ran on without SCHED_FIFO")
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "cannot run with SCHED_FIFO priority 10" in proc.stderr and "LimitRTPRIO" in proc.stderr


def test_rlimit_rtprio_alone_gives_a_service_without_cap_sys_nice_sched_fifo(tmp_path):
    """What LimitRTPRIO=10 does for User=cellguard: SCHED_FIFO 10 without the capability."""
    code = ("import logging, os; from cellguard.runtime.process import apply_rt_priority; "
            "apply_rt_priority(10, logging.getLogger('t')); "
            "print(os.sched_getscheduler(0) == os.SCHED_FIFO, os.sched_getparam(0).sched_priority)")
    import resource

    if resource.getrlimit(resource.RLIMIT_RTPRIO)[1] < 10 and not has_capability(CAP_SYS_RESOURCE):
        pytest.skip("RLIMIT_RTPRIO cannot be raised here: this machine's root lacks CAP_SYS_RESOURCE "
                    "(not in its capability bounding set); the systemd units use CAP_SYS_NICE instead")
    proc = subprocess.run(without_cap_sys_nice([sys.executable, "-c", code]), preexec_fn=rtprio_limit(10),
                          cwd=tmp_path, capture_output=True, text=True, timeout=60)
    if proc.returncode == 2 and "Operation not permitted" in proc.stderr:
        pytest.skip(f"the kernel refuses SCHED_FIFO under RLIMIT_RTPRIO here: {proc.stderr.strip()[-300:]}")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["True", "10"]


# ---------------------------------------------------------------- Type=notify and the watchdog

@pytest.mark.parametrize("name", RUNTIME_SERVICES)
def test_runtime_units_are_type_notify_with_a_watchdog(name):
    u = unit(name)
    assert u.get("Service", "Type") == "notify"
    assert seconds(u.get("Service", "WatchdogSec", "0")) > 0


def test_a_service_tells_systemd_it_is_ready_and_pings_the_watchdog_while_its_loop_turns(tmp_path):
    """The sd_notify datagrams of a real governor process, read from a socket standing in for
    systemd's (tests/test_systemd_boot.py has systemd itself read them)."""
    address = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(address)
    sock.settimeout(60)
    env = dict(os.environ, NOTIFY_SOCKET=address, WATCHDOG_USEC="600000")   # pings every 0.2 s
    proc = subprocess.Popen([venv_bin("cellguard-governor"), "-m", "peer", "--no-multicast-scouting",
                             "-l", "tcp/127.0.0.1:0"], env=env, cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        assert sock.recv(4096).decode().startswith("READY=1")
        pings = []
        t0 = time.monotonic()
        while len(pings) < 5:
            assert sock.recv(4096) == b"WATCHDOG=1"
            pings.append(time.monotonic() - t0)
        proc.send_signal(signal.SIGSTOP)      # frozen: no more pings
        time.sleep(0.1)
        sock.settimeout(0.1)
        while True:                           # what was sent before the stop took hold
            try:
                sock.recv(4096)
            except TimeoutError:
                break
        sock.settimeout(1.0)
        with pytest.raises(TimeoutError):
            sock.recv(4096)
        proc.send_signal(signal.SIGCONT)
        sock.settimeout(5)
        assert sock.recv(4096) == b"WATCHDOG=1"
        proc.send_signal(signal.SIGINT)
        messages = []
        while b"STOPPING=1" not in messages:
            messages.append(sock.recv(4096))
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sock.close()
    gaps = [b - a for a, b in zip(pings, pings[1:])]
    assert max(gaps) < 0.6, gaps   # within WATCHDOG_USEC


# ---------------------------------------------------------------- restarts and stops

@pytest.mark.parametrize("path", sorted(UNITS.glob("*.service")), ids=lambda p: p.name)
def test_a_configuration_error_exit_2_is_not_restarted(path):
    u = Unit(path)
    if u.get("Service", "Restart", "no") == "no":
        return
    assert "2" in u.words("Service", "RestartPreventExitStatus"), f"{path.name}: exit 2 restarts forever"


def test_the_recorders_stop_deadline_is_shorter_than_what_systemd_and_compose_give_it():
    from cellguard_recorder import main as recorder

    deadline_s = recorder.STOP_DEADLINE_S      # before: none (an unbounded drain)
    assert deadline_s is not None and deadline_s > 0
    stop_s = seconds(unit("recorder").get("Service", "TimeoutStopSec"))
    assert stop_s >= deadline_s + 5, (stop_s, deadline_s)
    grace_s = seconds(compose()["services"]["recorder"]["stop_grace_period"])
    assert grace_s >= deadline_s + 5, (grace_s, deadline_s)


# ---------------------------------------------------------------- clock sync

@pytest.mark.parametrize("path", sorted(UNITS.glob("*.service")), ids=lambda p: p.name)
def test_units_that_judge_ages_start_after_clock_sync(path):
    u = Unit(path)
    if "controller-emulator" in path.name:   # a bench tool on loopback: no cross-host ages
        return
    assert "time-sync.target" in u.words("Unit", "After"), path.name
    assert "time-sync.target" in u.words("Unit", "Wants"), path.name


def test_the_install_enables_chrony_wait():
    """time-sync.target is passive: nothing waits for the clock unless a unit like chrony-wait
    is enabled (Debian ships it disabled)."""
    text = (REPO / "deploy" / "README.md").read_text()
    assert re.search(r"systemctl enable [^\n]*chrony-wait", text)


# ---------------------------------------------------------------- zenohd

def test_the_zenohd_unit_runs_the_zenohd_the_install_script_installs():
    argv0 = unit("zenohd").get("Service", "ExecStart").split()[0].lstrip("@-:+!")
    script = (REPO / "deploy" / "install_zenohd.sh").read_text()
    m = re.search(r'system_bin="\$\{ZENOHD_SYSTEM_BIN:-([^}]+)\}"', script)
    assert m, "install_zenohd.sh installs zenohd only in ~/.cargo/bin, which User=cellguard cannot read"
    installed = f"{m.group(1)}/zenohd"
    if "/" in argv0:
        assert argv0 == installed, (argv0, installed)
    else:
        assert argv0 == "zenohd" and m.group(1) in SYSTEMD_EXEC_SEARCH_PATH


@pytest.mark.skipif(os.geteuid() != 0, reason="the system copy is made when installing as root")
def test_install_zenohd_copies_zenohd_where_the_unit_finds_it(tmp_path):
    from netns import zenohd_unavailable

    if why := zenohd_unavailable():
        pytest.skip(why)
    env = dict(os.environ, ZENOHD_SYSTEM_BIN=str(tmp_path / "bin"))
    proc = subprocess.run(["bash", str(REPO / "deploy" / "install_zenohd.sh")], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    copy = tmp_path / "bin" / "zenohd"
    assert copy.is_file() and os.access(copy, os.X_OK), proc.stdout
    version = subprocess.run([str(copy), "--version"], capture_output=True, text=True, timeout=30).stdout
    from importlib.metadata import version as package_version
    assert f"zenohd v{package_version('eclipse-zenoh')}" in version


# ---------------------------------------------------------------- compose volume and metrics

def test_compose_named_volumes_are_owned_by_the_images_user():
    """A new named volume takes the ownership of the image's directory at its mount point;
    where the image has none, it is root's and the service user cannot write it."""
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    user = re.search(r"^USER (\S+)", dockerfile, re.M).group(1)
    runs = " ".join(re.findall(r"^RUN ((?:.*\\\n)*.*)", dockerfile, re.M))
    made = set(re.findall(r"mkdir -p (\S+)", runs))
    owned = re.findall(rf"chown (-R )?{user}(?::\S+)? (\S+)", runs)
    c = compose()
    for name, svc in c["services"].items():
        for vol in svc.get("volumes", []):
            source, target = vol.split(":")[:2]
            if source.startswith((".", "/")) or source not in c.get("volumes", {}):
                continue
            assert any(target == m or m.startswith(target + "/") for m in made), (
                f"{name}: the image has no {target}: the volume {source} is created root-owned")
            assert any(target == path or (recursive and target.startswith(path + "/")) for recursive, path in owned), (
                f"{name}: {target} is not {user}'s in the image")


def test_compose_recorder_metrics_are_reachable_from_other_hosts():
    cmd = compose()["services"]["recorder"]["command"]
    assert "--metrics-port" in cmd
    host = cmd[cmd.index("--metrics-host") + 1] if "--metrics-host" in cmd else "127.0.0.1"
    assert host not in ("127.0.0.1", "localhost", "::1"), "metrics on loopback: the fleet's Prometheus cannot scrape them"


# ---------------------------------------------------------------- shared memory under systemd

def test_host_profiles_turn_zenoh_shared_memory_off():
    """Under systemd (User=cellguard) zenoh 1.10.2's session could not create its /dev/shm
    segment (EPERM) and every service exited at start (found by tests/test_systemd_boot.py)."""
    import json5

    profiles = sorted((REPO / "deploy" / "hosts").glob("*.json5")) + sorted((REPO / "deploy" / "secure" / "hosts").glob("*.json5"))
    assert profiles
    for path in profiles:
        transport = json5.loads(path.read_text())["zenoh"]["transport"]
        assert transport.get("shared_memory", {}).get("enabled") is False, path.name


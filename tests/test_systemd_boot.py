"""The cell under a booted systemd: deploy/README.md's install, run for real.

A Debian 12 root from debootstrap (deploy/nspawn/make_root.sh, cached in
/var/cache/cellguard-test/) is booted with ``systemd-nspawn -b``: systemd is PID 1 there. The
two shell blocks of deploy/README.md's "Install on each PC (systemd)" run in it line by line
as root: the first before boot, with the host's network (git clone of this checkout, ``make
install``: pip from the lock), the second in the booted machine, which has only its own
loopback. One machine holds every host of the cell: the router, the compute, mocap and robot
PCs and the controller emulator. What the test adds, and why, is in deploy/README.md ("What
the boot test adds"). Then it checks:

- every service reaches its running health state (``cellguard health``);
- the loop's services run SCHED_FIFO at priority 10 as User=cellguard (``/proc/<pid>/sched``);
- ``Type=notify`` and ``WatchdogSec``: a frozen governor (SIGSTOP) is killed by systemd's
  watchdog and restarted, and the robot is stopped meanwhile (the gateway writes 0 %);
- exit 2 (a configuration error) is not restarted;
- after a reboot, the services wait for clock sync: they start only after chrony has
  synchronised (a time server started late, by the test) and chrony-wait has finished.

Needs root, systemd-nspawn, debootstrap and zenohd (make setup installs them and makes the
root); skips naming what is missing. Part of ``make test`` (CELLGUARD_BOOT_TEST=0 leaves it
out): measured here, on a 2-core machine shared with other test runs, a whole run took 4 min 8 s
with pip's cache warm, 16 min 53 s the first time on a machine (every wheel downloaded, the
numba kernels compiled).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import pytest

import nspawn
from conftest import REPO
from netns import zenohd_path, zenohd_unavailable

pytestmark = [pytest.mark.slow]

LOOP_SERVICES = ("mocap", "joints", "distance", "governor", "abb-gateway")
RT_PRIORITY = 10
UNITS = {"zenohd": "cellguard-zenohd@zenohd", "joints": "cellguard-joints@compute-pc",
         "distance": "cellguard-distance@compute-pc", "governor": "cellguard-governor@compute-pc",
         "recorder": "cellguard-recorder@compute-pc", "mocap": "cellguard-mocap@mocap-pc",
         "abb-gateway": "cellguard-abb-gateway@robot-pc", "emulator": "cellguard-controller-emulator@robot-pc"}
RUNNING_STATE = {"mocap": ("OK",), "joints": ("OK",), "distance": ("OK",), "governor": ("RUN", "SLOW"),
                 "recorder": ("OK",), "abb-gateway": ("CONNECTED",)}
# Units ordered after time-sync.target (the emulator, a bench tool on loopback, is not).
CLOCK_UNITS = {name: unit for name, unit in UNITS.items() if name != "emulator"}
ROUTER = "tcp/127.0.0.1:7447"
VENV = "/opt/cellguard/.venv/bin"

# The test's own additions (deploy/README.md, "What the boot test adds"): every host in one
# machine, so each profile points at the router on 127.0.0.1 and the gateway at the emulator;
# chrony follows a time server on 127.0.0.1; chronyd runs with -x (the clock is the host's: the
# container has no CAP_SYS_TIME, which Debian's chrony.service requires by a condition).
ONE_MACHINE_EDITS = r"""
cd /opt/cellguard
sed -i 's#tcp/10\.10\.1\.1:7447#tcp/127.0.0.1:7447#' deploy/hosts/*.json5
sed -i 's#tcp://192\.168\.125\.1:11300#tcp://127.0.0.1:11300#' deploy/hosts/robot-pc.json5
sed -i 's#^server 10\.10\.1\.1 #server 127.0.0.1 #' deploy/chrony/cell-pc.conf
sed -i 's#^DAEMON_OPTS=.*#DAEMON_OPTS="-F 1 -x"#' /etc/default/chrony
mkdir -p /etc/systemd/system/chrony.service.d
printf '[Unit]\nConditionCapability=\n' > /etc/systemd/system/chrony.service.d/container.conf
"""
# The cell's time server, started by the test when the clock is to become synchronised.
TIME_SERVER_CONF = ("local stratum 8\nallow 127.0.0.0/8\nbindaddress 127.0.0.1\ncmdport 0\nbindcmdaddress /\n"
                    "pidfile /run/time-server.pid\n")


def readme_blocks() -> list[str]:
    """The shell blocks of deploy/README.md's systemd install section, in order."""
    text = (REPO / "deploy" / "README.md").read_text()
    section = text.split("## Install on each PC (systemd)", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```sh\n(.*?)```", section, re.S)


def pip_environment() -> tuple[dict[str, str], dict[str, str]]:
    """How this host's pip reaches its index (settings, CA bundle), for the install."""
    env = {k: v for k, v in os.environ.items() if k.startswith("PIP_")}
    read_only = {}
    for path in ("/etc/pip.conf", env.get("PIP_CERT", ""), env.get("PIP_FIND_LINKS", "")):
        if path and Path(path).exists():
            read_only[path] = path
    return env, read_only


# Part of `make test` (CELLGUARD_BOOT_TEST=0 leaves it out): with pip's cache warm (PIP_CACHE,
# kept between runs on a machine) a whole run took 4 min 8 s here (9 passed, 2026-12-18, load
# average about 10); the first run on a machine, which downloads every wheel and compiles the
# numba kernels, took 16 min 53 s.
BOOT_TEST_ENABLED = os.environ.get("CELLGUARD_BOOT_TEST", "1") != "0"


@pytest.fixture(scope="module")
def machine():
    if not BOOT_TEST_ENABLED:
        pytest.skip("the systemd boot test is left out (CELLGUARD_BOOT_TEST=0)")
    reason = nspawn.unavailable() or zenohd_unavailable()
    if reason:
        pytest.skip(reason)
    reason = nspawn.make_root()
    if reason:
        pytest.skip(reason)
    # Not under pytest's basetemp: another pytest run on the machine prunes old basetemps, and
    # this one holds a mounted overlay for minutes.
    work = Path(tempfile.mkdtemp(prefix="cellguard-systemd-boot-", dir="/var/tmp"))
    install_block, start_block = readme_blocks()
    repo = nspawn.snapshot_repo(work / "cellguard.git")
    m = nspawn.Machine(work)
    m.mount()
    try:
        # zenohd as README's "zenohd, the router" says for a machine that cannot reach Eclipse's
        # channels: a copy of the one built here.
        shutil.copy2(zenohd_path(), m.path("/usr/local/bin/zenohd"))
        nspawn.PIP_CACHE.mkdir(parents=True, exist_ok=True)
        env, read_only = pip_environment()
        read_only[str(repo)] = "/srv/cellguard.git"
        script = install_block.replace("<cellguard>", "/srv/cellguard.git") + ONE_MACHINE_EDITS
        t0 = time.monotonic()
        done = m.install(script, binds={str(nspawn.PIP_CACHE): "/root/.cache/pip"}, read_only=read_only,
                         env=env, log=work / "install.log")
        install_s = time.monotonic() - t0
        if done.returncode != 0:
            pytest.fail(f"README install block failed ({done.returncode}):\n"
                        f"{(work / 'install.log').read_text(errors='replace')[-4000:]}")
        m.boot()
        m.install_s = install_s
        m.start_block = start_block
        yield m
    finally:
        m.close()
        if not m._mounted:
            shutil.rmtree(work, ignore_errors=True)


def health(m, service: str, timeout_s: float = 3.0) -> tuple[str, str]:
    proc = m.sh(f"{VENV}/cellguard health {service} -m client -e {ROUTER} --timeout-s {timeout_s}",
                check=False, timeout_s=timeout_s + 60)
    found = re.match(rf"{re.escape(service)}: (\S+) \((.*)\)", proc.stdout.strip())
    return (found.group(1), found.group(2)) if found else ("", proc.stdout.strip() + proc.stderr.strip()[-300:])


def wait_health(m, service: str, states, timeout_s: float = 120) -> tuple[str, str]:
    deadline = time.monotonic() + timeout_s
    seen = ("", "")
    while time.monotonic() < deadline:
        seen = health(m, service)
        if seen[0] in states:
            return seen
        time.sleep(1)
    journal = m.sh(f"journalctl -u {UNITS[service]} --no-pager -n 40", check=False).stdout
    raise AssertionError(f"{service}: health {seen}, not {states} within {timeout_s} s; journal:\n{journal}")


def main_pid(m, unit: str) -> int:
    return int(m.show(unit, "MainPID")["MainPID"])


def sched(m, pid: int) -> dict[str, str]:
    out = m.sh(f"cat /proc/{pid}/sched").stdout
    return {k.strip(): v.strip() for k, v in (line.split(":", 1) for line in out.splitlines()[2:] if ":" in line)}


class ActuationWatch:
    """The gateway's actuation records (what it wrote to the controller), from a subscriber
    inside the machine: (receive time on this host, override %, reason)."""

    CODE = (
        "import sys, time, zenoh\n"
        "from cellguard.runtime.bus import open_session\n"
        "from cellguard.runtime.config import BusSettings\n"
        "from cellguard.runtime.messages import decode\n"
        f"s = open_session(BusSettings(mode='client', connect=('{ROUTER}',)))\n"
        "def cb(sample):\n"
        "    m = decode('actuation', sample.payload.to_bytes(), source='actuation')\n"
        "    print(m.override_percent, m.reason, flush=True)\n"
        "s.declare_subscriber('cellguard/@v1/cell1/irb120/actuation', cb)\n"
        "print('ready', flush=True)\n"
        "sys.stdin.read()\n"
    )

    def __init__(self, m):
        self.proc = m.popen(f"{VENV}/python -c {shlex.quote(self.CODE)}", stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.records: list[tuple[float, float, str]] = []
        assert self.proc.stdout.readline().strip() == "ready", self.proc.stderr.read()[-2000:]
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self):
        for line in self.proc.stdout:
            value, _, reason = line.strip().partition(" ")
            self.records.append((time.monotonic(), float(value), reason))

    def between(self, t0: float, t1: float):
        return [r for r in list(self.records) if t0 <= r[0] <= t1]

    def close(self):
        self.proc.stdin.close()
        self.proc.terminate()
        self.proc.wait(20)


@pytest.fixture(scope="module")
def cell(machine):
    t0 = time.monotonic()
    proc = machine.sh("set -euxo pipefail\n" + machine.start_block, timeout_s=600)
    machine.start_s = time.monotonic() - t0
    assert proc.returncode == 0
    for service, states in RUNNING_STATE.items():
        wait_health(machine, service, states)
    return machine


def test_every_service_reaches_its_running_health_state(cell):
    for unit in UNITS.values():
        state = cell.show(unit, "ActiveState", "SubState", "Type")
        assert state["ActiveState"] == "active" and state["SubState"] == "running", (unit, state)
    for service, states in RUNNING_STATE.items():
        wait_health(cell, service, states, timeout_s=60)
    # The recorder writes where its unit lets it (StateDirectory) as User=cellguard.
    listing = cell.sh("find /var/lib/cellguard -type f -user cellguard -size +0").stdout
    assert "recording" in listing or ".mcap" in listing, listing


@pytest.mark.parametrize("service", LOOP_SERVICES)
def test_the_loop_services_run_sched_fifo_at_the_configured_priority_as_the_service_user(cell, service):
    pid = main_pid(cell, UNITS[service])
    info = sched(cell, pid)
    assert info["policy"] == "1", f"{service}: policy {info['policy']} (1 = SCHED_FIFO)"
    assert int(info["prio"]) == 99 - RT_PRIORITY, f"{service}: kernel prio {info['prio']}"
    status = cell.sh(f"cat /proc/{pid}/status").stdout
    uid = re.search(r"^Uid:\s+(\d+)", status, re.M).group(1)
    assert uid == cell.sh("id -u cellguard").stdout.strip() != "0"
    # Only CAP_SYS_NICE (bit 23), no other capability.
    assert int(re.search(r"^CapEff:\s+(\w+)", status, re.M).group(1), 16) == 1 << 23


def test_a_frozen_service_is_killed_by_the_watchdog_and_restarted_and_the_robot_stops_meanwhile(cell):
    unit = UNITS["governor"]
    watch = ActuationWatch(cell)
    try:
        before = cell.show(unit, "NRestarts", "MainPID", "WatchdogUSec")
        assert before["WatchdogUSec"] not in ("0", "infinity"), before
        # Moving first, where the machine lets the loop keep its deadlines (on an overloaded
        # machine the loop stops the robot by itself now and then, which is its safe state).
        deadline = time.monotonic() + 30
        while not any(r[1] > 0 for r in watch.between(time.monotonic() - 0.5, time.monotonic())):
            if time.monotonic() > deadline:
                break
            time.sleep(0.2)
        t_stop = time.monotonic()
        cell.sh(f"kill -STOP {before['MainPID']}")
        deadline = time.monotonic() + 30
        while int(cell.show(unit, "NRestarts")["NRestarts"]) == int(before["NRestarts"]):
            assert time.monotonic() < deadline, cell.show(unit, "ActiveState", "SubState", "Result")
            time.sleep(0.2)
        t_killed = time.monotonic()
        # Back: the new process serves (publishes its health), whatever its safety state.
        wait_health(cell, "governor", ("RUN", "SLOW", "STOP", "FAULT"))
        after = cell.show(unit, "NRestarts", "MainPID")
        assert after["MainPID"] != before["MainPID"]
        journal = cell.sh(f"journalctl -u {unit} --no-pager -n 60").stdout
        assert "Watchdog timeout" in journal, journal[-3000:]
        # The robot: stopped within the gateway's 50 ms command age limit of the freeze (the
        # records in flight aside), and held at 0 % until the governor was back.
        frozen = watch.between(t_stop + 0.2, t_killed)
        assert frozen and all(r[1] == 0.0 for r in frozen), frozen[:20]
        # The last ping came at most a third of WatchdogSec (3 s) before the freeze.
        assert t_killed - t_stop >= 1.9, "killed before WatchdogSec ran out"
    finally:
        watch.close()


def test_exit_2_a_configuration_error_is_not_restarted(cell):
    unit = "cellguard-governor@no-such-profile"     # /etc/cellguard/no-such-profile.json5 is missing
    cell.sh(f"systemctl start {unit} || true")
    time.sleep(4)                                   # RestartSec=1: a restart would have come
    state = cell.show(unit, "ActiveState", "Result", "ExecMainStatus", "NRestarts")
    assert state["ExecMainStatus"] == "2" and state["ActiveState"] == "failed", state
    assert state["NRestarts"] == "0", state
    journal = cell.sh(f"journalctl -u {unit} --no-pager").stdout
    assert "configuration error" in journal and "no-such-profile.json5" in journal


def test_after_a_reboot_the_services_start_only_on_a_synchronised_clock(cell):
    """chrony-wait (enabled by the README) holds time-sync.target until chrony is synchronised;
    no time server answers until the test starts one, so the services must wait for it."""
    cell.poweroff()
    cell.boot()
    governor = UNITS["governor"]
    time.sleep(8)       # the boot gets as far as it can without a synchronised clock
    waiting = {name: cell.show(unit, "ActiveState")["ActiveState"] for name, unit in CLOCK_UNITS.items()}
    assert cell.show("chrony-wait.service", "ActiveState")["ActiveState"] == "activating", waiting
    assert all(s == "inactive" for s in waiting.values()), waiting
    cell.sh(f"printf {json.dumps(TIME_SERVER_CONF)} > /run/time-server.conf && "
            "systemd-run --unit=test-time-server /usr/sbin/chronyd -x -d -f /run/time-server.conf")
    server_start = int(cell.show("test-time-server.service", "ExecMainStartTimestampMonotonic")
                       ["ExecMainStartTimestampMonotonic"])
    for service, states in RUNNING_STATE.items():
        wait_health(cell, service, states, timeout_s=180)
    synced = int(cell.show("chrony-wait.service", "ActiveEnterTimestampMonotonic")["ActiveEnterTimestampMonotonic"])
    assert synced > server_start
    for name, unit in CLOCK_UNITS.items():
        started = int(cell.show(unit, "ExecMainStartTimestampMonotonic")["ExecMainStartTimestampMonotonic"])
        assert started > synced, (name, started, synced)
    assert int(cell.show(governor, "NRestarts")["NRestarts"]) == 0

"""Simulated hosts for the multi-host, fault and security tests: network namespaces on a bridge.

    topo = Topology(["router", "mocap", "compute", "robot"], impaired=["mocap"])
    topo.up()
    proc = topo.popen("compute", [venv_bin("cellguard-distance"), "-m", "client", ...])
    topo.link_down("mocap"); topo.link_up("mocap")
    topo.impair("mocap", delay_ms=100)              # tc netem, or the userspace one below
    topo.down()

Each host is a network namespace with one veth to a bridge in the root namespace (the cell's
switch); the bridge also has an address so the test process can join the cell network as an
observer. Addresses are 10.213.<n>.<i>/24, the bridge .254. Everything this module creates is
named with one prefix (``cgn`` + 4 hex digits), so leftovers of an interrupted run are found
and removed (``cleanup_leftovers``); processes still inside a leftover namespace were started
by these tests and are ended by their pid.

Impairment. ``tc qdisc ... netem`` is used when the kernel has sch_netem. When it does not
(this machine's kernel is built without it), an impaired link gets a userspace equivalent: the
host's veth is not put on the bridge directly; a small forwarder process (``python
tests/netns.py impair``) copies every Ethernet frame between it and a second veth pair that is
on the bridge, applying delay, jitter (uniform, like netem's default), loss and duplication,
each direction independently. Segmentation and checksum offloads are turned off (ethtool) on
the veths, so every frame copied is complete and within the MTU.

``MultiHostCell`` puts the whole loop on such hosts (zenohd on ``router``; mocap; joints,
distance, governor, recorder on ``compute``; gateway and emulator on ``robot``), each service
started as deploy/ says (client mode, its host's config), or all on one host (the benchmark's
reference).

Also here, as subcommands of ``python tests/netns.py``:
- ``emulator ARGS`` runs the controller emulator (same flags as cellguard-controller-emulator)
  and prints each state transition with its CLOCK_MONOTONIC stamp (``T <stamp_s> <from> <to>
  <reason> <detail>``), so a test can measure the time from a fault to the controller's stop
  exactly (CLOCK_MONOTONIC is shared by all namespaces);
- ``impair IF_A IF_B`` is the userspace link impairer;
- ``rogue ENDPOINT`` is the security tests' rogue client (forged commands, joints, actuation).
"""

from __future__ import annotations

import heapq
import json
import os
import random
import re
import secrets
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PREFIX = "cgn"
SUBNET_BASE = "10.213"
ZENOH_PORT = 7447


# ---------------------------------------------------------------------- availability

def _run(*argv: str, check: bool = True, timeout: float = 20, **kw) -> subprocess.CompletedProcess:
    proc = subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout, **kw)
    if check and proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({proc.returncode}): {proc.stderr.strip()}")
    return proc


SIOCGIFFLAGS, SIOCSIFFLAGS, IFF_UP = 0x8913, 0x8914, 0x1


def set_link_up(ifname: str, up: bool) -> None:
    """Set an interface of this network namespace up or down (SIOCSIFFLAGS, root)."""
    import fcntl
    import struct

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        name = ifname.encode()
        flags = struct.unpack("16sH14s", fcntl.ioctl(s, SIOCGIFFLAGS, struct.pack("16sH14s", name, 0, b"")))[1]
        flags = flags | IFF_UP if up else flags & ~IFF_UP
        fcntl.ioctl(s, SIOCSIFFLAGS, struct.pack("16sH14s", name, flags, b""))


_NETNS_REASON: str | None = None


def netns_unavailable() -> str:
    """Why network namespaces cannot be used here ('' when they can). Cached."""
    global _NETNS_REASON
    if _NETNS_REASON is not None:
        return _NETNS_REASON
    reason = ""
    if sys.platform != "linux":
        reason = "network namespaces need Linux"
    elif os.geteuid() != 0:
        reason = "network namespaces need root"
    elif not shutil.which("ip"):
        reason = "the ip command (iproute2) is missing: apt-get install iproute2"
    else:
        name = f"{PREFIX}probe{os.getpid() % 100000}"
        proc = _run("ip", "netns", "add", name, check=False)
        if proc.returncode != 0:
            reason = f"ip netns add failed: {proc.stderr.strip()}"
        else:
            _run("ip", "netns", "del", name, check=False)
    _NETNS_REASON = reason
    return reason


def zenohd_path() -> str | None:
    """A zenohd binary: on PATH or in ~/.cargo/bin (deploy/install_zenohd.sh puts it there)."""
    found = shutil.which("zenohd")
    if found:
        return found
    cargo_bin = Path(os.environ.get("CARGO_HOME", Path.home() / ".cargo")) / "bin" / "zenohd"
    return str(cargo_bin) if cargo_bin.exists() else None


def zenohd_unavailable() -> str:
    """Why zenohd cannot be used ('' when a binary of eclipse-zenoh's version is there)."""
    import importlib.metadata

    path = zenohd_path()
    want = importlib.metadata.version("eclipse-zenoh")
    if path is None:
        return f"zenohd not found (make setup builds zenohd {want} with cargo: deploy/install_zenohd.sh)"
    out = _run(path, "--version", check=False).stdout
    m = re.search(r"zenohd v(\d+\.\d+\.\d+)", out)
    if not m or m.group(1) != want:
        return f"{path} is zenohd {m.group(1) if m else '?'}, eclipse-zenoh is {want}"
    return ""


def kernel_netem() -> bool:
    """True if the kernel has sch_netem (tc qdisc add ... netem works)."""
    name = f"{PREFIX}nt{os.getpid() % 100000}"
    if _run("ip", "link", "add", name, "type", "dummy", check=False).returncode != 0:
        return False
    try:
        return _run("tc", "qdisc", "add", "dev", name, "root", "netem", "delay", "1ms", check=False).returncode == 0
    finally:
        _run("ip", "link", "del", name, check=False)


OWNERS = Path("/tmp/cellguard-netns")      # <topology prefix>.owner: the pid that made it


def _owner_alive(topology_prefix: str) -> bool:
    try:
        pid = int((OWNERS / f"{topology_prefix}.owner").read_text())
    except (OSError, ValueError):
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def cleanup_leftovers(prefix: str = PREFIX) -> list[str]:
    """Remove namespaces, links and forwarders left by an interrupted run; names removed.

    A topology whose owner (the process that made it) still runs is left alone: another test
    session may be using it at the same time."""
    removed = []
    out = _run("ip", "netns", "list", check=False).stdout
    for line in out.splitlines():
        ns = line.split()[0] if line.split() else ""
        if not ns.startswith(prefix) or _owner_alive(ns.split("-")[0]):
            continue
        pids = _run("ip", "netns", "pids", ns, check=False).stdout.split()
        for pid in pids:                    # started by these tests inside their namespace
            try:
                os.kill(int(pid), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
        _run("ip", "netns", "del", ns, check=False)
        removed.append(ns)
    links = _run("ip", "-o", "link", "show", check=False).stdout
    for m in re.finditer(r"^\d+: ([^:@]+)[:@]", links, re.M):
        name = m.group(1)
        if name.startswith(prefix) and not name.startswith(prefix + "probe") \
                and not _owner_alive(name[:len(prefix) + 4]):
            _run("ip", "link", "del", name, check=False)
            removed.append(name)
    return removed


# ---------------------------------------------------------------------- topology

# Frames copied by the userspace impairer must be complete: no segmentation offload (frames
# larger than the MTU) and no checksum offload (a checksum left for the NIC to fill in).
_OFFLOADS_OFF = ("tx", "off", "tso", "off", "gso", "off", "gro", "off")


@dataclass
class Host:
    name: str
    index: int
    ns: str
    address: str
    ns_if: str         # the host's interface (inside its namespace)
    root_if: str       # its veth peer in the root namespace
    port_if: str       # the bridge port of this host's link (root_if, or the forwarder's far veth)
    fwd_if: str = ""   # the forwarder's near veth (impaired links without kernel netem)
    impairer: subprocess.Popen | None = None


@dataclass
class Topology:
    """Hosts as network namespaces on one bridge; see the module docstring."""

    host_names: list[str]
    impaired: list[str] = field(default_factory=list)
    tag: str = field(default_factory=lambda: secrets.token_hex(2))

    def __post_init__(self):
        routes = _run("ip", "-4", "route", check=False).stdout
        for _ in range(50):     # a subnet no other live topology (or this host) routes
            if f"{SUBNET_BASE}.{int(self.tag, 16) % 250 + 1}.0/24" not in routes:
                break
            self.tag = secrets.token_hex(2)
        self.prefix = f"{PREFIX}{self.tag}"
        self.subnet = f"{SUBNET_BASE}.{int(self.tag, 16) % 250 + 1}"
        self.bridge = f"{self.prefix}br"
        self.observer_address = f"{self.subnet}.254"
        self.hosts: dict[str, Host] = {}
        self.procs: list[subprocess.Popen] = []
        self.netem = "none"
        for i, name in enumerate(self.host_names, start=1):
            self.hosts[name] = Host(name=name, index=i, ns=f"{self.prefix}-{name}", address=f"{self.subnet}.{i}",
                                    ns_if=f"{self.prefix}{i}n", root_if=f"{self.prefix}{i}h",
                                    port_if=f"{self.prefix}{i}h")

    # ---- life cycle ----
    def up(self) -> "Topology":
        try:
            self._up()
        except Exception:
            self.down()
            raise
        return self

    def _up(self) -> None:
        ip = lambda *a: _run("ip", *a)  # noqa: E731
        OWNERS.mkdir(parents=True, exist_ok=True)
        (OWNERS / f"{self.prefix}.owner").write_text(str(os.getpid()))
        ip("link", "add", self.bridge, "type", "bridge")
        ip("addr", "add", f"{self.observer_address}/24", "dev", self.bridge)
        ip("link", "set", self.bridge, "up")
        kernel = kernel_netem() if self.impaired else False
        self.netem = "tc" if kernel else ("userspace" if self.impaired else "none")
        if self.netem == "userspace" and not shutil.which("ethtool"):
            raise RuntimeError("userspace link impairment needs ethtool (apt-get install ethtool) "
                               "to turn segmentation offloads off")
        for h in self.hosts.values():
            ip("netns", "add", h.ns)
            self._ns_sysctl(h.ns, "net/ipv6/conf/all/disable_ipv6", "1")
            ip("link", "add", h.root_if, "type", "veth", "peer", "name", h.ns_if)
            ip("link", "set", h.ns_if, "netns", h.ns)
            ip("-n", h.ns, "addr", "add", f"{h.address}/24", "dev", h.ns_if)
            ip("-n", h.ns, "link", "set", "lo", "up")
            ip("-n", h.ns, "link", "set", h.ns_if, "up")
            if h.name in self.impaired and self.netem == "userspace":
                h.fwd_if, h.port_if = f"{self.prefix}{h.index}a", f"{self.prefix}{h.index}b"
                ip("link", "add", h.fwd_if, "type", "veth", "peer", "name", h.port_if)
                for dev in (h.root_if, h.fwd_if):
                    self._root_sysctl(f"net/ipv6/conf/{dev}/disable_ipv6", "1")
                    ip("link", "set", dev, "up")
            ip("link", "set", h.port_if, "master", self.bridge)
            self._root_sysctl(f"net/ipv6/conf/{h.port_if}/disable_ipv6", "1")
            ip("link", "set", h.port_if, "up")
            if h.root_if != h.port_if:
                ip("link", "set", h.root_if, "up")
        if self.netem == "userspace":
            for h in self.hosts.values():   # every veth a frame of an impaired link can cross
                _run("ip", "netns", "exec", h.ns, "ethtool", "-K", h.ns_if, *_OFFLOADS_OFF, check=False)
                for dev in {h.root_if, h.port_if, h.fwd_if} - {""}:
                    _run("ethtool", "-K", dev, *_OFFLOADS_OFF, check=False)
            for name in self.impaired:
                h = self.hosts[name]
                # SCHED_FIFO above the services: it stands in for the kernel's qdisc.
                chrt = ["chrt", "-f", "20"] if shutil.which("chrt") else []
                h.impairer = subprocess.Popen(
                    [*chrt, sys.executable, __file__, "impair", h.root_if, h.fwd_if, "--seed", str(h.index)],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, bufsize=1)
                line = h.impairer.stdout.readline()
                if not line.startswith("READY"):
                    raise RuntimeError(f"link impairer for {name} did not start: {line!r}")
        # Every host reaches every other one (a few pings over the bridge settle ARP).
        for h in self.hosts.values():
            self.wait_reachable(h.name, self.hosts[self.host_names[0]].address)

    def down(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                try:
                    proc.kill()
                except ProcessLookupError:
                    pass
        for proc in self.procs:
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                pass
        for h in self.hosts.values():
            if h.impairer is not None and h.impairer.poll() is None:
                h.impairer.kill()
                h.impairer.wait(5)
        for h in self.hosts.values():
            pids = _run("ip", "netns", "pids", h.ns, check=False).stdout.split()
            for pid in pids:    # anything still inside was started by this test
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            _run("ip", "netns", "del", h.ns, check=False)
            for dev in (h.root_if, h.fwd_if):
                if dev:
                    _run("ip", "link", "del", dev, check=False)
        _run("ip", "link", "del", self.bridge, check=False)
        (OWNERS / f"{self.prefix}.owner").unlink(missing_ok=True)

    def __enter__(self):
        return self.up()

    def __exit__(self, *exc):
        self.down()

    # ---- helpers ----
    def _ns_sysctl(self, ns: str, key: str, value: str) -> None:
        _run("ip", "netns", "exec", ns, "sh", "-c", f"echo {value} > /proc/sys/{key}", check=False)

    @staticmethod
    def _root_sysctl(key: str, value: str) -> None:
        try:
            Path("/proc/sys", key).write_text(value)
        except OSError:
            pass

    def address(self, host: str) -> str:
        return self.hosts[host].address

    def endpoint(self, host: str, port: int = ZENOH_PORT, proto: str = "tcp") -> str:
        return f"{proto}/{self.address(host)}:{port}"

    def command(self, host: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.hosts[host].ns, *argv]

    def popen(self, host: str, argv: list[str], **kw) -> subprocess.Popen:
        """Start a process on a host (``ip netns exec`` execs it: the pid is the program's)."""
        kw.setdefault("stdin", subprocess.DEVNULL)
        proc = subprocess.Popen(self.command(host, argv), **kw)
        self.procs.append(proc)
        return proc

    def wait_reachable(self, host: str, address: str, timeout_s: float = 10.0) -> None:
        """Until a TCP connect from ``host`` to ``address`` is answered (refused counts)."""
        code = ("import socket,sys,time\n"
                f"end=time.monotonic()+{timeout_s}\n"
                "while time.monotonic()<end:\n"
                "  s=socket.socket(); s.settimeout(0.5)\n"
                f"  try: s.connect(({address!r}, 9)); sys.exit(0)\n"
                "  except ConnectionRefusedError: sys.exit(0)\n"
                "  except OSError: time.sleep(0.1)\n"
                "  finally: s.close()\n"
                "sys.exit(1)\n")
        proc = _run(*self.command(host, [sys.executable, "-c", code]), check=False, timeout=timeout_s + 10)
        if proc.returncode != 0:
            raise RuntimeError(f"{address} unreachable from {host} within {timeout_s} s")

    # ---- faults ----
    def link_down(self, host: str) -> None:
        """Pull the host's cable: its bridge port goes down (one ioctl, so the fault happens
        when it is called, not after an ``ip`` process has started)."""
        set_link_up(self.hosts[host].port_if, False)

    def link_up(self, host: str) -> None:
        set_link_up(self.hosts[host].port_if, True)

    def impair(self, host: str, *, delay_ms: float = 0.0, jitter_ms: float = 0.0, loss: float = 0.0,
               duplicate: float = 0.0) -> None:
        """netem on the host's link, both directions; all zero clears it. loss/duplicate in [0, 1]."""
        h = self.hosts[host]
        if host not in self.impaired:
            raise ValueError(f"host {host!r} was not set up as impaired; impaired: {self.impaired}")
        clear = not (delay_ms or jitter_ms or loss or duplicate)
        if self.netem == "tc":
            for dev, ns in ((h.ns_if, h.ns), (h.root_if, None)):
                base = ["tc", "qdisc", "replace" if not clear else "del", "dev", dev, "root"]
                if not clear:
                    base += ["netem", "delay", f"{delay_ms}ms", f"{jitter_ms}ms", "loss", f"{loss * 100}%",
                             "duplicate", f"{duplicate * 100}%"]
                argv = base if ns is None else ["ip", "netns", "exec", ns, *base]
                _run(*argv, check=not clear)
            return
        h.impairer.stdin.write(f"set {delay_ms} {jitter_ms} {loss} {duplicate}\n")
        h.impairer.stdin.flush()
        line = h.impairer.stdout.readline()
        if not line.startswith("OK"):
            raise RuntimeError(f"link impairer for {host}: {line!r}")

    def clear_impairment(self, host: str) -> None:
        self.impair(host)


# ---------------------------------------------------------------------- stamped emulator

@dataclass(frozen=True)
class EmulatorTransition:
    stamp_s: float      # CLOCK_MONOTONIC
    from_state: str
    to_state: str
    reason: str
    detail: str


class StampedEmulator:
    """Reads a ``netns.py emulator`` process's stdout: its port and its stamped transitions."""

    def __init__(self, proc: subprocess.Popen, timeout_s: float = 20.0):
        self.proc = proc
        self.port = 0
        self.transitions: list[EmulatorTransition] = []
        self._cond = threading.Condition()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                raise RuntimeError(f"emulator exited before listening (code {proc.poll()})")
            if line.startswith("LISTENING "):
                self.port = int(line.split()[1])
                break
        else:
            raise RuntimeError("emulator did not report its port")
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in iter(self.proc.stdout.readline, ""):
            parts = line.rstrip("\n").split(" ", 5)
            if parts[0] == "T" and len(parts) >= 5:
                tr = EmulatorTransition(float(parts[1]), parts[2], parts[3], parts[4], parts[5] if len(parts) > 5 else "")
                with self._cond:
                    self.transitions.append(tr)
                    self._cond.notify_all()

    @property
    def state(self) -> str:
        with self._cond:
            return self.transitions[-1].to_state if self.transitions else "WAITING"

    def wait_for(self, predicate, *, after_s: float = 0.0, timeout_s: float = 10.0) -> EmulatorTransition | None:
        """The first transition stamped after ``after_s`` that satisfies ``predicate``, or None."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for tr in self.transitions:
                    if tr.stamp_s > after_s and predicate(tr):
                        return tr
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def wait_running(self, *, after_s: float = 0.0, timeout_s: float = 20.0) -> EmulatorTransition | None:
        """RUNNING now (and since after_s), or the next transition to RUNNING."""
        with self._cond:
            if self.transitions and self.transitions[-1].to_state == "RUNNING" and self.transitions[-1].stamp_s > after_s:
                return self.transitions[-1]
        return self.wait_for(lambda t: t.to_state == "RUNNING", after_s=after_s, timeout_s=timeout_s)

    def wait_stop(self, *, after_s: float, timeout_s: float = 5.0) -> EmulatorTransition | None:
        """The first stop (RUNNING -> STOPPED or WAITING) after ``after_s``."""
        return self.wait_for(lambda t: t.from_state == "RUNNING" and t.to_state != "RUNNING",
                             after_s=after_s, timeout_s=timeout_s)

    def stops_between(self, t0: float, t1: float) -> list[EmulatorTransition]:
        with self._cond:
            return [t for t in self.transitions if t0 < t.stamp_s <= t1 and t.from_state == "RUNNING"
                    and t.to_state != "RUNNING"]


def _emulator_main(argv: list[str]) -> int:
    """``netns.py emulator ARGS``: the controller emulator with stamped transitions on stdout."""
    import logging

    from cellguard_emulator.main import parse_config
    from cellguard_emulator.server import Emulator

    config = parse_config(argv)
    logging.basicConfig(level=config.log_level, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    done = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: done.set())
    emulator = Emulator(config.emulator)
    port = emulator.start()
    print(f"LISTENING {port}", flush=True)
    reported = 0

    def report():
        nonlocal reported
        trs = emulator.transitions()
        for tr in trs[reported:]:
            detail = (tr.detail or "-").replace("\n", " ")
            print(f"T {tr.stamp_s:.6f} {tr.from_state} {tr.to_state} {tr.reason or '-'} {detail}", flush=True)
        reported = len(trs)

    try:
        while not done.wait(0.005):
            report()
    finally:
        emulator.stop()
        report()
    return 0


# ---------------------------------------------------------------------- the cell on hosts

HOST_OF = {"mocap": "mocap", "joints": "compute", "distance": "compute", "governor": "compute",
           "recorder": "compute", "abb-gateway": "robot"}
HOST_CONFIG = {"mocap": "mocap-pc", "compute": "compute-pc", "robot": "robot-pc"}
# The loop's processes run SCHED_FIFO, as the deploy/systemd units run them: on a busy 2-core
# machine ordinary scheduling lets other work delay a stage past its 50 ms deadline.
RT_PRIORITY = 10
START_ORDER = ("recorder", "joints", "distance", "governor", "abb-gateway", "mocap")
FAR_CSV = "time_s,elbow_x,elbow_y,elbow_z,wrist_x,wrist_y,wrist_z,hand_x,hand_y,hand_z\n" + "".join(
    f"{i * 0.002:.3f},1.2,0.0,0.4,1.2,0.25,0.4,1.2,0.4,0.4\n" for i in range(500))


def venv_bin(name: str) -> str:
    return os.path.join(os.path.dirname(sys.executable), name)


class MultiHostCell:
    """The whole loop on simulated hosts: zenohd on ``router``, mocap on ``mocap``; joints,
    distance, governor, recorder on ``compute``; gateway and controller emulator on ``robot``.

    Services run with the deploy/ host configurations (client mode, explicit endpoint, no
    multicast scouting), the endpoint overridden with ``-e`` to the router's address here. The
    simulated person stands 1.2 m from the robot (a replayed CSV), so the robot runs at 100 %
    and every stop is a fault's. ``secure`` (a directory made by deploy/secure/make_certs.sh)
    switches to the secure profile: TLS endpoint, each service with its own certificate.
    """

    def __init__(self, out_dir, *, impaired=(), secure: str | None = None, extra_hosts=(),
                 router_config: str | None = None, mocap_args=(), recorder_rerun: bool = False,
                 rt_priority: int = RT_PRIORITY, single_host: bool = False):
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.secure = Path(secure) if secure else None
        # role -> namespace: four hosts, or (single_host, the reference) one host for everything.
        roles = ("router", "mocap", "compute", "robot")
        self.placement = {r: ("host" if single_host else r) for r in roles}
        hosts = list(dict.fromkeys(self.placement.values()))
        self.topo = Topology([*hosts, *extra_hosts], impaired=list(impaired))
        self.router_config = router_config or str(
            (self.secure / "zenohd.json5") if self.secure else REPO / "deploy" / "zenohd.json5")
        self.proto = "tls" if self.secure else "tcp"
        self.procs: dict[str, subprocess.Popen] = {}
        self.incarnation: dict[str, int] = {}
        self.csv = self.out / "far.csv"
        self.csv.write_text(FAR_CSV)
        self.mocap_args = list(mocap_args)
        self.recorder_rerun = recorder_rerun
        self.rt_priority = rt_priority if os.geteuid() == 0 else 0
        self.router: subprocess.Popen | None = None
        self.router_starts = 0
        self.emulator: StampedEmulator | None = None
        self.observer = None
        self.health = None

    @property
    def router_endpoint(self) -> str:
        # The deploy/ host configs' retry settings, which ride on the endpoint.
        return (self.topo.endpoint(self.placement["router"], proto=self.proto)
                + "#retry_period_init_ms=100;retry_period_max_ms=1000")

    # ---- start ----
    def start(self, services=START_ORDER) -> "MultiHostCell":
        try:
            self.topo.up()
            self.start_router()
            self.start_emulator()
            self.open_observer()
            for name in services:
                self.start_service(name)
        except Exception:
            self.close()
            raise
        return self

    def start_router(self) -> None:
        self.router_starts += 1
        log = open(self.out / f"zenohd.{self.router_starts}.log", "wb")
        self.router = self.topo.popen(self.placement["router"], [*self.chrt(), zenohd_path(), "-c", self.router_config],
                                      stdout=log, stderr=log,
                                      env={**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn")})
        self.wait_listening(self.placement["compute"], self.topo.address(self.placement["router"]), ZENOH_PORT)

    def wait_listening(self, host: str, address: str, port: int, timeout_s: float = 20.0) -> None:
        code = ("import socket,sys,time\n"
                f"end=time.monotonic()+{timeout_s}\n"
                "while time.monotonic()<end:\n"
                "  s=socket.socket(); s.settimeout(0.5)\n"
                f"  try: s.connect(({address!r}, {port})); sys.exit(0)\n"
                "  except OSError: time.sleep(0.05)\n"
                "  finally: s.close()\n"
                "sys.exit(1)\n")
        if _run(*self.topo.command(host, [sys.executable, "-c", code]), check=False,
                timeout=timeout_s + 10).returncode != 0:
            raise RuntimeError(f"nothing listens on {address}:{port} (seen from {host}) after {timeout_s} s")

    def start_emulator(self) -> None:
        log = open(self.out / "emulator.log", "wb")
        proc = self.topo.popen(self.placement["robot"], [*self.chrt(), sys.executable, str(Path(__file__).resolve()), "emulator",
                                         "--host", "127.0.0.1", "--port", "0"],
                               stdout=subprocess.PIPE, stderr=log, text=True)
        self.procs["emulator"] = proc
        self.emulator = StampedEmulator(proc)

    def open_observer(self) -> None:
        """The test's own Zenoh session: a client on the cell network (the bridge's address)."""
        import json5
        import zenoh

        from cellguard.runtime.bus import zenoh_config
        from cellguard.runtime.config import BusSettings
        from conftest import HealthWatch

        # As a service on the compute PC would be configured (same transport as the router).
        host_zenoh = json5.loads((REPO / "deploy" / "hosts" / "compute-pc.json5").read_text())["zenoh"]
        bus = BusSettings(mode="client", connect=(self.router_endpoint,), zenoh=host_zenoh,
                          zenoh_config_file=str(self.secure / "monitor.zenoh.json5") if self.secure else "")
        self.observer = zenoh.open(zenoh_config(bus))
        self.health = HealthWatch(self.observer)

    def chrt(self) -> list[str]:
        """SCHED_FIFO for a process without the --rt-priority flag (zenohd, the emulator)."""
        return ["chrt", "-f", str(self.rt_priority)] if self.rt_priority and shutil.which("chrt") else []

    def service_argv(self, name: str, *extra: str) -> list[str]:
        host = HOST_OF.get(name, name)
        script = f"cellguard-{name}" if not name.startswith("mocap") else "cellguard-mocap"
        argv = [venv_bin(script), "-m", "client", "-e", self.router_endpoint, "--no-multicast-scouting",
                "-c", str(REPO / "deploy" / ("secure/hosts" if self.secure else "hosts")
                          / f"{HOST_CONFIG.get(host, 'mocap-pc')}.json5")]
        if name == "abb-gateway":
            argv += ["--controller", f"tcp://127.0.0.1:{self.emulator.port}"]
        elif name.startswith("mocap"):
            argv += ["--source", "replay", "--csv", str(self.csv), *self.mocap_args]
        if self.rt_priority and name != "recorder":   # the loop, as deploy/systemd runs it
            argv += ["--rt-priority", str(self.rt_priority)]
        if name == "recorder":
            n = self.incarnation.get(name, 0) + 1
            argv += ["--out", str(self.out / f"recording.{n}"), "--rerun", "true" if self.recorder_rerun else "false"]
        return argv + list(extra)

    def service_env(self, name: str) -> dict:
        env = dict(os.environ)
        if self.secure:
            cert_name = "mocap" if name.startswith("mocap") else name
            env["ZENOH_CONFIG"] = str(self.secure / f"{cert_name}.zenoh.json5")
        return env

    def start_service(self, name: str, *extra: str, host: str | None = None) -> subprocess.Popen:
        n = self.incarnation.get(name, 0) + 1
        argv = self.service_argv(name, *extra)
        self.incarnation[name] = n
        log = open(self.out / f"{name}.{n}.log", "wb")
        role = HOST_OF.get(name, name)
        proc = self.topo.popen(host or self.placement.get(role, role), argv, stdout=log, stderr=log,
                               env=self.service_env(name))
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        n = self.incarnation.get(name, 1)
        path = self.out / (f"{name}.{n}.log" if name != "emulator" else "emulator.log")
        return path.read_text(errors="replace") if path.exists() else ""

    def recording(self, n: int | None = None) -> Path:
        return self.out / f"recording.{n or self.incarnation.get('recorder', 1)}" / "recording.mcap"

    def dead(self) -> dict[str, int]:
        """Processes of this cell that have exited, with their codes."""
        out = {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}
        if self.router is not None and self.router.poll() is not None:
            out["zenohd"] = self.router.returncode
        return out

    def wait_running(self, *, after_s: float = 0.0, timeout_s: float = 120.0) -> EmulatorTransition:
        """Until the robot runs (after ``after_s``); fails fast, with the log, if a process died."""
        deadline = time.monotonic() + timeout_s
        while True:
            tr = self.emulator.wait_running(after_s=after_s, timeout_s=min(0.5, max(0.0, deadline - time.monotonic())))
            if tr is not None:
                return tr
            dead = self.dead()
            if dead:
                name = next(iter(dead))
                raise RuntimeError(f"exited: {dead}; {name} log:\n{self.log(name)[-3000:]}")
            if time.monotonic() >= deadline:
                states = {n: (h.state, h.reason) for n, h in sorted(self.health.latest.items())} if self.health else {}
                raise RuntimeError(f"the robot did not run within {timeout_s} s; health: {states}")

    # ---- faults ----
    def send(self, name: str, sig: int) -> None:
        self.procs[name].send_signal(sig)

    def restart(self, name: str) -> None:
        proc = self.procs[name]
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        self.start_service(name)

    def kill_router(self, sig: int = signal.SIGKILL) -> None:
        self.router.send_signal(sig)
        self.router.wait(10)

    # ---- stop ----
    def stop_services(self, names=None) -> dict[str, int]:
        """SIGINT in the launcher's stop order (mocap first, recorder last); exit codes."""
        order = ["mocap", "abb-gateway", "governor", "distance", "joints", "recorder", "emulator"]
        names = [n for n in (names or list(self.procs)) if n in self.procs]
        names.sort(key=lambda n: order.index(n) if n in order else -1)
        codes = {}
        for name in names:
            proc = self.procs[name]
            if proc.poll() is None:
                proc.send_signal(signal.SIGCONT)
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            codes[name] = proc.returncode
        return codes

    def close(self) -> dict[str, int]:
        codes = {}
        try:
            codes = self.stop_services()
        finally:
            if self.observer is not None:
                try:
                    self.observer.close()
                except Exception:
                    pass
                self.observer = None
            if self.router is not None and self.router.poll() is None:
                self.router.send_signal(signal.SIGINT)
                try:
                    self.router.wait(5)
                except subprocess.TimeoutExpired:
                    self.router.kill()
            self.topo.down()
        return codes

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------- rogue client

ROGUE_MARK = 0x0BADC0DE          # in every forged message, so a test can recognise it downstream


def _rogue_main(argv: list[str]) -> int:
    """``netns.py rogue ENDPOINT [--zenoh-config FILE] [--seconds S]``: a client that forges
    what only the governor and the gateway may publish: speed commands that would pass every
    gateway check (governor's source id, fresh stamp, rising sequence, valid CRC-32, 100 %
    RUN), joint samples and actuation records. Prints ``CONNECT-FAILED <why>`` if the router
    will not have it, else ``PUBLISHED <n>``."""
    import argparse

    import zenoh

    from cellguard.runtime.messages import Stamper, seal_speed_command
    from cellguard.runtime.streams import encoding_for, key
    from cellguard.v1 import messages_pb2 as pb

    p = argparse.ArgumentParser(prog="netns.py rogue")
    p.add_argument("endpoint")
    p.add_argument("--zenoh-config", default="")
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--first-seq", type=int, default=10**12)
    args = p.parse_args(argv)
    conf = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else zenoh.Config()
    for path, value in (("mode", "client"), ("connect/endpoints", [args.endpoint]), ("connect/timeout_ms", 3000),
                        ("scouting/multicast/enabled", False), ("transport/unicast/lowlatency", False),
                        ("transport/unicast/qos/enabled", True)):
        conf.insert_json5(path, json.dumps(value))
    try:
        session = zenoh.open(conf)
    except Exception as exc:  # noqa: BLE001 - any refusal is the result
        print(f"CONNECT-FAILED {exc}".replace("\n", " "), flush=True)
        return 0
    pubs = {stream: session.declare_publisher(key("cell1", "irb120", stream),
                                              encoding=zenoh.Encoding(encoding_for(cls)))
            for stream, cls in (("speed_cmd", pb.SpeedCommand), ("joints/raw", pb.JointSample),
                                ("actuation", pb.Actuation))}
    gov, gw = Stamper("governor"), Stamper("abb-gateway")
    gov.seq = args.first_seq
    n = 0
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        cmd = pb.SpeedCommand(override_percent=100.0, mode=pb.SpeedCommand.RUN, distance_m=2.0,
                              human_stamp_ns=time.time_ns(), joints_stamp_ns=time.time_ns(), state="RUN",
                              reason=f"rogue {ROGUE_MARK:#x}")
        gov.stamp(cmd)
        seal_speed_command(cmd)
        pubs["speed_cmd"].put(cmd.SerializeToString())
        js = pb.JointSample(positions_rad=[0.0] * 6, controller_seq=ROGUE_MARK, received_ns=time.time_ns())
        gw.stamp(js)
        pubs["joints/raw"].put(js.SerializeToString())
        act = pb.Actuation(actuated_stamp_ns=time.time_ns(), override_percent=100.0, controller_seq=ROGUE_MARK,
                           reason=f"rogue {ROGUE_MARK:#x}")
        gw.stamp(act)
        pubs["actuation"].put(act.SerializeToString())
        n += 1
        time.sleep(0.005)
    print(f"PUBLISHED {n}", flush=True)
    session.close()
    return 0


# ---------------------------------------------------------------------- userspace netem

ETH_P_ALL = 0x0003
PACKET_OUTGOING = 4


class Impairer:
    """Copies Ethernet frames between two interfaces with netem-like delay, jitter, loss, duplication."""

    def __init__(self, if_a: str, if_b: str, *, seed: int = 0):
        self.socks = []
        for name in (if_a, if_b):
            s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            s.bind((name, ETH_P_ALL))   # the protocol in host byte order (Python applies htons)
            s.setblocking(False)
            self.socks.append(s)
        self.rng = random.Random(seed)
        self.delay_s = self.jitter_s = self.loss = self.duplicate = 0.0
        self.queue: list[tuple[float, int, int, bytes]] = []
        self.n = 0
        self.counts = {"forwarded": 0, "lost": 0, "duplicated": 0}

    def set(self, delay_ms: float, jitter_ms: float, loss: float, duplicate: float) -> None:
        self.delay_s, self.jitter_s = delay_ms / 1000.0, jitter_ms / 1000.0
        self.loss, self.duplicate = loss, duplicate

    def _schedule(self, out: int, frame: bytes, now: float) -> None:
        if self.loss and self.rng.random() < self.loss:
            self.counts["lost"] += 1
            return
        copies = 2 if self.duplicate and self.rng.random() < self.duplicate else 1
        if copies == 2:
            self.counts["duplicated"] += 1
        for _ in range(copies):
            d = self.delay_s + (self.rng.uniform(-self.jitter_s, self.jitter_s) if self.jitter_s else 0.0)
            if d <= 0 and not self.queue:
                self._send(out, frame)
                continue
            self.n += 1
            heapq.heappush(self.queue, (now + max(0.0, d), self.n, out, frame))

    def _send(self, out: int, frame: bytes) -> None:
        try:
            self.socks[out].send(frame)
            self.counts["forwarded"] += 1
        except OSError:     # interface down, buffer full: the frame is lost, as on a wire
            self.counts["lost"] += 1

    def run(self, control) -> None:
        fds = [*self.socks, control]
        while True:
            now = time.monotonic()
            while self.queue and self.queue[0][0] <= now:
                _, _, out, frame = heapq.heappop(self.queue)
                self._send(out, frame)
            timeout = max(0.0, self.queue[0][0] - now) if self.queue else 0.5
            readable, _, _ = select.select(fds, [], [], timeout)
            now = time.monotonic()
            for r in readable:
                if r is control:
                    line = control.readline()
                    if not line:
                        return
                    words = line.split()
                    if words and words[0] == "set" and len(words) == 5:
                        self.set(*(float(w) for w in words[1:]))
                        print("OK", json.dumps(self.counts), flush=True)
                    elif words and words[0] == "stats":
                        print("OK", json.dumps(self.counts), flush=True)
                    else:
                        print(f"ERROR {line.strip()!r}: set DELAY_MS JITTER_MS LOSS DUPLICATE | stats", flush=True)
                    continue
                src = 0 if r is self.socks[0] else 1
                for _ in range(64):
                    try:
                        frame, addr = r.recvfrom(65536)
                    except BlockingIOError:
                        break
                    if addr[2] == PACKET_OUTGOING:      # our own transmission, seen on the way out
                        continue
                    self._schedule(1 - src, frame, now)


def _impair_main(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="netns.py impair")
    p.add_argument("if_a")
    p.add_argument("if_b")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    imp = Impairer(args.if_a, args.if_b, seed=args.seed)
    print("READY", flush=True)
    imp.run(sys.stdin)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO / "services"))
    cmd, rest = (sys.argv[1], sys.argv[2:]) if len(sys.argv) > 1 else ("", [])
    if cmd == "emulator":
        sys.exit(_emulator_main(rest))
    if cmd == "impair":
        sys.exit(_impair_main(rest))
    if cmd == "rogue":
        sys.exit(_rogue_main(rest))
    print("usage: netns.py emulator [cellguard-controller-emulator flags] | impair IF_A IF_B [--seed N]"
          " | rogue ENDPOINT [--zenoh-config FILE]",
          file=sys.stderr)
    sys.exit(2)

"""Process tuning, the same for every service: stop signals, SCHED_FIFO, PM QoS, gc freezing.

What a process asks of the machine before and while it serves, apart from the bus:
``install_stop_handlers`` (SIGINT/SIGTERM request a stop, and the process leaves within a
deadline), ``apply_rt_priority`` (SCHED_FIFO), ``request_cpu_latency`` and ``PerCpuLatency``
(Linux PM QoS: how fast idle CPUs wake), ``freeze_startup_heap`` (no collection walks the
start-up objects), ``release_freed_heap`` (freed heap back to the system after a burst).
``cellguard.runtime.service.ServiceRuntime`` applies them; the command line
(``cellguard.runtime.config.parse_service_command_line``) installs the stop handlers first of all.
"""

from __future__ import annotations

import ctypes
import faulthandler
import functools
import gc
import logging
import os
import resource
import signal
import struct
import sys
import threading


# One stop request per process, set by SIGINT/SIGTERM. The handlers are installed as soon as
# the command line is parsed (``install_stop_handlers``), before the slow imports and model
# loading: a signal arriving then must not be lost (some libraries swallow KeyboardInterrupt
# in their optional imports) and must not leave a half-started service running.
STOP_REQUESTED = threading.Event()


# Whatever a service is doing when asked to stop, it leaves within this long: its outputs go
# stale, which every downstream stage treats as stop. A service that must finish files passes
# its own (bounded) deadline to ServiceRuntime (the recorder: cellguard_recorder.main).
STOP_DEADLINE_S = 5.0


def _on_stop_signal(signum, _frame, *, deadline_s: float = STOP_DEADLINE_S):
    first = not STOP_REQUESTED.is_set()
    STOP_REQUESTED.set()
    logging.getLogger("cellguard").info("signal %s: stopping", signal.Signals(signum).name)
    if first:
        timer = threading.Timer(deadline_s, _stop_deadline_passed, args=(deadline_s,))
        timer.daemon = True
        timer.start()


def _stop_deadline_passed(deadline_s: float) -> None:
    faulthandler.dump_traceback(file=sys.stderr)
    logging.getLogger("cellguard").error("still running %.1f s after the stop request (stacks above): exiting",
                                         deadline_s)
    logging.shutdown()
    os._exit(0)


def install_stop_handlers(deadline_s: float = STOP_DEADLINE_S) -> None:
    """SIGINT and SIGTERM request a stop; the process leaves at the latest ``deadline_s`` after
    the first one."""
    if threading.current_thread() is threading.main_thread():
        handler = functools.partial(_on_stop_signal, deadline_s=deadline_s)
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)


# Exit status for a configuration that cannot be had (as for a bad setting): systemd does not
# restart it (RestartPreventExitStatus=2), compose shows it.
CONFIG_ERROR_EXIT = 2


def apply_rt_priority(priority: int, log: logging.Logger) -> bool:
    """SCHED_FIFO at ``priority`` for every thread of this process: those it has already (a
    tracker library's reader, started before the runtime so that a bad body map is refused
    first) and those it starts later (they inherit it).

    Asked for and refused, the service does not start (exit 2): the latency bench/results/README.md reports
    was measured with SCHED_FIFO, and a loop silently running without it is not what was
    configured. It needs RLIMIT_RTPRIO >= priority (systemd ``LimitRTPRIO=``, compose
    ``ulimits: rtprio``) or CAP_SYS_NICE."""
    if priority <= 0:
        return False
    param = os.sched_param(priority)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, param)
        for tid in _thread_ids():
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            except ProcessLookupError:
                pass                           # the thread ended meanwhile
    except OSError as exc:
        soft, hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
        log.error("cannot run with SCHED_FIFO priority %d (%s; RLIMIT_RTPRIO %s/%s): not starting. "
                  "Allow it (systemd LimitRTPRIO=%d, compose ulimits rtprio %d, or CAP_SYS_NICE) or drop "
                  "--rt-priority", priority, exc, soft, hard, priority, priority)
        raise SystemExit(CONFIG_ERROR_EXIT) from None
    log.info("running with SCHED_FIFO priority %d", priority)
    return True


def _thread_ids() -> list[int]:
    """The kernel ids of this process's threads (Linux: /proc/self/task)."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return []


def freeze_startup_heap() -> int:
    """Collect once, then move every object alive now (modules, robot model, meshes, session)
    into the collector's permanent generation, so no later collection walks them; objects made
    per sample are collected as before. Measured in a cell (gc callbacks, 60 s at 500 Hz): a
    full collection took up to 56 ms in distance, 38 in joints and 17 in governor, holding the
    interpreter, so one coming due while the cell runs stalls that stage as long; with the
    freeze no collection in the loop's services took over 0.5 ms. Returns the objects frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def release_freed_heap() -> bool:
    """Give the heap that is free back to the system (glibc's ``malloc_trim(0)``: every arena,
    free pages inside them too). glibc keeps what a burst freed for reuse, so a process that once
    held a backlog stays larger. Measured in the recorder after a 250,000-sample backlog had
    drained and its queue was renewed: RSS 71 MB, 63 MB after the trim (1.3 ms). False where the
    C library has no malloc_trim (musl) or nothing could be released."""
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return bool(trim(0))


CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


def request_cpu_latency(latency_us: int, log: logging.Logger, device: str = CPU_LATENCY_DEVICE) -> int | None:
    """Hold a Linux PM QoS request: idle CPUs wake within ``latency_us`` (0 = stay out of
    deep idle states). The request lasts while the returned file descriptor stays open
    (for the life of the process); None when not requested or not possible."""
    if latency_us < 0:
        return None
    try:
        fd = os.open(device, os.O_WRONLY)
        os.write(fd, struct.pack("i", latency_us))
    except OSError as exc:
        log.warning("cannot request CPU latency %d us via %s (%s): none held", latency_us, device, exc)
        return None
    log.info("holding a CPU wake-up latency request of %d us (%s)", latency_us, device)
    return fd


# Per-CPU PM QoS (sysfs, root). Its own spelling: "0" is no constraint, "n/a" is 0 us (no idle
# state at all: the CPU polls).
CPU_RESUME_LATENCY_PATH = "/sys/devices/system/cpu/cpu{cpu}/power/pm_qos_resume_latency_us"


class PerCpuLatency:
    """While open, the listed CPUs wake within ``latency_us`` (0: they never enter an idle
    state, they poll); the other CPUs are left alone. Unlike ``request_cpu_latency`` this is a
    setting of the machine, not of a process: each CPU's old value is read on enter and written
    back on exit (a process killed by SIGKILL leaves it set).

    Why only some CPUs: on a VM whose host caps its CPU time, vCPUs that all poll when idle
    spend the whole cap, and the host then pauses the VM for ms at a time (on this 2-core VM
    the loop's samples over 5 ms rose about fivefold with every CPU polling); one polling CPU
    keeps most of the faster wake-ups. Figures: bench/results/README.md, the loop."""

    def __init__(self, cpus, latency_us: int, log: logging.Logger, path: str = CPU_RESUME_LATENCY_PATH):
        self.cpus = list(cpus)
        self.latency_us = int(latency_us)
        self.log = log
        self.path = path
        self.held: dict[int, str] = {}      # cpu -> the value it had before

    def _write(self, cpu: int, value: str) -> None:
        with open(self.path.format(cpu=cpu), "w") as fh:
            fh.write(value)

    def __enter__(self):
        value = "n/a" if self.latency_us == 0 else str(self.latency_us)
        for cpu in self.cpus:
            try:
                with open(self.path.format(cpu=cpu)) as fh:
                    old = fh.read().strip()
                self._write(cpu, value)
            except OSError as exc:
                self.log.warning("cannot set CPU %d's wake-up latency to %d us (%s): none set", cpu,
                                 self.latency_us, exc)
                self._restore()
                return self
            self.held[cpu] = old
        if self.held:
            self.log.info("CPUs %s wake within %d us while the cell runs", sorted(self.held), self.latency_us)
        return self

    def _restore(self) -> None:
        for cpu, old in self.held.items():
            try:
                self._write(cpu, old)
            except OSError as err:
                self.log.warning("cannot restore CPU %d's wake-up latency %r (%s)", cpu, old, err)
        self.held.clear()

    def __exit__(self, *exc):
        self._restore()
        return False

"""CPU wake-up latency for some CPUs only (``cellguard up --cpu-latency-cpus``): a sysfs
setting of the machine, so what matters is that it is set for the cell's lifetime, on those
CPUs only, and put back as it was."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from cellguard.tools.launcher import _cpu_list, up
from cellguard.runtime.process import CPU_RESUME_LATENCY_PATH, PerCpuLatency
from conftest import free_port, venv_bin

LOG = logging.getLogger("test")


def fake_sysfs(tmp_path, values: dict[int, str]) -> str:
    for cpu, value in values.items():
        (tmp_path / f"cpu{cpu}").write_text(value + "\n")
    return str(tmp_path / "cpu{cpu}")


def read(tmp_path, cpu: int) -> str:
    return (tmp_path / f"cpu{cpu}").read_text().strip()


def test_zero_is_written_in_sysfs_spelling_on_the_listed_cpus_and_put_back(tmp_path):
    path = fake_sysfs(tmp_path, {0: "0", 1: "0"})
    with PerCpuLatency([0], 0, LOG, path=path) as held:
        assert read(tmp_path, 0) == "n/a"          # sysfs: "n/a" = 0 us (no idle state); "0" = no constraint
        assert read(tmp_path, 1) == "0"            # other CPUs untouched
        assert held.held == {0: "0"}
    assert read(tmp_path, 0) == "0"


def test_a_number_is_written_as_is_and_the_old_value_whatever_it_was_comes_back(tmp_path):
    path = fake_sysfs(tmp_path, {0: "n/a", 1: "40"})
    with PerCpuLatency([0, 1], 25, LOG, path=path):
        assert (read(tmp_path, 0), read(tmp_path, 1)) == ("25", "25")
    assert (read(tmp_path, 0), read(tmp_path, 1)) == ("n/a", "40")


def test_a_cpu_that_cannot_be_set_leaves_every_cpu_as_it_was(tmp_path, caplog):
    path = fake_sysfs(tmp_path, {0: "0"})           # cpu1 has no file
    with caplog.at_level(logging.WARNING):
        with PerCpuLatency([0, 1], 0, LOG, path=path) as held:
            assert held.held == {}
            assert read(tmp_path, 0) == "0"
    assert "cannot set CPU 1's wake-up latency" in caplog.text


def test_cpu_list_accepts_cpus_available_here_only():
    import argparse

    first = min(os.sched_getaffinity(0))
    assert _cpu_list(f"{first}") == [first]
    for bad in ("x", "", "4096", "0,4096"):
        with pytest.raises(argparse.ArgumentTypeError):
            _cpu_list(bad)


def test_cpu_list_without_a_latency_is_refused():
    with pytest.raises(SystemExit) as exc:
        up(["--cpu-latency-cpus", "0"])
    assert exc.value.code == 2


REAL = Path(CPU_RESUME_LATENCY_PATH.format(cpu=0))


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0 or not os.access(REAL, os.W_OK), reason="needs root and a writable CPU 0 PM QoS file")
def test_cellguard_up_holds_it_while_running_and_restores_it_on_ctrl_c(tmp_path):
    before = REAL.read_text().strip()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([venv_bin("cellguard"), "up", "--out", str(tmp_path), "-l", endpoint, "--no-rerun",
                             "--cpu-latency-us", "0", "--cpu-latency-cpus", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (tmp_path / "mocap.log").exists():   # mocap starts last
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.2)
        time.sleep(2)
        during = REAL.read_text().strip()
        distance_pid = json.loads((tmp_path / "pids.json").read_text())["distance"]
        distance_argv = Path(f"/proc/{distance_pid}/cmdline").read_bytes().split(b"\0")
    finally:
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    assert during == "n/a"
    assert b"--cpu-latency-us" not in distance_argv      # no every-CPU request from the services
    assert REAL.read_text().strip() == before

"""A service whose start-up hangs (its Zenoh session or a declaration never returns) does
not stay behind silently: it logs where it hung and exits 1, so the launcher or systemd sees
a failed service."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time

# a service runtime with a 1 s start-up deadline
HEADER = textwrap.dedent("""
    import time
    from dataclasses import dataclass
    import cellguard.runtime.service as service
    from cellguard.runtime.config import BusSettings

    @dataclass
    class Settings:
        pass

    service.STARTUP_STACKS_AFTER_S = 0.5
    service.STARTUP_FORCE_AFTER_S = 1.0
""")


def test_hung_start_up_logs_the_stacks_and_exits_1():
    script = HEADER + textwrap.dedent("""

        def never_returns(bus):
            time.sleep(3600)

        service.open_session = never_returns
        with service.ServiceRuntime("probe-startup", BusSettings(), Settings()):
            print("not reached", flush=True)
    """)
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    elapsed = time.monotonic() - t0
    assert proc.returncode == 1, proc.stderr
    assert "not reached" not in proc.stdout
    assert "never_returns" in proc.stderr          # the stacks say where it hung
    assert "start-up hung for 1.0 s" in proc.stderr
    assert elapsed < 30


def test_normal_start_up_is_not_cut_short():
    script = HEADER + textwrap.dedent("""
        with service.ServiceRuntime("probe-startup", BusSettings(mode="peer", listen=("tcp/127.0.0.1:0",)), Settings(),
                                    install_signals=False):
            time.sleep(1.5)                          # past the start-up deadline: still running
            print("ran", flush=True)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "ran" in proc.stdout
    assert "start-up hung" not in proc.stderr


def test_start_up_objects_are_frozen_out_of_later_collections():
    """Everything alive when start-up ends (modules, models, session) goes to the collector's
    permanent generation: later full collections do not walk it (they took up to 56 ms in
    the loop's services)."""
    script = HEADER + textwrap.dedent("""
        import gc
        before = gc.get_freeze_count()
        with service.ServiceRuntime("probe-startup", BusSettings(mode="peer", listen=("tcp/127.0.0.1:0",)), Settings(),
                                    install_signals=False):
            print("frozen", before, gc.get_freeze_count(), flush=True)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    _, before, after = proc.stdout.split()
    # (before: 0 on Python 3.11, 375 on 3.12.1, where objects are frozen before the runtime
    # starts; what the runtime freezes is the difference)
    assert int(after) - int(before) > 10_000
    assert "start-up objects frozen out of garbage collection" in proc.stderr


def test_a_process_that_embeds_the_runtime_lives_on_after_a_normal_exit():
    """The exit watchdog guards only the close: once the runtime has closed in time, the
    process that embedded it goes on (it was cut short by os._exit 3.5 s later)."""
    script = HEADER + textwrap.dedent("""
        service.EXIT_FORCE_AFTER_S = 0.5
        with service.ServiceRuntime("probe-exit", BusSettings(mode="peer", listen=("tcp/127.0.0.1:0",)), Settings(),
                                    install_signals=False):
            pass
        time.sleep(1.5)                              # past the exit watchdog's deadline
        print("still here", flush=True)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "still here" in proc.stdout
    assert "hung" not in proc.stderr

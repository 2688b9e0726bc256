"""The governor as a process: a latched fault, ``cellguard reset`` refused while the fault is
present and accepted once it is gone; speed commands on the bus stop and resume."""

import subprocess
import threading
import time

import pytest

from cellguard.runtime.messages import Stamper
from cellguard.v1 import messages_pb2 as pb
from conftest import PREFIX, HealthWatch, Services, free_port, open_router, venv_bin

pytestmark = pytest.mark.slow


def reset(endpoint):
    return subprocess.run([venv_bin("cellguard"), "reset", "-m", "client", "-e", endpoint, "--timeout-s", "10"],
                          capture_output=True, text=True, timeout=60)


def test_latched_fault_and_operator_reset(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    services = Services(endpoint, tmp_path)
    health = HealthWatch(router)
    cmds = []
    sub = router.declare_subscriber(PREFIX + "speed_cmd", lambda s: cmds.append(pb.SpeedCommand.FromString(s.payload.to_bytes())))
    try:
        services.start("governor", "--restart-hold-s", "0.2", "--reset-quiet-s", "0.3")
        health.wait_for("governor", lambda h: h.state == "INIT", timeout_s=60)
        pub = router.declare_publisher(PREFIX + "separation", encoding="application/protobuf;cellguard.v1.Separation")
        st = Stamper("distance")
        feeding = threading.Event()
        feeding.set()
        replay = []

        def feed():
            while feeding.is_set():
                m = pb.Separation(valid=True, distance_m=0.5, trigger=pb.Separation.HUMAN)
                st.stamp(m)
                pub.put(m.SerializeToString())
                if len(replay) < 1:
                    replay.append(m.SerializeToString())
                time.sleep(0.005)

        th = threading.Thread(target=feed, daemon=True)
        th.start()
        health.wait_for("governor", lambda h: h.state == "RUN", timeout_s=30)
        assert reset(endpoint).returncode == 1            # nothing latched: refused
        # a replayed (old) separation: sequence fault, latched
        pub.put(replay[0])
        h = health.wait_for("governor", lambda h: h.state == "FAULT" and "latched" in h.reason, timeout_s=30)
        assert h.counters.get("fault_sequence", 0) >= 1
        time.sleep(0.3)
        assert cmds[-1].override_percent == 0.0 and cmds[-1].latched and cmds[-1].fault == "sequence"
        # inputs stop: the fault (missing input) is present, reset refused
        feeding.clear()
        th.join()
        time.sleep(0.3)
        r = reset(endpoint)
        assert r.returncode == 1 and "refused" in r.stdout, r.stdout + r.stderr
        # good inputs again, quiet for longer than reset_quiet_s: accepted, then back to RUN
        feeding.set()
        th = threading.Thread(target=feed, daemon=True)
        th.start()
        time.sleep(1.0)
        assert health.get("governor").state == "FAULT"
        r = reset(endpoint)
        assert r.returncode == 0 and "accepted" in r.stdout, r.stdout + r.stderr
        health.wait_for("governor", lambda h: h.state == "RUN", timeout_s=30)
        assert cmds[-1].override_percent > 0
        feeding.clear()
        th.join()
        assert health.get("governor").counters.get("resets_accepted") == 1
    finally:
        codes = services.stop_all()
        sub.undeclare()
        router.close()
    assert codes == {"governor": 0}, services.log("governor")

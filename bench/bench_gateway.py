"""abb-gateway: from a speed command arriving on Zenoh to its bytes written (issue target
<= 0.2 ms p99). The gateway runs as its own process against a TCP sink that speaks the wire
format; commands are published at 500 Hz; the gateway's own trace stamps give
receive (Zenoh callback) -> actuated (right after the write returned)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from cellguard.runtime.messages import Stamper, seal_speed_command
from cellguard.v1 import messages_pb2 as pb

TARGET_P99_MS = 0.2
PREFIX = "cellguard/@v1/cell1/irb120/"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _session(endpoint: str):
    from cellguard.runtime.bus import open_session
    from cellguard.runtime.config import BusSettings

    return open_session(BusSettings(mode="router", listen=(endpoint,)))


def measure(n: int, rt_priority: int, log_path: str, cpu_latency_us: int = -1) -> dict:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    sink = socket.socket()
    sink.bind(("127.0.0.1", 0))
    sink.listen(1)
    port = sink.getsockname()[1]
    session = _session(endpoint)
    acts = []
    session.declare_subscriber(PREFIX + "actuation", lambda s: acts.append(s.payload.to_bytes()))
    exe = os.path.join(os.path.dirname(sys.executable), "cellguard-abb-gateway")
    log = open(log_path, "wb")
    proc = subprocess.Popen([exe, "-m", "client", "-e", endpoint, "--controller", f"tcp://127.0.0.1:{port}",
                             "--rt-priority", str(rt_priority), "--cpu-latency-us", str(cpu_latency_us)],
                            stdout=log, stderr=log)
    conn, _ = sink.accept()
    stop = threading.Event()

    def drain():
        conn.settimeout(0.1)
        while not stop.is_set():
            try:
                if not conn.recv(65536):
                    return
            except socket.timeout:
                pass

    threading.Thread(target=drain, daemon=True).start()
    pub = session.declare_publisher(PREFIX + "speed_cmd", encoding="application/protobuf;cellguard.v1.SpeedCommand")
    time.sleep(1.5)
    st = Stamper("governor")
    t_next = time.monotonic()
    for i in range(n):
        c = pb.SpeedCommand(override_percent=50.0 + (i % 50), mode=pb.SpeedCommand.RUN, distance_m=0.2,
                            trigger=pb.Separation.HUMAN)
        st.stamp(c)
        c.human_stamp_ns = c.header.stamp_ns
        pub.put(seal_speed_command(c).SerializeToString())
        t_next += 0.002
        time.sleep(max(0.0, t_next - time.monotonic()))
    time.sleep(0.5)
    stop.set()
    proc.terminate()
    proc.wait(10)
    session.close()
    write_ms, hop_ms = [], []
    for raw in acts:
        a = pb.Actuation()
        a.ParseFromString(raw)
        if not a.fresh:
            continue
        g = next(t for t in a.trace if t.stage == "gateway")
        write_ms.append((a.actuated_stamp_ns - g.receive_ns) * 1e-6)
        hop_ms.append((a.actuated_stamp_ns - a.origin_stamp_ns) * 1e-6)
    w, h = np.array(write_ms), np.array(hop_ms)
    q = lambda v, p: float(np.percentile(v, p))
    return {"n": int(w.size), "commands": n,
            "arrival_to_written_ms": {"p50": q(w, 50), "p99": q(w, 99), "max": float(w.max())},
            "publish_to_written_ms": {"p50": q(h, 50), "p99": q(h, 99), "max": float(h.max())}}


def run(results_dir: str, *, n: int = int(os.environ.get("CELLGUARD_BENCH_GATEWAY_N", "10000"))) -> dict:
    os.makedirs(results_dir, exist_ok=True)
    out = {"target_p99_ms": TARGET_P99_MS, "rate_hz": 500}
    out["normal"] = measure(n, 0, os.path.join(results_dir, "gateway_normal.log"))
    out["rt_priority_10"] = measure(n, 10, os.path.join(results_dir, "gateway_rt.log"))
    # SCHED_FIFO plus a PM QoS request of 0 us: idle CPUs poll instead of sleeping, so the
    # gateway's code does not run cold after every 2 ms of idling.
    out["rt_priority_10_cpu_latency_0us"] = measure(n, 10, os.path.join(results_dir, "gateway_rt_qos.log"), 0)
    modes = ("normal", "rt_priority_10", "rt_priority_10_cpu_latency_0us")
    out["meets_target"] = {k: out[k]["arrival_to_written_ms"]["p99"] <= TARGET_P99_MS for k in modes}
    with open(os.path.join(results_dir, "gateway.json"), "w") as fh:
        json.dump(out, fh, indent=2)
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    run(os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))

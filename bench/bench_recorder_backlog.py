"""The recorder's memory after a backlog: RSS before a burst, at its peak, and once the queue
has drained, with the queue renewed after a backlog (``cellguard_recorder.sample_queue``) and
without, and with the old 20,000-sample batches.

A real recorder process (client of a real Zenoh router, ``--rerun false`` as in the soak)
records four HumanPose streams at 500 Hz; then one publisher sends as fast as it can for
``burst_s`` (faster than the recorder writes: a backlog, as when the recorder is starved for a
few seconds), then the 500 Hz traffic goes on while RSS is sampled. Each variant runs
``rounds`` times, interleaved; the file's count is checked against what was sent (nothing
lost, nothing twice). Output: ``bench/results/recorder_backlog.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

from bench.bench_loop import _free_port

RESULTS_DIR = Path(__file__).resolve().parent / "results"
PREFIX = "cellguard/@v1/cell1/irb120/"
STREAMS = 4
RATE_HZ = 500.0
SETTLE_S = 20.0          # steady traffic before the burst (the recorder's start-up heap settles)
AFTER_S = 30.0           # steady traffic after it, RSS sampled every 5 s

# What each variant changes in cellguard_recorder.main before it runs.
VARIANTS = {
    "renewed": {},
    "not_renewed": {"RENEW_AFTER_BACKLOG": 10 ** 12},
    "not_renewed_batch_20000": {"RENEW_AFTER_BACKLOG": 10 ** 12, "BATCH_MAX": 20_000},
}


def _rss_mb(pid: int) -> float:
    return psutil.Process(pid).memory_info().rss / (1 << 20)


def _recorder(endpoint: str, out: str, overrides: dict) -> subprocess.Popen:
    code = ("import sys, cellguard_recorder.main as m\n"
            + "".join(f"m.{k} = {v!r}\n" for k, v in overrides.items())
            + "sys.exit(m.main(sys.argv[1:]))")
    return subprocess.Popen([sys.executable, "-c", code, "-m", "client", "-e", endpoint, "--out", out,
                             "--rerun", "false"], stdout=subprocess.DEVNULL, stderr=open(Path(out) / "rec.log", "wb"))


def one_run(overrides: dict, burst_s: float) -> dict:
    import zenoh

    from cellguard.runtime.bus import open_session
    from cellguard.runtime.config import BusSettings
    from cellguard.runtime.messages import Stamper
    from cellguard.tools.report import recording_summary
    from cellguard.v1 import messages_pb2 as pb

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with tempfile.TemporaryDirectory(prefix="bench-backlog-") as out, \
            open_session(BusSettings(mode="router", listen=(endpoint,))) as router:
        rec = _recorder(endpoint, out, overrides)
        pub = router.declare_publisher(PREFIX + "human", congestion_control=zenoh.CongestionControl.BLOCK)
        st = Stamper("bench")
        seg = pb.Segment(name="forearm", a=pb.Vec3(x=0.5, z=0.3), b=pb.Vec3(x=0.7, z=0.3), radius_m=0.05)
        pose = pb.HumanPose(person_id="p", segments=[seg] * 4)
        sent = 0

        def steady(seconds: float, every_s: float = 0.0) -> list[float]:
            nonlocal sent
            rss, t_end, next_put = [], time.monotonic() + seconds, time.monotonic()
            next_rss = time.monotonic() + every_s if every_s else float("inf")
            while time.monotonic() < t_end:
                for _ in range(STREAMS):
                    pub.put(st.stamp(pose).SerializeToString())
                    sent += 1
                next_put += 1.0 / RATE_HZ
                if time.monotonic() >= next_rss:
                    rss.append(round(_rss_mb(rec.pid), 1))
                    next_rss += every_s
                time.sleep(max(0.0, next_put - time.monotonic()))
            return rss

        time.sleep(6.0)                       # the recorder is up and subscribed
        steady(SETTLE_S)
        before = _rss_mb(rec.pid)
        peak, burst, t_end = before, 0, time.monotonic() + burst_s
        while time.monotonic() < t_end:
            pub.put(st.stamp(pose).SerializeToString())
            sent += 1
            burst += 1
            if burst % 10_000 == 0:
                peak = max(peak, _rss_mb(rec.pid))
        after = steady(AFTER_S, every_s=5.0)
        pub.undeclare()
        rec.send_signal(signal.SIGINT)
        code = rec.wait(60)
        recorded = recording_summary(os.path.join(out, "recording.mcap"))["counts"].get(PREFIX + "human", 0)
    return {"exit_code": code, "burst_samples": burst, "rss_mb_before": round(before, 1), "rss_mb_peak": round(peak, 1),
            "rss_mb_after": after, "growth_after": round(after[-1] / before, 3),
            "sent": sent, "recorded": recorded, "exact": recorded == sent}


def run(out_dir: str | Path = RESULTS_DIR, *, rounds: int = 3, burst_s: float = 4.0) -> dict:
    runs: dict[str, list] = {name: [] for name in VARIANTS}
    for _ in range(rounds):
        for name, overrides in VARIANTS.items():
            r = one_run(overrides, burst_s)
            runs[name].append(r)
            print(f"{name}: {r['burst_samples']} in the burst, RSS {r['rss_mb_before']} -> peak {r['rss_mb_peak']}"
                  f" -> {r['rss_mb_after'][-1]} MB; {r['recorded']} of {r['sent']} recorded", flush=True)
    summary = {name: {"growth_after_median": float(np.median([r["growth_after"] for r in rs])),
                      "rss_mb_added_median": float(np.median([r["rss_mb_after"][-1] - r["rss_mb_before"] for r in rs])),
                      "burst_samples_median": int(np.median([r["burst_samples"] for r in rs])),
                      "every_sample_recorded": all(r["exact"] for r in rs)}
               for name, rs in runs.items()}
    report = {"date": time.strftime("%Y-%m-%d"), "rounds": rounds, "burst_s": burst_s, "streams": STREAMS,
              "rate_hz": RATE_HZ, "machine": {"cpus": os.cpu_count(), "note": "2 shared cores, noisy"},
              "variants": {name: overrides for name, overrides in VARIANTS.items()},
              "summary": summary, "runs": runs}
    path = Path(out_dir) / "recorder_backlog.json"
    path.write_text(json.dumps(report, indent=2) + "\n")
    return {"summary": summary, "file": path.name}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--burst-s", type=float, default=4.0)
    args = ap.parse_args(argv)
    print(json.dumps(run(rounds=args.rounds, burst_s=args.burst_s)["summary"], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

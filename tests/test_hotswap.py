"""Hot-swappable sensors: liveliness tokens, live-source tracking, conservative fusion.

Three tiers: the fusion rules with no bus; liveliness on loopback sessions; the whole loop as
processes on loopback (a Zenoh router in the test, the controller emulator with stamped
transitions) where a second mocap joins, replaces the first while the robot keeps moving, and
losing the last source stops the robot. The same scenario across simulated hosts is in
tests/test_multihost.py.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cellguard.runtime.bus import zenoh_config
from cellguard.runtime.config import BusSettings
from cellguard.runtime.liveliness import LivelinessKeyError, LiveSet, declare_token, source_of, token_key
from cellguard.runtime.messages import Stamper, set_vec3
from cellguard.v1 import messages_pb2 as pb
from cellguard_distance.main import DistanceSettings, SeparationComputer
from cellguard_distance.sources import HumanSources
from conftest import HealthWatch, free_port, venv_bin
from netns import StampedEmulator

HERE = Path(__file__).resolve().parent
MS = 1_000_000


def pose(source: str, seq: int, stamp_ns: int, *, x: float = 1.0) -> pb.HumanPose:
    """An arm at x metres in front of the robot (forearm along +y, hand beyond)."""
    msg = pb.HumanPose(person_id="person1")
    for name, a, b, r in (("forearm", (x, 0.0, 0.4), (x, 0.25, 0.4), 0.05),
                          ("hand", (x, 0.25, 0.4), (x, 0.4, 0.4), 0.065)):
        seg = msg.segments.add(name=name, radius_m=r, shape=pb.Segment.CAPSULE)
        set_vec3(seg.a, a)
        set_vec3(seg.b, b)
    msg.header.source_id, msg.header.seq, msg.header.stamp_ns = source, seq, stamp_ns
    return msg


# ---------------------------------------------------------------- fusion rules, no bus

def test_single_unannounced_source_passes_through_unchanged():
    s = HumanSources(age_limit_s=0.05)
    p = pose("mocap/sim", 1, 1000 * MS)
    s.add_pose(p, 1000 * MS)
    fused, why = s.fused(1001 * MS)
    assert fused is p and why == ""
    # Stale and alone: still used, so its age makes the separation invalid (as before).
    fused, _ = s.fused(1200 * MS)
    assert fused is p


def test_two_sources_fuse_to_union_with_oldest_stamp():
    s = HumanSources(age_limit_s=0.05)
    s.set_alive("mocap/a", True)
    s.set_alive("mocap/b", True)
    s.add_pose(pose("mocap/a", 5, 1000 * MS, x=1.0), 1000 * MS)
    s.add_pose(pose("mocap/b", 9, 1004 * MS, x=0.7), 1004 * MS)
    fused, why = s.fused(1005 * MS)
    assert why == ""
    assert len(fused.segments) == 4
    assert fused.header.stamp_ns == 1000 * MS and fused.header.source_id == "mocap/a"


def test_joining_source_without_data_does_not_stop_but_a_silent_live_one_does():
    s = HumanSources(age_limit_s=0.05)
    s.set_alive("mocap/a", True)
    s.add_pose(pose("mocap/a", 1, 1000 * MS), 1000 * MS)
    s.set_alive("mocap/b", True)                 # joined, nothing published yet
    fused, _ = s.fused(1001 * MS)
    assert fused.header.source_id == "mocap/a" and len(fused.segments) == 2
    s.add_pose(pose("mocap/b", 1, 1002 * MS), 1002 * MS)
    s.add_pose(pose("mocap/a", 2, 1100 * MS), 1100 * MS)
    fused, _ = s.fused(1100 * MS)                # b is alive but silent for 98 ms
    assert fused.header.stamp_ns == 1002 * MS, "the stale live source sets the age: stop"


def test_token_gone_drops_source_at_once_and_last_one_gone_gives_reason():
    s = HumanSources(age_limit_s=0.05)
    for src in ("mocap/a", "mocap/b"):
        s.set_alive(src, True)
        s.add_pose(pose(src, 1, 1000 * MS), 1000 * MS)
    assert s.set_alive("mocap/a", False)
    fused, _ = s.fused(1001 * MS)
    assert fused.header.source_id == "mocap/b"
    assert s.set_alive("mocap/b", False)
    fused, why = s.fused(1001 * MS)
    assert fused is None and "no live human source" in why and "mocap/b" in why
    assert not s.set_alive("mocap/b", False), "a second delete changes nothing"
    s.set_alive("mocap/c", True)
    fused, why = s.fused(1002 * MS)
    assert fused is None and "have not published yet" in why


def test_stale_unannounced_source_fades_out_when_another_covers():
    s = HumanSources(age_limit_s=0.05)
    s.add_pose(pose("replay", 1, 1000 * MS), 1000 * MS)
    s.set_alive("mocap/a", True)
    s.add_pose(pose("mocap/a", 1, 1200 * MS), 1200 * MS)
    fused, _ = s.fused(1200 * MS)
    assert fused.header.source_id == "mocap/a" and "replay" not in s.entries


@pytest.fixture(scope="module")
def computer():
    from cellguard.core.robot_model import load_robot_model
    from cellguard.core.workspace import Workspace

    c = SeparationComputer(Workspace(load_robot_model()), DistanceSettings())
    _separation(c, pose("warm-up", 1, time.time_ns()))   # compile the kernels: later calls are fast
    return c


def _separation(computer, human):
    state = pb.RobotState(positions_rad=[0.0] * 6, joints_stamp_ns=time.time_ns())
    Stamper("joints").stamp(state)
    computer.set_robot(state)
    computer.set_human(human)
    return computer.compute(pb.Separation.HUMAN, time.time_ns())


def test_fusion_is_conservative_min_of_the_sources(computer):
    now = time.time_ns()
    far, near = pose("mocap/a", 1, now, x=1.0), pose("mocap/b", 1, now, x=0.8)
    d_far = _separation(computer, far).distance_m
    d_near = _separation(computer, near).distance_m
    assert d_near < d_far
    s = HumanSources(age_limit_s=0.05)
    for src, p in (("mocap/a", far), ("mocap/b", near)):
        s.set_alive(src, True)
        s.add_pose(p, now)
    fused, _ = s.fused(now)
    sep = _separation(computer, fused)
    assert sep.valid and sep.distance_m == pytest.approx(min(d_far, d_near), abs=1e-9)


def test_liveliness_keys_are_checked():
    assert token_key("cell1", "irb120", "mocap", "mocap/left") == "cellguard/@v1/cell1/irb120/alive/mocap/mocap/left"
    assert source_of("cellguard/@v1/cell1/irb120/alive/mocap", "cellguard/@v1/cell1/irb120/alive/mocap/x/y") == "x/y"
    for bad in ("", "a//b", "/a", "a/", "a*", "a b", "$x"):
        with pytest.raises(LivelinessKeyError):
            token_key("cell1", "irb120", "mocap", bad)


# ---------------------------------------------------------------- liveliness on loopback

def _client(endpoint):
    import zenoh

    return zenoh.open(zenoh_config(BusSettings(mode="client", connect=(endpoint,))))


def services_like_router(endpoint):
    """A router in this process with the services' own transport defaults (both ends of a
    link must agree on the transport)."""
    import zenoh

    return zenoh.open(zenoh_config(BusSettings(mode="router", listen=(endpoint,))))


def _until(predicate, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_live_set_sees_tokens_before_and_after_and_their_end():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = BusSettings()
    with services_like_router(endpoint):
        early = _client(endpoint)
        early_token = declare_token(early, bus, "mocap", "mocap/early")
        watcher = _client(endpoint)
        live = LiveSet(watcher, bus, "mocap")
        assert _until(lambda: live.alive() == {"mocap/early"}), "history: a token declared before"
        late = _client(endpoint)
        late_token = declare_token(late, bus, "mocap", "mocap/late")  # noqa: F841 (dropping it undeclares it)
        assert _until(lambda: live.alive() == {"mocap/early", "mocap/late"})
        early_token.undeclare()
        assert _until(lambda: live.alive() == {"mocap/late"}), "an undeclared token"
        late.close()
        assert _until(lambda: live.alive() == set()), "a closed session takes its token"
        events = [(e.source_id, e.alive) for e in live.take_events()]
        assert events == [("mocap/early", True), ("mocap/late", True), ("mocap/early", False), ("mocap/late", False)]
        live.close()
        for s in (early, watcher):
            s.close()


# ---------------------------------------------------------------- the loop as processes

FAR_CSV = "time_s,elbow_x,elbow_y,elbow_z,wrist_x,wrist_y,wrist_z,hand_x,hand_y,hand_z\n" + "".join(
    f"{i * 0.002:.3f},{x:.3f},0.0,0.4,{x:.3f},0.25,0.4,{x:.3f},0.4,0.4\n" for i, x in enumerate(np.full(500, 1.2)))


class LoopbackCell:
    """The loop on loopback: router in the test, each service a process, stamped emulator."""

    def __init__(self, tmp_path):
        self.tmp = tmp_path
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.router = services_like_router(self.endpoint)
        self.health = HealthWatch(self.router)
        self.procs: dict[str, subprocess.Popen] = {}
        self.csv = tmp_path / "far.csv"
        self.csv.write_text(FAR_CSV)
        emu = subprocess.Popen([sys.executable, str(HERE / "netns.py"), "emulator", "--port", "0"],
                               stdout=subprocess.PIPE, stderr=open(tmp_path / "emulator.log", "wb"), text=True)
        self.procs["emulator"] = emu
        self.emulator = StampedEmulator(emu)

    def start(self, name, script, *args):
        log = open(self.tmp / f"{name}.log", "wb")
        self.procs[name] = subprocess.Popen([venv_bin(f"cellguard-{script}"), "-m", "client", "-e", self.endpoint, *args],
                                            stdout=log, stderr=log, stdin=subprocess.DEVNULL)
        return self.procs[name]

    def start_mocap(self, name, source_id):
        return self.start(name, "mocap", "--source", "replay", "--csv", str(self.csv), "--source-id", source_id)

    def log(self, name):
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def close(self):
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in self.procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.router.close()


@pytest.mark.slow
def test_second_mocap_joins_then_replaces_first_while_robot_moves_and_last_loss_stops(tmp_path):
    cell = LoopbackCell(tmp_path)
    try:
        cell.start("joints", "joints")
        cell.start("distance", "distance")
        cell.start("governor", "governor")
        cell.start("abb-gateway", "abb-gateway", "--controller", f"tcp://127.0.0.1:{cell.emulator.port}")
        cell.start_mocap("mocap-a", "mocap/a")
        assert cell.emulator.wait_running(timeout_s=60), f"loop never ran:\n{cell.log('distance')[-2000:]}"
        time.sleep(1.0)
        t_join = time.monotonic()
        cell.start_mocap("mocap-b", "mocap/b")
        cell.health.wait_for("distance", lambda h: h.counters.get("live_sources", 0) == 2, timeout_s=30)
        time.sleep(1.0)
        # The first source leaves (SIGINT: its token goes with its session): b carries on.
        cell.procs["mocap-a"].send_signal(signal.SIGINT)
        assert cell.procs["mocap-a"].wait(15) == 0
        cell.health.wait_for("distance", lambda h: h.counters.get("live_sources", 0) == 1
                             and h.counters.get("source_leaves", 0) >= 1)
        time.sleep(1.0)
        t_replaced = time.monotonic()
        stops = cell.emulator.stops_between(t_join, t_replaced)
        assert not stops, f"the robot stopped during the join or the replacement: {stops}"
        assert "mocap/b joined" in cell.log("distance") and "mocap/a left" in cell.log("distance")
        # The last source dies: the token goes when its connection closes, the robot stops.
        t_kill = time.monotonic()
        cell.procs["mocap-b"].send_signal(signal.SIGKILL)
        stop = cell.emulator.wait_stop(after_s=t_kill, timeout_s=5)
        assert stop is not None, "losing the last source did not stop the robot"
        stop_ms = (stop.stamp_s - t_kill) * 1000
        # Bound: the 50 ms human age limit plus one 10 ms detection period (the token usually
        # goes first, within a few ms); 90 ms of margin for a busy 2-core machine.
        assert stop_ms < 150, f"stop {stop_ms:.1f} ms after the last source was lost"
        h = cell.health.wait_for("distance", lambda h: h.state == "INVALID")
        assert "no live human source" in h.reason or "old" in h.reason, h.reason
        # A source that comes back resumes the loop by itself.
        cell.start_mocap("mocap-c", "mocap/c")
        assert cell.emulator.wait_running(after_s=stop.stamp_s, timeout_s=60), "no resume after a source came back"
    finally:
        cell.close()
    for name in ("joints", "distance", "governor", "abb-gateway"):
        assert cell.procs[name].returncode == 0, f"{name}: {cell.log(name)[-1500:]}"

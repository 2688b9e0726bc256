"""``cellguard replay``: restamping (pure), and re-running distance and governor on a real
recording with the same and with new parameters (whole processes)."""

import json
import subprocess

import pytest

from cellguard.tools.replay import REPLAY_STAGE, restamp
from cellguard.v1 import messages_pb2 as pb
from conftest import free_port, venv_bin


def test_restamp_keeps_the_recorded_stamp_in_the_trace():
    msg = pb.HumanPose()
    msg.header.seq, msg.header.stamp_ns, msg.header.source_id = 77, 1_000_000_000, "mocap/sim"
    msg.trace.add(stage="mocap", receive_ns=1_000_000_000, publish_ns=1_000_050_000)
    restamp("human", msg, offset_ns=None, seq=1)
    assert msg.header.seq == 1 and msg.header.source_id == "mocap/sim"
    shift = msg.header.stamp_ns - 1_000_000_000
    assert shift > 0
    assert msg.trace[0].receive_ns == 1_000_000_000 + shift and msg.trace[0].publish_ns == 1_000_050_000 + shift
    assert msg.trace[-1].stage == REPLAY_STAGE and msg.trace[-1].receive_ns == 1_000_000_000
    js = pb.JointSample(controller_seq=5, received_ns=3)
    js.header.stamp_ns = 3
    restamp("joints/raw", js, offset_ns=None, seq=9, controller_seq_offset=100)
    assert js.controller_seq == 105 and js.received_ns == js.header.stamp_ns > 3


def test_replay_refuses_bad_arguments(tmp_path):
    from cellguard.tools.replay import main

    assert main([str(tmp_path / "missing.mcap")]) == 2


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("orig")
    proc = subprocess.run([venv_bin("cellguard"), "up", "--duration", "5", "--out", str(out), "--no-rerun",
                           "-l", f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return out / "recording.mcap"


def replay(recording, out, *extra):
    proc = subprocess.run([venv_bin("cellguard"), "replay", str(recording), "--out", str(out), "--speed", "1",
                           "-l", f"tcp/127.0.0.1:{free_port()}", *extra], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads((out / "compare.json").read_text()), proc.stdout


@pytest.fixture(scope="module")
def same(recording, tmp_path_factory):
    return replay(recording, tmp_path_factory.mktemp("same"))


@pytest.mark.slow
def test_replay_with_the_same_parameters_reproduces_the_separations(recording, same):
    c, stdout = same
    assert "re-run vs recording" in stdout
    sep, cmd = c["separation_m"], c["override_percent"]
    assert c["republished"]["human"] > 1000 and c["republished"]["joints/raw"] > 200
    assert sep["matched"] > 500 and cmd["matched"] > 300
    # Same inputs, same geometry: equal where the newest robot state paired with a human
    # sample is the same one, and always close. (The governor's ramps and restart hold
    # depend on time, so its states agree less exactly.)
    assert sep["difference"]["mean_abs"] < 0.005
    assert sep["difference"]["equal_fraction"] > 0.5
    assert c["governor_state"]["agreement"] > 0.5


@pytest.mark.slow
def test_replay_with_a_larger_stop_distance_stops_more(recording, same, tmp_path):
    cfg = tmp_path / "params.json5"
    cfg.write_text("{ governor: { d_stop_m: 0.2, d_slow_m: 0.35 } }")
    c, _ = replay(recording, tmp_path / "wide", "-c", str(cfg))
    base = same[0]["override_percent"]
    cmd = c["override_percent"]
    assert cmd["matched"] > 300
    # Against the re-run with the same parameters (same inputs, same replay start), not against
    # the recording: a live run stops now and then for its own reasons (a joint sample 55 ms old
    # at start-up, then a 0.5 s restart hold) that a re-run does not repeat, so the recording can
    # be the slower of the two even under a wider stop distance.
    assert cmd["rerun_stop_fraction"] > base["rerun_stop_fraction"]
    assert cmd["rerun_mean"] < base["rerun_mean"]              # new parameters: slower on average

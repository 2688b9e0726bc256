"""Closed-loop safety scenarios: motion scripts, suites, planning, truth evaluation, the loop.

Pure logic first (no bus), then the evaluation of a synthetic recording whose outcome is known
by construction, then one short scenario through the whole loop (``cellguard scenarios run``
with the CI suite: every service its own process). No timing is asserted anywhere.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from cellguard_mocap.motion import ArmScript, ScriptError
from cellguard.tools.scenarios.plan import PARTS, Program, distances, meeting_phase, plan_approach
from cellguard.tools.scenarios.runner import ProgramClock, law_available, prepare
from cellguard.tools.scenarios.suite import CI_SUITE, DEFAULT_SUITE, SuiteError, load_suite
from cellguard_mocap.motion import DEFAULT_ARM
from conftest import venv_bin
from cellguard_governor.settings import GovernorSettings

REPO = Path(__file__).resolve().parents[1]


def line_script(v=1.6, length=0.8, hold=0.5, a=8.0):
    return ArmScript.from_dict({
        "start_m": [1.2, 0.0, 0.4], "reach_dir": [-1, 0, 0],
        "moves": [{"label": "approach", "to_m": [1.2 - length, 0.0, 0.4], "speed_mps": v, "accel_mps2": a},
                  {"label": "hold", "hold_s": hold},
                  {"label": "withdraw", "to_m": [1.2, 0.0, 0.4], "speed_mps": 1.0}]})


# ------------------------------------------------------------------ motion scripts

def test_trapezoid_reaches_the_hand_speed_and_ends_at_rest_on_target():
    s = line_script(v=1.6, length=0.8, a=8.0)
    t0, t1 = s.events()["approach"]
    assert t0 == 0.0
    # 0.2 s up, 0.3 s at 1.6 m/s, 0.2 s down
    assert t1 == pytest.approx(0.2 + (0.8 - 0.32) / 1.6 + 0.2)
    assert s.hand_speed_at(t1 / 2) == pytest.approx(1.6, rel=1e-3)
    assert s.hand_speed_at(0.05) == pytest.approx(8.0 * 0.05, rel=1e-2)
    np.testing.assert_allclose(s.hand_tip_at(t1), [0.4, 0.0, 0.4], atol=1e-9)
    np.testing.assert_allclose(s.hand_tip_at(t1 + 0.3), [0.4, 0.0, 0.4], atol=1e-9)   # holding
    np.testing.assert_allclose(s.hand_tip_at(-5.0), [1.2, 0.0, 0.4])                  # before the start
    np.testing.assert_allclose(s.hand_tip_at(1e3), [1.2, 0.0, 0.4])                   # after the end
    speeds = [s.hand_speed_at(t) for t in np.linspace(0.001, t1 - 0.001, 200)]
    assert max(speeds) <= 1.6 + 1e-6


def test_short_move_is_triangular():
    s = line_script(v=2.0, length=0.1, a=8.0)
    t1 = s.events()["approach"][1]
    assert t1 == pytest.approx(2 * np.sqrt(0.1 / 8.0))
    assert max(s.hand_speed_at(t) for t in np.linspace(0, t1, 101)) < 2.0


def test_arm_segments_follow_the_reach_direction():
    s = line_script()
    (n1, elbow, wrist, r1), (n2, wrist2, tip, r2) = s.segments_at(0.0)
    assert (n1, n2) == ("forearm", "hand") and (r1, r2) == (0.05, 0.065)
    np.testing.assert_allclose(wrist, wrist2)
    assert np.linalg.norm(tip - wrist) == pytest.approx(DEFAULT_ARM["hand_length_m"])
    assert tip[0] < wrist[0] < elbow[0]          # reaching towards -x
    assert elbow[2] == pytest.approx(wrist[2] - DEFAULT_ARM["elbow_drop_m"])


def test_published_pose_has_dropouts_window_and_offset_truth_has_none():
    data = dict(line_script().data, dropouts=[[0.1, 0.2]], active=[0.0, 0.5], offset_m=[0.01, 0, 0])
    s = ArmScript.from_dict(data)
    assert s.published_at(0.15) is None and s.published_at(0.6) is None and s.published_at(-0.1) is None
    p = s.published_at(0.3)
    np.testing.assert_allclose(p.hand_tip - s.pose_at(0.3).hand_tip, [0.01, 0, 0])


@pytest.mark.parametrize("bad, field", [({"start_m": [0, 0]}, "start_m"),
                                        ({"moves": [{"to_m": [0, 0, 0], "speed_mps": 0}]}, "speed_mps"),
                                        ({"moves": [{"hold_s": -1}]}, "hold_s"),
                                        ({"arm": {"radius": 1}}, "arm.radius"),
                                        ({"dropouts": [[0.5, 0.1]]}, "dropouts[0]")])
def test_bad_scripts_name_the_field(bad, field):
    data = {"start_m": [1, 0, 0.4], **bad}
    with pytest.raises(ScriptError, match=field.replace("[", r"\[").replace("]", r"\]")):
        ArmScript.from_dict(data)


def test_script_exports_a_replay_csv_the_mocap_reads(tmp_path):
    from cellguard_mocap.arm_sources import read_arm_csv

    s = ArmScript.from_dict(dict(line_script().data, dropouts=[[0.2, 0.3]]))
    path = tmp_path / "arm.csv"
    s.write_csv(str(path), rate_hz=100.0)
    rows = read_arm_csv(str(path))
    times = np.array([r.t_s for r in rows])
    assert not np.any((times >= 0.2) & (times < 0.3))            # the dropout is a gap
    r = rows[10]
    np.testing.assert_allclose(r.hand_tip, s.pose_at(r.t_s).hand_tip, atol=1e-5)


# ------------------------------------------------------------------ suites

def test_default_suite_covers_the_issue_matrix():
    suite = load_suite(DEFAULT_SUITE)
    names = [s.name for s in suite.scenarios]
    assert len(names) == len(set(names))
    approach = [s for s in suite.scenarios if s.name.startswith("approach_")]
    assert {s.target for s in approach} == set(PARTS)
    assert {s.direction for s in approach} == {"head_on", "oblique"}
    assert {s.hand_speed_mps for s in approach} == {0.25, 0.5, 1.0, 1.6, 2.0}
    assert {s.reaction_delay_ms for s in approach} == {300.0, 400.0, 500.0}
    assert len(approach) == 4 * 2 * 5 * 3
    assert any(s.direction == "closing" for s in suite.scenarios)
    assert any(s.dropouts_s for s in suite.scenarios) and any(s.swap for s in suite.scenarios)
    assert any(s.plan.get("end_distance_m") for s in suite.scenarios)   # hold inside the slow zone
    assert suite.run_laws == ("lasota", "lasota_lookahead", "iso15066", "iso15066_stop", "iso15066_stop_program")
    # the ablations are runnable laws, not run unless named: each differs from its base law in
    # exactly the mean it turns off
    ablations = set(suite.laws) - set(suite.run_laws)
    assert ablations == {"iso15066_stop_no_margin", "iso15066_stop_program_hold_0_5s", "iso15066_stop_program_speed_1_5",
                         "iso15066_stop_program_no_hold", "iso15066_stop_program_path"}
    program = suite.laws["iso15066_stop_program"]
    # the path law is the program law and its learned path (the runner learns it: "learn")
    path_law = suite.laws["iso15066_stop_program_path"]
    assert {k: v for k, v in path_law.items() if program.get(k) != v} == {"program_path": "learn"}
    for hold in ("iso15066_stop_program_hold_0_5s", "iso15066_stop_program_no_hold"):   # and a candidate
        assert {k for k in program if program[k] != suite.laws[hold].get(k)} == {"restart_hold_s"}, hold
    assert {k for k in program if program[k] != suite.laws["iso15066_stop_program_speed_1_5"].get(k)} == {
        "robot_speed_full_mps", "stop_time_s", "stop_distance_m"}
    stop = suite.laws["iso15066_stop"]
    assert {k for k in stop if stop[k] != suite.laws["iso15066_stop_no_margin"][k]} == {"command_margin_m"}
    assert suite.laws["lasota"] == {"law": "lasota", "lookahead": False}
    # every law of the suite is a governor configuration the governor accepts
    for name, section in suite.laws.items():
        assert GovernorSettings(**section).law == section["law"], name
    assert GovernorSettings(**suite.laws["iso15066_stop"]).stops_protect
    for subset in ("ci", "default"):
        assert suite.select(subset=subset), subset
    assert "approach_tool_head_on_1.6mps_400ms" in names


def test_suite_errors_name_the_entry(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("scenarios:\n  - name: x\n    speed: 3\n")
    with pytest.raises(SuiteError, match="unknown key 'speed'; valid: name"):
        load_suite(p)
    p.write_text("scenarios:\n  - name: x\n    target: elbow\n")
    with pytest.raises(SuiteError, match="target 'elbow'; valid: base_column"):
        load_suite(p)
    p.write_text("scenarios:\n  - name: 'a_{hand_speed_mps}'\n    matrix: {hand_speed_mps: [1.0, 1.0]}\n")
    with pytest.raises(SuiteError, match="duplicate"):
        load_suite(p)
    p.write_text("laws: {a: {law: lasota}}\nablations: {a: {law: iso15066}}\nscenarios: []\n")
    with pytest.raises(SuiteError, match="'a' is both a law and an ablation"):
        load_suite(p)
    p.write_text("laws: {a: {law: lasota}}\nablations: [b]\nscenarios: []\n")
    with pytest.raises(SuiteError, match="ablations: expected a mapping"):
        load_suite(p)


def test_json_suite_with_own_script_and_matrix(tmp_path):
    p = tmp_path / "mine.json"
    p.write_text(json.dumps({
        "name": "mine", "laws": {"lasota": {"law": "lasota"}},
        "scenarios": [{"name": "reach_{reaction_delay_ms}ms", "kind": "script", "matrix": {"reaction_delay_ms": [300, 500]},
                       "script": line_script().data, "sync": {"tau_s": 2.0, "script_s": 0.7}}]}))
    suite = load_suite(p)
    assert [s.name for s in suite.scenarios] == ["reach_300ms", "reach_500ms"]
    prep = prepare(suite.scenarios[0], suite, str(tmp_path / "start"))
    assert prep.sync_tau_s == 2.0 and prep.arrival_script_s == 0.7
    assert prep.script["start_file"] == str(tmp_path / "start")


def test_laws_are_config_sections_checked_against_this_governor():
    assert law_available({"law": "lasota"}) == (True, "")
    ok, why = law_available({"law": "no-such-law"})
    assert not ok and "law" in why
    ok, why = law_available({"no_such_setting": 1})
    assert not ok


# ------------------------------------------------------------------ planning on the program

@pytest.mark.parametrize("part", sorted(PARTS))
def test_approach_end_point_is_in_the_path_of_a_moving_part(part):
    program = Program(0.5)
    plan = plan_approach(part=part, direction="head_on", hand_speed_mps=1.6, program=program, arm=DEFAULT_ARM)
    tau = plan.info["meet_tau_s"]
    q = program.trajectory.position_rad(tau)
    s = ArmScript.from_dict(plan.script)
    end = s.hand_tip_at(plan.arrival_script_s)
    np.testing.assert_allclose(end, plan.info["end_m"])
    per = distances(q, end, s.reach_dir, DEFAULT_ARM)
    d_part = min(per[b] for b in PARTS[part] if b in per)
    if plan.info["end_mode"] == "depth":
        assert d_part == 0.0                       # without a monitor the robot runs into the hand
        q_arr = program.trajectory.position_rad(tau - plan.info["lead_s"])
        assert min(distances(q_arr, end, s.reach_dir, DEFAULT_ARM).values()) > 0.05   # not yet when it arrives
    else:
        assert d_part == pytest.approx(0.03, abs=0.003)
    # starts far away, outside every law's zone
    assert min(distances(q, s.hand_tip_at(0.0), s.reach_dir, DEFAULT_ARM).values()) > 2.0
    t0, t1 = s.events()["approach"]
    assert s.hand_speed_at(0.5 * (t0 + t1)) == pytest.approx(1.6, rel=1e-3)


def test_closing_approach_moves_against_the_part():
    program = Program(0.5)
    plan = plan_approach(part="tool", direction="closing", hand_speed_mps=1.0, program=program, arm=DEFAULT_ARM)
    from cellguard.tools.scenarios.plan import part_reference

    tau = plan.info["meet_tau_s"]
    v = part_reference("tool", program.trajectory.position_rad(tau + 1e-3)) - \
        part_reference("tool", program.trajectory.position_rad(tau - 1e-3))
    d = np.array(plan.info["approach_dir"])
    assert d @ (v / np.linalg.norm(v)) < -0.9


def test_meeting_phase_is_on_the_long_swing():
    program = Program(0.5)
    tau = meeting_phase(program, -0.35)
    assert program.trajectory.position_rad(tau)[0] == pytest.approx(-0.35, abs=1e-6)
    assert program.trajectory.velocity_rad_per_tau(tau)[0] < 0


def test_program_clock_tracks_the_phase_and_speed():
    program = Program(0.5)
    clock = ProgramClock(program)
    tr = program.trajectory
    tau, t = 0.7, 0.0
    for k in range(400):                        # 3.2 s at half speed through the pick dwell
        clock.update(t, tr.position_rad(tau))
        tau += 0.5 * 0.008
        t += 0.008
    assert clock.unwrapped_s == pytest.approx(0.5 * 0.008 * 399, abs=0.35)   # the dwell is ambiguous
    assert clock.speed() == pytest.approx(0.5, abs=0.05)


# ------------------------------------------------------------------ truth from a synthetic recording

def _synthetic_run(tmp_path, script: ArmScript, *, t_slow_s: float, stop_s: float, resume_s: float,
                   duration_s: float = 6.0, start_tau_s: float | None = None, eased_delay_s: float | None = None):
    """A recording whose robot runs at full speed, is told to stop at t_slow_s, decelerates
    linearly to rest in stop_s, and moves again from resume_s (script time).

    ``eased_delay_s``: instead of a stop frame at t_slow_s, the override written ramps from 100
    to 0 % in run mode over stop_s from t_slow_s, the robot follows it that much later, and the
    stop frame comes once it is at rest."""
    from cellguard.telemetry.recording import McapBusWriter
    from cellguard.runtime.streams import key
    from cellguard.v1 import messages_pb2 as pb

    program = Program(0.5)
    tr = program.trajectory
    if start_tau_s is None:  # script time 0.5 s (1.5 s into the recording) is mid-way through the long swing
        swing = max(tr._segments, key=lambda s: abs(float(s.dq_rad[0])))
        start_tau_s = swing.start_tau_s + swing.duration_s / 2 - 1.5
    t0_ns = 1_800_000_000_000_000_000
    rec = tmp_path / "cell" / "recording.mcap"
    rec.parent.mkdir(parents=True)
    with open(rec, "wb") as fh:
        w = McapBusWriter(fh)
        tau, f = start_tau_s, 1.0
        lag = eased_delay_s or 0.0
        for i in range(int((duration_s + 1.0) / 0.008)):
            t = -1.0 + i * 0.008
            f = 1.0 if t < t_slow_s + lag else (max(0.0, 1.0 - (t - t_slow_s - lag) / stop_s) if t < resume_s else
                                                min(1.0, (t - resume_s) / 0.4))
            tau += f * 0.008
            ns = t0_ns + int(t * 1e9)
            js = pb.JointSample(positions_rad=tr.position_rad(tau).tolist(), controller_seq=i + 1, received_ns=ns)
            js.header.stamp_ns = ns
            w.write(key("cell1", "irb120", "joints/raw"), js.SerializeToString(), log_time_ns=ns, publish_time_ns=ns)
            if eased_delay_s is None:
                stopped = t_slow_s <= t < resume_s
                written = 0.0 if stopped else 100.0
            else:
                stopped = t_slow_s + lag + stop_s + 0.05 <= t < resume_s
                written = 100.0 if not t_slow_s <= t < resume_s else max(0.0, 100.0 * (1 - (t - t_slow_s) / stop_s))
            a = pb.Actuation(actuated_stamp_ns=ns, override_percent=0.0 if stopped else written,
                             mode=pb.SpeedCommand.STOP if stopped else pb.SpeedCommand.RUN)
            w.write(key("cell1", "irb120", "actuation"), a.SerializeToString(), log_time_ns=ns, publish_time_ns=ns)
        w.finish()
    (tmp_path / "truth_script.json").write_text(json.dumps(script.data))
    (tmp_path / "run.json").write_text(json.dumps({
        "scenario": {"name": "synthetic", "program_speed_fraction": 0.5, "reaction_delay_ms": 400.0},
        "law": "test", "status": "ran", "script_start_ns": t0_ns, "recording": str(rec)}))
    return tmp_path


def test_frames_held_back_on_the_way_are_not_read_as_a_jolt():
    """A tool gliding at 1.1 m/s, sampled every 8 ms; a 24 ms pause of the receiver bunches
    three frames with the fourth. Placed at their receive times they would read as a violent
    deceleration; left out, the derivatives see the steady glide they are."""
    from cellguard.tools.scenarios.truth import _derivatives, received_on_time

    t_sample = np.arange(0.0, 1.0, 0.008)
    tool = np.stack([1.1 * t_sample, np.zeros_like(t_sample), np.zeros_like(t_sample)], axis=1)
    t_recv = t_sample + 0.0002
    k = 60
    t_recv[k:k + 3] = t_recv[k + 3] - np.array([60e-6, 40e-6, 20e-6])   # held back, then together
    _, _, a_raw, _ = _derivatives(t_recv, tool)
    assert np.abs(a_raw).max() > 20.0                # what the evaluation read before

    keep = received_on_time(t_recv)
    assert list(np.flatnonzero(~keep)) == [k, k + 1, k + 2]
    _, speed, a_tan, _ = _derivatives(t_recv[keep], tool[keep])
    assert np.abs(a_tan).max() < 0.5
    assert speed[10:-10] == pytest.approx(1.1, abs=0.01)


def test_a_pause_of_the_sender_keeps_every_frame():
    """A gap before a frame (the controller sent it late) is not a bunch: nothing is left out."""
    from cellguard.tools.scenarios.truth import received_on_time

    t = np.arange(0.0, 1.0, 0.008)
    t[50:] += 0.024
    assert received_on_time(t).all()


def test_truth_measures_stop_resume_and_cycle_time(tmp_path):
    from cellguard.tools.scenarios.truth import evaluate_run

    far = ArmScript.from_dict({"start_m": [2.0, 0.0, 0.4], "reach_dir": [-1, 0, 0],
                               "moves": [{"label": "approach", "to_m": [1.8, 0, 0.4]}, {"label": "hold", "hold_s": 1.0},
                                         {"label": "withdraw", "to_m": [2.0, 0, 0.4]}]})
    t_leave = far.events()["withdraw"][0]
    run = _synthetic_run(tmp_path, far, t_slow_s=0.5, stop_s=0.1, resume_s=t_leave + 0.5)
    t = evaluate_run(run, prefer_cad=False)
    assert t["contact"] is False and t["min_separation_m"] > 1.0
    assert "capsule" in t["geometry"]
    assert t["slowdown_t_s"] == pytest.approx(0.5, abs=0.01)
    assert t["stop_time_s"] == pytest.approx(0.1, abs=0.02)
    assert 0.0 < t["stop_distance_m"] < 0.1          # at most 0.05 s of full speed (~1 m/s) plus a sample
    assert t["time_to_resume_s"] == pytest.approx(0.5, abs=0.02)
    assert t["time_stopped_s"] == pytest.approx(t_leave + 0.5 - 0.6, abs=0.05)
    # progress: full speed except the stop (0.05 s lost in the ramp down, the stop, 0.2 s in the ramp up)
    lost = (0.05 + (t_leave + 0.5 - 0.6) + 0.2) / t["window_s"]
    assert t["cycle_time_lost"] == pytest.approx(lost, abs=0.06)
    assert t["peak_decel_mps2"] > 3.0                # ~1 m/s to 0 in 0.1 s (smoothed over 56 ms)
    assert t["window_peak_decel_mps2"] >= t["peak_decel_mps2"]   # the stop is within the window
    # the stop frame acts at once and finds the tool at full speed
    assert t["stop_command_t_s"] == pytest.approx(0.5, abs=0.01) and t["stop_acts_t_s"] == t["stop_command_t_s"]
    assert t["stop_command_tool_speed_mps"] > 0.2
    assert (run / "series.npz").exists()


def test_truth_measures_a_stop_the_override_prepared_from_when_it_acts(tmp_path):
    """The override ramps down in run mode, the robot follows 0.4 s later (the reaction delay
    of run.json), the stop frame finds it at rest: the stop is measured from when it acts, not
    from the slow-down (the program running on at full speed before it is not the stop)."""
    from cellguard.tools.scenarios.truth import evaluate_run

    far = ArmScript.from_dict({"start_m": [2.0, 0.0, 0.4], "reach_dir": [-1, 0, 0],
                               "moves": [{"label": "approach", "to_m": [1.8, 0, 0.4]}, {"label": "hold", "hold_s": 2.0},
                                         {"label": "withdraw", "to_m": [2.0, 0, 0.4]}]})
    hard = evaluate_run(_synthetic_run(tmp_path / "hard", far, t_slow_s=0.5, stop_s=0.1, resume_s=5.0),
                        prefer_cad=False)
    t = evaluate_run(_synthetic_run(tmp_path / "eased", far, t_slow_s=0.1, stop_s=0.4, resume_s=5.0,
                                    eased_delay_s=0.4), prefer_cad=False)
    assert hard["stop_command_tool_speed_mps"] > 0.2                    # the robot moves at 0.5 s
    assert t["slowdown_t_s"] == pytest.approx(0.1, abs=0.02)              # 1 point below 100 %
    assert t["stop_acts_t_s"] == pytest.approx(t["slowdown_t_s"] + 0.4)   # + the reaction delay
    assert t["stop_command_t_s"] == pytest.approx(0.95, abs=0.02)       # at rest by then
    assert t["stop_command_tool_speed_mps"] < 0.01
    # (the program's own blends, slowed down, still count within the stop)
    assert t["peak_decel_mps2"] < hard["peak_decel_mps2"]


def test_truth_sees_contact_when_the_robot_runs_into_the_hand(tmp_path):
    from cellguard.tools.scenarios.truth import evaluate_run

    program = Program(0.5)
    plan = plan_approach(part="tool", direction="head_on", hand_speed_mps=1.6, program=program, arm=DEFAULT_ARM,
                         walk_in_m=0.0)
    s = ArmScript.from_dict(plan.script)
    # the robot is at the planned phase when the hand arrives (full speed from script time -1 s),
    # so it reaches the meeting phase while the hand holds there, and it never stops
    start_tau = plan.sync_tau_s - plan.arrival_script_s - 1.0
    run = _synthetic_run(tmp_path, s, t_slow_s=99.0, stop_s=0.1, resume_s=100.0, duration_s=3.0,
                         start_tau_s=start_tau)
    t = evaluate_run(run, prefer_cad=False)
    assert t["contact"] is True and t["contact_robot_moving"] is True
    # no slow-down: no stop to measure (the program's own blends are not a stop)
    assert t["slowdown_t_s"] is None and t["peak_decel_mps2"] is None
    assert t["window_peak_decel_mps2"] > 0.0
    assert t["min_separation_m"] == 0.0
    assert t["slowdown_t_s"] is None and t["stop_distance_m"] is None


# ------------------------------------------------------------------ the whole loop

@pytest.mark.slow
def test_ci_suite_through_the_whole_loop(tmp_path):
    """One approach at 1.6 m/s with a tracking dropout, every service a process: the look-ahead
    law and S_p charged for the protective stop (iso15066_stop)."""
    out = tmp_path / "scen"
    proc = subprocess.run([venv_bin("cellguard"), "scenarios", "run", "--suite", str(CI_SUITE), "--out", str(out)],
                          capture_output=True, text=True, timeout=900, cwd=str(tmp_path))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads((out / "scenarios.json").read_text())
    (name, entry), = result["scenarios"].items()
    assert set(entry["laws"]) == {"lasota_lookahead", "iso15066_stop"}
    for law, t in entry["laws"].items():
        assert t["status"] == "ran", law
        assert t["contact"] is False and t["min_separation_m"] > 0.0, law
        assert t["mocap_sources"] == ["mocap/scripted"]
        assert t["mocap_max_gap_s"] >= 0.025                 # the scripted 30 ms dropout happened
        assert t["window_s"] > 4.0 and 0.0 <= t["cycle_time_lost"] <= 1.0
        assert t["slowdown_t_s"] is not None                 # the person made the robot slow down
    assert entry["oracle"]["min_separation_moving_m"] >= 0.06      # the oracle of the scenario, beside them
    assert 0.0 <= entry["oracle"]["cycle_time_lost"] <= min(t["cycle_time_lost"] for t in entry["laws"].values())
    t = entry["laws"]["lasota_lookahead"]
    md = (out / "scenarios.md").read_text()
    assert name in md and "lasota_lookahead" in md
    assert (out / entry["plot"]).stat().st_size > 0
    run = json.loads((out / "runs" / name / "lasota_lookahead" / "run.json").read_text())
    assert run["sync"]["how"].startswith("synchronised")  # the robot ran before the person came in


# ------------------------------------------------------------------ report

def test_missing_law_is_recorded_not_available_and_shown_so(tmp_path):
    from cellguard.tools.scenarios.report import write_report
    from cellguard.tools.scenarios.runner import run_scenario

    p = tmp_path / "s.yaml"
    p.write_text("laws:\n  future: {law: lasota, no_such_setting: 1}\n"
                 "scenarios:\n  - {name: a, target: tool, hand_speed_mps: 1.0}\n")
    suite = load_suite(p)
    rec = run_scenario(suite.scenarios[0], suite, "future", tmp_path / "out" / "runs" / "a" / "future")
    assert rec["status"] == "not available" and "no_such_setting" in rec["reason"]
    result = write_report(tmp_path / "out", plots=False)
    assert result["scenarios"]["a"]["laws"]["future"]["status"] == "not available"
    assert "| a | not available |" in (tmp_path / "out" / "scenarios.md").read_text()


def test_findings_name_the_paper_law_contacts_and_check_the_targets():
    from cellguard.tools.scenarios.report import findings, markdown

    def entry(v, contacts):
        return {"info": {"hand_speed_mps": v, "reaction_delay_ms": 400.0, "target": "tool", "direction": "head_on"},
                "laws": {law: {"status": "ran", "contact": c, "min_separation_m": 0.0 if c else 0.05,
                               "stop_distance_m": 0.2, "cycle_time_lost": 0.3, "contact_robot_moving": c,
                               "peak_decel_mps2": 12.0 if c else 2.0, "peak_jerk_mps3": 300.0,
                               "stop_command_tool_speed_mps": 0.9 if c else 0.01}
                         for law, c in contacts.items()}}

    data = {"laws": ["lasota", "lasota_lookahead", "iso15066"], "scenarios": {
        "slow": entry(1.0, {"lasota": False, "lasota_lookahead": False, "iso15066": False}),
        "fast": entry(2.0, {"lasota": True, "lasota_lookahead": True, "iso15066": False})}}
    f = findings(data)
    assert [c["scenario"] for c in f["paper_law_contacts"]] == ["fast"]
    assert f["targets"]["lasota_lookahead"]["no_contact_up_to_1.6_mps"] is True
    assert f["targets"]["lasota_lookahead"]["no_contact_at_2.0_mps"] is False
    assert f["targets"]["iso15066"]["no_contact_at_2.0_mps"] is True
    assert f["stops"]["lasota"] == {"runs_with_a_stop": 2, "peak_decel_mps2_median": 7.0, "peak_decel_mps2_max": 12.0,
                                    "peak_jerk_mps3_median": 300.0, "stop_commands": 2,
                                    "stop_command_tool_speed_mps_median": 0.455, "stop_commands_near_rest": 1}
    assert f["per_law"]["lasota_lookahead"] == {"runs": 2, "oracle_cycle_time_lost_median": None,
                                                "contacts_robot_moving": 1, "min_separation_m": 0.0,
                                                "cycle_time_lost_median": 0.3, "stop_commands": 2,
                                                "stop_commands_near_rest": 1, "peak_decel_mps2_median": 7.0}
    assert f["per_law"]["iso15066"]["contacts_robot_moving"] == 0
    md = markdown(data)
    assert "| iso15066 | 2 | 0 | 50 mm | 30 % | - | 2 of 2 | 2.0 m/s^2 |" in md
    data["scenarios"]["slow"]["oracle"] = {"cycle_time_lost": 0.1}
    data["scenarios"]["fast"]["oracle"] = {"cycle_time_lost": 0.2}
    assert "| iso15066 | 2 | 0 | 50 mm | 30 % | 15 % | 2 of 2 | 2.0 m/s^2 |" in markdown(data)
    assert "- iso15066: 2 stops; peak deceleration median 2.0, max 2.0 m/s^2" in md
    assert "tool speed at the stop frame median 0.01 m/s, near rest in 2 of 2" in md
    assert "| fast | **CONTACT** / 0 mm / 200 mm / 30 % |" in md
    assert "- fast: hand 2.0 m/s" in md


def test_cli_lists_a_subset_and_refuses_unknown_ones(capsys):
    from cellguard.tools.cli import main

    assert main(["scenarios", "list", "--subset", "ci"]) == 0
    out = capsys.readouterr().out
    assert "approach_tool_head_on_1.6mps_400ms" in out and "1 scenarios x 5 laws" in out
    assert "ablations, run when named: iso15066_stop_no_margin" in out
    assert main(["scenarios", "list", "--subset", "nope"]) == 2
    assert "subset 'nope': valid: ci, default" in capsys.readouterr().err


def test_truth_counts_a_hand_running_into_the_robot_at_rest_apart(tmp_path):
    from cellguard.tools.scenarios.truth import evaluate_run

    program = Program(0.5)
    plan = plan_approach(part="tool", direction="head_on", hand_speed_mps=1.0, program=program, arm=DEFAULT_ARM,
                         walk_in_m=0.0)
    s = ArmScript.from_dict(plan.script)
    # the robot stops at the meeting phase before the hand gets there (0.1 s ramp: 0.05 s of path)
    t_slow = plan.arrival_script_s - 0.5
    start_tau = plan.info["meet_tau_s"] - (t_slow + 1.0) - 0.05
    run = _synthetic_run(tmp_path, s, t_slow_s=t_slow, stop_s=0.1, resume_s=100.0, duration_s=3.0,
                         start_tau_s=start_tau)
    t = evaluate_run(run, prefer_cad=False)
    assert t["min_separation_m"] == 0.0
    assert t["contact"] is False and t["touch_robot_at_rest"] is True


def test_the_runner_waits_for_the_cells_services_before_reading_the_recording(tmp_path):
    """After cellguard up has gone (a hung launcher is killed), its services may still be
    finishing (the recorder its file): the runner waits for them, and kills what is left."""
    import subprocess
    import time

    from cellguard.tools.scenarios.runner import _alive, _wait_for_services

    quick = subprocess.Popen(["sh", "-c", "sleep 0.3"])
    stuck = subprocess.Popen(["sleep", "30"])
    pids = tmp_path / "pids.json"
    pids.write_text(json.dumps({"recorder": quick.pid, "governor": stuck.pid}))
    t0 = time.monotonic()
    _wait_for_services(pids, timeout_s=1.0)
    waited = time.monotonic() - t0
    assert stuck.wait(5) == -9 and quick.poll() == 0          # the stuck one was killed
    assert waited >= 0.3                                        # not before the quick one was done
    assert not _alive(stuck.pid)
    _wait_for_services(tmp_path / "missing.json")             # no pids file: nothing to wait for

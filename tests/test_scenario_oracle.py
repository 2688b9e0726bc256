"""The offline oracle: the most program progress a law knowing the person's future could keep."""

from cellguard_mocap.motion import ArmScript, DEFAULT_ARM
from cellguard.tools.scenarios.oracle import OracleLimits, oracle
from cellguard.tools.scenarios.plan import Program, plan_approach


def _approach(hand_speed_mps=1.6):
    program = Program(0.5)
    plan = plan_approach(part="tool", direction="head_on", hand_speed_mps=hand_speed_mps, program=program,
                         arm=dict(DEFAULT_ARM), lead_m=0.0)
    return ArmScript.from_dict(plan.script), program.trajectory, plan.sync_tau_s - plan.arrival_script_s


def test_nobody_near_costs_nothing():
    _, trajectory, phase = _approach()
    far = ArmScript.from_dict({"start_m": [4.0, 0.0, 0.5], "moves": [{"hold_s": 5.0}]})
    res = oracle(far, trajectory, phase_at_start_s=phase, window_s=3.0)
    assert res.cycle_time_lost < 1e-6 and res.time_stopped_s == 0.0
    assert res.progress_s > 2.99


def test_hand_in_the_path_stops_the_robot_short_of_d_stop_and_only_as_long_as_needed():
    script, trajectory, phase = _approach()
    window = script.events()["withdraw"][1] + 1.0
    res = oracle(script, trajectory, phase_at_start_s=phase, window_s=window)
    assert res.min_separation_moving_m >= OracleLimits().d_stop_m          # never moves within d_stop
    assert res.time_stopped_s > 0.5                                        # the hand sat in its path
    assert 0.0 < res.cycle_time_lost < 0.5
    # a larger d_stop keeps it further away and costs at least as much
    wide = oracle(script, trajectory, phase_at_start_s=phase, window_s=window,
                  limits=OracleLimits(d_stop_m=0.2))
    assert wide.min_separation_moving_m >= 0.2 and wide.progress_s <= res.progress_s + 1e-9


def _program_law_iso():
    from cellguard_governor.settings import GovernorSettings
    from cellguard.tools.scenarios.suite import load_suite
    return GovernorSettings(**load_suite(None).laws["iso15066_stop_program"]).iso()


def test_the_s_p_oracles_keep_the_law_s_protective_distance_and_cost_more_than_d_stop():
    from cellguard.core.iso15066 import protective_separation_m
    script, trajectory, phase = _approach()
    window = script.events()["withdraw"][1] + 2.0
    iso = _program_law_iso()
    runs = {c: oracle(script, trajectory, phase_at_start_s=phase, window_s=window,
                      limits=OracleLimits(constraint=c, iso=None if c == "d_stop" else iso))
            for c in ("d_stop", "sp", "sp_path")}
    # while moving the sp oracle is never nearer than S_p at the lowest speed (0.45 m here)
    assert runs["sp"].min_separation_moving_m >= protective_separation_m(0.0, iso) - 1e-9
    # the robot's path keeps at least the person's reach over T_r (+ C + Z_d + Z_r)
    reach_m = 2.0 * iso.reaction_time_s + iso.uncertainty_m
    assert runs["sp_path"].min_separation_moving_m >= reach_m - 1e-9
    # charging the person's possible speed costs progress; taking the robot's approach along
    # its path, not as its fastest point, gives some of it back
    assert runs["d_stop"].cycle_time_lost < runs["sp_path"].cycle_time_lost <= runs["sp"].cycle_time_lost + 1e-9
    assert runs["sp"].time_stopped_s > runs["d_stop"].time_stopped_s


def test_the_s_p_oracle_costs_nothing_with_nobody_near_and_refuses_a_bad_constraint():
    import pytest
    _, trajectory, phase = _approach()
    far = ArmScript.from_dict({"start_m": [4.0, 0.0, 0.5], "moves": [{"hold_s": 5.0}]})
    res = oracle(far, trajectory, phase_at_start_s=phase, window_s=2.0,
                 limits=OracleLimits(constraint="sp", iso=_program_law_iso()))
    assert res.cycle_time_lost < 1e-6
    with pytest.raises(ValueError, match="one of d_stop, sp, sp_path"):
        OracleLimits(constraint="iso")
    with pytest.raises(ValueError, match="needs the law's IsoParams"):
        OracleLimits(constraint="sp_path")


def test_the_trace_follows_the_oracle_step_by_step():
    script, trajectory, phase = _approach()
    trace = []
    res = oracle(script, trajectory, phase_at_start_s=phase, window_s=4.0, trace=trace)
    t, phi, f = (list(col) for col in zip(*trace))
    assert len(trace) == 400 and t[0] == 0.0 and phi[0] == phase
    assert all(0.0 <= x <= 1.0 for x in f) and min(f) == 0.0          # it stopped for the hand
    assert abs((phi[-1] + f[-1] * 0.01 - phase) - res.progress_s) < 1e-9


def test_the_resume_gate_holds_the_robot_at_rest_for_its_delay_after_moving_on_is_safe():
    script, trajectory, phase = _approach()
    window = script.events()["withdraw"][1] + 2.0
    iso = _program_law_iso()
    t0, t1 = [], []
    at_once = oracle(script, trajectory, phase_at_start_s=phase, window_s=window,
                     limits=OracleLimits(constraint="sp", iso=iso), trace=t0)
    gated = oracle(script, trajectory, phase_at_start_s=phase, window_s=window,
                   limits=OracleLimits(constraint="sp", iso=iso, resume_delay_s=0.4), trace=t1)

    def restart_s(trace):       # the first step moving again after the stop for the hand
        stopped = [i for i, (_, _, f) in enumerate(trace) if f == 0.0]
        return trace[next(i for i in range(stopped[0], len(trace)) if trace[i][2] > 0.0)][0]
    assert abs(restart_s(t1) - restart_s(t0) - 0.4) < 0.011
    assert gated.progress_s < at_once.progress_s

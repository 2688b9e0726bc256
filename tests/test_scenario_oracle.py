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

# cellguard closed-loop safety scenarios: the default suite.
#
# Every scenario runs the whole cell (`cellguard up`, every service its own process) with
# the emulated IRB-120 executing its pick-and-place program and a scripted person
# (`cellguard-mocap --source scripted`), once per speed law below. Extend it with your own
# cell: copy this file, change `robot`, add `kind: script` scenarios with your motions.
# See services/cellguard/tools/scenarios/suite.py for every key.
name: default
description: >
  Approaches of a hand towards each part of the robot (base column, upper arm, forearm,
  tool) at 0.25-2.0 m/s, head-on and oblique, at controller reaction delays of 300, 400 and
  500 ms; a hand holding inside the slow zone; reaching into the path of the moving robot;
  tracking dropouts; a sensor swap in the middle of an approach.

robot:
  program_speed_fraction: 0.5     # emulator: peak joint speed at 100 % / joint maximum
  reaction_delay_ms: 400          # emulator: delay before a new override applies

human:                            # defaults of the planned approaches (plan.py)
  arm: {forearm_length_m: 0.27, hand_length_m: 0.19, forearm_radius_m: 0.05, hand_radius_m: 0.065,
        elbow_drop_m: 0.08}
  start_distance_m: 0.9           # the hand's reach starts this far back along its approach line
  accel_mps2: 8.0                 # hand acceleration / deceleration
  hold_s: 1.5                     # at the end point
  withdraw_speed_mps: 1.0
  walk_in_m: 2.5                  # the person walks in from this much further out (and leaves to there)
  walk_speed_mps: 1.6
  away_s: 2.0                     # then stays away (time to resume is measured here)
  depth_m: 0.03                   # end point this far inside the path of a moving part
  clearance_m: 0.03               # or this far short of a part that does not move
  lead_m: 0.15                    # robot part still this far away when the hand arrives

laws:                             # name -> governor section of the cellguard config
  lasota: {law: lasota, lookahead: false}           # the paper's law as published
  lasota_lookahead: {law: lasota, lookahead: true}  # with look-ahead over the reaction horizon
  iso15066: {law: iso15066}                         # ISO/TS 15066 S_p with its default parameters
  # S_p charged for the protective stop's reaction (StopMove, 0.1 s), not the speed change's
  # (0.5 s); braking from 1.5 m/s in 0.2 s over 0.15 m (the emulator measures about 0.14 s and
  # 0.10 m); v_h 2.0 m/s at every distance (the suite's hands reach 2.0 m/s beyond 0.5 m).
  iso15066_stop: &stop {law: iso15066, protective_action: stop, stop_reaction_s: 0.1, stop_time_s: 0.2,
                        stop_distance_m: 0.15, human_speed: fixed, human_speed_mps: 2.0, command_margin_m: 0.03}
  # iso15066_stop with the program's own speed and a short restart hold:
  # - v_full 1.3 m/s: the emulated program's fastest point measured at 100 % (1.27 m/s; `cellguard
  #   safety-report --recording`), not the 1.5 m/s every law above assumes; braking from it at the
  #   same deceleration as above (7.5 m/s^2): 0.175 s over 0.115 m. The speed supervision stops
  #   the robot (latched) should the program ever outrun it.
  # - restart_hold_s 0.1 (0.5 above): after a stop the separation must stay clear 0.1 s before
  #   the override rises; the law still bounds every command, so the hold only damps chatter.
  iso15066_stop_program: &program {<<: *stop, robot_speed_full_mps: 1.3, stop_time_s: 0.175,
                                   stop_distance_m: 0.115, restart_hold_s: 0.1}

ablations:                        # run only when named (--laws): one mean turned off at a time
  iso15066_stop_no_margin: {<<: *stop, command_margin_m: 0.0}
  iso15066_stop_program_hold_0_5s: {<<: *program, restart_hold_s: 0.5}
  iso15066_stop_program_speed_1_5: {<<: *program, robot_speed_full_mps: 1.5, stop_time_s: 0.2, stop_distance_m: 0.15}
  # a candidate, not an ablation (measured 2026-12-22, bench/results/README.md: 0.6 points on the
  # median, within the run-to-run spread; not made the default): no restart hold at all (the
  # law still bounds every command)
  iso15066_stop_program_no_hold: {<<: *program, restart_hold_s: 0.0}
  # the program law with the robot's future from its program: the runner first runs the cell
  # with the person away for two cycles and learns the path from that recording (`cellguard
  # learn-path`); the easing then predicts the separation along it (comfort only: S_p and the
  # protective stop are the program law's)
  iso15066_stop_program_path: {<<: *program, program_path: learn}

run:
  tail_s: 1.0                     # keep recording after the script ends
  settle_s: 1.0                   # robot running at full speed this long before the script starts
  robot_wait_s: 20.0              # the robot must run by then (else the cell is restarted once)

subsets:
  ci: ["approach_tool_head_on_1.6mps_400ms"]
  # The benchmark's default (`make bench`): 24 of the 167 scenarios, each under every law.
  default:
    - "approach_tool_head_on_[12].*mps_400ms"
    - "approach_forearm_head_on_[12].*mps_400ms"
    - "approach_tool_head_on_0.5mps_400ms"
    - "approach_upper_arm_head_on_1.6mps_400ms"
    - "approach_base_column_head_on_1.6mps_400ms"
    - "approach_tool_oblique_1.6mps_400ms"
    - "approach_tool_head_on_1.6mps_[35]00ms"
    - "closing_*_1.6mps_400ms"
    - "meet_tool_head_on_*_400ms"
    - "meet_tool_closing_1.6mps_400ms"
    - "meet_forearm_head_on_1.6mps_400ms"
    - "hold_in_slow_zone"
    - "dropout_*"
    - "sensor_swap_*"
    - "steady_walk_in_*"
    - "stand_near_path_reaching"

scenarios:
  - name: "approach_{target}_{direction}_{hand_speed_mps}mps_{reaction_delay_ms}ms"
    kind: approach
    description: hand towards a robot part, ending inside its path (or just short of a part that does not move)
    matrix:
      target: [base_column, upper_arm, forearm, tool]
      direction: [head_on, oblique]
      hand_speed_mps: [0.25, 0.5, 1.0, 1.6, 2.0]
      reaction_delay_ms: [300, 400, 500]

  - name: "closing_{target}_{hand_speed_mps}mps_{reaction_delay_ms}ms"
    kind: approach
    description: reaching into the path while the robot moves towards the hand (closing speed = both)
    direction: closing
    matrix:
      target: [forearm, tool]
      hand_speed_mps: [1.0, 1.6, 2.0]
      reaction_delay_ms: [400]

  - name: "meet_{target}_{direction}_{hand_speed_mps}mps_{reaction_delay_ms}ms"
    kind: approach
    description: >
      the hand reaches the path just as the part gets there (no lead: the robot at full speed
      would be at the meeting phase when the hand arrives), so the gap closes at hand + robot speed
    plan: {lead_m: 0.0}
    matrix:
      target: [forearm, tool]
      direction: [head_on, closing]
      hand_speed_mps: [1.0, 1.6, 2.0]
      reaction_delay_ms: [300, 400, 500]

  - name: hold_in_slow_zone
    kind: approach
    description: hand stops behind the base column inside the slow zone (0.10 m, capsule model), holds 3 s, withdraws
    target: base_column
    direction: behind
    hand_speed_mps: 0.5
    plan: {end_distance_m: 0.10, hold_s: 3.0}

  - name: dropout_forearm_1.0mps
    kind: approach
    description: tracking drops out twice during the approach (30 ms, then 250 ms just before arrival)
    target: forearm
    direction: head_on
    hand_speed_mps: 1.0
    dropouts_s: [[-0.6, -0.57], [-0.3, -0.05]]

  - name: sensor_swap_tool_1.0mps
    kind: approach
    description: a second sensor (1 cm off) joins 0.5 s before arrival, the first leaves 0.3 s before arrival
    target: tool
    direction: head_on
    hand_speed_mps: 1.0
    swap: {at_s: -0.3, overlap_s: 0.2, offset_m: [0.01, 0.0, 0.0]}

  - name: stand_near_path_reaching
    kind: script
    description: >
      a person standing with the hand about 1.0 m from the robot's swept path (capsule model),
      reaching in three times to 0.5 m from it at 1.0 m/s and back, 1.5 s apart; never inside
      the path, so every stop it causes is the law's caution
    script:
      start_m: [4.0, 0.0, 0.45]
      reach_dir: [-1.0, 0.0, 0.0]
      moves:
        - {label: walk_in, to_m: [1.52, 0.0, 0.45], speed_mps: 1.6}
        - {label: stand, hold_s: 1.5}
        - {label: reach_1, to_m: [1.02, 0.0, 0.45], speed_mps: 1.0}
        - {label: hold_1, hold_s: 0.3}
        - {label: back_1, to_m: [1.52, 0.0, 0.45], speed_mps: 1.0}
        - {label: stand_1, hold_s: 1.5}
        - {label: reach_2, to_m: [1.02, 0.0, 0.45], speed_mps: 1.0}
        - {label: hold_2, hold_s: 0.3}
        - {label: back_2, to_m: [1.52, 0.0, 0.45], speed_mps: 1.0}
        - {label: stand_2, hold_s: 1.5}
        - {label: reach_3, to_m: [1.02, 0.0, 0.45], speed_mps: 1.0}
        - {label: hold_3, hold_s: 0.3}
        - {label: back_3, to_m: [1.52, 0.0, 0.45], speed_mps: 1.0}
        - {label: stand_3, hold_s: 1.5}
        - {label: leave, to_m: [4.0, 0.0, 0.45], speed_mps: 1.6}
        - {label: away, hold_s: 2.0}

  - name: "steady_walk_in_{target}_{hand_speed_mps}mps_{reaction_delay_ms}ms"
    kind: approach
    description: >
      a person walking in steadily at the hand's speed (not 1.6 m/s) and reaching on: a stop the
      override can prepare, since the approach starts well beyond speed x (reaction + ramp);
      the gentle-stop case (tool speed when the stop frame comes)
    direction: head_on
    plan: {walk_speed_mps: 0.5}
    matrix:
      target: [tool, forearm]
      hand_speed_mps: [0.5]
      reaction_delay_ms: [500]

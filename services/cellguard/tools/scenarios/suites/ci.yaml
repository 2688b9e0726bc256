# The short suite the CI test runs: one approach, look-ahead and S_p charged for the protective stop.
name: ci
robot: {program_speed_fraction: 0.5, reaction_delay_ms: 400}
human: {hold_s: 1.0, away_s: 1.5, walk_in_m: 1.5}
laws:
  lasota_lookahead: {law: lasota, lookahead: true}
  iso15066_stop: {law: iso15066, protective_action: stop, stop_reaction_s: 0.1, stop_time_s: 0.2,
                  stop_distance_m: 0.15, human_speed: fixed, human_speed_mps: 2.0, command_margin_m: 0.03}
run: {tail_s: 0.5, settle_s: 0.5, robot_wait_s: 15.0}
scenarios:
  - name: approach_tool_head_on_1.6mps
    kind: approach
    target: tool
    direction: head_on
    hand_speed_mps: 1.6
    dropouts_s: [[-0.2, -0.17]]

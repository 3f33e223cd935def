# robust_box_conditions for the PID, with its tuning for one period of delay
# (PidConfig.PRESETS "realtime_delay"; tests/test_robust.py holds this file's base to it).
#   flexmpc sweep robust_box_conditions_pid
study: robust_box_conditions_pid
description: >-
  PID (delay tuning) on the 3^4 grid through the box L1 x0.8-1.2, E x0.7-1.3, m x0.7-1.3,
  torque gain x0.7-1.3; true plant on the 4/4/8 mesh, one period of command delay, 2^16-count
  encoder, 1 um u10 noise.
base:
  controller: pid
  duration_s: 4.0
  mesh: [4, 4, 8]
  command_delay_steps: 1
  encoder_counts_per_turn: 65536
  noise_u10_std_m: 1.0e-6
  pid: {kp: 2.0, kd: 0.1, tf_s: 0.04}
grid:
  L1: [0.8, 1.0, 1.2]
  E: [0.7, 1.0, 1.3]
  m: [0.7, 1.0, 1.3]
  torque_gain: [0.7, 1.0, 1.3]
plots:
  - heatmap: {x: L1, y: E, value: settle_0p02mm_ms}
  - heatmap: {x: m, y: torque_gain, value: settle_0p02mm_ms}

# The robustness box of issue 15 under the conditions of a real rig (benchmarks.md, the
# robustness row): the true plant on a refined 4/4/8 mesh against the controller's 1/1/2 model
# (its higher modes unmodelled), one period between a measurement and its command (as in the
# realtime graph; the MPC is told), q from an encoder of 2^16 counts per turn and 1 um RMS of
# noise on u10; the MPC at its nominal S0 tuning on the 3^4 grid of robust_box (the PID beside
# it: robust_box_conditions_pid).
#   flexmpc sweep robust_box_conditions
study: robust_box_conditions
description: >-
  MPC (nominal S0 tuning) on the 3^4 grid through the box L1 x0.8-1.2, E x0.7-1.3,
  m x0.7-1.3, torque gain x0.7-1.3; true plant on the 4/4/8 mesh, one period of
  command delay, 2^16-count encoder, 1 um u10 noise.
base:
  controller: mpc
  duration_s: 4.0
  mesh: [4, 4, 8]
  command_delay_steps: 1
  encoder_counts_per_turn: 65536
  noise_u10_std_m: 1.0e-6
grid:
  L1: [0.8, 1.0, 1.2]
  E: [0.7, 1.0, 1.3]
  m: [0.7, 1.0, 1.3]
  torque_gain: [0.7, 1.0, 1.3]
plots:
  - heatmap: {x: L1, y: E, value: settle_0p02mm_ms}
  - heatmap: {x: m, y: torque_gain, value: settle_0p02mm_ms}

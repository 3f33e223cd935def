# robust_box_conditions for the MPC with the "rig_stable" preset (robust_box_rig_tuning), on
# two refined true meshes, 4/4/8 and 8/8/16, against the 1/1/2 model.
#   flexmpc sweep robust_box_conditions_rig_tuning
study: robust_box_conditions_rig_tuning
description: >-
  MPC with the rig_stable preset on the 3^4 grid through the box, true plant on the 4/4/8 and
  8/8/16 meshes, one period of command delay, 2^16-count encoder, 1 um u10 noise.
base:
  controller: mpc
  duration_s: 4.0
  command_delay_steps: 1
  encoder_counts_per_turn: 65536
  noise_u10_std_m: 1.0e-6
  mpc: {w_u10: 1000.0, w_dtau: 0.15, terminal_r: 490.0}
  observer: {convergence_radius: 0.857, state_noise_scale: 0.0, torque_noise_std_nm: 2.2,
             u10_noise_std_m: 2.4e-4}
grid:
  mesh: [[4, 4, 8], [8, 8, 16]]
  L1: [0.8, 1.0, 1.2]
  E: [0.7, 1.0, 1.3]
  m: [0.7, 1.0, 1.3]
  torque_gain: [0.7, 1.0, 1.3]
plots:
  - heatmap: {x: L1, y: E, value: settle_0p02mm_ms, at: {mesh: [4, 4, 8]}}
  - heatmap: {x: L1, y: E, value: settle_0p02mm_ms, at: {mesh: [8, 8, 16]}}

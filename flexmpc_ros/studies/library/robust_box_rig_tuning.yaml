# The robustness box of issue 15 (robust_box) for the MPC with the "rig_stable" preset
# (flexmpc_ros.sim.robustness.PRESETS; tests/test_robust.py holds this file's base to it):
# box_stable with a lighter deflection weight, chosen on the box under a rig's conditions
# (robust_box_conditions_rig_tuning, docs/robustness.md).
#   flexmpc sweep robust_box_rig_tuning
study: robust_box_rig_tuning
description: >-
  MPC with the rig_stable preset (w_u10 1000, w_dtau 0.15, terminal_r 490; fading-memory
  Kalman filter, convergence radius 0.857, torque noise 2.2 N m, u10 noise 240 um, no
  independent state noise) on the 3^4 grid through the box L1 x0.8-1.2, E x0.7-1.3,
  m x0.7-1.3, torque gain x0.7-1.3.
base:
  controller: mpc
  duration_s: 4.0
  mpc: {w_u10: 1000.0, w_dtau: 0.15, terminal_r: 490.0}
  observer: {convergence_radius: 0.857, state_noise_scale: 0.0, torque_noise_std_nm: 2.2,
             u10_noise_std_m: 2.4e-4}
grid:
  L1: [0.8, 1.0, 1.2]
  E: [0.7, 1.0, 1.3]
  m: [0.7, 1.0, 1.3]
  torque_gain: [0.7, 1.0, 1.3]
plots:
  - heatmap: {x: L1, y: E, value: settle_0p02mm_ms}
  - heatmap: {x: m, y: torque_gain, value: settle_0p02mm_ms}

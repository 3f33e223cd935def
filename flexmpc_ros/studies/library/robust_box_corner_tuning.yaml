# The robustness box of issue 15 (robust_box) for the MPC with the "corner_stable" preset
# (flexmpc_ros.sim.robustness.preset_configs; tests/test_robust.py holds this file's base to
# it): the tuning chosen on the linear closed loop over the box's 16 corners. It holds the
# corners but not six plants inside the box (docs/robustness.md).
#   flexmpc sweep robust_box_corner_tuning --workers 1
study: robust_box_corner_tuning
description: >-
  MPC with the corner_stable preset (w_u10 650, w_dtau 1, terminal_r 55; observer with
  torque noise 0.6 N m, u10 noise 2.5 um, no independent state noise) on the 3^4 grid
  through the box L1 x0.8-1.2, E x0.7-1.3, m x0.7-1.3, torque gain x0.7-1.3.
base:
  controller: mpc
  duration_s: 4.0
  mpc: {w_u10: 650.0, w_dtau: 1.0, terminal_r: 55.0}
  observer: {convergence_radius: 1.0, state_noise_scale: 0.0, torque_noise_std_nm: 0.6,
             u10_noise_std_m: 2.5e-6}
grid:
  L1: [0.8, 1.0, 1.2]
  E: [0.7, 1.0, 1.3]
  m: [0.7, 1.0, 1.3]
  torque_gain: [0.7, 1.0, 1.3]
plots:
  - heatmap: {x: L1, y: E, value: settle_0p02mm_ms}
  - heatmap: {x: m, y: torque_gain, value: settle_0p02mm_ms}

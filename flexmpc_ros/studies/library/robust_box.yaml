# The robustness box of issue 15 for the MPC (nominal S0 tuning, 1 kHz, Hp 55, Hc 5) and the
# PID side by side: true plants with the crank length, Young's modulus, mass per length and
# actuator gain at 0.8/1.0/1.2, 0.7/1.0/1.3, 0.7/1.0/1.3, 0.7/1.0/1.3 times the controller's
# nominal model (the 16 corners, the face and edge midpoints and the centre), 4 s closed
# loops (long enough for the robust preset's slowest corners, robust_box_corner_tuning).
#   flexmpc sweep robust_box --workers 1
study: robust_box
description: >-
  MPC (nominal S0 tuning) and PID on the 3^4 grid through the box L1 x0.8-1.2, E x0.7-1.3,
  m x0.7-1.3, torque gain x0.7-1.3; settling time to 0.02 mm on u10_erls, unstable plants
  marked.
base:
  duration_s: 4.0
grid:
  controller: [mpc, pid]
  L1: [0.8, 1.0, 1.2]
  E: [0.7, 1.0, 1.3]
  m: [0.7, 1.0, 1.3]
  torque_gain: [0.7, 1.0, 1.3]
plots:
  - heatmap: {x: L1, y: E, value: settle_0p02mm_ms, at: {controller: mpc}}
  - heatmap: {x: L1, y: E, value: settle_0p02mm_ms, at: {controller: mpc, m: 1.0, torque_gain: 1.0}}
  - heatmap: {x: m, y: torque_gain, value: settle_0p02mm_ms, at: {controller: mpc}}
  - heatmap: {x: L1, y: E, value: settle_0p02mm_ms, at: {controller: pid}}
  - heatmap: {x: m, y: torque_gain, value: settle_0p02mm_ms, at: {controller: pid}}

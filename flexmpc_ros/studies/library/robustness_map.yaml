# Robustness map of the S0 MPC (1 kHz, Hp 55, Hc 5) over four uncertain parameters of the
# true plant: crank length, Young's modulus, mass per length and actuator gain, as factors on
# the controller's nominal model. 5 x 5 x 3 x 3 = 225 closed loops of 2 s (the nominal loop
# settles to 0.02 mm in 0.37 s; the slowest stable plants of the paper in 0.9 s).
#   flexmpc sweep robustness_map
study: robustness_map
description: >-
  S0 MPC on true plants with L1 x0.8-1.2, E x0.7-1.3, m x0.7-1.3 and torque gain x0.7-1.3;
  settling time to 0.02 mm, unstable plants marked.
base:
  controller: mpc
  duration_s: 2.0
grid:
  L1: {start: 0.8, stop: 1.2, num: 5}
  E: {start: 0.7, stop: 1.3, num: 5}
  m: [0.7, 1.0, 1.3]
  torque_gain: [0.7, 1.0, 1.3]
plots:
  - heatmap: {x: L1, y: E, value: settle_0p02mm_ms}
  - heatmap: {x: L1, y: E, value: settle_0p02mm_ms, at: {m: 1.0, torque_gain: 1.0}}
  - heatmap: {x: m, y: torque_gain, value: settle_0p02mm_ms, at: {L1: 1.0, E: 1.0}}

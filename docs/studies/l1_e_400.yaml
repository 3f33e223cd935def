# Timing study: a 20 x 20 map over crank length and Young's modulus, 400 closed loops of 1 s
# (MPC 1 kHz, scenario S0 otherwise) (docs/performance.md, "Studies").
study: l1_e_400
base: {controller: mpc, duration_s: 1.0}
grid:
  L1: {start: 0.8, stop: 1.2, num: 20}
  E: {start: 0.7, stop: 1.3, num: 20}
plots:
  - heatmap: {x: L1, y: E, value: settle_0p1mm_ms}

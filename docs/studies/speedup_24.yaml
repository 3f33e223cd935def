# Timing study: 24 closed loops of 1 s (MPC 1 kHz), run once with --workers 1 and once with
# --workers 2 to measure the speedup of the embedded LocalCluster (docs/performance.md, "Studies").
study: speedup_24
base: {controller: mpc, duration_s: 1.0}
grid:
  L1: [0.9, 0.95, 1.0, 1.05]
  E: [0.8, 0.9, 1.0, 1.1, 1.2, 1.3]

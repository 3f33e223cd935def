# Timing study: the CPU of one study point, scenario S0 (MPC 1 kHz, 4 s), eight times (the
# seeds change the points' keys, not the runs: S0 has no noise). The table's cpu_s column is
# each point's CPU on its worker (docs/performance.md, "Studies").
#   flexmpc sweep docs/studies/s0_cpu.yaml --workers 1 --out out/sweep/s0_cpu
study: s0_cpu
base: {controller: mpc, duration_s: 4.0}
grid:
  seed: [0, 1, 2, 3, 4, 5, 6, 7]

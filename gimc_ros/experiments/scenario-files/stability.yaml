# The paper's Figs. 11-14: the ball held at X, a 1.5 ms delay switched on at 0.5 s (beyond K0's
# 1.377 ms sampled delay margin). Format: docs/scenario-files.md.
version: 1
name: stability
description: "ball at X, 1.5 ms delay switched on at 0.5 s (Figs. 11-14)"
duration_s: 3.0
window_start_s: 0.5
events:
  - {t_s: 0.5, delay_s: 0.0015}
latency_s: 0.0
noise_std_m: 2.0e-6
seeds: [1]
controllers: [K0, K, GIMC_detector]

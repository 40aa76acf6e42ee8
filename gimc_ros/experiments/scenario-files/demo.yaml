# What `gimc demo` runs live (and `gimc sim --scenario demo` offline): the paper's step, then its
# stability experiment. The 1 mm step of the reference at 0.3 s, then a 1.5 ms delay (beyond K0's
# 1.377 ms sampled delay margin) at 0.8 s: K0 alone would oscillate, GIMC switches to K.
# Format: docs/scenario-files.md.
version: 1
name: demo
description: "1 mm step at 0.3 s, then a 1.5 ms delay at 0.8 s: the switch to K"
duration_s: 3.3
window_start_s: 0.3
events:
  - {t_s: 0.3, reference_m: 0.001}
  - {t_s: 0.8, delay_s: 0.0015}
latency_s: 0.0002
noise_std_m: 2.0e-6
seeds: [1]
controllers: [K0, K, GIMC_detector]

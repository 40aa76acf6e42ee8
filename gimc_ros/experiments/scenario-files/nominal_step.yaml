# The paper's Fig. 6 / 9: the 1 mm reference step (gap 5 -> 6 mm) on the nominal plant (Table I).
# Format: docs/scenario-files.md. `gimc sim --scenario nominal_step` runs this file.
version: 1
name: nominal_step
description: "1 mm step, nominal plant (Fig. 6, 9)"
duration_s: 1.2
window_start_s: 0.2
events:
  - {t_s: 0.2, reference_m: 0.001}
latency_s: 0.0
noise_std_m: 2.0e-6
seeds: [1]
controllers: [K0, K, GIMC, GIMC_detector]

# The paper's Fig. 7 / 10: Table II (mass 0.357 -> 0.197 kg and a 1 ms actuator delay) applied at
# 0.5 s to a ball levitating at X, then the 1 mm step at 1.5 s. Format: docs/scenario-files.md.
version: 1
name: perturbed_step
description: "Table II (m = 0.197 kg, 1 ms delay) at 0.5 s, 1 mm step at 1.5 s (Fig. 7, 10)"
duration_s: 2.5
window_start_s: 1.5
events:
  - {t_s: 0.5, mass_kg: 0.197}
  - {t_s: 0.5, delay_s: 0.001}
  - {t_s: 1.5, reference_m: 0.001}
latency_s: 0.0
noise_std_m: 2.0e-6
seeds: [1]
controllers: [K0, K, GIMC, GIMC_detector]

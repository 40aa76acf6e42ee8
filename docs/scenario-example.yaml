# An example scenario file (docs/scenario-files.md): the 1 mm step up and back down, with the coil
# losing 30 % of its force in between. Run it offline:
#   gimc sim --scenario-file docs/scenario-example.yaml --out out/example
version: 1
name: step_up_down_coil_fault
description: "1 mm step up at 0.2 s, coil 30 % weaker at 0.6 s, step back down at 1.2 s"
duration_s: 2.5
window_start_s: 0.2            # the metrics window; the step metrics describe the step at 0.2 s
plant: {mass_kg: 0.357}        # plant_sim_node's parameters at t = 0 (here: the nominal mass)
events:                        # in time order; t_s is the plant's time
  - {t_s: 0.2, reference_m: 0.001}    # the controller's set-point: gap 5 -> 6 mm
  - {t_s: 0.6, coil_gain: 0.7}        # a plant fault: the coil 30 % weaker
  - {t_s: 1.2, reference_m: 0.0}      # back to X = 5 mm
latency_s: 0.0003              # the offline timing model: sample -> command applied
noise_std_m: 2.0e-6
seeds: [1, 2, 3]               # one run per seed; the plot shows the first
controllers: [K0, K, GIMC_detector]
metrics: [levitated, oscillating, max_abs_deviation_m, iae, overshoot_pct, settling_time_s, switch_times_s]

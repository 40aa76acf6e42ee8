# Parameters of the plant_sim node (gimc_ros/nodes/plant_sim_node.py), ROS 2 parameter-file format:
#   plant_sim_node --ros-args --params-file params/plant_sim.yaml
# Every value is checked at start-up with the same rules as a runtime change; a bad value stops
# the node with a message naming the value and the allowed range.
plant_sim:
  ros__parameters:
    # --- read-only (start-up only) -------------------------------------------------------------
    timing: realtime            # 'realtime': 1 kHz on the wall clock (absolute deadlines);
                                # 'lockstep': sample k+1 only after the command for sample k
                                # (reproducible whatever the machine load)
    lockstep_timeout_s: 0.1     # lockstep: advance anyway after this long without a command (counted)
    seed: 0                     # sensor-noise generator seed
    true_state_every: 1         # publish true_state every N samples (1 = 1 kHz)
    wait_for_controller: true   # hold sample 0 until a controller is matched on gap/coil_current
    wait_for_subscribers: 1     # [1, 100]  gap subscribers to wait for (2: controller + recorder)
    rt_priority: 0              # SCHED_FIFO priority of the 1 kHz loop thread (0 = normal scheduling)
    # --- runtime (ros2 param set / gimc param set; applied at the next sample boundary, logged) --
    lockstep_latency_s: 0.0002  # [0, 0.01] s  lockstep: simulated controller + transport latency
    mass_kg: 0.357              # [0.05, 2.0] kg  ball mass (Table I 0.357; Table II fault 0.197)
    delay_s: 0.0                # [0, 0.01] s  injected actuator delay (0.1 ms resolution; 1.5e-3 =
                                #   the stability experiment, beyond K0's 1.377 ms delay margin)
    noise_std_m: 2.0e-6         # [0, 1e-4] m  gap-sensor white noise (standard deviation)
    force_disturbance_N: 0.0    # [-5, 5] N  constant external force, positive pushes the ball down
    sensor_gain: 1.0            # [0.5, 1.5]  sensor gain fault: measured = gain x gap + bias + noise
    sensor_bias_m: 0.0          # [-2e-3, 2e-3] m  sensor bias fault
    coil_gain: 1.0              # [0.3, 1.5]  actuator gain: scales k of (9) (0.7 = coil 30 % weaker)
    rate_hz: 1000.0             # read-only [100, 20000] Hz; not 1000 only for timing benchmarks

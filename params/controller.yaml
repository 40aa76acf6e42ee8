# Parameters of the controller node (gimc_ros/nodes/controller_node.py), ROS 2 parameter-file format:
#   controller_node --ros-args --params-file params/controller.yaml
# All runtime parameters can be changed while running (ros2 param set / gimc param set); a
# refused value is reported with the reason and changes nothing.
controller:
  ros__parameters:
    # threshold: detector threshold J_th on |r| in metres, (0, 1e-2]. Leave it out to use the
    # calibrated value stored with the controllers (gimc_ros/data/controllers.npz, ~4.8e-5 m).
    # threshold: 4.8e-5
    mode: auto            # 'auto' (the detector switch decides), 'k0' (K0 only), 'k' (q always on: K)
    reference_m: 0.0      # [-2e-3, 3e-3] m  set-point as an offset from X = 5 mm, positive = bigger gap
    rule: latched         # switch rule: memoryless (the paper's), latched, hysteresis, backoff
    switch_init: bumpless # at switch-on: bumpless (zero Q's states, observer re-seeded at the
                          #   measurement: f = q = 0), k_reset (zero K0's, observer's, Q's: K from
                          #   zero state), q_reset (zero Q's only), running (the paper's structure)
    ramp_s: 0.0           # [0, 10] s  time for q's gain to move between 0 and 1 on a switch
    # --- read-only ---------------------------------------------------------------------------
    stale_after_s: 0.01         # [0.002, 0.5] s  no measurement this long: noticed, ERROR at once
    lost_peer_timeout_s: 0.25   # [0.002, 1] s  no measurement this long: coil off (safe state), ERROR
    diagnostics_period_s: 1.0   # [0.1, 60] s  period of /diagnostics
    rt_priority: 0              # SCHED_FIFO priority of the executor thread (0 = normal scheduling)

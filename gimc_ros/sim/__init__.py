"""Simulation (no ROS): the nonlinear maglev, the offline closed loop and its metrics, and the
ROS-free real-time pieces (deadline sleep, tick scheduler) the plant node runs on."""

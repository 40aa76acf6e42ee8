"""Experiments (no ROS): the paper's scenarios, J_th calibration, studies, tables and plots."""

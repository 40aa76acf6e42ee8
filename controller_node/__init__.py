"""controller_node: the ROS 2 shell (see node.py); the mathematics it runs is in :mod:`gimc_ros`."""

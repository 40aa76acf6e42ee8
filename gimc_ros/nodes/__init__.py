"""ROS 2 nodes: thin shells around the control core."""

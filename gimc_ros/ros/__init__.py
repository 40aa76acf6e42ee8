"""The ROS 2 layer: topic table and QoS, parameter specs and validation, diagnostics, process
plumbing, the client session and the bag recorder. Only this layer (and the node packages and
the ROS commands of the CLI) imports rclpy."""

"""ROS 2 nodes of the simulator: the only modules of the package that import rclpy."""

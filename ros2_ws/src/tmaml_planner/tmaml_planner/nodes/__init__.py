"""ROS 2 nodes and clients of the planner package: the only modules that import rclpy."""

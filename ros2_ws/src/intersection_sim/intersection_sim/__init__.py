"""Unprotected-left-turn intersection simulator: a pure numpy core and a thin ROS 2 node."""

"""Test set-up: the pure core is imported from the source tree, no build needed."""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
for pkg in ('intersection_sim', 'tmaml_planner'):
    src = str(ROOT / 'ros2_ws' / 'src' / pkg)
    if src not in sys.path:
        sys.path.insert(0, src)


@pytest.fixture
def bed(tmp_path: Path):
    """Yield a private ROS domain with the test's node processes; tear it down afterwards."""
    from ros_helpers import RosTestbed  # needs rclpy: imported by the ROS tests only
    testbed = RosTestbed(tmp_path)
    try:
        yield testbed
    finally:
        testbed.close()

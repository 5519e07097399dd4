"""``ros2 launch intersection_sim sim.launch.py``: the simulator with config/sim.yaml."""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    """Start sim_node with its parameter file (``params_file:=...`` for another one)."""
    default_params = PathJoinSubstitution(
        [FindPackageShare('intersection_sim'), 'config', 'sim.yaml'])
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='parameter file of sim_node'),
        Node(package='intersection_sim', executable='sim_node', name='sim_node',
             parameters=[LaunchConfiguration('params_file')], output='screen'),
    ])

"""``ros2 launch tmaml_planner closed_loop.launch.py``: simulator and planner, closed loop.

The same run as ``tmaml_planner.cli.launcher.run_closed_loop`` (the pip-only launcher):
both nodes with their shipped parameter files, then the launch arguments on top. The
launch ends when the simulator has run its episodes.

    ros2 launch tmaml_planner closed_loop.launch.py policy:=rule_based num_episodes:=30
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    """Start sim_node and planner_node; arguments mode, policy, num_episodes, seed."""
    args = [
        DeclareLaunchArgument('mode', default_value='lockstep', choices=['lockstep', 'realtime'],
                              description='sim_node stepping mode'),
        DeclareLaunchArgument('policy', default_value='t_maml_ddpg_gated',
                              description="'rule_based', a shipped checkpoint name or a .pt path"),
        DeclareLaunchArgument('num_episodes', default_value='30',
                              description='episodes to run (0 = forever)'),
        DeclareLaunchArgument('seed', default_value='10000',
                              description='seed of the first episode; episode i uses seed + i'),
    ]
    sim = Node(
        package='intersection_sim', executable='sim_node', name='sim_node', output='screen',
        parameters=[
            PathJoinSubstitution([FindPackageShare('intersection_sim'), 'config', 'sim.yaml']),
            {'mode': ParameterValue(LaunchConfiguration('mode'), value_type=str),
             'num_episodes': ParameterValue(LaunchConfiguration('num_episodes'),
                                            value_type=int),
             'seed': ParameterValue(LaunchConfiguration('seed'), value_type=int)},
        ])
    planner = Node(
        package='tmaml_planner', executable='planner_node', name='planner_node',
        output='screen',
        parameters=[
            PathJoinSubstitution([FindPackageShare('tmaml_planner'), 'config', 'planner.yaml']),
            {'policy': ParameterValue(LaunchConfiguration('policy'), value_type=str)},
        ])
    stop_when_done = RegisterEventHandler(OnProcessExit(
        target_action=sim,
        on_exit=[EmitEvent(event=Shutdown(reason='sim_node finished its episodes'))]))
    return LaunchDescription([*args, planner, sim, stop_when_done])

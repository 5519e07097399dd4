"""``ros2 launch tmaml_planner trainer.launch.py``: trainer_node on a watched bag folder.

trainer_node with its shipped parameter file, then the launch arguments on top. It trains
on every complete bag that appears in ``watch_dir`` (for example the ``bag_path`` folders
of sim_node runs) and rewrites ``output`` after each round; a planner_node running that
file picks it up with ``ros2 service call /planner_node/reload std_srvs/srv/Trigger``.

    ros2 launch tmaml_planner trainer.launch.py watch_dir:=bags output:=bag_policy.pt
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    """Start trainer_node; arguments watch_dir, output, algorithm, updates_per_bag."""
    args = [
        DeclareLaunchArgument('watch_dir', default_value='bags',
                              description='folder of bag directories to train on'),
        DeclareLaunchArgument('output', default_value='bag_policy.pt',
                              description='policy checkpoint written after each round'),
        DeclareLaunchArgument('algorithm', default_value='t_ddpg',
                              choices=['ddpg', 't_ddpg', 't_maml_ddpg'],
                              description='model to learn'),
        DeclareLaunchArgument('updates_per_bag', default_value='2000',
                              description='gradient updates per new bag'),
    ]
    trainer = Node(
        package='tmaml_planner', executable='trainer_node', name='trainer_node',
        output='screen',
        parameters=[
            PathJoinSubstitution([FindPackageShare('tmaml_planner'), 'config', 'trainer.yaml']),
            {'watch_dir': ParameterValue(LaunchConfiguration('watch_dir'), value_type=str),
             'output': ParameterValue(LaunchConfiguration('output'), value_type=str),
             'algorithm': ParameterValue(LaunchConfiguration('algorithm'), value_type=str),
             'updates_per_bag': ParameterValue(LaunchConfiguration('updates_per_bag'),
                                               value_type=int)},
        ])
    return LaunchDescription([*args, trainer])

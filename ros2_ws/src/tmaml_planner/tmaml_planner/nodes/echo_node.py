"""Benchmark baseline: answers each traffic_state with a fixed command, no policy."""

from __future__ import annotations

from rclpy.node import Node

from intersection_sim.conversions import command_to_msg
from intersection_sim.nodes.spin import run_node
from intersection_sim.state import SOURCE_POLICY, Command
from tmaml_msgs.msg import AccelCommand, TrafficState
from tmaml_planner.nodes.planner_node import RELIABLE


class EchoNode(Node):
    """Decodes nothing but the header and step; publishes a zero acceleration."""

    def __init__(self) -> None:
        """Wire the echo."""
        super().__init__('echo_node')
        self.pub = self.create_publisher(AccelCommand, 'accel_cmd', RELIABLE)
        self.create_subscription(TrafficState, 'traffic_state', self._on_state, RELIABLE)

    def _on_state(self, msg: TrafficState) -> None:
        cmd = Command(episode_id=msg.episode_id, step=msg.step, acceleration=0.0,
                      source=SOURCE_POLICY, policy='echo')
        self.pub.publish(command_to_msg(cmd, AccelCommand, msg.header))


def main(args: list[str] | None = None) -> None:
    """Entry point of ``ros2 run tmaml_planner echo_node``."""
    run_node(EchoNode, args, name='echo_node', package='tmaml_planner')


if __name__ == '__main__':
    main()

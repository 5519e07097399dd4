"""Print how often messages arrive on a topic (no ros2cli needed).

The pip-only set-up has no ``ros2 topic hz``; this does the same for any topic whose message
type is importable here (ours, std_msgs, ...):

  topic_rate /traffic_state                    # ros2 topic hz /traffic_state
  topic_rate /car1/accel_cmd --duration 10     # stop after 10 s

It waits for a publisher, finds the topic's type in the ROS graph, subscribes with a
best-effort QoS (which matches reliable publishers too) without decoding the messages, and
prints the rate over the last ``--window`` messages once every ``--period`` s.
Exit codes: 0 after ``--duration`` or Ctrl-C, 2 when no publisher of the topic appeared or
its type cannot be imported.
"""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Any

import rclpy
import tyro
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data

from tmaml_planner.metrics import RateMeter
from tmaml_planner.nodes.tools import run_tool

PROG = 'topic_rate'


@dataclass(frozen=True)
class RateOptions:
    """Options.

    Attributes:
        topic: the topic (relative names resolve in the root namespace: traffic_state is
            /traffic_state).
        window: the rate is over the last this many messages.
        period: s between two printed lines.
        duration: stop after this many s (0: until Ctrl-C).
        wait_s: s to wait for a publisher of the topic.
    """

    topic: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar='TOPIC')]
    window: int = 100
    period: float = 1.0
    duration: float = 0.0
    wait_s: float = 10.0


def message_class(type_name: str) -> Any:
    """Import ``pkg/msg/Name`` (the graph's type string) as a message class.

    Raises:
        ValueError: not a message type string, or not importable here.
    """
    parts = type_name.split('/')
    if len(parts) != 3 or parts[1] != 'msg':
        raise ValueError(f'{type_name!r} is not a message type (pkg/msg/Name)')
    try:
        return getattr(importlib.import_module(f'{parts[0]}.msg'), parts[2])
    except (ImportError, AttributeError):
        raise ValueError(f'message type {type_name} is not importable here: install or '
                         f'source its package') from None


def find_type(node: Node, topic: str, wait_s: float) -> str:
    """Wait until ``topic`` has a publisher; return its type string."""
    deadline = time.monotonic() + wait_s
    while True:
        types = dict(node.get_topic_names_and_types())
        if topic in types and node.count_publishers(topic) > 0:
            return str(types[topic][0])
        if time.monotonic() >= deadline:
            seen = sorted(t for t in types if not t.startswith(('/rosout', '/parameter_events')))
            raise ValueError(f'no publisher of {topic} after {wait_s:g} s (topics seen: '
                             f'{seen or "none"}; is ROS_DOMAIN_ID the publisher\'s?)')
        rclpy.spin_once(node, timeout_sec=0.1)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run tmaml_planner topic_rate``."""
    try:
        opts = tyro.cli(RateOptions, prog=PROG, description=__doc__, args=argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if opts.window < 1 or opts.period <= 0 or opts.duration < 0 or opts.wait_s < 0:
        print(f'{PROG}: --window must be >= 1, --period > 0, --duration and --wait-s >= 0',
              file=sys.stderr)
        return 2
    topic = '/' + opts.topic.lstrip('/')
    return run_tool(PROG, lambda node: watch(node, topic, opts))


def watch(node: Node, topic: str, opts: RateOptions) -> int:
    """Wait for a publisher of ``topic``, then print its rate until ``opts.duration``."""
    meter = RateMeter(opts.window)
    try:
        type_name = find_type(node, topic, opts.wait_s)
        msg_type = message_class(type_name)
    except ValueError as exc:
        print(f'{PROG}: {exc}', file=sys.stderr)
        return 2
    node.create_subscription(msg_type, topic, lambda _raw: meter.add(time.monotonic()),
                             qos_profile_sensor_data, raw=True)
    print(f'{PROG}: {topic} ({type_name})', flush=True)
    start = next_print = time.monotonic()
    printed = 0
    try:
        while not opts.duration or time.monotonic() - start < opts.duration:
            rclpy.spin_once(node, timeout_sec=0.05)
            if time.monotonic() >= next_print + opts.period:
                next_print = time.monotonic()
                stats = meter.stats()
                if meter.count == printed:
                    line = 'no new messages' if printed else 'no messages yet'
                else:
                    line = str(stats) if stats else f'{meter.count} message(s) so far'
                printed = meter.count
                print(f'{topic}: {line}', flush=True)
    except (KeyboardInterrupt, ExternalShutdownException):    # Ctrl-C ends a watch: a summary
        pass
    stats = meter.stats()
    print(f'{topic}: {meter.count} messages in {time.monotonic() - start:.1f} s'
          + (f'; last {stats}' if stats else ''), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""Call a std_srvs/Trigger service, such as sim_node's ``~/reset`` (no ros2cli needed).

  trigger /sim_node/reset             # ros2 service call /sim_node/reset std_srvs/srv/Trigger
  trigger /car1/planner_node/reload   # (planner_policy reload does the same for a planner)

Prints the service's message. Exit codes: 0 success, 1 the service answered failure, 2 no
such service answered within ``--wait-s``.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated

import rclpy
import tyro
from rclpy.executors import ExternalShutdownException
from std_srvs.srv import Trigger

PROG = 'trigger'


@dataclass(frozen=True)
class TriggerOptions:
    """Options.

    Attributes:
        service: the service's full name (e.g. /sim_node/reset).
        wait_s: s to wait for the service and for its answer.
    """

    service: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar='SERVICE')]
    wait_s: float = 10.0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run tmaml_planner trigger``."""
    try:
        opts = tyro.cli(TriggerOptions, prog=PROG, description=__doc__, args=argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    name = '/' + opts.service.strip('/')
    rclpy.init()
    node = rclpy.create_node(f'trigger_{os.getpid()}', start_parameter_services=False)
    try:
        client = node.create_client(Trigger, name)
        if not client.wait_for_service(timeout_sec=opts.wait_s):
            print(f'{PROG}: no service {name} after {opts.wait_s:g} s: is its node running, '
                  f'on this ROS_DOMAIN_ID, under this name?', file=sys.stderr)
            return 2
        future = client.call_async(Trigger.Request())
        rclpy.spin_until_future_complete(node, future, timeout_sec=opts.wait_s)
        answer = future.result() if future.done() else None
        if answer is None:
            print(f'{PROG}: {name} did not answer within {opts.wait_s:g} s', file=sys.stderr)
            return 2
        print(f'{PROG}: {name}: {answer.message}',
              file=sys.stdout if answer.success else sys.stderr)
        return 0 if answer.success else 1
    except (KeyboardInterrupt, ExternalShutdownException):    # Ctrl-C, SIGTERM
        return 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())

"""Call a std_srvs/Trigger service, such as sim_node's ``~/reset`` (no ros2cli needed).

  trigger /sim_node/reset             # ros2 service call /sim_node/reset std_srvs/srv/Trigger
  trigger /car1/planner_node/reload   # (planner_policy reload does the same for a planner)

Prints the service's message. Exit codes: 0 success, 1 the service answered failure, 2 no
such service answered within ``--wait-s``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated

import tyro
from rclpy.node import Node
from std_srvs.srv import Trigger

from tmaml_planner.nodes.tools import call_service, run_tool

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

    def body(node: Node) -> int:
        answer = call_service(node, Trigger, name, Trigger.Request(), opts.wait_s)
        print(f'{PROG}: {name}: {answer.message}',
              file=sys.stdout if answer.success else sys.stderr)
        return 0 if answer.success else 1

    return run_tool(PROG, body)

if __name__ == '__main__':
    sys.exit(main())

"""Show, switch or reload a running planner_node's policy (no ros2cli needed).

The pip-only set-up has no ``ros2 param`` or ``ros2 service``; this does what they would do
for the planner, through the node's own parameter services and its ``~/reload`` service:

  planner_policy get                  # ros2 param get /planner_node policy
  planner_policy set t_ddpg           # ros2 param set /planner_node policy t_ddpg
  planner_policy reload               # ros2 service call /planner_node/reload std_srvs/srv/Trigger

``--node /car1/planner_node`` addresses a planner under a namespace or another name. The ROS
domain is the environment's (``ROS_DOMAIN_ID``). Exit codes: 0 done, 1 the planner refused
(the reason is printed; it keeps its policy), 2 no such planner answered.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Union

import tyro
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.node import Node
from std_srvs.srv import Trigger

from tmaml_planner.nodes.tools import call_service, run_tool

PROG = 'planner_policy'
WHO = 'the planner (--node)'


@dataclass(frozen=True)
class GetCommand:
    """Print the planner's ``policy`` parameter.

    Attributes:
        node: the planner's full name (e.g. /car1/planner_node under a namespace).
        wait_s: s to wait for the planner to answer.
    """

    node: str = '/planner_node'
    wait_s: float = 10.0


@dataclass(frozen=True)
class SetCommand:
    """Set the planner's ``policy``: it loads and checks the new one before switching.

    Attributes:
        policy: 'rule_based', a shipped checkpoint name (t_maml_ddpg_gated, t_ddpg_gated,
            ddpg, t_ddpg, t_maml_ddpg) or a .pt path.
        node: the planner's full name (e.g. /car1/planner_node under a namespace).
        wait_s: s to wait for the planner to answer (loading a checkpoint included).
    """

    policy: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar='POLICY')]
    node: str = '/planner_node'
    wait_s: float = 10.0


@dataclass(frozen=True)
class ReloadCommand:
    """Ask the planner to reload its checkpoint file if a trainer rewrote it.

    Attributes:
        node: the planner's full name (e.g. /car1/planner_node under a namespace).
        wait_s: s to wait for the planner to answer (loading a checkpoint included).
    """

    node: str = '/planner_node'
    wait_s: float = 10.0


Command = Union[  # noqa: UP007 (tyro reads the Annotated subcommand names from a Union)
    Annotated[GetCommand, tyro.conf.subcommand('get', description=GetCommand.__doc__)],
    Annotated[SetCommand, tyro.conf.subcommand('set', description=SetCommand.__doc__)],
    Annotated[ReloadCommand, tyro.conf.subcommand('reload',
                                                  description=ReloadCommand.__doc__)],
]


def parse_args(argv: Sequence[str] | None = None) -> GetCommand | SetCommand | ReloadCommand:
    """Parse the command line (``--help`` and usage errors exit, as argparse does)."""
    return tyro.cli(Command, prog=PROG, description=__doc__,  # type: ignore[call-overload]
                    args=argv)


def full_name(node: str) -> str:
    """``planner_node`` -> ``/planner_node``; a trailing / is dropped."""
    return '/' + node.strip('/')


def run(cmd: GetCommand | SetCommand | ReloadCommand, node: Node) -> int:
    """Carry out ``cmd`` through ``node``; print the outcome; return the exit code."""
    target = full_name(cmd.node)
    if isinstance(cmd, GetCommand):
        got = call_service(node, GetParameters, f'{target}/get_parameters',
                    GetParameters.Request(names=['policy']), cmd.wait_s, WHO, resend=True)
        if not got.values or got.values[0].type != ParameterType.PARAMETER_STRING:
            print(f'{PROG}: {target} has no policy parameter: is it a planner_node?',
                  file=sys.stderr)
            return 2
        print(got.values[0].string_value)
        return 0
    if isinstance(cmd, SetCommand):
        value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=cmd.policy)
        res = call_service(node, SetParameters, f'{target}/set_parameters',
                    SetParameters.Request(parameters=[Parameter(name='policy', value=value)]),
                    cmd.wait_s, WHO, resend=True)
        result = res.results[0]
        if not result.successful:
            print(f'{PROG}: {target} refused policy {cmd.policy!r} and keeps its policy: '
                  f'{result.reason}', file=sys.stderr)
            return 1
        print(f'{PROG}: {target} now runs policy {cmd.policy!r}')
        return 0
    answer = call_service(node, Trigger, f'{target}/reload', Trigger.Request(), cmd.wait_s,
                          WHO, resend=True)
    print(f'{PROG}: {target}: {answer.message}',
          file=sys.stdout if answer.success else sys.stderr)
    return 0 if answer.success else 1


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run tmaml_planner planner_policy``."""
    try:
        cmd = parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    return run_tool(PROG, lambda node: run(cmd, node))

if __name__ == '__main__':
    sys.exit(main())

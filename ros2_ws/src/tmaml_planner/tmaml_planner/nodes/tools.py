"""What the pip-only tools (planner_policy, trigger, topic_rate) share: a short-lived node.

:func:`run_tool` brings up rclpy and a node, runs the tool's body with it and turns the ways a
tool ends into exit codes; :func:`call_service` is a bounded service call.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


class UnansweredError(Exception):
    """A service or topic did not answer within the wait: exit code 2."""


def call_service(node: Node, srv_type: Any, name: str, request: Any, wait_s: float,
                 who: str = 'its node') -> Any:
    """Call service ``name``: wait up to ``wait_s`` for it, then as long for the answer.

    Raises:
        UnansweredError: no such service, or no answer, in time (``who`` names the server
            in the message).
    """
    client = node.create_client(srv_type, name)
    if not client.wait_for_service(timeout_sec=wait_s):
        raise UnansweredError(f'no service {name} after {wait_s:g} s: is {who} running, on '
                              f'this ROS_DOMAIN_ID, under this name?')
    future = client.call_async(request)
    rclpy.spin_until_future_complete(node, future, timeout_sec=wait_s)
    if not future.done() or future.result() is None:
        raise UnansweredError(f'{name} did not answer within {wait_s:g} s')
    return future.result()


def run_tool(prog: str, body: Callable[[Node], int]) -> int:
    """Run ``body`` with a fresh node; return its exit code.

    :class:`UnansweredError` is one ``<prog>: ...`` line and exit code 2; Ctrl-C or SIGTERM
    ends the tool quietly (exit code 130).
    """
    rclpy.init()
    node = rclpy.create_node(f'{prog}_{os.getpid()}', start_parameter_services=False)
    try:
        return body(node)
    except UnansweredError as exc:
        print(f'{prog}: {exc}', file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):    # Ctrl-C, SIGTERM
        return 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()

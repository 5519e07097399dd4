"""What the pip-only tools (planner_policy, trigger, topic_rate) share: a short-lived node.

:func:`run_tool` brings up rclpy and a node, runs the tool's body with it and turns the ways a
tool ends into exit codes; :func:`call_service` is a bounded service call.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


class UnansweredError(Exception):
    """A service or topic did not answer within the wait: exit code 2."""


RESEND_S = 2.0     # s without an answer before the request is sent again


def call_service(node: Node, srv_type: Any, name: str, request: Any, wait_s: float,
                 who: str = 'its node', resend: bool = False) -> Any:
    """Call service ``name``: wait up to ``wait_s`` for it, then as long for the answer.

    With ``resend`` (for idempotent requests only: a get, a set to a value, a reload of a
    file) the request is sent again every :data:`RESEND_S` seconds without an answer: a
    server that has not yet discovered this client's response reader drops its response
    ("failed to send response (timeout)" in its log), which happens on a loaded machine
    right after the service appears.

    Raises:
        UnansweredError: no such service, or no answer, in time (``who`` names the server
            in the message).
    """
    client = node.create_client(srv_type, name)
    if not client.wait_for_service(timeout_sec=wait_s):
        raise UnansweredError(f'no service {name} after {wait_s:g} s: is {who} running, on '
                              f'this ROS_DOMAIN_ID, under this name?')
    deadline = time.monotonic() + wait_s
    while True:
        future = client.call_async(request)
        left = deadline - time.monotonic()
        step = min(left, RESEND_S) if resend else left
        rclpy.spin_until_future_complete(node, future, timeout_sec=max(step, 0.0))
        if future.done() and future.result() is not None:
            return future.result()
        client.remove_pending_request(future)
        if time.monotonic() >= deadline:
            raise UnansweredError(f'{name} did not answer within {wait_s:g} s')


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

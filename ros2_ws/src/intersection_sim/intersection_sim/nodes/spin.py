"""One ``main()`` for every node of the workspace: init, build, spin, clean shutdown."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TypeVar

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.task import Future

N = TypeVar('N', bound=Node)

FLUSH_S = 0.2   # s, lets the last messages leave before the participant goes


def run_node(make: Callable[[], N], args: list[str] | None, *, name: str,
             until: Callable[[N], Future | None] | None = None,
             exit_code: Callable[[N], int] | None = None,
             startup_errors: tuple[type[Exception], ...] = ()) -> None:
    """Run one node until Ctrl-C, an external shutdown or ``until(node)`` completes.

    Args:
        make: builds the node (after ``rclpy.init``).
        args: command-line arguments for ``rclpy.init`` (``None``: ``sys.argv``).
        name: the executable's name, for the one-line start-up error.
        until: returns the node's future that ends the run; without it, or when it returns
            ``None``, the node spins until shutdown.
        exit_code: the process's exit status once ``until`` completed.
        startup_errors: exceptions printed as ``<name>: cannot start: <error>`` with exit
            status 2 instead of a traceback (bad parameters, checkpoints, files).

    Raises:
        SystemExit: with a non-zero status on a start-up error or a failed run.
    """
    rclpy.init(args=args)
    node: N | None = None
    code = 0
    try:
        node = make()
        done = until(node) if until is not None else None
        if done is None:
            rclpy.spin(node)
        else:
            rclpy.spin_until_future_complete(node, done)
            code = exit_code(node) if exit_code is not None else 0
            time.sleep(FLUSH_S)
    except startup_errors as exc:
        print(f'{name}: cannot start: {exc}', file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    if code:
        raise SystemExit(code)

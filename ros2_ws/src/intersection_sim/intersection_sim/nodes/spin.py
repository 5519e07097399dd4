"""One ``main()`` for every node of the workspace: ``--help``, init, build, spin, shutdown."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

import rclpy
from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.task import Future

N = TypeVar('N', bound=Node)

FLUSH_S = 0.2   # s, lets the last messages leave before the participant goes
# rclpy's own refusals of a parameter value (out of a declared range, of another type):
# bad input at start-up for every node.
PARAMETER_ERRORS = (InvalidParameterValueException, InvalidParameterTypeException)


def wants_help(args: Sequence[str] | None) -> bool:
    """Whether ``-h`` / ``--help`` comes before any ``--ros-args`` (``None``: ``sys.argv``)."""
    argv = list(sys.argv[1:] if args is None else args[1:])
    if '--ros-args' in argv:
        argv = argv[:argv.index('--ros-args')]
    return '-h' in argv or '--help' in argv


def help_text(package: str, name: str, params_file: str | None = None) -> str:
    """Usage and every parameter with its default, from the package's ``config/`` file.

    The shipped parameter file ``params_file`` lists every declared parameter with its
    default and a comment (``tests/test_config.py`` keeps it equal to the declarations).
    """
    usage = (f'usage: ros2 run {package} {name} [--ros-args (-p NAME:=VALUE | '
             f'--params-file FILE | -r __ns:=/NS) ...]')
    if params_file is None:
        return f'{usage}\n\n{name} has no ROS parameters of its own.'
    try:
        config = Path(get_package_share_directory(package)) / 'config'
    except PackageNotFoundError:
        return f'{usage}\n(package {package} is not installed: no parameter list)'
    lines = (config / params_file).read_text().splitlines()
    start = lines.index('  ros__parameters:') + 1
    params = [line for line in lines[start:] if line.startswith('    ')]
    return '\n'.join([usage, '', f'ROS parameters with their defaults ({params_file} of '
                      f'{package}; set them with -p or --params-file):', *params])


def run_node(make: Callable[[], N], args: list[str] | None, *, name: str, package: str,
             params_file: str | None = None,
             until: Callable[[N], Future | None] | None = None,
             exit_code: Callable[[N], int] | None = None,
             startup_errors: tuple[type[Exception], ...] = (),
             run_errors: tuple[type[Exception], ...] = ()) -> None:
    """Run one node until Ctrl-C, an external shutdown or ``until(node)`` completes.

    ``-h`` / ``--help`` (before ``--ros-args``) prints :func:`help_text` and returns.

    Args:
        make: builds the node (after ``rclpy.init``).
        args: command-line arguments for ``rclpy.init`` (``None``: ``sys.argv``).
        name: the executable's name, for the one-line start-up error.
        package: the ROS package it belongs to (for ``--help``).
        params_file: its shipped parameter file in the package's ``config/`` (for ``--help``).
        until: returns the node's future that ends the run; without it, or when it returns
            ``None``, the node spins until shutdown.
        exit_code: the process's exit status once ``until`` completed.
        startup_errors: exceptions raised while building the node (bad parameters,
            checkpoints, files), printed as one line ``<name>: cannot start: <error>`` with
            exit status 2 instead of a traceback; rclpy's parameter refusals always are.
        run_errors: exceptions raised later that end the run the same way, as
            ``<name>: stopped: <error>`` (anything else keeps its traceback).

    Raises:
        SystemExit: with a non-zero status on a start-up error or a failed run.
    """
    if wants_help(args):
        print(help_text(package, name, params_file))
        return
    refused: tuple[type[Exception], ...] = (*startup_errors, *PARAMETER_ERRORS)
    rclpy.init(args=args)
    node: N | None = None
    code = 0
    try:
        try:
            node = make()
        except refused as exc:
            print(f'{name}: cannot start: {exc}', file=sys.stderr)
            raise SystemExit(2) from None
        done = until(node) if until is not None else None
        if done is None:
            rclpy.spin(node)
        else:
            rclpy.spin_until_future_complete(node, done)
            code = exit_code(node) if exit_code is not None else 0
            time.sleep(FLUSH_S)
    except run_errors as exc:
        print(f'{name}: stopped: {exc}', file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    if code:
        raise SystemExit(code)

"""One ``main()`` for every node of the workspace: ``--help``, init, build, spin, shutdown."""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import TypeVar

import rclpy
from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

N = TypeVar('N', bound=Node)

FLUSH_S = 0.2   # s, lets the last messages leave before the participant goes
# s, the longest the executor waits before Python runs a pending signal handler: a blocked
# rcl wait does not return on a signal, and Python handlers run only between bytecodes.
POLL_S = 0.1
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


class StopRequest:
    """SIGINT and SIGTERM as a request to stop the node between callbacks, never inside one.

    rclpy's own handlers let Python raise ``KeyboardInterrupt`` wherever the main thread is,
    for example halfway through a bag chunk or a checkpoint being written, which leaves a
    torn file behind a complete ``metadata.yaml``. This one only records the signal; the
    spin loop of :func:`run_node` checks it after each callback and then shuts down the
    node as after any other end. A second signal, once a stop is pending, gets the
    operating system's default action (the process ends at once, as after SIGKILL: bags
    are truncated and recoverable).
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        """Nothing requested; no handler installed yet."""
        self.signum: int | None = None      # the signal that asked the node to stop
        self._previous: dict[int, object] = {}

    def install(self) -> StopRequest:
        """Handle :attr:`SIGNALS` (only the main thread can; elsewhere nothing changes)."""
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._previous[s] = signal.signal(s, self._on_signal)
        return self

    def restore(self) -> None:
        """Put back the handlers :meth:`install` replaced."""
        for s, handler in self._previous.items():
            signal.signal(s, handler)    # type: ignore[arg-type]
        self._previous.clear()

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        del frame
        if self.signum is None:
            self.signum = signum
            for s in self._previous:
                signal.signal(s, signal.SIG_DFL)    # the next signal ends the process


def run_node(make: Callable[[], N], args: list[str] | None, *, name: str, package: str,
             params_file: str | None = None,
             until: Callable[[N], Future | None] | None = None,
             exit_code: Callable[[N], int] | None = None,
             startup_errors: tuple[type[Exception], ...] = (),
             run_errors: tuple[type[Exception], ...] = ()) -> None:
    """Run one node until Ctrl-C, SIGTERM, an external shutdown or ``until(node)`` completes.

    ``-h`` / ``--help`` (before ``--ros-args``) prints :func:`help_text` and returns. A signal
    ends the run after the callback it arrived in (:class:`StopRequest`), with exit status 0.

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
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = StopRequest()
    executor: SingleThreadedExecutor | None = None
    node: N | None = None
    code = 0
    try:
        stop.install()
        executor = SingleThreadedExecutor()
        try:
            node = make()
        except refused as exc:
            print(f'{name}: cannot start: {exc}', file=sys.stderr)
            raise SystemExit(2) from None
        done = until(node) if until is not None else None
        executor.add_node(node)
        while stop.signum is None and rclpy.ok() and (done is None or not done.done()):
            executor.spin_once(timeout_sec=POLL_S)
        if stop.signum is not None:
            node.get_logger().info(f'{signal.Signals(stop.signum).name} received: stopping')
        elif done is not None and done.done():
            code = exit_code(node) if exit_code is not None else 0
            time.sleep(FLUSH_S)
    except run_errors as exc:
        print(f'{name}: stopped: {exc}', file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass    # a signal before the handlers were installed, or rclpy.shutdown elsewhere
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        stop.restore()
    if code:
        raise SystemExit(code)

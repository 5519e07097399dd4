"""Open-loop replay through a real planner_node process: recorded states out, commands back.

:func:`run_open_loop` starts ``planner_node`` on a private ROS domain, publishes the states
of an :func:`tmaml_planner.recorded.replay.open_loop_plan` from an in-process rclpy node (each
stamped with the current time, so the planner's staleness check sees a live stream), and
collects the AccelCommand answering each one, matched by the echoed header stamp.
Two paces: ``recorded`` publishes each state at its recorded offset from the first whatever
the planner does (a planner slower than the recording falls behind and may drop states);
``answer`` publishes the next state as soon as the previous one is answered. With either,
the first state is published again every ``FIRST_RESEND_S`` until it is answered (a state
written just after discovery can be lost), and the pace starts from that answer.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import rclpy
from builtin_interfaces.msg import Time
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from intersection_sim.conversions import command_from_msg, snapshot_to_msg
from tmaml_msgs.msg import AccelCommand, TrafficState, VehicleState
from tmaml_planner.cli.launcher import LaunchError, isolated_env, start_node, stop_node
from tmaml_planner.nodes.planner_node import RELIABLE
from tmaml_planner.recorded.replay import Answer, OpenLoopRequest

PACES = ('recorded', 'answer')


class OpenLoopClient:
    """An rclpy node in its own context: publishes traffic_state, hears accel_cmd."""

    def __init__(self, domain_id: int) -> None:
        """Create the context, node, publisher and subscription on ``domain_id``."""
        self.context = rclpy.Context()
        rclpy.init(args=['bag_eval'], context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('bag_eval_open_loop', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.pub = self.node.create_publisher(TrafficState, 'traffic_state', RELIABLE)
        self.sub = self.node.create_subscription(AccelCommand, 'accel_cmd', self._on_cmd,
                                                 RELIABLE)
        self.sent: dict[tuple[int, int], tuple[int, float]] = {}   # stamp -> (index, t)
        self.answers: list[Answer | None] = []
        self._last_ns = 0

    def _on_cmd(self, msg: Any) -> None:
        now = time.perf_counter()
        cmd = command_from_msg(msg)
        hit = self.sent.get(cmd.stamp) if cmd.stamp is not None else None
        if hit is None or self.answers[hit[0]] is not None:
            return                      # not one of ours, or answered already
        index, t_pub = hit
        self.answers[index] = Answer.to(cmd, now - t_pub)

    def connected(self) -> bool:
        """Whether the planner's subscription and publisher are matched."""
        return self.pub.get_subscription_count() >= 1 and self.sub.get_publisher_count() >= 1

    def publish(self, index: int, req: OpenLoopRequest) -> None:
        """Publish request ``index`` with a fresh, unique stamp."""
        ns = max(self.node.get_clock().now().nanoseconds, self._last_ns + 1)
        self._last_ns = ns
        sec, nanosec = divmod(ns, 10**9)
        msg = snapshot_to_msg(req.snap, TrafficState, VehicleState,
                              stamp=Time(sec=sec, nanosec=nanosec))
        self.sent[(msg.header.stamp.sec, msg.header.stamp.nanosec)] = (index,
                                                                      time.perf_counter())
        self.pub.publish(msg)

    def spin_until(self, deadline: float, done: Any = None) -> None:
        """Spin until the monotonic ``deadline`` or until ``done()`` holds."""
        while time.monotonic() < deadline and not (done is not None and done()):
            self.executor.spin_once(timeout_sec=min(0.01, max(deadline - time.monotonic(),
                                                              0.0)))

    def close(self) -> None:
        """Destroy the node and shut its context down."""
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


FIRST_RESEND_S = 0.25   # s between copies of the first state until the planner answers it


def run_open_loop(plan: Sequence[OpenLoopRequest], policy: str, *, pace: str = 'recorded',
                  answer_timeout: float = 2.0, startup_timeout: float = 60.0,
                  log_dir: Path, planner_params: Mapping[str, Any] | None = None,
                  domain_id: int | None = None) -> list[Answer | None]:
    """Publish ``plan`` to a fresh planner_node running ``policy``; return its answers.

    Args:
        plan: the requests, in order.
        policy: the planner's ``policy`` parameter.
        pace: ``recorded`` or ``answer`` (see the module docstring).
        answer_timeout: s to wait for an answer (``answer`` pace), or after the last
            publication for the missing ones.
        startup_timeout: s for the planner to start and be discovered.
        log_dir: where ``planner_node.log`` goes.
        planner_params: more planner parameters (e.g. ``torch_threads``).
        domain_id: ROS domain (a random private one by default).

    Returns:
        one answer per request, None for a state never answered.

    Raises:
        LaunchError: the planner exited, was not discovered in time, or answered none of
            the first ten states (``answer`` pace).
    """
    if pace not in PACES:
        raise ValueError(f'pace must be one of {PACES}, got {pace!r}')
    env = isolated_env(domain_id)
    log = log_dir / 'planner_node.log'
    proc = start_node('tmaml_planner', 'planner_node',
                      {'policy': policy, **(planner_params or {})}, env, log)
    client: OpenLoopClient | None = None

    def check_alive() -> None:
        if proc.poll() is not None:
            tail = log.read_text(errors='replace')[-1500:] if log.exists() else ''
            raise LaunchError(f'planner_node exited with code {proc.returncode}; see {log}'
                              f'\n{tail}')

    try:
        client = OpenLoopClient(int(env['ROS_DOMAIN_ID']))
        client.answers = [None] * len(plan)
        deadline = time.monotonic() + startup_timeout
        while not client.connected():
            check_alive()
            if time.monotonic() > deadline:
                raise LaunchError(f'planner_node not discovered within {startup_timeout:.0f} '
                                  f's; see {log}')
            client.spin_until(time.monotonic() + 0.05)
        answers = client.answers
        # Discovery is not symmetric: a state written right after the match can be lost. The
        # first state goes out until it is answered (a repeated state gets the command
        # already sent), then the clock starts.
        while plan and answers[0] is None:
            check_alive()
            if time.monotonic() > deadline:
                raise LaunchError(f'planner_node did not answer the first state within '
                                  f'{startup_timeout:.0f} s; see {log}')
            client.publish(0, plan[0])
            client.spin_until(time.monotonic() + FIRST_RESEND_S, lambda: answers[0] is not None)
        t0 = time.monotonic() - (plan[0].offset_s if plan else 0.0)
        misses = 0
        for i, req in enumerate(plan):
            if i == 0:
                continue
            if pace == 'recorded':
                client.spin_until(t0 + req.offset_s)
                client.publish(i, req)
            else:
                client.publish(i, req)
                client.spin_until(time.monotonic() + answer_timeout,
                                  lambda i=i: answers[i] is not None)
                misses = misses + 1 if answers[i] is None else 0
                if misses >= 10:
                    check_alive()
                    raise LaunchError(f'planner_node answered none of 10 states in a row '
                                      f'({answer_timeout:.1f} s each); see {log}')
            if i % 100 == 0:
                check_alive()
        client.spin_until(time.monotonic() + answer_timeout,
                          lambda: all(a is not None for a in answers))
        check_alive()
        return list(answers)
    finally:
        if client is not None:
            client.close()
        stop_node(proc)

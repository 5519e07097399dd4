"""ROS 2 node: publishes traffic_state and episode_event, applies accel_cmd."""

from __future__ import annotations

import json
import time
from pathlib import Path

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rclpy.task import Future
from std_srvs.srv import Trigger

from intersection_sim.bags import BagError, BagWriter, OfferedQos
from intersection_sim.conversions import command_from_msg, result_to_msg, snapshot_to_msg
from intersection_sim.engine import SimConfig
from intersection_sim.layout import NAMED_LAYOUTS, parse_layouts
from intersection_sim.nodes.ros_params import declare_number, describe
from intersection_sim.nodes.spin import run_node
from intersection_sim.runner import Decision, Ignored, Kind, Mode, SimRunner
from intersection_sim.scenario import ScenarioConfig
from intersection_sim.state import EpisodeResult, TrafficSnapshot, outcome_name
from tmaml_msgs.msg import AccelCommand, EpisodeEvent, TrafficState, VehicleState

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                      history=HistoryPolicy.KEEP_LAST)
# Episode events stay available to late joiners (the last 100), like a latched topic.
EVENTS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                    history=HistoryPolicy.KEEP_LAST,
                    durability=DurabilityPolicy.TRANSIENT_LOCAL)


NOMINAL_PERIOD_S = 0.1     # the decision period of DESIGN.md and of the shipped policies


def ignored_summary(res: EpisodeResult) -> str:
    """``', 2 duplicate, 1 late commands ignored'`` ('' when none was ignored)."""
    parts = [f'{n} {name}' for n, name in ((res.duplicate_commands, 'duplicate'),
                                          (res.late_commands, 'late'),
                                          (res.mismatched_commands, 'mismatched')) if n]
    return f', {", ".join(parts)} commands ignored' if parts else ''


class SimNode(Node):
    """Thin adapter around :class:`SimRunner`."""

    def __init__(self) -> None:
        """Declare parameters, build the runner, wire topics, timers and the service."""
        super().__init__('sim_node')
        p = self.declare_parameter
        self.mode = p('mode', 'lockstep', describe('lockstep or realtime')).value
        self.rate = declare_number(
            self, 'rate_hz', 10.0, 'decision rate, Hz: realtime ticks this often; a decision '
            'period is time_scale / rate_hz s of simulated time (both modes)', 0.1, 100.0)
        self.time_scale = declare_number(
            self, 'time_scale', 1.0, 'simulated seconds per wall-clock second in realtime '
            'mode (1 = wall-clock speed); sets the decision period with rate_hz', 0.01, 100.0)
        self.planner_wait_s = declare_number(
            self, 'planner_wait_s', 10.0, 'realtime: wait this long for a planner before '
            'episode 0 (0 = do not wait), s', 0.0, 3600.0)
        layouts = p('layouts', 'A', describe(f'comma-separated layouts drawn per episode, '
                                          f'from {sorted(NAMED_LAYOUTS)}')).value
        vmin = p('min_vehicles', 3, describe('fewest oncoming vehicles', 1, 5, True)).value
        vmax = p('max_vehicles', 5, describe('most oncoming vehicles', 1, 5, True)).value
        seed = p('seed', 0, describe('seed of episode 0; episode i uses seed + i')).value
        n = p('num_episodes', 0, describe('episodes to run, 0 = forever', 0, 1_000_000,
                                       True)).value
        self.resend_s = declare_number(
            self, 'lockstep_resend_s', 1.0,
            'lockstep (and realtime before the first command of episode 0): republish the '
            'state when no command came for this long, s', 0.05, 60.0)
        self.results_path = p('results_path', '', describe(
            'append one JSON line per finished episode to this file ("" = off)')).value
        self.exit_on_finish = p('exit_on_finish', True, describe(
            'shut the node down after the last episode')).value
        self.bag_path = p('bag_path', '', describe(
            'record traffic_state, accel_cmd and episode_event into a new rosbag2 MCAP bag '
            'directory at this path ("" = off)')).value
        if self.mode not in ('lockstep', 'realtime'):
            raise ValueError(f"parameter mode must be 'lockstep' or 'realtime', "
                             f'got {self.mode!r}')
        try:
            names = parse_layouts(layouts)
        except ValueError as exc:
            raise ValueError(f'parameter layouts: {exc}') from None
        config = SimConfig(scenario=ScenarioConfig(layouts=names, min_vehicles=vmin,
                                                   max_vehicles=vmax))
        self.period = self.time_scale / self.rate
        try:
            config = config.with_period(self.period)
        except ValueError as exc:
            raise ValueError(f'parameters time_scale {self.time_scale:g} / rate_hz '
                             f'{self.rate:g}: {exc}') from None
        self.runner = SimRunner(config, seed=seed, num_episodes=n, mode=Mode(self.mode),
                                resend_s=self.resend_s, planner_wait_s=self.planner_wait_s)
        self.finished = Future()

        self.state_pub = self.create_publisher(TrafficState, 'traffic_state', RELIABLE)
        self.event_pub = self.create_publisher(EpisodeEvent, 'episode_event', EVENTS)
        self.cmd_sub = self.create_subscription(AccelCommand, 'accel_cmd', self._on_command,
                                                RELIABLE)
        self.bag: BagWriter | None = None
        if self.bag_path:
            self.bag = self._open_bag(self.bag_path)
        self.create_service(Trigger, '~/reset', self._on_reset)
        if self.mode == 'realtime':
            self.create_timer(1.0 / self.rate, self._on_tick)   # rate_hz of wall-clock time
        else:
            self.create_timer(0.1, self._on_resend_check)
        log = self.get_logger()
        speed = (f', {self.time_scale:g}x wall-clock speed at {self.rate:g} Hz'
                 if self.mode == 'realtime' else '')
        log.info(f'{self.mode} mode, layouts {names}, {vmin}-{vmax} vehicles, seed {seed}, '
                 f'episodes {n or "unlimited"}, decision period {self.period:g} s{speed}')
        if abs(self.period - NOMINAL_PERIOD_S) > 1e-9:
            log.warning(f'decision period {self.period:g} s (time_scale / rate_hz): the '
                        f'shipped policies were trained at {NOMINAL_PERIOD_S:g} s; set '
                        f'time_scale to rate_hz * {NOMINAL_PERIOD_S:g} to keep it')
        if self.mode == 'realtime' and self.planner_wait_s > 0:
            log.info(f'waiting up to {self.planner_wait_s:g} s for a planner (a subscriber of '
                     f'{self.state_pub.topic_name} and a publisher of '
                     f'{self.cmd_sub.topic_name}) to answer the first state of episode 0')
        else:
            self._apply(self.runner.on_start())

    # -- recording -----------------------------------------------------------------------
    def _open_bag(self, path: str) -> BagWriter:
        topics = {'traffic_state': self.state_pub.topic_name,
                  'accel_cmd': self.cmd_sub.topic_name,
                  'episode_event': self.event_pub.topic_name}
        qos = {'traffic_state': OfferedQos(depth=RELIABLE.depth),
               'accel_cmd': OfferedQos(depth=RELIABLE.depth),
               'episode_event': OfferedQos(depth=EVENTS.depth,
                                           durability='transient_local')}
        try:
            bag = BagWriter(path, topics=topics, qos=qos, serialize=serialize_message).open()
        except BagError as exc:
            raise ValueError(f'parameter bag_path: {exc}') from exc
        self.get_logger().info(f'recording {sorted(topics.values())} into {path}')
        return bag

    def _record(self, topic: str, msg: object) -> None:
        if self.bag is not None and self.bag.is_open:
            self.bag.write(topic, msg, self.get_clock().now().nanoseconds)

    def close_bag(self) -> None:
        """Finish the bag (MCAP summary and metadata.yaml); safe to call more than once."""
        if self.bag is not None and self.bag.is_open:
            self.bag.close()
            self.get_logger().info(f'bag {self.bag_path} closed: {self.bag.counts}')

    def destroy_node(self) -> None:
        """Close the bag, then destroy the node."""
        self.close_bag()
        super().destroy_node()

    # -- publishing ----------------------------------------------------------------------
    def _publish_state(self, snap: TrafficSnapshot) -> None:
        msg = snapshot_to_msg(snap, TrafficState, VehicleState,
                              stamp=self.get_clock().now().to_msg())
        self.state_pub.publish(msg)
        self.runner.published((msg.header.stamp.sec, msg.header.stamp.nanosec),
                              time.monotonic())
        self._record('traffic_state', msg)

    def _publish_event(self, res: EpisodeResult) -> None:
        e = result_to_msg(res, EpisodeEvent, stamp=self.get_clock().now().to_msg())
        self.event_pub.publish(e)
        self._record('episode_event', e)

    def _apply(self, d: Decision) -> None:
        """Publish and log what the runner decided."""
        log = self.get_logger()
        if d.kind is Kind.IGNORE:
            if d.ignored in (Ignored.LATE, Ignored.MISMATCHED) or d.rejected:
                log.warning(f'ignored a {d.ignored.value if d.ignored else ""} command: '
                            f'{d.reason}', throttle_duration_sec=1.0)
            elif d.ignored is Ignored.DUPLICATE:
                log.info(f'ignored a duplicate command: {d.reason}', throttle_duration_sec=1.0)
            else:
                log.debug(f'ignored command: {d.reason}')
        elif d.rejected:
            log.warning(f'rejected command for {d.rejected}; applying a comfortable stop',
                        throttle_duration_sec=1.0)
        if d.missed and d.state is not None:
            log.warning(f'no command for step {d.state.step - 1}: comfortable stop '
                        f'({d.missed} missed so far)', throttle_duration_sec=1.0)
        if d.kind is Kind.RESEND and d.state is not None:
            log.info(f'no command for step {d.state.step} after {self.resend_s:.1f} s: '
                     f'publishing it again', throttle_duration_sec=5.0)
        # The terminal state is published too (then the episode event), so the state stream
        # of an episode is complete: a recording of it rebuilds every transition.
        if d.state is not None:
            self._publish_state(d.state)
        if d.ended is not None:
            self._finish(d.ended)
        if d.kind is Kind.START and d.reason:
            log.info(f'episode 0: {d.reason}')
        elif d.kind is Kind.STEP and d.reason:
            log.info(d.reason)
        if d.start is not None:
            self._publish_event(d.start.result)
            self._publish_state(d.start.state)
        if d.finished:
            log.info('all episodes done')
            if not self.finished.done():
                self.finished.set_result(True)

    def _finish(self, res: EpisodeResult) -> None:
        self._publish_event(res)
        if self.bag is not None:
            self.bag.flush()     # a finished episode is on disk even if the node is killed
        self.get_logger().info(
            f'episode {res.episode_id} (seed {res.seed}): {outcome_name(res.outcome)} after '
            f'{res.duration:.1f} s, return {res.episode_return:.1f}, '
            f'{res.fallback_steps} fallback steps, {res.rejected_commands} rejected commands'
            f'{ignored_summary(res)}')
        if self.results_path:
            path = Path(self.results_path)
            path.parent.mkdir(parents=True, exist_ok=True)
            with path.open('a') as f:
                f.write(json.dumps(res.as_dict()) + '\n')

    # -- callbacks -----------------------------------------------------------------------
    def _on_command(self, msg: AccelCommand) -> None:
        self._record('accel_cmd', msg)   # every command received, also those refused
        self._apply(self.runner.on_command(command_from_msg(msg)))

    def _on_tick(self) -> None:
        if self.runner.waiting_for_planner:       # realtime, before episode 0 steps
            present = (self.state_pub.get_subscription_count() > 0
                       and self.cmd_sub.get_publisher_count() > 0)
            self._apply(self.runner.on_planner_check(present, time.monotonic()))
            return
        self._apply(self.runner.on_tick())

    def _on_resend_check(self) -> None:
        self._apply(self.runner.on_resend_check(time.monotonic()))

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        d = self.runner.on_reset()
        self._apply(d)
        assert d.start is not None
        response.success = True
        response.message = (f'episode {d.start.result.episode_id} restarted '
                            f'(seed {d.start.result.seed})')
        return response


def main(args: list[str] | None = None) -> None:
    """Entry point of ``ros2 run intersection_sim sim_node``."""
    def until(node: SimNode) -> Future | None:
        return node.finished if node.exit_on_finish else None
    run_node(SimNode, args, name='sim_node', package='intersection_sim',
             params_file='sim.yaml', until=until,
             startup_errors=(ValueError,))


if __name__ == '__main__':
    main()

"""ROS 2 node: learns a policy from MCAP bags and writes checkpoints the planner loads.

Bags come from the ``bags`` parameter and, with ``watch_dir``, from every new bag directory
that appears there complete (:class:`~tmaml_planner.learning.bag_training.BagWatcher`). Each round
trains ``updates_per_bag`` updates per new bag, then writes the policy (``output``) and the
resumable state next to it, both atomically. A restarted node with the same ``output``
resumes from that state. Progress goes to ``~/progress`` (std_msgs/String, one JSON object
per event) and to the log; a bag that cannot be used is logged with the reason and skipped.

With ``adapt_from`` (a meta-trained run's ``train_state.pt`` or ``networks.pt``) the node
adapts instead of training (:mod:`tmaml_planner.learning.bag_adaptation`): after each bag
it adapts the trained actor to the episodes of all bags so far, the K support episodes of
a new intersection, and writes ``output``, which a running planner_node hot-reloads.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from std_msgs.msg import String

from intersection_sim.nodes.ros_params import declare_number, describe
from intersection_sim.nodes.spin import run_node
from tmaml_planner.checkpoint import CheckpointError
from tmaml_planner.learning.bag_adaptation import AdaptationSession, BagAdapter
from tmaml_planner.learning.bag_training import (
    BagTrainer,
    BagWatcher,
    TrainingSession,
    load_train_config,
    state_path_for,
)

PROGRESS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                      history=HistoryPolicy.KEEP_LAST)


class TrainerNode(Node):
    """Thin adapter around :class:`TrainingSession`: timers, parameters, progress, logs."""

    def __init__(self) -> None:
        """Declare parameters, build (or resume) the trainer, start the timers."""
        super().__init__('trainer_node')
        p = self.declare_parameter
        bags_param = p('bags', Parameter.Type.STRING_ARRAY, describe(
            'bag directories (or .mcap files) to train on'))
        if bags_param.type_ == Parameter.Type.NOT_SET:
            # An empty list has no type on the command line or in a file: make it a typed [].
            self.set_parameters([Parameter('bags', Parameter.Type.STRING_ARRAY, [])])
        bags = list(bags_param.value or [])
        watch_dir = p('watch_dir', '', describe(
            'folder whose new bag directories are trained on once complete ("" = off)')).value
        watch_period = declare_number(self, 'watch_period_s', 1.0,
                                      'seconds between two looks at watch_dir', 0.05, 3600.0)
        algorithm = p('algorithm', 't_ddpg', describe('ddpg, t_ddpg or t_maml_ddpg')).value
        k = p('k', 0, describe('frames per state; 0 = the algorithm default (ddpg 1, else 4)',
                            0, 64, True)).value
        seed = p('seed', 0, describe('seed of networks and sampling')).value
        train_config = p('train_config', '', describe(
            'YAML of TrainConfig keys (config/train.yaml) for ddpg and maml settings; '
            'algorithm, k, seed and torch_threads here override it ("" = defaults)')).value
        threads = p('torch_threads', 1, describe('torch intra-op threads', 1, 256, True)).value
        bc_alpha = declare_number(
            self, 'bc_alpha', 0.0,
            'TD3+BC actor-loss weight for ddpg / t_ddpg; 0 = the DDPG actor loss', 0.0, 1e6)
        per_bag = p('updates_per_bag', 2000, describe(
            'gradient updates per new bag in a round', 1, 100_000_000, True)).value
        total = p('total_updates', 0, describe(
            'stop training at this many updates in all (0 = no limit)',
            0, 1_000_000_000, True)).value
        self.chunk = p('updates_per_callback', 100, describe(
            'updates between two progress messages (the node stays responsive between)',
            1, 100_000, True)).value
        output = p('output', 'bag_policy.pt', describe(
            'policy checkpoint written after each round (the planner loads it)')).value
        state_path = p('state_path', '', describe(
            'resumable state ("" = <output stem>.state.pt); resumed from when it exists')).value
        init = p('init_checkpoint', '', describe(
            'start from this policy or state checkpoint when there is no state to resume '
            '("" = from scratch)')).value
        adapt_from = p('adapt_from', '', describe(
            "adapt this meta-trained run's train_state.pt (or its networks.pt) to the bags "
            'instead of training ("" = train)')).value
        adapt_steps = p('adapt_steps', 1, describe(
            'actor steps of each adaptation (adapt_from)', 1, 1000, True)).value
        self.exit_when_done = p('exit_when_done', True, describe(
            'shut down once the listed bags are trained (without watch_dir) or '
            'total_updates is reached')).value

        self.finished = Future()
        self.exit_code = 0
        self.progress_pub = self.create_publisher(String, '~/progress', PROGRESS)
        self.session: TrainingSession | AdaptationSession
        if adapt_from:
            adapter = BagAdapter(adapt_from, steps=adapt_steps)
            self.session = AdaptationSession(adapter, output)
            self.get_logger().info(
                f'adapting {adapt_from} ({adapter.cfg.algorithm}, k={adapter.cfg.frames}) '
                f'to the bags: {adapter.maml.critic_fit_steps} critic fit steps, '
                f'{adapt_steps} actor step(s) at {adapter.maml.inner_lr}; output {output}')
            self._start_bags(bags, watch_dir, watch_period)
            return
        cfg = load_train_config(train_config or None, algorithm=algorithm, k=k, seed=seed,
                                torch_threads=threads)
        state = state_path or state_path_for(output)
        start = str(state) if _exists(state) else (init or None)
        trainer = BagTrainer(cfg, bc_alpha=bc_alpha, init=start)
        self.session = TrainingSession(trainer, output, updates_per_bag=per_bag,
                                       total_updates=total, state_path=state)
        self.get_logger().info(
            f'{cfg.algorithm} (k={cfg.frames}, seed {cfg.seed}, bc_alpha {bc_alpha}), '
            f'{per_bag} updates per bag, total {total or "unlimited"}; output {output}'
            + (f'; started from {start} ({len(trainer.bags)} bags, {trainer.updates} '
               f'updates)' if start else ''))
        for report in trainer.resume_reports:
            for w in report.warnings:
                self.get_logger().warning(f'resumed bag {report.path}: {w}')
            if report.error:
                self.get_logger().error(f'resumed state lists bag {report.path}, now '
                                        f'unusable: {report.error}')
        self._start_bags(bags, watch_dir, watch_period)

    def _start_bags(self, bags: list[str], watch_dir: str, watch_period: float) -> None:
        self.session.queue(bags)
        self.watcher = BagWatcher(watch_dir) if watch_dir else None
        if self.watcher is not None:
            self.get_logger().info(f'watching {watch_dir} for new bags every '
                                   f'{watch_period:.2f} s')
            self.create_timer(watch_period, self._on_watch)
        self.create_timer(0.05, self._on_tick)

    def _publish(self, event: dict[str, Any]) -> None:
        self.progress_pub.publish(String(data=json.dumps(event, sort_keys=True)))
        log = self.get_logger()
        kind = event['event']
        if kind == 'bag_added':
            log.info(f'bag {event["path"]}: {event["episodes"]} episodes, '
                     f'{event["transitions"]} transitions'
                     + (f' ({len(event["skipped"])} episodes left out: '
                        f'{event["skipped"][0]})' if event['skipped'] else ''))
            for w in event['warnings']:
                log.warning(f'bag {event["path"]}: {w}')
        elif kind == 'bag_skipped':
            if event['duplicate']:
                log.info(f'bag {event["path"]} was trained on already; skipped')
            else:
                path, error = event['path'], event['error']
                log.error(f'skipped bag {error if path in error else f"{path}: {error}"}')
        elif kind == 'progress':
            losses = ', '.join(f'{key} {event[key]:.3g}'
                               for key in ('critic_loss', 'actor_loss', 'meta_loss')
                               if key in event)
            log.info(f'{event["updates"]} updates (round {event["round"]}, '
                     f'{event["round_left"]} to go): {losses}', throttle_duration_sec=2.0)
        elif kind == 'checkpoint':
            log.info(f'checkpoint {event["path"]} ({event["name"]}: {event["bags_total"]} '
                     f'bags, {event["episodes_total"]} episodes, {event["updates"]} updates)')
        elif kind == 'budget_spent':
            log.info(f'total_updates reached ({event["updates"]} updates)')
        elif kind == 'diverged':
            log.error(f'training diverged after {event["updates"]} updates, stopped: '
                      f'{event["error"]}')

    def _on_watch(self) -> None:
        assert self.watcher is not None
        new = self.watcher.poll()
        if new:
            self.get_logger().info(f'new bags in {self.watcher.folder}: '
                                   f'{[p.name for p in new]}')
            self.session.queue(new)

    def _on_tick(self) -> None:
        if self.finished.done():
            return
        events = self.session.step(self.chunk)
        for e in events:
            self._publish(e)
        s = self.session
        if not s.idle or not (self.exit_when_done or s.diverged):
            return          # a diverged run stops even when watching: it cannot recover
        if s.budget_spent or self.watcher is None or s.diverged:
            if s.diverged:
                self.exit_code = 1   # the run failed; the last good checkpoint stays
            elif (s.checkpoints == 0 if isinstance(s, AdaptationSession)
                  else not _exists(s.output)):
                self.exit_code = 2   # bad input, as bag_eval
                self.get_logger().error(
                    'no usable bag: nothing was trained and no checkpoint was written '
                    '(see the skipped bags above)')
            self._publish({'event': 'done', 'exit_code': self.exit_code,
                           'updates': s.trainer.updates, 'checkpoints': s.checkpoints})
            self.finished.set_result(True)


def _exists(path: str | Path) -> bool:
    return Path(path).is_file()


def main(args: list[str] | None = None) -> None:
    """Entry point of ``ros2 run tmaml_planner trainer_node``."""
    run_node(TrainerNode, args, name='trainer_node', package='tmaml_planner',
             params_file='trainer.yaml',
             until=lambda node: node.finished,
             exit_code=lambda node: node.exit_code,
             startup_errors=(CheckpointError, ValueError, OSError),
             run_errors=(CheckpointError, ValueError, OSError))


if __name__ == '__main__':
    main()

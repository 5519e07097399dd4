"""Adapt a meta-trained actor to a new intersection from a few recorded bags (no ROS).

The product side of few-shot adaptation (:mod:`tmaml_planner.learning.few_shot`).
:class:`BagAdapter` starts from a run's ``train_state.pt``: the meta-trained actor and
critic. Planner checkpoints hold no critic, so they cannot be adapted. The complete
episodes of the bags added so far are the K support episodes. :meth:`BagAdapter.adapt`
fits the task critic on them and steps the actor, with the same procedure and settings
as the meta-training's inner step and the simulator protocol
(:func:`~tmaml_planner.learning.task_adaptation.adapt_policy`). Each adaptation starts
again from the meta-trained actor, on all the episodes so far: the result depends on
the bags, not on how many rounds delivered them.

:class:`AdaptationSession` is what ``trainer_node`` runs with ``adapt_from``. Bags are
queued, and :meth:`~AdaptationSession.step` adds them and writes the adapted policy
(``output``, atomically) after each bag that brought episodes. A running planner_node
whose ``policy`` is that file hot-reloads it, safety gate and all.
"""

from __future__ import annotations

import os
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from intersection_sim.reward import REWARDS
from tmaml_planner.checkpoint import make_metadata, save_checkpoint
from tmaml_planner.learning.agents import MAMLConfig
from tmaml_planner.learning.bag_training import BagReport, read_bag_transitions
from tmaml_planner.learning.few_shot import load_trained
from tmaml_planner.learning.networks import Actor
from tmaml_planner.learning.sim_training import _jsonable
from tmaml_planner.learning.task_adaptation import adapt_policy, gradient_steps, task_data
from tmaml_planner.recorded.transitions import Transitions


class BagAdapter:
    """K-shot adaptation of a trained agent from the episodes of recorded bags."""

    def __init__(self, state_path: str | os.PathLike[str], *, steps: int = 1,
                 adaptation: MAMLConfig | None = None) -> None:
        """Load the trained agent (its ``train_state.pt``).

        Args:
            state_path: the run's training state, or its ``networks.pt`` (actor,
                critic, targets, config).
            steps: actor steps per adaptation.
            adaptation: the adaptation settings; default the run's own ``maml`` settings
                with the task-critic step.

        Raises:
            ValueError: a planner checkpoint or a file without a training config.
            CheckpointError: unreadable or damaged.
        """
        if steps < 1:
            raise ValueError(f'steps must be >= 1, got {steps}')
        self.state_path = str(state_path)
        self.agent, self.cfg = load_trained(Path(state_path))
        self.maml = adaptation or replace(self.cfg.maml, adaptation='task_critic')
        self.steps = int(steps)
        self.bags: list[str] = []
        self.parts: list[Transitions] = []
        self.actor: Actor | None = None

    @property
    def episodes(self) -> int:
        """Support episodes so far (K)."""
        return len(self.parts)

    @property
    def transitions(self) -> int:
        """Support transitions so far."""
        return sum(len(p) for p in self.parts)

    @property
    def updates(self) -> int:
        """Gradient steps of the last adaptation (0 before the first)."""
        return gradient_steps(self.maml, self.steps) if self.actor is not None else 0

    def add_bag(self, path: str | os.PathLike[str]) -> BagReport:
        """Add the complete episodes of one bag to the support set (a report, never raises).

        Their rewards are rebuilt with the reward the run trained on (``cfg.reward``).
        """
        key = os.path.abspath(path)
        if key in self.bags:
            return BagReport(path=key, duplicate=True)
        report, parts = read_bag_transitions(path, self.cfg.frames, self.cfg.stable_slots,
                                             REWARDS[self.cfg.reward])
        if report.ok:
            self.bags.append(key)
            self.parts += parts
        return report

    def adapt(self) -> Actor:
        """Adapt the trained actor on every support episode so far; return the new actor.

        Raises:
            ValueError: no support episode yet.
        """
        if not self.parts:
            raise ValueError('no support episode: add a bag with complete episodes first')
        data = task_data(self.agent, self.parts, self.cfg.reward_scale)
        self.actor = adapt_policy(self.agent, data, self.maml, self.steps)
        return self.actor

    def default_name(self) -> str:
        """Name the planner shows, e.g. ``t_maml_ddpg_adapted_k5``."""
        return f'{self.cfg.algorithm}_adapted_k{self.episodes}'

    def save_policy(self, path: str | os.PathLike[str], name: str | None = None) -> Path:
        """Write the adapted actor as a planner checkpoint (atomically).

        Raises:
            ValueError: nothing adapted yet.
        """
        if self.actor is None:
            raise ValueError('nothing adapted yet: call adapt() first')
        cfg = self.cfg
        meta = make_metadata(cfg.algorithm, cfg.frames, cfg.ddpg.hidden, cfg.ddpg.activation,
                             kind='policy', name=name or self.default_name(),
                             source='adapted', adapted_from=self.state_path,
                             bags=list(self.bags), support_episodes=self.episodes,
                             support_transitions=self.transitions,
                             gradient_steps=self.updates, seed=cfg.seed,
                             stable_slots=cfg.stable_slots,
                             adaptation={k: v for k, v in asdict(self.maml).items()},
                             train_config=_jsonable(asdict(cfg)))
        return save_checkpoint(path, meta, {'actor': self.actor.state_dict()})


class AdaptationSession:
    """Queue bags; after each bag with episodes, adapt and write the policy.

    :meth:`step` returns events as :class:`~tmaml_planner.learning.bag_training.TrainingSession`
    does (``bag_added``, ``bag_skipped``, ``checkpoint``), so trainer_node reports both the
    same way.
    """

    budget_spent = False
    diverged = ''

    def __init__(self, adapter: BagAdapter, output: str | os.PathLike[str]) -> None:
        """Adapt with ``adapter``; write the policy to ``output``."""
        self.trainer = adapter
        self.output = Path(output)
        self.pending: list[str] = []
        self.checkpoints = 0

    @property
    def idle(self) -> bool:
        """Nothing queued."""
        return not self.pending

    def queue(self, paths: Any) -> None:
        """Queue bags (bags already added are skipped then)."""
        self.pending += [str(p) for p in paths]

    def _status(self) -> dict[str, Any]:
        a = self.trainer
        return {'updates': a.updates, 'bags_total': len(a.bags), 'episodes_total': a.episodes,
                'transitions_total': a.transitions}

    def step(self, max_updates: int = 0) -> list[dict[str, Any]]:
        """Add one queued bag; after a bag with episodes adapt and write the policy."""
        events: list[dict[str, Any]] = []
        if not self.pending:
            return events
        report = self.trainer.add_bag(self.pending.pop(0))
        kind = 'bag_added' if report.ok else 'bag_skipped'
        events.append({'event': kind, **report.as_dict(), **self._status()})
        if report.ok:
            self.trainer.adapt()
            name = self.trainer.default_name()
            self.trainer.save_policy(self.output, name=name)
            self.checkpoints += 1
            events.append({'event': 'checkpoint', 'path': str(self.output), 'name': name,
                           **self._status()})
        return events

"""Learning DDPG, T-DDPG and T-MAML-DDPG from recorded bags (no ROS, no simulator).

The data: every complete episode of the bags
(:func:`~tmaml_planner.recorded.episodes.load_episodes`),
turned into k-frame transitions with the online trainer's frames, outcomes and rewards
(:func:`tmaml_planner.recorded.transitions.episode_transitions`), goes into a
:class:`~tmaml_planner.learning.agents.ReplayBuffer`. Bags can be added at any time; later updates
sample the old and the new transitions alike.

The updates, per algorithm (``TrainConfig.algorithm``, with its ``ddpg`` and ``maml``
settings and ``k``):

* ddpg / t_ddpg: ``DDPG.update`` on a uniform minibatch (critic TD step, actor step, target
  update), exactly as online. With ``bc_alpha > 0`` the actor loss is TD3+BC's (Fujimoto and
  Gu, 2021): ``-lambda * mean Q(s, pi(s)) + mean((pi(s) - a)^2)`` with ``lambda = bc_alpha /
  mean|Q(s, pi(s))|`` and actions in units of the half range
  (:class:`~tmaml_planner.learning.agents.DDPGBC`). It keeps the actor near the recorded
  actions, where the critic has data: right for bags of a good driver, wrong for bags of
  random exploration. Measured on the flywheel data of ``tests/test_flywheel.py`` (300
  Ornstein-Uhlenbeck exploration episodes, pass rate 0.46; 5000 updates; 100 held-out
  scenarios, explorer 0.52): T-DDPG passes 0.87 / 0.86 / 0.78 (seeds 0, 1, 2) with the plain
  DDPG loss and 0.44 with TD3+BC at ``bc_alpha = 2.5``, so the plain loss is the default.
* t_maml_ddpg: the online trainer's meta-iteration
  (:class:`~tmaml_planner.learning.agents.MetaIteration`) on tasks that are recorded
  episodes: support and query states are drawn from one episode each (disjoint halves of
  its steps). With ``maml.matched_updates`` one meta-update follows every critic update
  (as many actor updates as T-DDPG); without, one follows every
  ``2 * tasks_per_meta_update * mean episode steps * updates_per_step`` critic updates,
  the ratio of an online meta-iteration.

Checkpoints: :meth:`BagTrainer.save_policy` writes the actor for the planner
(:func:`tmaml_planner.policies.make_policy` loads it), :meth:`BagTrainer.save_state`
writes everything needed to go on (networks, optimisers, random generators, counters and
the list of bags; not the replay contents: the bags are the data and are read again on
resume). Both are atomic (:func:`tmaml_planner.checkpoint.save_checkpoint`). A
:class:`BagTrainer` can start from either, or from the online trainer's
``train_state.pt``; a checkpoint of another frame layout, ``k`` or network is refused with
a :class:`~tmaml_planner.checkpoint.CheckpointError` naming both sides.

:class:`TrainingSession` runs the rounds of ``trainer_node`` (queue bags, train
``updates_per_bag`` per new bag, checkpoint) and :class:`BagWatcher` finds new bags in a
folder; the node only wires them to ROS.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from intersection_sim.bags import BagError
from intersection_sim.reward import RewardConfig
from tmaml_planner.checkpoint import (
    CheckpointError,
    NonFiniteWeightsError,
    load_checkpoint,
    make_metadata,
    save_checkpoint,
)
from tmaml_planner.features import FRAME_LAYOUT_VERSION, FRAME_SIZE
from tmaml_planner.learning.agents import (
    MAMLDDPG,
    MetaIteration,
    ReplayBuffer,
    Task,
    make_agent,
)
from tmaml_planner.learning.sim_training import TrainConfig, _jsonable, config_from_dict
from tmaml_planner.recorded.episodes import load_episodes
from tmaml_planner.recorded.transitions import (
    RecordingError,
    Transitions,
    concatenate,
    episode_transitions,
)
from tmaml_planner.rollout import state_dim

BAG_STATE_KIND = 'bag_train_state'
"""``metadata['kind']`` of :meth:`BagTrainer.save_state` files."""


@dataclass
class BagReport:
    """What adding one bag gave.

    Attributes:
        path: the bag (absolute path).
        episodes: complete episodes used.
        transitions: transitions added to the replay buffer.
        skipped: episodes left out, with the reason of each.
        warnings: what reading the bag lost (a truncated bag), as texts.
        error: why the whole bag was refused ('' when it was used).
        duplicate: the bag had been added before (nothing added again).
    """

    path: str
    episodes: int = 0
    transitions: int = 0
    skipped: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    error: str = ''
    duplicate: bool = False

    @property
    def ok(self) -> bool:
        """Whether transitions of this bag were added."""
        return not self.error and not self.duplicate

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return asdict(self)


class BagTrainer:
    """Learn one of the three models from bags; see the module docstring."""

    def __init__(self, config: TrainConfig, *, bc_alpha: float = 0.0,
                 init: str | os.PathLike[str] | None = None) -> None:
        """Build the agent from ``config`` (deterministic for ``config.seed``).

        Args:
            config: algorithm, k, seed, replay size, torch threads, ``ddpg`` and ``maml``.
            bc_alpha: TD3+BC weight (ddpg and t_ddpg only); 0 = DDPG's actor loss.
            init: start from this checkpoint: a planner policy (the actor; the critic
                starts afresh), a :meth:`save_state` file (resume: its bags are read
                again) or the online trainer's ``train_state.pt`` (its networks and
                optimisers).

        Raises:
            CheckpointError: ``init`` unreadable, or of another frame layout, k or network.
            ValueError: ``bc_alpha`` with t_maml_ddpg, or negative.
        """
        self.cfg = config
        self.k = config.frames
        self.bc_alpha = float(bc_alpha)
        torch.set_num_threads(config.torch_threads)
        dim = state_dim(self.k)
        self.agent = make_agent(config.algorithm, dim, ddpg=config.ddpg, maml=config.maml,
                                seed=config.seed, bc_alpha=bc_alpha)
        self.replay = ReplayBuffer(dim, config.replay_size, seed=config.seed)
        self.rng = np.random.default_rng(config.seed)
        # T-MAML-DDPG's schedule (the online trainer's); it draws from this generator.
        self.meta = (MetaIteration(self.agent, self.rng) if isinstance(self.agent, MAMLDDPG)
                     else None)
        self.bags: list[str] = []          # absolute paths of the bags used, in order
        self.episodes = 0
        self.transitions = 0
        self.train_time = 0.0              # s spent in updates
        self._task_episodes: list[np.ndarray] = []   # states per episode (t_maml_ddpg)
        self.init_path = str(init) if init is not None else ''
        self.resume_reports: list[BagReport] = []
        if init is not None:
            self._init_from(Path(init))

    # -- the agent's identity ------------------------------------------------------------
    def _expected(self) -> dict[str, Any]:
        d = self.cfg.ddpg
        return {'frame_layout_version': FRAME_LAYOUT_VERSION, 'frame_size': FRAME_SIZE,
                'k': self.k, 'hidden': [int(h) for h in d.hidden], 'activation': d.activation,
                'stable_slots': self.cfg.stable_slots}

    def check_checkpoint(self, meta: dict[str, Any], path: str | os.PathLike[str]) -> None:
        """Raise unless the checkpoint's inputs and network are the trainer's.

        Raises:
            CheckpointError: naming the checkpoint's and the trainer's values.
        """
        mine = self._expected()
        # A checkpoint from before the stable-slot option stacks its frames per frame.
        theirs = {key: meta.get(key, False if key == 'stable_slots' else None)
                  for key in mine}
        if theirs != mine:
            diff = [key for key in mine if theirs[key] != mine[key]]
            raise CheckpointError(
                f'checkpoint {path} does not match the bags and network of this trainer '
                f'(differs in {diff}): the checkpoint has {theirs}; the trainer rebuilds '
                f"the bags' transitions with frame layout version {FRAME_LAYOUT_VERSION} "
                f'and k={self.k} and expects {mine}. Start without it, or set k, '
                f"stable_slots and ddpg.hidden / ddpg.activation to the checkpoint's")

    def _init_from(self, path: Path) -> None:
        data = load_checkpoint(path)
        meta = data['metadata']
        self.check_checkpoint(meta, path)
        agent_state = data.get('agent')
        actor_state = data.get('actor')
        resume = meta.get('kind') == BAG_STATE_KIND
        if resume and meta.get('algorithm') != self.cfg.algorithm:
            raise CheckpointError(
                f'checkpoint {path} resumes a {meta.get("algorithm")} bag training; this '
                f'trainer runs {self.cfg.algorithm}: use the same algorithm, or start from '
                f'its policy file instead')
        if not isinstance(agent_state, dict) and not isinstance(actor_state, dict):
            raise CheckpointError(f'checkpoint {path} holds neither an actor nor an agent '
                                  f'state')
        try:
            if isinstance(agent_state, dict):
                self.agent.load_state_dict(agent_state)
            elif isinstance(actor_state, dict):
                self.agent.actor.load_state_dict(actor_state, strict=True)
                self.agent.actor_target.load_state_dict(actor_state, strict=True)
        except (RuntimeError, KeyError, ValueError) as exc:
            raise CheckpointError(f'checkpoint {path}: weights do not fit the network its '
                                  f'metadata describes: {exc}') from exc
        if not resume:
            return
        self.replay.rng.bit_generator.state = data['replay_rng']
        self.rng.bit_generator.state = data['rng']
        self.train_time = float(data.get('train_time', 0.0))
        # The replay buffer is rebuilt from the same bags in the same order.
        self.resume_reports = self.add_bags(list(data.get('bags', [])))

    # -- data ----------------------------------------------------------------------------
    def add_bag(self, path: str | os.PathLike[str]) -> BagReport:
        """Add the complete episodes of one bag to the replay buffer.

        A truncated bag is used up to its last complete chunk; its warning
        (:class:`~intersection_sim.bags.BagWarning`) is kept in the report's ``warnings``.

        Raises:
            BagError: unreadable, empty, or without our topics (the message says which).
            RecordingError: no complete episode in the bag.
        """
        key = os.path.abspath(path)
        if key in self.bags:
            return BagReport(path=key, duplicate=True)
        report, parts = bag_transitions(path, self.k, self.cfg.stable_slots)
        tr = concatenate(parts)
        self.replay.add(tr.states, tr.actions, tr.rewards, tr.next_states, tr.terminals)
        if self.meta is not None:
            self._task_episodes += [p.states for p in parts]
        self.bags.append(key)
        self.episodes += len(parts)
        self.transitions += len(tr)
        report.episodes, report.transitions = len(parts), len(tr)
        return report

    def add_bags(self, paths: Iterable[str | os.PathLike[str]]) -> list[BagReport]:
        """Add several bags; a bad bag is reported (``error``), never raised."""
        reports = []
        for p in paths:
            try:
                reports.append(self.add_bag(p))
            except (BagError, RecordingError, OSError) as exc:
                reports.append(BagReport(path=os.path.abspath(p), error=str(exc)))
        return reports

    # -- learning ------------------------------------------------------------------------
    @property
    def updates(self) -> int:
        """Gradient updates so far (critic updates; the counter goes into checkpoints)."""
        return self.agent.updates

    def _task(self) -> Task:
        """Support and query states of one recorded episode (disjoint halves of it)."""
        assert self.meta is not None
        states = self._task_episodes[int(self.rng.integers(len(self._task_episodes)))]
        n = len(states)
        order = self.rng.permutation(n)
        half = max(n // 2, 1)
        support_pool, query_pool = order[:half], order[half:] if n > 1 else order
        return (self.meta.draw_states(states[support_pool]),
                self.meta.draw_states(states[query_pool]))

    def _meta_period(self) -> int:
        """Critic updates per meta-iteration, from the recorded episodes' mean length."""
        assert self.meta is not None
        return self.meta.critic_updates_per_iteration(
            self.transitions / max(self.episodes, 1), self.cfg.updates_per_step)

    def train(self, updates: int) -> dict[str, float]:
        """Run ``updates`` gradient updates; return the mean losses over them.

        Raises:
            RecordingError: no transitions yet (add a bag first).
        """
        if updates <= 0:
            return {}
        if self.replay.size == 0:
            raise RecordingError('no transitions to learn from: add a bag with complete '
                                 'episodes first')
        t0 = time.monotonic()
        batch_size = self.cfg.ddpg.batch_size
        sums: dict[str, float] = {}
        counts: dict[str, int] = {}

        def note(metrics: dict[str, float]) -> None:
            for key, v in metrics.items():
                sums[key] = sums.get(key, 0.0) + v
                counts[key] = counts.get(key, 0) + 1

        if self.meta is not None:
            losses = self.meta.learn_at_will(updates, lambda: self.replay.sample(batch_size),
                                             self._task, self._meta_period())
            for key, values in losses.items():
                for v in values:
                    note({key: v})
        else:
            for _ in range(updates):
                note(self.agent.update(self.replay.sample(batch_size)))
        self.train_time += time.monotonic() - t0
        return {key: sums[key] / counts[key] for key in sums}

    # -- checkpoints ---------------------------------------------------------------------
    def _metadata(self, **extra: Any) -> dict[str, Any]:
        cfg = self.cfg
        return make_metadata(cfg.algorithm, self.k, cfg.ddpg.hidden, cfg.ddpg.activation,
                             source='bags', bags=list(self.bags), episodes=self.episodes,
                             transitions=self.transitions, updates=self.agent.updates,
                             actor_updates=self.agent.actor_updates, seed=cfg.seed,
                             bc_alpha=self.bc_alpha, init=self.init_path,
                             stable_slots=cfg.stable_slots,
                             train_config=_jsonable(asdict(cfg)), **extra)

    def default_name(self) -> str:
        """Name the planner shows for the current policy, e.g. ``t_ddpg_bags_u2000``."""
        return f'{self.cfg.algorithm}_bags_u{self.agent.updates}'

    def save_policy(self, path: str | os.PathLike[str], name: str | None = None) -> Path:
        """Write the actor as a planner checkpoint (atomically)."""
        meta = self._metadata(kind='policy', name=name or self.default_name())
        return save_checkpoint(path, meta, {'actor': self.agent.actor.state_dict()})

    def save_state(self, path: str | os.PathLike[str]) -> Path:
        """Write what resuming needs (atomically); the bags are listed, not copied."""
        meta = self._metadata(kind=BAG_STATE_KIND)
        return save_checkpoint(path, meta, {
            'agent': self.agent.state_dict(), 'bags': list(self.bags),
            'replay_rng': self.replay.rng.bit_generator.state,
            'rng': self.rng.bit_generator.state, 'train_time': self.train_time})


def bag_transitions(path: str | os.PathLike[str], k: int, stable_slots: bool,
                    reward_config: RewardConfig | None = None
                    ) -> tuple[BagReport, list[Transitions]]:
    """Read one bag: its report and the k-frame transitions of each complete episode.

    ``reward_config``: the reward the transitions get (default: the simulator's).

    Raises:
        BagError: unreadable, empty, or without our topics (the message says which).
        RecordingError: no complete episode in the bag.
    """
    key = os.path.abspath(path)
    report = BagReport(path=key)
    data = load_episodes([path])
    report.warnings = [str(w) for w in data.warnings]
    report.skipped = list(data.skipped)
    parts: list[Transitions] = []
    for ep in data.episodes:
        try:
            parts.append(episode_transitions(ep, k, reward_config=reward_config,
                                             stable_slots=stable_slots))
        except RecordingError as exc:
            report.skipped.append(str(exc))
    if not parts:
        why = f' ({report.skipped[0]})' if report.skipped else ''
        raise RecordingError(f'{key}: no complete episode in the bag{why}; record whole '
                             f'episodes (sim_node bag_path) and retry')
    return report, parts


def read_bag_transitions(path: str | os.PathLike[str], k: int, stable_slots: bool,
                         reward_config: RewardConfig | None = None
                         ) -> tuple[BagReport, list[Transitions]]:
    """:func:`bag_transitions`, with a bad bag reported (``error``) instead of raised."""
    try:
        report, parts = bag_transitions(path, k, stable_slots, reward_config)
    except (BagError, RecordingError, OSError) as exc:
        return BagReport(path=os.path.abspath(path), error=str(exc)), []
    report.episodes = len(parts)
    report.transitions = sum(len(p) for p in parts)
    return report, parts


def load_train_config(path: str | os.PathLike[str] | None = None,
                      **overrides: Any) -> TrainConfig:
    """Build a TrainConfig: defaults, then a YAML file of its keys, then ``overrides``.

    The file has the keys of ``config/train.yaml``; ``overrides`` are keys too (e.g.
    ``algorithm='t_ddpg', k=4, seed=0``).

    Raises:
        ValueError: unknown keys or bad values; OSError: an unreadable file.
    """
    d: dict[str, Any] = {}
    if path:
        try:
            loaded = yaml.safe_load(Path(path).read_text()) or {}
        except yaml.YAMLError as exc:
            raise ValueError(f'{path}: not YAML ({exc})') from exc
        if not isinstance(loaded, dict):
            raise ValueError(f'{path}: expected a mapping of TrainConfig keys')
        d.update(loaded)
    d.update(overrides)
    return config_from_dict(d)


class BagWatcher:
    """New complete bag directories in a folder.

    A subdirectory counts once it has a ``metadata.yaml`` (rosbag2 and
    :class:`~intersection_sim.bags.BagWriter` write it when the bag is closed) and its
    files' sizes and modification times were the same at two polls in a row.
    """

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        """Watch ``folder`` (it may not exist yet)."""
        self.folder = Path(folder)
        self.seen: set[Path] = set()
        self._last: dict[Path, tuple[tuple[str, int, int], ...]] = {}

    def poll(self) -> list[Path]:
        """Return the bags that became complete since the last poll, sorted by name."""
        if not self.folder.is_dir():
            return []
        found = []
        for d in sorted(self.folder.iterdir()):
            if d in self.seen or not d.is_dir() or not (d / 'metadata.yaml').is_file():
                continue
            try:
                sig = tuple((f.name, f.stat().st_size, f.stat().st_mtime_ns)
                            for f in sorted(d.iterdir()) if f.is_file())
            except OSError:
                continue      # removed while we looked
            if self._last.get(d) == sig:
                self.seen.add(d)
                found.append(d)
            else:
                self._last[d] = sig
        return found


def state_path_for(output: str | os.PathLike[str]) -> Path:
    """Where the resumable state of a policy checkpoint goes: ``x.pt`` -> ``x.state.pt``."""
    out = Path(output)
    return out.with_name(out.stem + '.state' + (out.suffix or '.pt'))


class TrainingSession:
    """Rounds of bag training: queue bags, train ``updates_per_bag`` each, checkpoint.

    :meth:`step` does a bounded amount of work and returns progress events (dicts with an
    ``event`` key: ``bag_added``, ``bag_skipped``, ``progress``, ``checkpoint``,
    ``budget_spent``, ``diverged``), so a node can call it from a timer and stay responsive.
    A run whose networks turned NaN or inf is ``diverged``: its checkpoint is not written (the
    last good one stays), and the session trains no more.
    """

    def __init__(self, trainer: BagTrainer, output: str | os.PathLike[str], *,
                 updates_per_bag: int, total_updates: int = 0,
                 state_path: str | os.PathLike[str] | None = None) -> None:
        """Train ``trainer``; write the policy to ``output`` and the state next to it.

        Args:
            trainer: the bag trainer (possibly resumed).
            output: policy checkpoint path.
            updates_per_bag: updates of a round per bag added in it.
            total_updates: stop training at this many updates in all (0 = no limit).
            state_path: resumable state (default: :func:`state_path_for` ``output``).
        """
        if updates_per_bag < 1 or total_updates < 0:
            raise ValueError('updates_per_bag >= 1 and total_updates >= 0 are required')
        self.trainer = trainer
        self.output = Path(output)
        self.state_path = Path(state_path) if state_path else state_path_for(output)
        self.updates_per_bag = int(updates_per_bag)
        self.total_updates = int(total_updates)
        self.pending: list[str] = []
        self.round_left = 0
        self.rounds = 0
        self.checkpoints = 0
        self.diverged = ''                   # why training stopped: NaN or inf weights
        self._budget_reported = False

    @property
    def budget_spent(self) -> bool:
        """Whether ``total_updates`` is reached."""
        return bool(self.total_updates) and self.trainer.updates >= self.total_updates

    @property
    def idle(self) -> bool:
        """Nothing queued and no round under way (or training diverged)."""
        return bool(self.diverged) or (not self.pending and self.round_left == 0)

    def queue(self, paths: Iterable[str | os.PathLike[str]]) -> None:
        """Queue bags for the next round (bags already added are skipped then)."""
        self.pending += [str(p) for p in paths]

    def _status(self) -> dict[str, Any]:
        t = self.trainer
        return {'updates': t.updates, 'round': self.rounds, 'round_left': self.round_left,
                'bags_total': len(t.bags), 'episodes_total': t.episodes,
                'transitions_total': t.transitions, 'train_time_s': round(t.train_time, 3)}

    def step(self, max_updates: int) -> list[dict[str, Any]]:
        """Add the queued bags, or run up to ``max_updates`` updates of the current round."""
        events: list[dict[str, Any]] = []
        if self.diverged:
            return events
        if self.pending:
            paths, self.pending = self.pending, []
            added = 0
            if self.budget_spent:
                reports = [BagReport(path=p, error=f'total_updates ({self.total_updates}) '
                                                   f'reached: not trained on') for p in paths]
            else:
                reports = self.trainer.add_bags(paths)
            for report in reports:
                if report.ok:
                    added += 1
                    events.append({'event': 'bag_added', **report.as_dict()})
                else:
                    events.append({'event': 'bag_skipped', **report.as_dict()})
            if added:
                if self.round_left == 0:
                    self.rounds += 1
                self.round_left += added * self.updates_per_bag
                if self.total_updates:
                    self.round_left = min(self.round_left,
                                          self.total_updates - self.trainer.updates)
            for e in events:
                e.update(self._status())
            return events
        if self.round_left > 0:
            n = min(max_updates, self.round_left)
            losses = self.trainer.train(n)
            self.round_left -= n
            events.append({'event': 'progress', **self._status(),
                           **{key: round(v, 4) for key, v in losses.items()
                              if math.isfinite(v)}})
            if self.round_left == 0:
                events.append(self.checkpoint())
        if self.budget_spent and not self._budget_reported:
            self._budget_reported = True
            events.append({'event': 'budget_spent', **self._status()})
        return events

    def checkpoint(self) -> dict[str, Any]:
        """Write the policy and the state atomically; return the ``checkpoint`` event."""
        name = self.trainer.default_name()
        try:
            self.trainer.save_policy(self.output, name=name)
            self.trainer.save_state(self.state_path)
        except NonFiniteWeightsError as exc:
            self.diverged, self.round_left, self.pending = str(exc), 0, []
            return {'event': 'diverged', 'error': self.diverged, **self._status()}
        self.checkpoints += 1
        return {'event': 'checkpoint', 'path': str(self.output), 'name': name,
                'state_path': str(self.state_path), **self._status()}

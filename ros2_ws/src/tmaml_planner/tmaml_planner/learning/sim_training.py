"""Online training of DDPG, T-DDPG and T-MAML-DDPG in the simulator (no ROS).

Budget and protocol (DESIGN.md section 5): ``episodes`` training episodes, MAML's support
and query episodes included; every ``eval_every`` training episodes a deterministic test
on the fixed held-out bank (seeds from ``TEST_BANK_SEED``), never learned from.
Checkpoints hold the whole training state (networks, optimisers, replay, every random
generator, T-MAML-DDPG's task queue), so a resumed run continues exactly where the
checkpoint was taken.

The trainer supplies data; the learning is the agents': DDPG and T-DDPG take
``updates_per_step`` updates per collected step, T-MAML-DDPG runs support and query
episodes of ``tasks_per_meta_update`` scenarios per iteration and hands them to its
:class:`~tmaml_planner.learning.agents.MetaIteration` (the schedule the bag trainer uses).
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from intersection_sim.engine import SimConfig
from intersection_sim.reward import ACTION_MAX, ACTION_MIN, REWARDS
from intersection_sim.scenario import ScenarioConfig
from intersection_sim.state import Outcome
from intersection_sim.tasks import EVAL_EPISODE_OFFSET, TrafficTask, task_set
from tmaml_planner.checkpoint import ALGORITHMS, load_checkpoint, make_metadata, save_checkpoint
from tmaml_planner.learning.agents import (
    MAMLDDPG,
    DDPGConfig,
    Exploration,
    MAMLConfig,
    MetaIteration,
    ReplayBuffer,
    make_agent,
)
from tmaml_planner.learning.task_adaptation import TaskMetaIteration, adapt_policy, task_data
from tmaml_planner.rollout import TEST_BANK_SEED, Episode, run_episodes, state_dim, training_seed
from tmaml_planner.rule_based import RULE_POLICIES, GapAcceptancePolicy, rule_config
from tmaml_planner.safety_gate import GATE_MARGINS, GateConfig, SafetyGate, check_margin

ALWAYS_GO = 'always_go'
WARMUP_POLICIES = ('uniform', *RULE_POLICIES, ALWAYS_GO)
"""What may drive the warm-up episodes (``TrainConfig.warmup_policy``, :class:`WarmUp`)."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
        algorithm: ddpg, t_ddpg or t_maml_ddpg.
        k: frames per state (0 = the algorithm's default: 1 for ddpg, 4 otherwise).
        episodes: training budget in episodes (MAML's support and query count).
        seed: run seed (networks, exploration, training scenarios).
        warmup_steps: the warm-up's actions (``warmup_policy``) for this many environment
            steps; no updates during them.
        warmup_policy: what drives the warm-up episodes: ``uniform`` (uniform-random
            actions, CleanRL's warm-up), a rule of
            :data:`~tmaml_planner.rule_based.RULE_POLICIES` (``rule_tuned``: the tuned
            rule's demonstrations, :class:`WarmUp`) or ``always_go`` (full acceleration
            proposed at every step: behind the gate, which vetoes what is unsafe, the
            demonstrations of the fastest gated policy found by scripts/tune_gate.py;
            only with ``train_gate``).
        updates_per_step: gradient updates per collected environment step.
        replay_size: replay capacity in transitions.
        parallel_episodes: episodes collected side by side between updates.
        eval_every: training episodes between deterministic tests.
        test_bank_size: scenarios in the held-out test bank.
        checkpoint_every: training episodes between resumable checkpoints.
        torch_threads: torch intra-op threads.
        flush_denormal: flush subnormal floats to zero on the CPU
            (``torch.set_flush_denormal``). Adam's second moments of near-zero gradients
            fall into that range and make its step several times slower (a population of
            five in ``scripts/bench_train.py``: 314 updates/s without, 418 with); the
            arithmetic changes only for values below about 1e-38. Off by default so that
            runs made before it repeat bit for bit.
        stable_slots: states keep a vehicle in the same slot across their frames (the
            newest frame's order, :class:`~tmaml_planner.features.FrameBuffer`); recorded
            in the policy checkpoint, so the planner stacks its states the same way.
        reward: the reward trained on, a name of ``intersection_sim.reward.REWARDS``:
            ``paper`` (the simulator's as configured) or ``product``
            (:data:`~intersection_sim.reward.PRODUCT_REWARD`: time under a speed limit) or
            ``product_discounted`` (the same with a collision cost sized on discounted
            returns, :data:`~intersection_sim.reward.PRODUCT_DISCOUNTED_REWARD`).
            The test curve's returns are under the same reward.
        yield_share: ``(lo, hi)``: train on traffic whose share of yielding drivers is
            drawn per episode from this range (``ScenarioConfig.yield_share``; the test
            curve's bank too); None: the simulator's fixed share (70 %). Not with
            ``train_tasks``, whose tasks set their own share.
        train_gate: train behind the safety gate (its parameters ``gate``): the actor's
            proposals go through the gate, the simulator executes the gate's command, and
            the replay keeps the proposal, so the gate is part of the environment the
            critic learns (:func:`~tmaml_planner.rollout.run_episodes`). The test curve
            runs gated too, as such a policy is deployed.
        gate: the parameters of that gate (:class:`~tmaml_planner.safety_gate.GateConfig`;
            default: the planner node's). Only with ``train_gate``, and only its margins
            (:data:`~tmaml_planner.safety_gate.GATE_MARGINS`, 0 to 10 s) may differ from
            the defaults.
        reward_scale: rewards are multiplied by this before they enter the replay (the
            critic's targets); logged returns are not. The paper's episode returns are
            of order -50 to -1000, so 0.01 gives the critic returns of order one.
        action_repeat: in the training episodes, each action (the warm-up's and the
            explorer's) is held for this many decision periods
            (:func:`~tmaml_planner.rollout.run_episodes`' ``hold``), and the replay keeps
            one transition per held decision with its steps' rewards summed, so one
            decision moves the return by ``action_repeat`` times as much. ``ddpg.gamma``
            is then the discount per held decision (0.99 ** 3 keeps the 10 s horizon at
            3). Exploration noise is drawn once per decision (its correlation time
            stays in seconds). Environment steps (warm-up, updates per step) are still
            counted in decision periods. The test curve and every evaluation decide at
            every period, as planner_node does. 1: the paper's.
        train_tasks: 0: every episode is a scenario of the simulator's generator, and
            T-MAML-DDPG's task is one scenario (support and query episodes share its
            seed). N > 0: train on the first N tasks of the ``train`` set of
            :mod:`intersection_sim.tasks` (driver populations on layout A, 3-4
            vehicles). Each episode is drawn from a random one of them, and a
            T-MAML-DDPG task's support and query are two different episodes of it.
            Needed by ``maml.adaptation = 'task_critic'``.
        ddpg: actor-critic settings.
        maml: meta-learning settings (t_maml_ddpg only).
    """

    algorithm: str = 't_ddpg'
    k: int = 0
    episodes: int = 2000
    seed: int = 0
    warmup_steps: int = 2000
    warmup_policy: str = 'uniform'
    updates_per_step: float = 0.25
    replay_size: int = 300_000
    parallel_episodes: int = 4
    eval_every: int = 20
    test_bank_size: int = 10
    checkpoint_every: int = 100
    torch_threads: int = 1
    flush_denormal: bool = False
    stable_slots: bool = False
    reward: str = 'paper'
    reward_scale: float = 1.0
    action_repeat: int = 1
    yield_share: tuple[float, float] | None = None
    train_gate: bool = False
    gate: GateConfig = field(default_factory=GateConfig)
    train_tasks: int = 0
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    maml: MAMLConfig = field(default_factory=MAMLConfig)

    def __post_init__(self) -> None:
        """Check the values."""
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f'algorithm must be one of {ALGORITHMS}, got {self.algorithm!r}')
        if self.k < 0 or self.episodes < 1 or self.eval_every < 1:
            raise ValueError('k >= 0, episodes >= 1 and eval_every >= 1 are required')
        if self.warmup_policy not in WARMUP_POLICIES:
            raise ValueError(f'warmup_policy must be one of {WARMUP_POLICIES}, '
                             f'got {self.warmup_policy!r}')
        if self.warmup_policy == ALWAYS_GO and not self.train_gate:
            raise ValueError(f'warmup_policy {ALWAYS_GO!r} demonstrates driving behind the '
                             f'safety gate (ungated it drives into traffic): set train_gate '
                             f'too, or use a rule ({", ".join(RULE_POLICIES)})')
        if self.reward not in REWARDS:
            raise ValueError(f'reward must be one of {sorted(REWARDS)}, got {self.reward!r}')
        if not (math.isfinite(self.reward_scale) and self.reward_scale > 0):
            raise ValueError(f'reward_scale must be a positive number, got {self.reward_scale}')
        if not 1 <= self.action_repeat <= 50:
            raise ValueError(f'action_repeat must be a whole number of decision periods in '
                             f'[1, 50], got {self.action_repeat}')
        if self.gate != GateConfig() and not self.train_gate:
            raise ValueError('gate settings only apply behind the gate: set train_gate too '
                             '(--train-gate), or leave gate at its defaults')
        default_gate = GateConfig()
        other = sorted(f.name for f in fields(GateConfig) if f.name not in GATE_MARGINS
                       and getattr(self.gate, f.name) != getattr(default_gate, f.name))
        if other:
            raise ValueError(f"only the gate's margins ({', '.join(GATE_MARGINS)}) can be "
                             f'trained behind, as planner_node deploys them; got {other}')
        for name in GATE_MARGINS:
            check_margin(f'gate.{name}', getattr(self.gate, name))
        if not 0 <= self.train_tasks <= 10_000:
            raise ValueError(f'train_tasks must be in [0, 10000], got {self.train_tasks}')
        if self.train_tasks and self.yield_share is not None:
            raise ValueError("yield_share varies the default generator's yielding, but with "
                             "train_tasks every episode is a task's, with the share its task "
                             'sets (the train set spreads it over 0-1): leave yield_share '
                             'unset')
        if (self.algorithm == 't_maml_ddpg' and self.maml.adaptation == 'task_critic'
                and not self.train_tasks):
            raise ValueError("maml.adaptation 'task_critic' adapts to tasks of the task "
                             'families: set train_tasks (e.g. 200)')
        if self.train_tasks and (self.episodes > TASK_EPISODES_PER_SEED or not
                                 0 <= _task_episode(self.seed, self.episodes)
                                 <= EVAL_EPISODE_OFFSET):
            raise ValueError(f'with train_tasks, a run has at most {TASK_EPISODES_PER_SEED} '
                             f'episodes and seed * {TASK_EPISODES_PER_SEED} + episodes stays '
                             f"within {EVAL_EPISODE_OFFSET} (the tasks' evaluation episodes "
                             f'come after): seed {self.seed} with {self.episodes} episodes '
                             f'does not')

    @property
    def frames(self) -> int:
        """Frames per state actually used."""
        if self.k:
            return self.k
        return 1 if self.algorithm == 'ddpg' else 4


class WarmUp:
    """The warm-up's actions for one batch of episodes (``TrainConfig.warmup_policy``).

    ``uniform``: uniform-random actions. A rule: every episode is driven by its own
    instance of the rule (it is stateful), with the run's exploration noise on its
    actions, so that the replay starts with the rule's demonstrations and actions near
    them; they are trained on like any other transition. ``always_go``: full acceleration
    with the run's exploration noise (clipped to the action range, so at or below it).
    """

    def __init__(self, policy: str) -> None:
        """Prepare the warm-up of one batch; ``policy`` as ``TrainConfig.warmup_policy``."""
        self.policy = policy
        self.params = None if policy in ('uniform', ALWAYS_GO) else rule_config(policy)
        self._rules: dict[int, GapAcceptancePolicy] = {}

    def actions(self, snaps: Any, rows: Sequence[int] | np.ndarray,
                rng: np.random.Generator, noise: Exploration) -> np.ndarray:
        """Return the actions of the states at ``rows`` of this step (``snaps``: all)."""
        if self.policy == 'uniform':
            return rng.uniform(ACTION_MIN, ACTION_MAX, size=len(rows))
        episodes = [int(snaps.episode_indices[j]) for j in rows]
        if self.policy == ALWAYS_GO:
            return noise.noisy(np.full(len(rows), ACTION_MAX), episodes, rng)
        rules = [self._rules.setdefault(e, GapAcceptancePolicy(self.params)) for e in episodes]
        a = np.array([rule.act(snaps[j]) for rule, j in zip(rules, rows, strict=True)])
        return noise.noisy(a, episodes, rng)


TASK_EPISODES_PER_SEED = 10_000
"""With ``train_tasks``: run seed ``s`` draws episode ``s * this + e`` of a task at its
training episode ``e``, so runs of different seeds never share an episode."""


def _task_episode(seed: int, episode: int) -> int:
    return seed * TASK_EPISODES_PER_SEED + episode


def draw_tasks(rng: np.random.Generator, tasks: Sequence[TrafficTask],
               n: int) -> list[TrafficTask]:
    """``n`` of ``tasks`` drawn uniformly by ``rng`` (without replacement while they last)."""
    pick = rng.choice(len(tasks), size=n, replace=n > len(tasks))
    return [tasks[int(i)] for i in pick]


def task_episode_seed(task: TrafficTask, run_seed: int, episode: int) -> int:
    """Seed of run ``run_seed``'s training episode ``episode``, run on ``task``."""
    return task.episode_seed(_task_episode(run_seed, episode))


def training_gate(config: TrainConfig) -> SafetyGate | None:
    """Return the gate a run trains and is tested behind (``train_gate``), or None."""
    return SafetyGate(config.gate) if config.train_gate else None


def training_sim_config(config: TrainConfig, sim_config: SimConfig | None) -> SimConfig | None:
    """Return the simulator settings a run trains in: ``sim_config`` with its changes.

    Its reward (``config.reward``) and its share of yielding drivers (``yield_share``).
    """
    if config.reward == 'paper' and config.yield_share is None:
        return sim_config
    sim = sim_config or SimConfig()
    if config.reward != 'paper':
        sim = replace(sim, reward=REWARDS[config.reward])
    if config.yield_share is not None:
        lo, hi = config.yield_share
        sim = replace(sim, scenario=replace(sim.scenario, yield_share=(float(lo), float(hi))))
    return sim


def config_from_dict(d: dict[str, Any], base: TrainConfig | None = None) -> TrainConfig:
    """Build a config from a (YAML) dict; unknown keys raise with the known ones."""
    base = base or TrainConfig()
    known = {f.name for f in fields(TrainConfig)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f'unknown training config keys {sorted(unknown)}; '
                         f'known: {sorted(known)}')
    kw = dict(d)
    if kw.get('yield_share') is not None:
        kw['yield_share'] = tuple(kw['yield_share'])
    for name, cls in (('ddpg', DDPGConfig), ('maml', MAMLConfig), ('gate', GateConfig)):
        if name in kw:
            sub = dict(kw[name])
            bad = set(sub) - {f.name for f in fields(cls)}
            if bad:
                raise ValueError(f'unknown {name} config keys {sorted(bad)}')
            if 'hidden' in sub:
                sub['hidden'] = tuple(sub['hidden'])
            kw[name] = replace(getattr(base, name), **sub)
    return replace(base, **kw)


def apply_torch_settings(config: TrainConfig) -> None:
    """Set this process's torch threads and subnormal handling from ``config``."""
    torch.set_num_threads(config.torch_threads)
    torch.set_flush_denormal(config.flush_denormal)


def config_matches(saved: Any, config: TrainConfig) -> bool:
    """Whether a checkpoint's ``train_config`` is ``config``.

    A key the checkpoint lacks (a field added since it was written, at the top or in
    ``ddpg`` / ``maml`` / ``gate``) matches when ``config`` has that field's default, so older runs
    still resume.
    """
    return _matches(saved, _jsonable(asdict(config)), _jsonable(asdict(TrainConfig())))


def _matches(saved: Any, now: dict[str, Any], default: dict[str, Any]) -> bool:
    if not isinstance(saved, dict) or set(saved) - set(now):
        return False
    for key, value in now.items():
        if key not in saved:
            if value != default[key]:
                return False
        elif isinstance(value, dict):
            if not _matches(saved[key], value, default[key]):
                return False
        elif saved[key] != value:
            return False
    return True


@dataclass
class TrainState:
    """Counters that go into every checkpoint."""

    episodes: int = 0
    env_steps: int = 0
    tests: int = 0
    wall_time: float = 0.0
    recent_outcomes: list[int] = field(default_factory=list)


class Trainer:
    """Runs a :class:`TrainConfig` and writes logs and checkpoints into ``out_dir``."""

    def __init__(self, config: TrainConfig, out_dir: Path,
                 sim_config: SimConfig | None = None, tensorboard: bool = True) -> None:
        """Build the agent, or resume it from ``out_dir/train_state.pt`` when present."""
        self.cfg = config
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.sim_config = training_sim_config(config, sim_config)
        apply_torch_settings(config)
        dim = state_dim(config.frames)
        self.agent = make_agent(config.algorithm, dim, ddpg=config.ddpg, maml=config.maml,
                                seed=config.seed)
        self.replay = ReplayBuffer(dim, config.replay_size, seed=config.seed)
        self.rng = np.random.default_rng(config.seed)
        # T-MAML-DDPG's schedule; it draws from the trainer's generator.
        self.meta: MetaIteration | None = None
        self.task_meta: TaskMetaIteration | None = None
        if isinstance(self.agent, MAMLDDPG):
            if config.maml.adaptation == 'task_critic':
                self.task_meta = TaskMetaIteration(self.agent, self.rng)
            else:
                self.meta = MetaIteration(self.agent, self.rng)
        self.tasks: list[TrafficTask] = task_set('train', config.train_tasks)
        self._scenarios: dict[int, ScenarioConfig] = {}   # episode seed -> its task's generator
        self.state = TrainState()
        self._writer: Any = None
        self.resumed = self._maybe_resume()
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter
            self._writer = SummaryWriter(str(self.out / 'tb'))

    # -- persistence ---------------------------------------------------------------------
    @property
    def state_path(self) -> Path:
        """The resumable checkpoint."""
        return self.out / 'train_state.pt'

    def _maybe_resume(self) -> bool:
        if not self.state_path.exists():
            for name in ('progress.csv', 'tests.csv'):
                (self.out / name).unlink(missing_ok=True)
            return False
        data = load_checkpoint(self.state_path)
        if not config_matches(data['metadata'].get('train_config'), self.cfg):
            raise ValueError(f'{self.state_path} was written by a run with another config; '
                             f'use a new output folder or the same config to resume')
        self.agent.load_state_dict(data['agent'])
        self.replay.load_state_dict(data['replay'])
        self.rng.bit_generator.state = data['rng']
        torch.set_rng_state(data['torch_rng'])
        if self.meta is not None:
            self.meta.queue.extend((s, q) for s, q in data.get('task_queue', []))
        if self.task_meta is not None:
            self.task_meta.load_state_dict(data.get('task_bank', []))
        s = data['counters']
        self.state = TrainState(**s)
        # Logs may hold rows written after the checkpoint: cut them back to it.
        for name, col in (('progress.csv', 'episode'), ('tests.csv', 'episode')):
            _truncate_csv(self.out / name, col, self.state.episodes)
        return True

    def save_state(self) -> None:
        """Write the resumable training state atomically."""
        meta = make_metadata(self.cfg.algorithm, self.cfg.frames, self.cfg.ddpg.hidden,
                             self.cfg.ddpg.activation, kind='train_state',
                             train_config=_jsonable(asdict(self.cfg)))
        save_checkpoint(self.state_path, meta, {
            'agent': self.agent.state_dict(), 'replay': self.replay.state_dict(),
            'rng': self.rng.bit_generator.state, 'torch_rng': torch.get_rng_state(),
            'counters': asdict(self.state),
            'task_queue': [list(t) for t in self.meta.queue] if self.meta else [],
            'task_bank': self.task_meta.state_dict() if self.task_meta else []})

    def save_policy(self, path: Path, name: str | None = None) -> Path:
        """Write the actor as a planner checkpoint."""
        meta = make_metadata(self.cfg.algorithm, self.cfg.frames, self.cfg.ddpg.hidden,
                             self.cfg.ddpg.activation, name=name or self.cfg.algorithm,
                             episodes=self.state.episodes, env_steps=self.state.env_steps,
                             seed=self.cfg.seed, stable_slots=self.cfg.stable_slots,
                             train_config=_jsonable(asdict(self.cfg)))
        return save_checkpoint(path, meta, {'actor': self.agent.actor.state_dict()})

    # -- acting --------------------------------------------------------------------------
    def _explore_policy(self, actors: Sequence[torch.nn.Module] | None = None) -> Callable:
        """Exploring policy: the warm-up (:class:`WarmUp`), then actor plus exploration noise.

        ``actors`` (one per episode of the batch) replace the agent's actor, as for MAML's
        query episodes collected with each task's adapted actor.
        """
        noise = Exploration.of(self.cfg.ddpg, self._dt)     # one process per episode
        warm = WarmUp(self.cfg.warmup_policy)

        def policy(states: np.ndarray, snaps: Any) -> np.ndarray:
            if self.state.env_steps < self.cfg.warmup_steps:
                return warm.actions(snaps, range(len(states)), self.rng, noise)
            idx = snaps.episode_indices
            if actors is None:
                return noise.noisy(self.agent.act(states), idx, self.rng).astype(np.float32)
            a = np.empty(len(states))
            with torch.no_grad():
                for j, i in enumerate(idx):
                    a[j] = float(actors[i](torch.as_tensor(states[j:j + 1]))[0, 0])
            return noise.noisy(a, idx, self.rng)
        return policy

    @property
    def _dt(self) -> float:
        """s, the decision period of the training episodes (``action_repeat`` periods).

        Exploration's correlated noise is drawn once per decision, so its correlation time
        stays in seconds whatever the hold.
        """
        return (self.sim_config or SimConfig()).limits.dt * self.cfg.action_repeat

    def _greedy_policy(self) -> Callable:
        def policy(states: np.ndarray, snaps: object) -> np.ndarray:
            return self.agent.act(states)
        return policy

    def _collect(self, seeds: list[int],
                 actors: Sequence[torch.nn.Module] | None = None) -> list[Episode]:
        scenarios = [self._scenarios.pop(s) for s in seeds] if self.tasks else None
        eps = run_episodes(seeds, self._explore_policy(actors), self.cfg.frames,
                           config=self.sim_config, record=True,
                           stable_slots=self.cfg.stable_slots, scenarios=scenarios,
                           gate=training_gate(self.cfg), hold=self.cfg.action_repeat)
        for ep in eps:
            self.replay.add(ep.states, ep.actions, ep.rewards * self.cfg.reward_scale,
                            ep.next_states, ep.terminals)
            self.state.env_steps += ep.steps
        return eps

    # -- learning ------------------------------------------------------------------------
    def _updates_for(self, steps: int) -> int:
        cfg = self.cfg
        if self.state.env_steps < cfg.warmup_steps or self.replay.size < 2 * cfg.ddpg.batch_size:
            return 0
        return int(round(steps * self.cfg.updates_per_step))

    def _td_updates(self, n: int, update_actor: bool) -> dict[str, float]:
        metrics: dict[str, float] = {}
        for _ in range(n):
            metrics = self.agent.update(self.replay.sample(self.cfg.ddpg.batch_size),
                                        update_actor=update_actor)
        return metrics

    def _draw_tasks(self, n: int) -> list[TrafficTask]:
        """:func:`draw_tasks` of the training tasks from the run's generator."""
        return draw_tasks(self.rng, self.tasks, n)

    def _task_seed(self, task: TrafficTask, episode: int) -> int:
        """Seed of training episode ``episode`` run on ``task`` (its generator is kept)."""
        seed = task_episode_seed(task, self.cfg.seed, episode)
        self._scenarios[seed] = task.scenario_config((self.sim_config or SimConfig()).scenario)
        return seed

    def _iteration(self) -> list[Episode]:
        """Collect the next episodes and learn from them; return the episodes."""
        cfg = self.cfg
        left = cfg.episodes - self.state.episodes
        e0 = self.state.episodes
        sample = lambda: self.replay.sample(cfg.ddpg.batch_size)  # noqa: E731
        if self.meta is None and self.task_meta is None:
            n = min(cfg.parallel_episodes, left)
            if self.tasks:
                seeds = [self._task_seed(t, e0 + i) for i, t in enumerate(self._draw_tasks(n))]
            else:
                seeds = [training_seed(cfg.seed, e0 + i) for i in range(n)]
            eps = self._collect(seeds)
            self._td_updates(self._updates_for(sum(e.steps for e in eps)), True)
            return eps
        # T-MAML-DDPG: a meta-iteration on ntask tasks.
        ntask = max(1, min(cfg.maml.tasks_per_meta_update, left // 2))
        if not self.tasks:
            # A task is a scenario: its support and its query episode share the seed
            # (the schedule is MetaIteration's).
            assert self.meta is not None
            seeds = [training_seed(cfg.seed, e0 + 2 * t) for t in range(ntask)]
            tasks, eps = self.meta.support_and_query(seeds, self._collect)
            self.meta.learn(tasks, self._updates_for(sum(e.steps for e in eps)), sample)
            return eps
        # A task of the task families: support and query are two different episodes.
        drawn = self._draw_tasks(ntask)
        support_seeds = [self._task_seed(t, e0 + 2 * i) for i, t in enumerate(drawn)]
        query_seeds = [self._task_seed(t, e0 + 2 * i + 1) for i, t in enumerate(drawn)]
        if self.meta is not None:
            tasks, eps = self.meta.support_and_query(support_seeds, self._collect,
                                                     query_seeds=query_seeds)
            self.meta.learn(tasks, self._updates_for(sum(e.steps for e in eps)), sample)
            return eps
        assert self.task_meta is not None and isinstance(self.agent, MAMLDDPG)
        scale = cfg.reward_scale
        supports = self._collect(support_seeds)
        sdata = [task_data(self.agent, [ep], scale) for ep in supports]
        actors = [adapt_policy(self.agent, d, cfg.maml) for d in sdata]
        queries = self._collect(query_seeds, actors)
        new = [(t.name, s, task_data(self.agent, [q], scale))
               for t, s, q in zip(drawn, sdata, queries, strict=True)]
        eps = [e for pair in zip(supports, queries, strict=True) for e in pair]
        self.task_meta.learn(new, self._updates_for(sum(e.steps for e in eps)), sample)
        return eps

    def evaluate(self, seeds: list[int]) -> list[Episode]:
        """Deterministic episodes of the current actor (nothing is learned)."""
        return run_episodes(seeds, self._greedy_policy(), self.cfg.frames,
                            config=self.sim_config, stable_slots=self.cfg.stable_slots,
                            gate=training_gate(self.cfg))

    # -- the loop ------------------------------------------------------------------------
    def train(self, progress: bool = True, stop_after: int | None = None) -> TrainState:
        """Train to the budget (or until ``stop_after`` episodes); log, test, checkpoint.

        Returns:
            the counters at the end.
        """
        cfg = self.cfg
        test_seeds = [TEST_BANK_SEED + i for i in range(cfg.test_bank_size)]
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=cfg.episodes, initial=self.state.episodes, unit='ep',
                       desc=f'{cfg.algorithm} seed {cfg.seed}', dynamic_ncols=True)
        prog = _CsvLog(self.out / 'progress.csv', PROGRESS_HEADER)
        tests = _CsvLog(self.out / 'tests.csv', TESTS_HEADER)
        if self.state.episodes == 0 and self.state.tests == 0:
            self._test(tests, test_seeds)
        t_start = time.monotonic() - self.state.wall_time
        last_ckpt = self.state.episodes
        while self.state.episodes < cfg.episodes:
            if stop_after is not None and self.state.episodes >= stop_after:
                break
            eps = self._iteration()
            for ep in eps:
                self.state.episodes += 1
                self.state.recent_outcomes = (self.state.recent_outcomes + [ep.outcome])[-50:]
                self.state.wall_time = time.monotonic() - t_start
                prog.write([self.state.episodes, self.state.env_steps,
                            round(self.state.wall_time, 2), ep.seed, ep.outcome, ep.steps,
                            round(ep.episode_return, 3), self.agent.updates,
                            self.agent.actor_updates])
                if self._writer is not None:
                    self._writer.add_scalar('train/return', ep.episode_return,
                                            self.state.episodes)
                if self.state.episodes % cfg.eval_every == 0:
                    self._test(tests, test_seeds)
            if bar is not None:
                recent = self.state.recent_outcomes
                rate = sum(o == Outcome.PASSED for o in recent) / max(len(recent), 1)
                bar.n = self.state.episodes
                bar.set_postfix(pass_rate=f'{rate:.2f}', steps=self.state.env_steps)
                bar.refresh()
            if self.state.episodes - last_ckpt >= cfg.checkpoint_every:
                self.save_state()
                last_ckpt = self.state.episodes
        self.save_state()
        if bar is not None:
            bar.close()
        if self._writer is not None:
            self._writer.flush()
        return self.state

    def _test(self, log: _CsvLog, seeds: list[int]) -> None:
        row = bank_metrics(self.evaluate(seeds))
        log.write([self.state.tests, self.state.episodes, self.state.env_steps,
                   round(self.state.wall_time, 2)] + [round(v, 4) for v in row.values()])
        if self._writer is not None:
            for key, v in row.items():
                self._writer.add_scalar(f'test/{key}', v, self.state.episodes)
        self.state.tests += 1


PROGRESS_HEADER = ['episode', 'env_steps', 'wall_time_s', 'seed', 'outcome', 'steps',
                   'return', 'critic_updates', 'actor_updates']
"""Columns of ``progress.csv``, one row per training episode."""
TESTS_HEADER = ['test_index', 'episode', 'env_steps', 'wall_time_s', 'mean_return',
                'pass_rate', 'collision_rate', 'timeout_rate', 'mean_time_to_pass_s',
                'first_scenario_return']
"""Columns of ``tests.csv``, one row per deterministic test on the held-out bank."""


def bank_metrics(eps: Sequence[Episode]) -> dict[str, float]:
    """Return the metrics of one test on the bank (a ``tests.csv`` row's values, in order)."""
    n = len(eps)
    row = {
        'mean_return': float(np.mean([e.episode_return for e in eps])),
        'pass_rate': sum(e.outcome == Outcome.PASSED for e in eps) / n,
        'collision_rate': sum(e.outcome == Outcome.COLLISION for e in eps) / n,
        'timeout_rate': sum(e.outcome == Outcome.TIMEOUT for e in eps) / n,
    }
    passed = [e.duration for e in eps if e.outcome == Outcome.PASSED]
    row['mean_time_to_pass_s'] = float(np.mean(passed)) if passed else float('nan')
    # The paper tests on a single episode; its analogue is the bank's first scenario.
    row['first_scenario_return'] = eps[0].episode_return
    return row


class _CsvLog:
    def __init__(self, path: Path, header: list[str]) -> None:
        self.path = path
        if not path.exists():
            with path.open('w', newline='') as f:
                csv.writer(f).writerow(header)

    def write(self, row: list[Any]) -> None:
        with self.path.open('a', newline='') as f:
            csv.writer(f).writerow(row)


def _truncate_csv(path: Path, column: str, last: int) -> None:
    if not path.exists():
        return
    with path.open(newline='') as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    col = rows[0].index(column)
    kept = [rows[0]] + [r for r in rows[1:] if int(r[col]) <= last]
    with path.open('w', newline='') as f:
        csv.writer(f).writerows(kept)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x

"""DDPG, T-DDPG and T-MAML-DDPG, each a visible delta on the one before (CleanRL style).

Read top to bottom; the sections are marked with ``# ====`` comments.

* DDPG (:class:`DDPG`): actor-critic with target networks and Gaussian exploration.
  :meth:`DDPG.update` is the whole algorithm on one screen: the TD target
  ``r + gamma * (1 - done) * Q'(s', pi'(s'))``, the critic's mean squared TD error, the
  actor's deterministic policy-gradient loss ``-mean Q(s, pi(s))`` (plus a saturation
  penalty) and the polyak update of both targets. The actor is updated every step (no TD3
  delay unless ``policy_frequency > 1``).
* TD3's base (``DDPGConfig.td3``, Fujimoto et al., 2018), an option of every model: twin
  critics with the smaller target Q in the TD target, target policy smoothing (clipped
  Gaussian noise on the target action) and the target networks updated with the actor,
  every ``policy_frequency`` critic updates. The deltas are in :meth:`DDPG.td_target`,
  :meth:`DDPG.critic_loss` and :meth:`DDPG.update`.
* TD3+BC's actor loss (:class:`DDPGBC`, for learning from bags): DDPG with one method
  replaced, :meth:`DDPGBC.actor_loss`; the batch's recorded actions come in with the batch.
* T-DDPG: DDPG on a state of ``k`` stacked frames. No line of this module changes: the
  last ``k`` frames are stacked by :class:`tmaml_planner.features.FrameBuffer` (in the
  simulator rollouts, the planner node and the bag transitions alike), the state has
  :func:`tmaml_planner.rollout.state_dim` ``(k)`` features, ``TrainConfig.frames`` picks
  ``k`` (1 for ddpg, 4 for the others unless set), and :func:`make_agent` builds the same
  :class:`DDPG` for ``ddpg`` and ``t_ddpg``.
* T-MAML-DDPG, the section "T-MAML-DDPG: the delta on DDPG": T-DDPG whose actor update is
  a MAML meta-update over scenario tasks. Three pieces, in learn2learn's vocabulary:
  the inner step (:meth:`MAMLDDPG.adapt`: one SGD step of size ``inner_lr`` on the support
  states' loss ``-Q(s, pi(s)) / mean|Q|`` with the critic frozen), the meta-update
  (:meth:`MAMLDDPG.meta_update`: the outer Adam step of the actor on the query states'
  loss through that step, second order unless ``first_order``) and the meta-iteration
  schedule (:class:`MetaIteration`: which tasks, how many critic TD steps, how many
  meta-updates, the queue of recent tasks). The critic learns by TD as in DDPG.

:func:`make_agent` is the one place where an algorithm name becomes an agent.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol, TypeVar

import numpy as np
import torch
from torch import nn
from torch.func import functional_call

from intersection_sim.reward import ACTION_MAX, ACTION_MIN
from tmaml_planner.checkpoint import ALGORITHMS
from tmaml_planner.learning.networks import Actor, Critic

Params = dict[str, torch.Tensor]


# ==== Data: the minibatch and the replay buffer ============================================
class Batch(NamedTuple):
    """A minibatch of transitions (float32 tensors; ``done`` is 1 for terminal)."""

    state: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_state: torch.Tensor
    done: torch.Tensor


class ReplayBuffer:
    """Uniform FIFO replay of numpy transitions."""

    def __init__(self, state_dim: int, capacity: int, seed: int) -> None:
        """Allocate ``capacity`` transitions of ``state_dim`` features."""
        self.capacity = int(capacity)
        self.state = np.zeros((capacity, state_dim), dtype=np.float32)
        self.next_state = np.zeros((capacity, state_dim), dtype=np.float32)
        self.action = np.zeros((capacity, 1), dtype=np.float32)
        self.reward = np.zeros((capacity, 1), dtype=np.float32)
        self.done = np.zeros((capacity, 1), dtype=np.float32)
        self.pos = 0
        self.size = 0
        self.rng = np.random.default_rng(seed)

    def add(self, state: np.ndarray, action: np.ndarray, reward: np.ndarray,
            next_state: np.ndarray, done: np.ndarray) -> None:
        """Append a batch of transitions (leading dimension = count)."""
        n = len(state)
        idx = (self.pos + np.arange(n)) % self.capacity
        self.state[idx] = state
        self.action[idx, 0] = np.asarray(action).reshape(n)
        self.reward[idx, 0] = np.asarray(reward).reshape(n)
        self.next_state[idx] = next_state
        self.done[idx, 0] = np.asarray(done).reshape(n)
        self.pos = int((self.pos + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))

    def sample(self, batch_size: int) -> Batch:
        """Draw a uniform minibatch."""
        if self.size == 0:
            raise RuntimeError('cannot sample from an empty replay buffer')
        idx = self.rng.integers(0, self.size, size=batch_size)
        t = torch.from_numpy
        return Batch(t(self.state[idx]), t(self.action[idx]), t(self.reward[idx]),
                     t(self.next_state[idx]), t(self.done[idx]))

    def state_dict(self) -> dict[str, object]:
        """Everything needed to resume (arrays trimmed to the filled part)."""
        n = self.size
        return {'state': torch.from_numpy(self.state[:n].copy()),
                'next_state': torch.from_numpy(self.next_state[:n].copy()),
                'action': torch.from_numpy(self.action[:n].copy()),
                'reward': torch.from_numpy(self.reward[:n].copy()),
                'done': torch.from_numpy(self.done[:n].copy()),
                'pos': self.pos, 'size': self.size,
                'rng': self.rng.bit_generator.state}

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict`."""
        n = int(d['size'])
        for name in ('state', 'next_state', 'action', 'reward', 'done'):
            getattr(self, name)[:n] = d[name].numpy()
        self.pos, self.size = int(d['pos']), n
        self.rng.bit_generator.state = d['rng']


# ==== DDPG ================================================================================
@dataclass(frozen=True)
class DDPGConfig:
    """DDPG hyper-parameters (CleanRL-like, DESIGN.md section 4, with smaller networks).

    CleanRL uses 256-256 networks and batch 256. Here 128-128 and batch 128 are the
    default: on a 2-core CPU one update then costs about 3.5 times less (measured 2.5 ms
    against 8.7 ms, and 7.8 ms against 15.3 ms for a second-order meta-update), which is
    what makes the 5-seed protocol fit on such a machine. ``hidden=[256, 256]`` and
    ``batch_size=256`` in a config file restore CleanRL's sizes.

    Attributes:
        hidden: hidden layer sizes of actor and critic.
        activation: activation of both networks (a smooth one lets MAML's second-order
            term carry critic curvature; the same for every model).
        actor_lr: Adam learning rate of the actor.
        critic_lr: Adam learning rate of the critic.
        gamma: discount.
        tau: polyak factor of the target networks.
        batch_size: minibatch size.
        exploration_noise: std of the Gaussian exploration noise, fraction of the range.
        exploration_correlation_s: s, correlation time of that noise within an episode
            (an Ornstein-Uhlenbeck process, :class:`Exploration`); 0 is white noise, the
            paper's, drawn as before. A correlated push lasts long enough to try "go now"
            against "wait": over 3 s, white noise of 0.9 m/s^2 std changes the ego's
            speed by about 0.5 m/s (std), the same std correlated over 2 s by about
            2.2 m/s.
        policy_frequency: actor update every this many critic updates (with ``td3``,
            the target networks' too; T-MAML-DDPG then takes one meta-update per this
            many critic updates).
        saturation_penalty: weight of ``mean(relu(|z| - saturation_margin)^2)`` on the
            actor's pre-tanh output ``z``, added to every actor loss. Zero while
            ``|z| <= saturation_margin``; it only pulls a saturated actor back, where the
            critic's gradient no longer passes the tanh (seen here: a T-MAML-DDPG actor
            stuck at z of about 20, full acceleration in every state).
        saturation_margin: ``|z|`` from which the penalty applies (tanh(2) = 0.96).
        td3: TD3's base: a second critic (``critic2``) and the smaller of the two target
            Qs in the TD target, target policy smoothing, the targets updated with the
            actor. Off: DDPG as before, bit for bit.
        target_noise: std of TD3's target policy smoothing noise, fraction of the half
            range (TD3's 0.2 on actions in [-1, 1]).
        target_noise_clip: that noise is clipped to this fraction of the half range.
    """

    hidden: tuple[int, ...] = (128, 128)
    activation: str = 'relu'
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 128
    exploration_noise: float = 0.1
    exploration_correlation_s: float = 0.0
    policy_frequency: int = 1
    saturation_penalty: float = 1.0
    saturation_margin: float = 2.0
    td3: bool = False
    target_noise: float = 0.2
    target_noise_clip: float = 0.5


class Exploration:
    """Exploration noise of one batch of episodes, white or Ornstein-Uhlenbeck.

    ``noisy(actions, episodes, rng)`` adds to each action the noise of its episode and
    clips to the action range. The noise is the exact discretisation of an OU process of
    stationary std ``std`` and correlation time ``correlation_s`` at period ``dt``:
    ``x_0 = std * e_0``, ``x_t = c * x_{t-1} + sqrt(1 - c^2) * std * e_t``,
    ``c = exp(-dt / correlation_s)``, with ``e`` the standard normals that ``rng`` draws, one
    per action in order: the same draws as white noise, which ``correlation_s = 0`` is.
    Each episode's process starts afresh the first time its key is seen, so use one object
    per batch of episodes.
    """

    def __init__(self, std: float, correlation_s: float, dt: float) -> None:
        """Noise of std ``std`` (m/s^2) correlated over ``correlation_s`` s at period ``dt``."""
        if std < 0 or correlation_s < 0 or dt <= 0:
            raise ValueError(f'exploration needs std >= 0, correlation_s >= 0 and dt > 0, got '
                             f'{std}, {correlation_s} and {dt}')
        self.std = float(std)
        self.c = float(np.exp(-dt / correlation_s)) if correlation_s > 0 else 0.0
        self._x: dict[int, float] = {}

    @classmethod
    def of(cls, config: DDPGConfig, dt: float) -> Exploration:
        """Build the exploration ``config`` asks for.

        ``exploration_noise`` is a fraction of the action range's half width, doubled
        (the std in m/s^2 is ``(ACTION_MAX - ACTION_MIN) * exploration_noise``).
        """
        std = (ACTION_MAX - ACTION_MIN) / 2.0 * config.exploration_noise * 2.0
        return cls(std, config.exploration_correlation_s, dt)

    def noise(self, episodes: Sequence[int] | np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        """Return the next noise value of each of ``episodes`` (one draw of ``rng`` each)."""
        e = rng.normal(0.0, self.std, size=len(episodes))
        if self.c == 0.0:
            return e
        keep = float(np.sqrt(1.0 - self.c ** 2))
        out = np.empty(len(episodes))
        for j, key in enumerate(episodes):
            prev = self._x.get(int(key))
            out[j] = e[j] if prev is None else self.c * prev + keep * e[j]
            self._x[int(key)] = float(out[j])
        return out

    def noisy(self, actions: np.ndarray, episodes: Sequence[int] | np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        """``actions`` plus their episodes' noise, clipped to the action range."""
        return np.clip(actions + self.noise(episodes, rng), ACTION_MIN, ACTION_MAX)


def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``target <- tau * source + (1 - tau) * target``, parameter by parameter."""
    with torch.no_grad():
        for tp, sp in zip(target.parameters(), source.parameters(), strict=True):
            tp.mul_(1.0 - tau).add_(sp, alpha=tau)


class DDPG:
    """DDPG on a ``state_dim`` state; T-DDPG is this agent with a k-frame state."""

    def __init__(self, state_dim: int, config: DDPGConfig | None = None, seed: int = 0) -> None:
        """Build networks and optimisers deterministically from ``seed``."""
        self.config = cfg = config or DDPGConfig()
        self.state_dim = state_dim
        torch.manual_seed(seed)
        self.actor = Actor(state_dim, cfg.hidden, cfg.activation)
        self.critic = Critic(state_dim, cfg.hidden, cfg.activation)
        self.actor_target = Actor(state_dim, cfg.hidden, cfg.activation)
        self.critic_target = Critic(state_dim, cfg.hidden, cfg.activation)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        # TD3's second critic, built after the others: actor and critic are initialised
        # as without it. Its target smoothing noise has a generator of its own, so the
        # run's other random streams do not move.
        self.critic2: Critic | None = None
        self.critic2_target: Critic | None = None
        self.critic2_opt: torch.optim.Optimizer | None = None
        self.noise_gen = torch.Generator().manual_seed(seed)
        if cfg.td3:
            self.critic2 = Critic(state_dim, cfg.hidden, cfg.activation)
            self.critic2_target = Critic(state_dim, cfg.hidden, cfg.activation)
            self.critic2_target.load_state_dict(self.critic2.state_dict())
            self.critic2_opt = torch.optim.Adam(self.critic2.parameters(), lr=cfg.critic_lr)
        self.updates = 0
        self.actor_updates = 0

    # -- acting --------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, state: np.ndarray) -> np.ndarray:
        """Return the actor's deterministic actions for a batch of states.

        Exploration noise is :class:`Exploration`'s, added by the trainers.
        """
        return self.actor(torch.as_tensor(state, dtype=torch.float32)).numpy()[:, 0].astype(
            np.float32)

    # -- learning: one update, top to bottom ---------------------------------------------
    def update(self, batch: Batch, update_actor: bool = True) -> dict[str, float]:
        """One DDPG update on ``batch``: critic step, actor step, polyak update.

        1. critic: Adam step on ``mean (Q(s, a) - y)^2`` with the TD target
           ``y = r + gamma * (1 - done) * Q'(s', pi'(s'))`` (:meth:`td_target`);
        2. actor (every ``policy_frequency`` critic steps, unless ``update_actor`` is
           false, as in T-MAML-DDPG whose actor learns by meta-updates): Adam step on
           :meth:`actor_loss` of the batch, ``-mean Q(s, pi(s))`` plus the saturation term;
        3. targets: ``theta' <- tau * theta + (1 - tau) * theta'`` for actor and critic
           (with ``td3``, only on the critic updates where the actor is due).

        Returns:
            ``critic_loss`` and, when the actor stepped, ``actor_loss``.
        """
        metrics = {'critic_loss': self.update_critic(batch)}
        self.updates += 1
        due = self.updates % self.config.policy_frequency == 0
        if update_actor and due:
            metrics['actor_loss'] = self.update_actor(batch)
        if due or not self.config.td3:
            self.soft_update_targets()
        return metrics

    def smoothed(self, action: torch.Tensor) -> torch.Tensor:
        """TD3's target policy smoothing: clipped Gaussian noise, then the action range."""
        cfg, scale = self.config, self.actor.action_scale
        noise = torch.randn(action.shape, generator=self.noise_gen) * (cfg.target_noise * scale)
        noise = noise.clamp(-cfg.target_noise_clip * scale, cfg.target_noise_clip * scale)
        lo, hi = self.actor.action_bias - scale, self.actor.action_bias + scale
        return (action + noise).clamp(lo, hi)

    def td_target(self, batch: Batch) -> torch.Tensor:
        """``r + gamma * (1 - done) * Q'(s', pi'(s'))``.

        With ``td3``: ``Q'`` is the smaller of the two target critics and ``pi'(s')`` is
        :meth:`smoothed`.
        """
        with torch.no_grad():
            next_a = self.actor_target(batch.next_state)
            if self.critic2_target is None:
                next_q = self.critic_target(batch.next_state, next_a)
            else:
                next_a = self.smoothed(next_a)
                next_q = torch.min(self.critic_target(batch.next_state, next_a),
                                   self.critic2_target(batch.next_state, next_a))
            return batch.reward + self.config.gamma * (1.0 - batch.done) * next_q

    def critic_loss(self, batch: Batch) -> torch.Tensor:
        """Mean squared TD error (with ``td3``: the sum over both critics, one target)."""
        y = self.td_target(batch)
        loss = torch.mean((self.critic(batch.state, batch.action) - y) ** 2)
        if self.critic2 is not None:
            loss = loss + torch.mean((self.critic2(batch.state, batch.action) - y) ** 2)
        return loss

    def update_critic(self, batch: Batch) -> float:
        """One Adam step on the critic (both critics with ``td3``)."""
        loss = self.critic_loss(batch)
        opts = [self.critic_opt] + ([self.critic2_opt] if self.critic2_opt else [])
        for opt in opts:
            opt.zero_grad()
        loss.backward()
        for opt in opts:
            opt.step()
        return float(loss.detach())

    def saturation_loss(self, pre_tanh: torch.Tensor) -> torch.Tensor:
        """Penalty on pre-tanh outputs beyond the margin (see :class:`DDPGConfig`)."""
        cfg = self.config
        excess = torch.relu(pre_tanh.abs() - cfg.saturation_margin)
        return cfg.saturation_penalty * (excess ** 2).mean()

    def actor_loss(self, batch: Batch) -> torch.Tensor:
        """Deterministic policy-gradient loss ``-mean Q(s, pi(s))`` plus the saturation term."""
        pre = self.actor.net(batch.state)
        action = torch.tanh(pre) * self.actor.action_scale + self.actor.action_bias
        return -self.critic(batch.state, action).mean() + self.saturation_loss(pre)

    def update_actor(self, batch: Batch) -> float:
        """One Adam step on the actor (the critic's gradients are discarded)."""
        loss = self.actor_loss(batch)
        self.actor_opt.zero_grad()
        loss.backward()
        self.actor_opt.step()
        self.actor_updates += 1
        return float(loss.detach())

    def soft_update_targets(self) -> None:
        """Polyak-average both target networks."""
        polyak_update(self.actor_target, self.actor, self.config.tau)
        polyak_update(self.critic_target, self.critic, self.config.tau)
        if self.critic2 is not None and self.critic2_target is not None:
            polyak_update(self.critic2_target, self.critic2, self.config.tau)

    # -- persistence ---------------------------------------------------------------------
    def state_dict(self) -> dict[str, object]:
        """Networks, targets, optimisers and counters (and TD3's second critic)."""
        d: dict[str, object] = {
            'actor': self.actor.state_dict(), 'critic': self.critic.state_dict(),
            'actor_target': self.actor_target.state_dict(),
            'critic_target': self.critic_target.state_dict(),
            'actor_opt': self.actor_opt.state_dict(),
            'critic_opt': self.critic_opt.state_dict(),
            'updates': self.updates, 'actor_updates': self.actor_updates}
        if self.critic2 is not None and self.critic2_target is not None \
                and self.critic2_opt is not None:
            d.update(critic2=self.critic2.state_dict(),
                     critic2_target=self.critic2_target.state_dict(),
                     critic2_opt=self.critic2_opt.state_dict(),
                     noise_gen=self.noise_gen.get_state())
        return d

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict`."""
        self.actor.load_state_dict(d['actor'])
        self.critic.load_state_dict(d['critic'])
        self.actor_target.load_state_dict(d['actor_target'])
        self.critic_target.load_state_dict(d['critic_target'])
        self.actor_opt.load_state_dict(d['actor_opt'])
        self.critic_opt.load_state_dict(d['critic_opt'])
        if self.critic2 is not None and self.critic2_target is not None \
                and self.critic2_opt is not None:
            if 'critic2' not in d:
                raise ValueError('the state has no second critic, but this agent is TD3 '
                                 '(ddpg.td3); resume it with the config it was written with')
            self.critic2.load_state_dict(d['critic2'])
            self.critic2_target.load_state_dict(d['critic2_target'])
            self.critic2_opt.load_state_dict(d['critic2_opt'])
            self.noise_gen.set_state(d['noise_gen'])
        self.updates = int(d['updates'])
        self.actor_updates = int(d['actor_updates'])


# ==== TD3+BC's actor loss: the delta on DDPG for learning from bags ========================
class DDPGBC(DDPG):
    """DDPG with TD3+BC's actor loss (Fujimoto and Gu, 2021); the delta is :meth:`actor_loss`.

    ``-lambda * mean Q(s, pi(s)) + mean((pi(s) - a)^2)`` with
    ``lambda = bc_alpha / mean|Q(s, pi(s))|`` and actions in units of the half range: it
    keeps the actor near the recorded actions ``a`` of the batch, where the critic has data.
    """

    def __init__(self, state_dim: int, config: DDPGConfig | None = None, seed: int = 0,
                 bc_alpha: float = 2.5) -> None:
        """Build the DDPG agent with the behaviour-cloning weight ``bc_alpha`` (> 0)."""
        if bc_alpha <= 0:
            raise ValueError(f'DDPGBC needs bc_alpha > 0, got {bc_alpha}; use DDPG for '
                             f"DDPG's actor loss")
        super().__init__(state_dim, config, seed)
        self.bc_alpha = float(bc_alpha)

    def actor_loss(self, batch: Batch) -> torch.Tensor:
        """``-lambda * mean Q(s, pi(s)) + mean((pi(s) - a)^2)`` plus the saturation term."""
        pre = self.actor.net(batch.state)
        action = torch.tanh(pre) * self.actor.action_scale + self.actor.action_bias
        q = self.critic(batch.state, action)
        lam = self.bc_alpha / (q.abs().mean().detach() + 1e-6)
        bc = (((action - batch.action) / self.actor.action_scale) ** 2).mean()
        return -lam * q.mean() + bc + self.saturation_loss(pre)


# ==== T-DDPG: DDPG on k stacked frames; nothing to add here (see the module docstring) ======


# ==== T-MAML-DDPG: the delta on DDPG ========================================================
@dataclass(frozen=True)
class MAMLConfig:
    """Meta-learning settings of T-MAML-DDPG.

    Attributes:
        inner_lr: SGD step size of the inner (adaptation) step.
        first_order: drop the second-order term (the ablation).
        tasks_per_meta_update: tasks whose query losses are summed in one meta-update
            (2 tasks of ``task_states`` = 64 query states: 128 states per actor update,
            the size of T-DDPG's minibatch).
        matched_updates: also run meta-updates from a queue of recent tasks so the actor
            gets as many updates as T-DDPG's (one per critic update).
        task_states: states per task drawn for the support and for the query loss.
        adaptation: what the inner step adapts with. ``shared_critic``: the shared
            critic, frozen (the paper-era inner step; the tasks are scenarios, queued by
            :class:`MetaIteration`). ``task_critic``: a copy of the critic fitted on
            the task's own support episodes, so the step carries what happened in them
            (:mod:`tmaml_planner.learning.task_adaptation`; needs a ``task_set`` to train
            on).
        critic_fit_steps: Adam steps of a task critic's fit (``task_critic``).
        critic_fit_lr: their learning rate.
        task_bank: tasks whose latest data the meta-batches are drawn from
            (``task_critic``).
        unadapted_weight: weight in the meta-loss of the unadapted actor's own query loss
            (the inner loss of the actor before the step, on each task's query states,
            scored by the critic that scores the adapted one). 0, MAML's meta-loss as the
            paper's: only the adapted actors are scored, so nothing asks the actor the
            planner deploys (adapted on nothing) to be a policy itself.
    """

    inner_lr: float = 0.05
    first_order: bool = False
    tasks_per_meta_update: int = 2
    matched_updates: bool = True
    task_states: int = 64
    adaptation: str = 'shared_critic'
    critic_fit_steps: int = 10
    critic_fit_lr: float = 1e-3
    task_bank: int = 64
    unadapted_weight: float = 0.0

    def __post_init__(self) -> None:
        """Check the values."""
        if not self.unadapted_weight >= 0:
            raise ValueError(f'maml.unadapted_weight must be a weight >= 0, got '
                             f'{self.unadapted_weight}')
        if self.adaptation not in ADAPTATIONS:
            raise ValueError(f'maml.adaptation must be one of {ADAPTATIONS}, got '
                             f'{self.adaptation!r}')
        if self.critic_fit_steps < 1 or self.critic_fit_lr <= 0 or \
                self.task_bank < self.tasks_per_meta_update:
            raise ValueError('maml.critic_fit_steps >= 1, maml.critic_fit_lr > 0 and '
                             'maml.task_bank >= maml.tasks_per_meta_update are required')


ADAPTATIONS = ('shared_critic', 'task_critic')
"""What T-MAML-DDPG's inner step adapts with (:attr:`MAMLConfig.adaptation`)."""


Task = tuple[torch.Tensor, torch.Tensor]
"""One task: its support states (the inner step) and its query states (the outer loss)."""


class MAMLDDPG(DDPG):
    """T-DDPG with the actor meta-trained by MAML: the inner step and the meta-update.

    The critic and the targets learn as in DDPG (``update(batch, update_actor=False)``);
    the actor learns only by :meth:`meta_update`. :class:`MetaIteration` schedules both.
    As in learn2learn's MAML: :meth:`adapt` is the inner step, plain SGD at
    ``maml.inner_lr`` on a functional copy of the parameters (no module surgery); the
    outer optimiser is the actor's Adam at ``config.actor_lr``; ``maml.first_order`` drops
    the second-order term (the inner gradient is then not differentiated).
    """

    def __init__(self, state_dim: int, config: DDPGConfig | None = None,
                 maml: MAMLConfig | None = None, seed: int = 0) -> None:
        """Build the DDPG parts and keep the MAML settings."""
        super().__init__(state_dim, config, seed)
        self.maml = maml or MAMLConfig()
        self.meta_updates = 0

    def _frozen_critic(self) -> Params:
        return {k: v.detach() for k, v in self.critic.named_parameters()}

    def inner_loss(self, params: Params, states: torch.Tensor, critic: Params) -> torch.Tensor:
        """``-mean Q(s, pi_params(s)) / mean|Q|`` with the critic's parameters frozen."""
        actions = functional_call(self.actor, params, (states,))
        q = functional_call(self.critic, critic, (states, actions))
        return -q.mean() / (q.abs().mean().detach() + 1e-6)

    def adapt(self, params: Params, support: torch.Tensor, critic: Params,
              create_graph: bool) -> Params:
        """One inner SGD step from ``params`` on the support states."""
        loss = self.inner_loss(params, support, critic)
        grads = torch.autograd.grad(loss, list(params.values()), create_graph=create_graph)
        return {k: p - self.maml.inner_lr * g
                for (k, p), g in zip(params.items(), grads, strict=True)}

    def adapted_actor(self, support: torch.Tensor) -> Actor:
        """Copy the actor and take one inner step (the copy collects the query episode)."""
        params = {k: v.detach().requires_grad_(True) for k, v in self.actor.named_parameters()}
        new = self.adapt(params, support, self._frozen_critic(), create_graph=False)
        actor = Actor(self.state_dim, self.config.hidden, self.config.activation)
        actor.load_state_dict({k: v.detach() for k, v in new.items()}, strict=False)
        return actor

    def meta_loss(self, tasks: list[Task]) -> torch.Tensor:
        """Sum over tasks of the query loss after adapting on that task's support.

        Plus the saturation term of the (deployed, unadapted) actor on the query states,
        and its own query loss at ``maml.unadapted_weight``.
        """
        critic = self._frozen_critic()
        params: Params = dict(self.actor.named_parameters())
        total = torch.zeros(())
        for support, query in tasks:
            adapted = self.adapt(params, support, critic,
                                 create_graph=not self.maml.first_order)
            total = total + self.inner_loss(adapted, query, critic)
            total = total + self.saturation_loss(self.actor.net(query))
            if self.maml.unadapted_weight:
                total = total + self.maml.unadapted_weight * self.inner_loss(params, query,
                                                                             critic)
        return total

    def meta_update(self, tasks: list[Task]) -> float:
        """One outer Adam step of the actor through the inner steps."""
        loss = self.meta_loss(tasks)
        self.actor_opt.zero_grad()
        loss.backward()
        self.actor_opt.step()
        self.actor_updates += 1
        self.meta_updates += 1
        return float(loss.detach())

    def state_dict(self) -> dict[str, object]:
        """DDPG's state plus the meta-update counter."""
        return {**super().state_dict(), 'meta_updates': self.meta_updates}

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict`."""
        super().load_state_dict(d)
        self.meta_updates = int(d.get('meta_updates', 0))


def critic_td_steps(agent: DDPG, n: int, sample: Callable[[], Batch]) -> list[float]:
    """``n`` TD steps of the critic with the actor frozen (a meta-iteration's); the losses."""
    return [agent.update(sample(), update_actor=False)['critic_loss'] for _ in range(n)]


class EpisodeData(Protocol):
    """What the meta-iteration reads of an episode: its states, one row per step."""

    states: np.ndarray


EpisodeT = TypeVar('EpisodeT', bound=EpisodeData)


class MetaIteration:
    """The meta-iteration schedule of T-MAML-DDPG: tasks in, TD steps and meta-updates out.

    One meta-iteration (:meth:`learn`) gets the new tasks and the number ``n`` of critic
    updates their data bought. It runs the ``n`` TD steps of the critic (actor frozen),
    one meta-update on the new tasks, and with ``matched_updates`` ``n - 1`` more, each on
    ``tasks_per_meta_update`` tasks drawn without replacement from a queue of the
    ``4 * tasks_per_meta_update`` most recent ones: as many actor updates as T-DDPG's
    (:meth:`meta_updates_for`: ``max(1, n // policy_frequency)`` in all, TD3's delay).

    The trainers only supply the tasks; both draw a task's states with :meth:`draw_states`:

    * online (:class:`~tmaml_planner.learning.sim_training.Trainer`): a task is a
      scenario; :meth:`support_and_query` runs its support and query episodes through
      the trainer's episode runner; ``n`` is what the steps of the iteration's episodes
      buy at ``updates_per_step``.
    * from bags (:class:`~tmaml_planner.learning.bag_training.BagTrainer`): a task is a
      recorded episode, support and query drawn from disjoint halves of its steps; tasks
      can be drawn at will, so :meth:`learn_at_will` runs a meta-iteration on fresh tasks
      every :meth:`critic_updates_per_iteration` critic updates (1 with
      ``matched_updates``: then the queue is never drawn from).

    ``rng`` is the trainer's generator (shared with its exploration), so a trainer's
    checkpoint of that generator and of :attr:`queue` resumes the schedule exactly.
    """

    def __init__(self, agent: MAMLDDPG, rng: np.random.Generator) -> None:
        """Schedule ``agent``'s updates; draw states and queued tasks from ``rng``."""
        self.agent = agent
        self.rng = rng
        self.queue: deque[Task] = deque(maxlen=4 * agent.maml.tasks_per_meta_update)

    def draw_states(self, states: np.ndarray) -> torch.Tensor:
        """``task_states`` rows of ``states`` drawn uniformly with replacement."""
        idx = self.rng.integers(0, len(states), size=self.agent.maml.task_states)
        return torch.from_numpy(states[idx])

    def adapted_actors(self, supports: list[torch.Tensor]) -> list[Actor]:
        """One adapted copy of the actor per task's support (they collect the queries)."""
        return [self.agent.adapted_actor(s) for s in supports]

    def support_and_query(self, seeds: list[int],
                          collect: Callable[[list[int], list[Actor] | None], list[EpisodeT]],
                          query_seeds: list[int] | None = None
                          ) -> tuple[list[Task], list[EpisodeT]]:
        """Run the support and the query episode of each task (scenario ``seeds``).

        The support episodes run with the actor (``collect(seeds, None)``); each task's
        support is :meth:`draw_states` of its support episode; the inner step on it gives
        an adapted actor per task, and the query episode runs with it
        (``collect(query_seeds, actors)``: by default the same scenarios, ``seeds``); the
        task's query is :meth:`draw_states` of that.

        Returns:
            the tasks, and the episodes: support and query of each task in turn.
        """
        supports = collect(seeds, None)
        support_states = [self.draw_states(ep.states) for ep in supports]
        queries = collect(seeds if query_seeds is None else query_seeds,
                          self.adapted_actors(support_states))
        tasks = [(s, self.draw_states(q.states))
                 for s, q in zip(support_states, queries, strict=True)]
        return tasks, [e for pair in zip(supports, queries, strict=True) for e in pair]

    def learn(self, tasks: list[Task], critic_updates: int,
              sample: Callable[[], Batch]) -> dict[str, list[float]]:
        """One meta-iteration: ``critic_updates`` TD steps, then the meta-updates.

        Args:
            tasks: the iteration's new tasks (none: TD steps only, no meta-update).
            critic_updates: TD steps of the critic the iteration's data bought; with none
                (the warm-up) nothing is learned and the tasks are not queued.
            sample: draws a minibatch of the replay buffer.

        Returns:
            the losses in order, under ``critic_loss`` and ``meta_loss``.
        """
        agent, maml = self.agent, self.agent.maml
        losses: dict[str, list[float]] = {'critic_loss': [], 'meta_loss': []}
        if critic_updates < 1:
            return losses
        losses['critic_loss'] = critic_td_steps(agent, critic_updates, sample)
        if not tasks:
            return losses
        losses['meta_loss'].append(agent.meta_update(tasks))
        self.queue.extend(tasks)
        if maml.matched_updates:
            for _ in range(self.meta_updates_for(critic_updates) - 1):
                size = min(maml.tasks_per_meta_update, len(self.queue))
                pick = self.rng.choice(len(self.queue), size=size, replace=False)
                losses['meta_loss'].append(agent.meta_update([self.queue[int(i)]
                                                              for i in pick]))
        return losses

    def meta_updates_for(self, critic_updates: int) -> int:
        """Meta-updates of a matched iteration of ``critic_updates`` (>= 1) TD steps.

        One per ``policy_frequency`` critic updates, as T-DDPG's actor, and at least one.
        """
        return max(1, critic_updates // self.agent.config.policy_frequency)

    def critic_updates_per_iteration(self, mean_episode_steps: float,
                                     updates_per_step: float) -> int:
        """Critic updates between meta-iterations when tasks can be drawn at will.

        ``policy_frequency`` with ``matched_updates`` (one meta-update per that many
        critic updates, as online: 1 unless TD3 delays the actor); otherwise what an
        online meta-iteration buys: ``2 * tasks_per_meta_update`` episodes of
        ``mean_episode_steps`` steps at ``updates_per_step``.
        """
        maml = self.agent.maml
        if maml.matched_updates:
            return self.agent.config.policy_frequency
        return max(1, round(2 * maml.tasks_per_meta_update * mean_episode_steps
                            * updates_per_step))

    def learn_at_will(self, updates: int, sample: Callable[[], Batch],
                      draw_task: Callable[[], Task], period: int) -> dict[str, list[float]]:
        """Run ``updates`` critic updates, a meta-iteration closing every ``period`` of them.

        The rhythm counts the agent's critic updates (``agent.updates``), so training in
        several calls, or resumed from a checkpoint, meta-updates at the same updates as
        one call. Each meta-iteration gets ``tasks_per_meta_update`` fresh tasks from
        ``draw_task``.

        Returns:
            the losses in order, under ``critic_loss`` and ``meta_loss``.
        """
        losses: dict[str, list[float]] = {'critic_loss': [], 'meta_loss': []}
        left = updates
        while left > 0:
            n = min(left, period - self.agent.updates % period)
            due = (self.agent.updates + n) % period == 0
            tasks = [draw_task() for _ in range(self.agent.maml.tasks_per_meta_update)] \
                if due else []
            for key, values in self.learn(tasks, n, sample).items():
                losses[key] += values
            left -= n
        return losses


# ==== The agent of each algorithm ===========================================================

def make_agent(algorithm: str, state_dim: int, *, ddpg: DDPGConfig | None = None,
               maml: MAMLConfig | None = None, seed: int = 0,
               bc_alpha: float = 0.0) -> DDPG:
    """Build the agent of ``algorithm`` on a ``state_dim`` state, deterministically.

    Args:
        algorithm: one of :data:`ALGORITHMS`; ddpg and t_ddpg are the same agent (the
            state of t_ddpg has more frames).
        state_dim: state features (:func:`tmaml_planner.rollout.state_dim` of ``k``).
        ddpg: actor-critic settings (default :class:`DDPGConfig`).
        maml: meta-learning settings (t_maml_ddpg only; default :class:`MAMLConfig`).
        seed: seed of the networks' initialisation.
        bc_alpha: TD3+BC weight (ddpg and t_ddpg only): > 0 gives :class:`DDPGBC`.

    Raises:
        ValueError: an unknown algorithm (the message lists the known ones), or
            ``bc_alpha`` negative or with t_maml_ddpg.
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f'unknown algorithm {algorithm!r}; expected one of {ALGORITHMS}')
    if bc_alpha < 0 or (bc_alpha > 0 and algorithm == 't_maml_ddpg'):
        raise ValueError(f'bc_alpha must be >= 0 and applies to ddpg and t_ddpg only, '
                         f'got {bc_alpha} with {algorithm}')
    if algorithm == 't_maml_ddpg':
        return MAMLDDPG(state_dim, ddpg, maml, seed=seed)
    if bc_alpha > 0:
        return DDPGBC(state_dim, ddpg, seed=seed, bc_alpha=bc_alpha)
    return DDPG(state_dim, ddpg, seed=seed)

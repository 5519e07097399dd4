"""DDPG, T-DDPG and T-MAML-DDPG, readable top to bottom.

* DDPG: actor-critic with target networks, Gaussian exploration, TD target and polyak
  update written out below; the actor is updated every step (no TD3 delay).
* T-DDPG: the same agent on a state of ``k`` stacked frames (``k = 1`` is DDPG); the
  frame stacking lives in :mod:`tmaml_planner.features`, so the delta here is nil.
* T-MAML-DDPG: T-DDPG whose actor update is a MAML meta-update over scenario tasks:
  an inner SGD step on the deterministic policy-gradient loss ``-Q(s, pi(s)) / mean|Q|``
  with the critic frozen, then the outer loss on the query states through that step
  (second order unless ``first_order``). The critic learns by TD as in DDPG.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.func import functional_call

from tmaml_planner.learning.networks import Actor, Critic

Params = dict[str, torch.Tensor]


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
        policy_frequency: actor (and target) update every this many critic updates.
        saturation_penalty: weight of ``mean(relu(|z| - saturation_margin)^2)`` on the
            actor's pre-tanh output ``z``, added to every actor loss. Zero while
            ``|z| <= saturation_margin``; it only pulls a saturated actor back, where the
            critic's gradient no longer passes the tanh (seen here: a T-MAML-DDPG actor
            stuck at z of about 20, full acceleration in every state).
        saturation_margin: ``|z|`` from which the penalty applies (tanh(2) = 0.96).
    """

    hidden: tuple[int, ...] = (128, 128)
    activation: str = 'relu'
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 128
    exploration_noise: float = 0.1
    policy_frequency: int = 1
    saturation_penalty: float = 1.0
    saturation_margin: float = 2.0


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
        self.updates = 0
        self.actor_updates = 0

    # -- acting --------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, state: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Actions for a batch of states; Gaussian noise added when ``rng`` is given."""
        a = self.actor(torch.as_tensor(state, dtype=torch.float32)).numpy()[:, 0]
        if rng is not None:
            scale = self.actor.action_scale * self.config.exploration_noise * 2.0
            a = a + rng.normal(0.0, scale, size=a.shape)
            lo = self.actor.action_bias - self.actor.action_scale
            hi = self.actor.action_bias + self.actor.action_scale
            a = np.clip(a, lo, hi)
        return a.astype(np.float32)

    # -- learning ------------------------------------------------------------------------
    def td_target(self, batch: Batch) -> torch.Tensor:
        """``r + gamma * (1 - done) * Q'(s', pi'(s'))``."""
        with torch.no_grad():
            next_q = self.critic_target(batch.next_state, self.actor_target(batch.next_state))
            return batch.reward + self.config.gamma * (1.0 - batch.done) * next_q

    def critic_loss(self, batch: Batch) -> torch.Tensor:
        """Mean squared TD error."""
        q = self.critic(batch.state, batch.action)
        return torch.mean((q - self.td_target(batch)) ** 2)

    def update_critic(self, batch: Batch) -> float:
        """One Adam step on the critic."""
        loss = self.critic_loss(batch)
        self.critic_opt.zero_grad()
        loss.backward()
        self.critic_opt.step()
        return float(loss.detach())

    def saturation_loss(self, pre_tanh: torch.Tensor) -> torch.Tensor:
        """Penalty on pre-tanh outputs beyond the margin (see :class:`DDPGConfig`)."""
        cfg = self.config
        excess = torch.relu(pre_tanh.abs() - cfg.saturation_margin)
        return cfg.saturation_penalty * (excess ** 2).mean()

    def actor_loss(self, states: torch.Tensor) -> torch.Tensor:
        """Deterministic policy-gradient loss ``-mean Q(s, pi(s))`` plus the saturation term."""
        pre = self.actor.net(states)
        action = torch.tanh(pre) * self.actor.action_scale + self.actor.action_bias
        return -self.critic(states, action).mean() + self.saturation_loss(pre)

    def update_actor(self, batch: Batch) -> float:
        """One Adam step on the actor (the critic's gradients are discarded)."""
        loss = self.actor_loss(batch.state)
        self.actor_opt.zero_grad()
        loss.backward()
        self.actor_opt.step()
        self.actor_updates += 1
        return float(loss.detach())

    def soft_update_targets(self) -> None:
        """Polyak-average both target networks."""
        polyak_update(self.actor_target, self.actor, self.config.tau)
        polyak_update(self.critic_target, self.critic, self.config.tau)

    def update(self, batch: Batch, update_actor: bool = True) -> dict[str, float]:
        """Critic step, actor step (every ``policy_frequency``), then the target update."""
        metrics = {'critic_loss': self.update_critic(batch)}
        self.updates += 1
        if update_actor and self.updates % self.config.policy_frequency == 0:
            metrics['actor_loss'] = self.update_actor(batch)
        self.soft_update_targets()
        return metrics

    # -- persistence ---------------------------------------------------------------------
    def state_dict(self) -> dict[str, object]:
        """Networks, targets, optimisers and counters."""
        return {'actor': self.actor.state_dict(), 'critic': self.critic.state_dict(),
                'actor_target': self.actor_target.state_dict(),
                'critic_target': self.critic_target.state_dict(),
                'actor_opt': self.actor_opt.state_dict(),
                'critic_opt': self.critic_opt.state_dict(),
                'updates': self.updates, 'actor_updates': self.actor_updates}

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict`."""
        self.actor.load_state_dict(d['actor'])
        self.critic.load_state_dict(d['critic'])
        self.actor_target.load_state_dict(d['actor_target'])
        self.critic_target.load_state_dict(d['critic_target'])
        self.actor_opt.load_state_dict(d['actor_opt'])
        self.critic_opt.load_state_dict(d['critic_opt'])
        self.updates = int(d['updates'])
        self.actor_updates = int(d['actor_updates'])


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
    """

    inner_lr: float = 0.05
    first_order: bool = False
    tasks_per_meta_update: int = 2
    matched_updates: bool = True
    task_states: int = 64


class MAMLDDPG(DDPG):
    """T-DDPG with the actor meta-trained by MAML (the delta on DDPG is below)."""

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

    def meta_loss(self, tasks: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """Sum over tasks of the query loss after adapting on that task's support.

        Plus the saturation term of the (deployed, unadapted) actor on the query states.
        """
        critic = self._frozen_critic()
        params: Params = dict(self.actor.named_parameters())
        total = torch.zeros(())
        for support, query in tasks:
            adapted = self.adapt(params, support, critic,
                                 create_graph=not self.maml.first_order)
            total = total + self.inner_loss(adapted, query, critic)
            total = total + self.saturation_loss(self.actor.net(query))
        return total

    def meta_update(self, tasks: list[tuple[torch.Tensor, torch.Tensor]]) -> float:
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

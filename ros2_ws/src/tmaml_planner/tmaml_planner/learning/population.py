"""Population training: N seeds of one configuration trained as one vectorised model.

Each member is the run :class:`~tmaml_planner.learning.sim_training.Trainer` would make of
``replace(config, seed=s)``: its own networks (initialised exactly as the single run's),
replay buffer, numpy generator (exploration, warm-up, replay draws), training scenarios,
counters, checkpoint (``train_state.pt`` in the single trainer's format, so either trainer
resumes it), planner policy, ``progress.csv`` and ``tests.csv``. What is shared is only the
arithmetic:

* parameters are stacked along a leading member axis and every layer is one batched matrix
  product (``torch.baddbmm`` over ``(N, out, in)`` weights); optimiser and polyak steps are
  multi-tensor kernels over the members' slices;
* one optimiser (:class:`StackedAdam`) steps all members; Adam is element-wise, and its step
  counts are kept per member, so this is N independent Adams;
* a loss is the sum of the members' losses, so its gradient is each member's own gradient
  (nothing couples two members);
* one batched engine runs all N x B episodes of an iteration side by side; each member's
  actions are drawn from its own generator in the order the single run draws them.

Members buy different numbers of updates per iteration (their episodes differ in length);
an update step masks the members that have none left: their parameters, Adam moments and
step counts, and their replay generators, are untouched.

The equality "a member trained in a population is the run trained alone" is exact here (the
tests allow 1e-5): the population of one and the population of N run the same kernels on
the same shapes per member (the one-unit output layer is padded to two units and acting
pads each member to its B episodes, because the batched product's kernel, and rounding,
changes with those sizes). Against the single :class:`Trainer` it holds to rounding only:
``nn.Linear``'s 2-D ``addmm`` and the batched ``baddbmm`` differ in the last bits, and Adam
turns such differences on near-zero gradients into full-size steps, so after hundreds of
updates the runs visibly part (the same schedule, counters and first episodes).

T-MAML-DDPG runs the single trainer's schedule (:class:`MetaIteration`'s) member by member:
the inner steps of all members are one batched step (their summed losses' gradient), the
query episodes act with each member's adapted actor, and the meta-update differentiates
through the inner step (second order unless ``first_order``) for every member at once;
members with fewer tasks in a meta-update are padded with tasks of weight 0. With the
task-critic step (``maml.adaptation = 'task_critic'``, :class:`TaskMetaIteration`'s
schedule) each member keeps its own bank; what uses one member's data alone (returns to
go, critic fits, the adapted query actors) runs on its plain agent, and a meta-update
scores each member's tasks with their own critics, stacked per task.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from intersection_sim.engine import SimConfig
from intersection_sim.reward import ACTION_MAX, ACTION_MIN
from intersection_sim.scenario import ScenarioConfig
from intersection_sim.state import Outcome
from intersection_sim.tasks import TrafficTask, task_set
from tmaml_planner.checkpoint import load_checkpoint, make_metadata, save_checkpoint
from tmaml_planner.learning.agents import (
    DDPG,
    MAMLDDPG,
    Batch,
    DDPGConfig,
    Exploration,
    MAMLConfig,
    ReplayBuffer,
    Task,
    make_agent,
)
from tmaml_planner.learning.sim_training import (
    PROGRESS_HEADER,
    TESTS_HEADER,
    TrainConfig,
    TrainState,
    WarmUp,
    _CsvLog,
    _jsonable,
    _truncate_csv,
    apply_torch_settings,
    bank_metrics,
    config_matches,
    draw_tasks,
    task_episode_seed,
    training_gate,
    training_sim_config,
)
from tmaml_planner.learning.task_adaptation import TaskMetaIteration, adapt_policy, task_data
from tmaml_planner.rollout import TEST_BANK_SEED, Episode, run_episodes, state_dim, training_seed

Params = dict[str, torch.Tensor]
_SCALE = (ACTION_MAX - ACTION_MIN) / 2.0
_BIAS = (ACTION_MAX + ACTION_MIN) / 2.0
_ACT = {'relu': torch.relu, 'silu': torch.nn.functional.silu, 'tanh': torch.tanh,
        'elu': torch.nn.functional.elu}


# ==== Stacked networks ======================================================================
def _is_weight(t: torch.Tensor) -> bool:
    return t.dim() == 2


def stack_layout(t: torch.Tensor) -> torch.Tensor:
    """Return a module tensor in the stacked layout (a ``(out, in)`` weight as ``(in, out)``)."""
    return t.t() if _is_weight(t) else t


class Stacked:
    """One network of N members, its parameters stacked along a leading member axis.

    ``params[name]`` is the ``(N, *shape)`` stack of the module parameter ``name`` (a
    contiguous leaf when ``grad``), a ``nn.Linear`` weight stored transposed, ``(N, in,
    out)``: the batched product then reads both operands in order and its weight gradient
    comes out contiguous (about a quarter faster than the ``(out, in)`` layout here).
    ``rows[i]`` lists member ``i``'s slices (contiguous views), for the optimiser's and the
    polyak update's multi-tensor kernels; :meth:`member` gives them in the module's layout.
    """

    def __init__(self, modules: Sequence[torch.nn.Module], device: torch.device,
                 grad: bool) -> None:
        """Stack the parameters of ``modules`` (one architecture) onto ``device``."""
        names = [n for n, _ in modules[0].named_parameters()]
        self.n = len(modules)
        self.params: Params = {}
        for name in names:
            t = torch.stack([stack_layout(dict(m.named_parameters())[name].detach())
                             for m in modules])
            self.params[name] = t.to(device).contiguous().requires_grad_(grad)
        self.rows = [[p[i] for p in self.params.values()] for i in range(self.n)]

    def member(self, i: int) -> Params:
        """Member ``i``'s parameters in the module's layout (views)."""
        return {k: stack_layout(v[i]) for k, v in self.params.items()}


def mlp_forward(params: Params, x: torch.Tensor, layers: int, activation: str) -> torch.Tensor:
    """Run each member's ``networks.mlp`` on its slice of ``x`` ``(N, batch, in)``.

    ``params`` are in the stacked layout (weights ``(N, in, out)``).
    """
    act = _ACT[activation]
    for i in range(layers):
        w, b = params[f'net.{2 * i}.weight'], params[f'net.{2 * i}.bias']
        if w.shape[2] == 1:
            # A one-unit layer padded with a zero unit: a batched matrix-vector product
            # takes another kernel for one member than for several (it rounds differently,
            # in the second-order meta-gradient too); a two-unit product does not.
            w = torch.cat([w, torch.zeros_like(w)], dim=2)
            b = torch.cat([b, torch.zeros_like(b)], dim=1)
            x = torch.baddbmm(b.unsqueeze(1), x, w)[..., :1]
        else:
            x = torch.baddbmm(b.unsqueeze(1), x, w)
        if i < layers - 1:
            x = act(x)
    return x


class StackedAdam:
    """Adam over a :class:`Stacked` network with per-member step counts.

    ``torch.optim.Adam``'s fused kernel (defaults: betas 0.9, 0.999, eps 1e-8, no weight
    decay) on the members' slices, each member's with its own step count: the same
    arithmetic as N ``torch.optim.Adam`` (bit-equal to the default, single-tensor one in
    the tests here). A step names the members it updates; the others are not passed to
    the kernel.
    """

    def __init__(self, net: Stacked, lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        """Zero moments and step counts for the members of ``net``."""
        self.net = net
        self.lr, self.betas, self.eps = float(lr), betas, float(eps)
        self.exp_avg = [torch.zeros_like(p) for p in net.params.values()]
        self.exp_avg_sq = [torch.zeros_like(p) for p in net.params.values()]
        dev = self.exp_avg[0].device
        self._steps = [torch.zeros((), device=dev) for _ in range(net.n)]

    @property
    def steps(self) -> np.ndarray:
        """Each member's step count."""
        return np.array([int(t.item()) for t in self._steps], dtype=np.int64)

    @torch.no_grad()
    def step_rows(self, grads: Sequence[torch.Tensor], idx: Sequence[int]) -> None:
        """One Adam step of members ``idx``; ``grads[k][j]`` is member ``idx[j]``'s."""
        if not idx:
            return
        grads = [g.contiguous() for g in grads]
        p, g, m, v, steps = [], [], [], [], []
        for j, i in enumerate(idx):
            p += self.net.rows[i]
            g += [t[j] for t in grads]
            m += [t[i] for t in self.exp_avg]
            v += [t[i] for t in self.exp_avg_sq]
            steps += [self._steps[i]] * len(grads)
        torch._foreach_add_([self._steps[i] for i in idx], 1.0)
        torch._fused_adam_(p, g, m, v, [], steps, amsgrad=False, lr=self.lr,
                           beta1=self.betas[0], beta2=self.betas[1], weight_decay=0.0,
                           eps=self.eps, maximize=False)

    def member_state(self, i: int, params: Sequence[torch.nn.Parameter]) -> dict[Any, Any]:
        """Member ``i``'s state in ``torch.optim.Adam``'s per-parameter layout."""
        steps = int(self._steps[i].item())
        if steps == 0:
            return {}
        return {p: {'step': torch.tensor(float(steps)),
                    'exp_avg': stack_layout(m[i].detach().cpu()).clone(),
                    'exp_avg_sq': stack_layout(v[i].detach().cpu()).clone()}
                for p, m, v in zip(params, self.exp_avg, self.exp_avg_sq, strict=True)}

    @torch.no_grad()
    def load_member(self, i: int, opt: torch.optim.Optimizer) -> None:
        """Copy member ``i``'s moments and step count from a single run's Adam."""
        params = [p for g in opt.param_groups for p in g['params']]
        st = [opt.state.get(p, {}) for p in params]
        self._steps[i].fill_(float(st[0]['step']) if st and 'step' in st[0] else 0.0)
        for s, m, v in zip(st, self.exp_avg, self.exp_avg_sq, strict=True):
            m[i] = stack_layout(s['exp_avg']).to(m.device) if s else 0.0
            v[i] = stack_layout(s['exp_avg_sq']).to(v.device) if s else 0.0


class PopulationAgent:
    """N DDPG (TD3 with ``td3``, TD3+BC with ``bc_alpha``) agents of one configuration, stacked.

    ``shadows`` are the members as plain :class:`DDPG` agents (on the CPU): they give the
    initialisation, the checkpoint layout and the policy networks; :meth:`to_shadows` and
    :meth:`from_shadows` copy between them and the stacked tensors.
    """

    def __init__(self, algorithm: str, dim: int, config: DDPGConfig, seeds: Sequence[int],
                 device: torch.device, bc_alpha: float = 0.0,
                 maml: MAMLConfig | None = None) -> None:
        """Build each member as :func:`make_agent` builds it alone, then stack them."""
        self.config, self.dim, self.device = config, dim, device
        self.n = len(seeds)
        self.layers = len(config.hidden) + 1
        self.maml = maml or MAMLConfig()
        self.shadows: list[DDPG] = [make_agent(algorithm, dim, ddpg=config, maml=maml,
                                               seed=int(s), bc_alpha=bc_alpha)
                                    for s in seeds]
        self.meta_updates = np.zeros(self.n, dtype=np.int64)
        self.bc_alpha = bc_alpha
        self.nets = {name: Stacked([getattr(a, name) for a in self.shadows], device,
                                   grad=not name.endswith('_target'))
                     for name in self.net_names}
        self.actor_opt = StackedAdam(self.nets['actor'], config.actor_lr)
        self.critic_opt = StackedAdam(self.nets['critic'], config.critic_lr)
        self.critic2_opt = (StackedAdam(self.nets['critic2'], config.critic_lr)
                            if config.td3 else None)
        self.updates = np.zeros(self.n, dtype=np.int64)
        self.actor_updates = np.zeros(self.n, dtype=np.int64)
        self.update_steps = 0           # calls of update(): batched steps of the members

    # -- the networks ---------------------------------------------------------------------
    @property
    def net_names(self) -> tuple[str, ...]:
        """The networks of each member (TD3 adds the second critic and its target)."""
        names = ('actor', 'critic', 'actor_target', 'critic_target')
        return names + (('critic2', 'critic2_target') if self.config.td3 else ())

    def _optimisers(self, agent: DDPG) -> list[tuple[torch.optim.Optimizer, StackedAdam]]:
        """Pairs (a member's Adam, the stacked Adam it is a slice of)."""
        pairs: list[tuple[torch.optim.Optimizer, StackedAdam]] = [
            (agent.actor_opt, self.actor_opt), (agent.critic_opt, self.critic_opt)]
        if agent.critic2_opt is not None and self.critic2_opt is not None:
            pairs.append((agent.critic2_opt, self.critic2_opt))
        return pairs

    @property
    def actor(self) -> Params:
        """The members' actor parameters, ``(N, *shape)`` each."""
        return self.nets['actor'].params

    @property
    def critic(self) -> Params:
        """The members' critic parameters."""
        return self.nets['critic'].params

    @property
    def actor_target(self) -> Params:
        """The members' target actor parameters."""
        return self.nets['actor_target'].params

    @property
    def critic_target(self) -> Params:
        """The members' target critic parameters."""
        return self.nets['critic_target'].params

    def actor_pre(self, params: Params, state: torch.Tensor) -> torch.Tensor:
        """Pre-tanh actor output, ``(N, batch, 1)``."""
        return mlp_forward(params, state, self.layers, self.config.activation)

    def act_fn(self, params: Params, state: torch.Tensor) -> torch.Tensor:
        """Accelerations of each member's actor."""
        return torch.tanh(self.actor_pre(params, state)) * _SCALE + _BIAS

    def q_fn(self, params: Params, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Each member's Q(s, a), the action scaled to [-1, 1] first."""
        a = (action - _BIAS) / _SCALE
        return mlp_forward(params, torch.cat([state, a], dim=-1), self.layers,
                           self.config.activation)

    @torch.no_grad()
    def act(self, states: torch.Tensor) -> np.ndarray:
        """Deterministic actions ``(N, batch)`` for per-member states ``(N, batch, D)``."""
        a = self.act_fn(self.actor, states.to(self.device))
        return a[..., 0].cpu().numpy()

    # -- one update of every member in ``mask`` -------------------------------------------
    def rows_of(self, params: Params, idx: Sequence[int], grad: bool = False) -> Params:
        """Return members ``idx``'s rows of ``params``.

        The stacked tensors themselves when that is every member, else a copy (detached
        leaves when ``grad``). Computing on the active members only is what makes an
        update cost what its members need: the batched product rounds each member's
        matrices alike whatever the others.
        """
        if len(idx) == self.n:
            return params
        at = torch.as_tensor(list(idx), device=self.device)
        return {k: (v.detach()[at].requires_grad_(True) if grad else v.detach()[at])
                for k, v in params.items()}

    def update(self, batch: Batch, mask: np.ndarray, update_actor: bool = True) -> np.ndarray:
        """:meth:`DDPG.update` of each member in ``mask``.

        ``batch`` holds the members in ``mask`` only, in member order: ``(M, batch, ...)``
        tensors for the ``M`` members updated; nothing is computed for the others.

        Returns:
            the members' critic losses (NaN for members not updated).
        """
        cfg = self.config
        idx = np.flatnonzero(mask).tolist()
        out = np.full(self.n, np.nan)
        if not idx:
            return out
        self.update_steps += 1
        nets = self.nets
        with torch.no_grad():
            actor_t, critic_t = (self.rows_of(self.actor_target, idx),
                                 self.rows_of(self.critic_target, idx))
            next_a = self.act_fn(actor_t, batch.next_state)
            if cfg.td3:
                next_a = self.smoothed(next_a, idx)
                next_q = torch.min(
                    self.q_fn(critic_t, batch.next_state, next_a),
                    self.q_fn(self.rows_of(nets['critic2_target'].params, idx),
                              batch.next_state, next_a))
            else:
                next_q = self.q_fn(critic_t, batch.next_state, next_a)
            y = batch.reward + cfg.gamma * (1.0 - batch.done) * next_q
        critic = self.rows_of(self.critic, idx, grad=True)
        q = self.q_fn(critic, batch.state, batch.action)
        losses = ((q - y) ** 2).mean(dim=(1, 2))
        if self.critic2_opt is None:
            grads = torch.autograd.grad(losses.sum(), list(critic.values()))
            self.critic_opt.step_rows(grads, idx)
        else:
            # DDPG.critic_loss with td3: the sum of both critics' losses, one backward.
            critic2 = self.rows_of(nets['critic2'].params, idx, grad=True)
            q2 = self.q_fn(critic2, batch.state, batch.action)
            losses = losses + ((q2 - y) ** 2).mean(dim=(1, 2))
            grads = torch.autograd.grad(losses.sum(),
                                        list(critic.values()) + list(critic2.values()))
            self.critic_opt.step_rows(grads[:len(critic)], idx)
            self.critic2_opt.step_rows(grads[len(critic):], idx)
        self.updates = self.updates + mask
        due = mask & (self.updates % cfg.policy_frequency == 0)
        if update_actor:
            amask = due
            aidx = np.flatnonzero(amask).tolist()
            if aidx:
                pos = [idx.index(i) for i in aidx]
                sub = batch if len(pos) == len(idx) else Batch(*(t[pos] for t in batch))
                actor = self.rows_of(self.actor, aidx, grad=True)
                loss = self.actor_losses(sub, actor, self.rows_of(self.critic, aidx)).sum()
                self.actor_opt.step_rows(torch.autograd.grad(loss, list(actor.values())),
                                         aidx)
                self.actor_updates = self.actor_updates + amask
        self._polyak(np.flatnonzero(due).tolist() if cfg.td3 else idx)
        out[idx] = losses.detach().cpu().numpy().astype(np.float64)
        return out

    def smoothed(self, action: torch.Tensor, idx: Sequence[int]) -> torch.Tensor:
        """:meth:`DDPG.smoothed` of members ``idx`` (``action`` holds their rows).

        Each member's noise comes from its own generator (its shadow's), as alone.
        """
        cfg = self.config
        noise = torch.stack([torch.randn(action.shape[1:], generator=self.shadows[i].noise_gen)
                             for i in idx]).to(action.device) * (cfg.target_noise * _SCALE)
        clip = cfg.target_noise_clip * _SCALE
        return (action + noise.clamp(-clip, clip)).clamp(_BIAS - _SCALE, _BIAS + _SCALE)

    def saturation_losses(self, pre: torch.Tensor) -> torch.Tensor:
        """:meth:`DDPG.saturation_loss` per member."""
        cfg = self.config
        excess = torch.relu(pre.abs() - cfg.saturation_margin)
        return cfg.saturation_penalty * (excess ** 2).mean(dim=(1, 2))

    def actor_losses(self, batch: Batch, actor: Params, critic: Params) -> torch.Tensor:
        """Return the actor losses (DDPG's, or TD3+BC's when ``bc_alpha > 0``).

        For the members whose rows ``actor`` and ``critic`` are; the critic is held fixed.
        """
        critic = {k: v.detach() for k, v in critic.items()}
        pre = self.actor_pre(actor, batch.state)
        action = torch.tanh(pre) * _SCALE + _BIAS
        q = self.q_fn(critic, batch.state, action)
        if self.bc_alpha > 0:
            lam = self.bc_alpha / (q.abs().mean(dim=(1, 2)).detach() + 1e-6)
            bc = (((action - batch.action) / _SCALE) ** 2).mean(dim=(1, 2))
            return -lam * q.mean(dim=(1, 2)) + bc + self.saturation_losses(pre)
        return -q.mean(dim=(1, 2)) + self.saturation_losses(pre)

    # -- T-MAML-DDPG: the inner step and the meta-update of every member ------------------
    def inner_losses(self, params: Params, states: torch.Tensor,
                     critic: Params) -> torch.Tensor:
        """:meth:`MAMLDDPG.inner_loss` per member: ``-mean Q / mean|Q|``, critic frozen."""
        q = self.q_fn(critic, states, self.act_fn(params, states))
        return -q.mean(dim=(1, 2)) / (q.abs().mean(dim=(1, 2)).detach() + 1e-6)

    def adapt(self, params: Params, support: torch.Tensor, critic: Params,
              create_graph: bool) -> Params:
        """:meth:`MAMLDDPG.adapt` per member.

        The members' losses are summed: their gradients, and second derivatives, stay
        each member's own.
        """
        loss = self.inner_losses(params, support, critic).sum()
        grads = torch.autograd.grad(loss, list(params.values()), create_graph=create_graph)
        return {k: p - self.maml.inner_lr * g
                for (k, p), g in zip(params.items(), grads, strict=True)}

    def adapted_params(self, support: torch.Tensor) -> Params:
        """Each member's actor after one inner step on its ``(N, S, D)`` support."""
        params = {k: v.detach().requires_grad_(True) for k, v in self.actor.items()}
        critic = {k: v.detach() for k, v in self.critic.items()}
        new = self.adapt(params, support.to(self.device), critic, create_graph=False)
        return {k: v.detach() for k, v in new.items()}

    def meta_update(self, support: torch.Tensor, query: torch.Tensor, weight: torch.Tensor,
                    mask: np.ndarray,
                    critics: Sequence[tuple[Params, Params]] | None = None) -> None:
        """:meth:`MAMLDDPG.meta_update` of the members in ``mask``.

        ``support`` and ``query`` are ``(N, T, S, D)``: member ``i``'s tasks ``t`` with
        ``weight[i, t] = 1``; a task of weight 0 pads a member with fewer tasks (its loss,
        and so its gradient, is multiplied by 0).

        ``critics`` (the task-critic step, :func:`task_meta_loss` per member): for each
        task ``t`` the members' support and query critics, stacked ``(N, ...)`` in the
        stacked layout. None: every task uses the shared critic.

        Only the members in ``mask`` are computed (:meth:`rows_of`, as :meth:`update`
        does): the matched meta-updates of an iteration run as many times as its busiest
        member needs, most of them for a few members.
        """
        idx = np.flatnonzero(mask).tolist()
        if not idx:
            return
        if len(idx) < self.n:
            at = torch.as_tensor(idx, device=support.device)
            support, query, weight = support[at], query[at], weight[at]
            if critics is not None:
                critics = [(self.rows_of(cs, idx), self.rows_of(cq, idx)) for cs, cq in critics]
        critic = self.rows_of({k: v.detach() for k, v in self.critic.items()}, idx)
        params = self.rows_of(self.actor, idx, grad=True)
        total = torch.zeros(len(idx), device=self.device)
        for t in range(support.shape[1]):
            s, q, w = support[:, t], query[:, t], weight[:, t]
            c_support, c_query = critics[t] if critics is not None else (critic, critic)
            adapted = self.adapt(params, s, c_support, create_graph=not self.maml.first_order)
            total = total + w * self.inner_losses(adapted, q, c_query)
            total = total + w * self.saturation_losses(self.actor_pre(params, q))
            if self.maml.unadapted_weight:
                total = total + w * self.maml.unadapted_weight * self.inner_losses(params, q,
                                                                                   c_query)
        grads = torch.autograd.grad(total.sum(), list(params.values()))
        self.actor_opt.step_rows(grads, idx)
        self.actor_updates = self.actor_updates + mask
        self.meta_updates = self.meta_updates + mask

    @torch.no_grad()
    def _polyak(self, idx: Sequence[int]) -> None:
        tau = self.config.tau
        if not idx:
            return
        for name in ('actor', 'critic', 'critic2')[:3 if self.config.td3 else 2]:
            target, source = self.nets[f'{name}_target'], self.nets[name]
            tp = [t for i in idx for t in target.rows[i]]
            torch._foreach_mul_(tp, 1.0 - tau)
            torch._foreach_add_(tp, [t for i in idx for t in source.rows[i]], alpha=tau)

    # -- the members as plain agents --------------------------------------------------------
    @torch.no_grad()
    def nets_to_shadows(self, idx: Sequence[int] | None = None) -> None:
        """Copy members ``idx``'s (None: all) networks into their plain agents.

        Not their Adams or counters: enough for what runs on a member's plain agent
        (the task-critic step's returns, critic fits and adaptation).
        """
        for i in range(self.n) if idx is None else idx:
            ag = self.shadows[i]
            for net in self.net_names:
                stacked = self.nets[net].params
                for name, p in getattr(ag, net).named_parameters():
                    p.copy_(stack_layout(stacked[name][i]).cpu())

    @torch.no_grad()
    def stack_params(self, params: Sequence[Params]) -> Params:
        """Stack one module-layout parameter set per member, ``(N, ...)`` stacked layout."""
        return {k: torch.stack([stack_layout(p[k].detach()) for p in params]).to(self.device)
                for k in params[0]}

    @torch.no_grad()
    def to_shadows(self) -> None:
        """Copy the stacked state into the plain agents (networks, Adams, counters)."""
        for i, ag in enumerate(self.shadows):
            for net in self.net_names:
                stacked = self.nets[net].params
                for name, p in getattr(ag, net).named_parameters():
                    p.copy_(stack_layout(stacked[name][i]).cpu())
            for opt, sopt in self._optimisers(ag):
                params = [p for g in opt.param_groups for p in g['params']]
                opt.state.clear()
                opt.state.update(sopt.member_state(i, params))
            ag.updates, ag.actor_updates = int(self.updates[i]), int(self.actor_updates[i])
            if isinstance(ag, MAMLDDPG):
                ag.meta_updates = int(self.meta_updates[i])

    @torch.no_grad()
    def from_shadows(self) -> None:
        """Copy the plain agents' state into the stacked tensors."""
        for i, ag in enumerate(self.shadows):
            for net in self.net_names:
                stacked = self.nets[net].params
                for name, p in getattr(ag, net).named_parameters():
                    stacked[name][i] = stack_layout(p.detach()).to(self.device)
            for opt, sopt in self._optimisers(ag):
                sopt.load_member(i, opt)
            self.updates[i], self.actor_updates[i] = ag.updates, ag.actor_updates
            if isinstance(ag, MAMLDDPG):
                self.meta_updates[i] = ag.meta_updates


# ==== The members' bookkeeping ==============================================================
class _Member:
    """One run of the population: its config, data, generator, counters and logs."""

    def __init__(self, config: TrainConfig, out: Path, dim: int) -> None:
        self.cfg = config
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.replay = ReplayBuffer(dim, config.replay_size, seed=config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.state = TrainState()
        self.prog: _CsvLog | None = None
        self.tests: _CsvLog | None = None
        self.writer: Any = None
        # T-MAML-DDPG's queue of recent tasks (MetaIteration.queue).
        self.queue: deque[Task] = deque(maxlen=4 * config.maml.tasks_per_meta_update)
        # The task-critic step's bank (TaskMetaIteration, on the member's plain agent).
        self.task_meta: TaskMetaIteration | None = None

    @property
    def state_path(self) -> Path:
        return self.out / 'train_state.pt'

    @property
    def next_path(self) -> Path:
        """A state written by the first phase of :meth:`PopulationTrainer.save_state`."""
        return self.out / 'train_state.next.pt'

    def updates_for(self, steps: int) -> int:
        """:meth:`Trainer._updates_for`: the updates ``steps`` new steps buy."""
        cfg = self.cfg
        if self.state.env_steps < cfg.warmup_steps or self.replay.size < 2 * cfg.ddpg.batch_size:
            return 0
        return int(round(steps * cfg.updates_per_step))


class PopulationTrainer:
    """Train ``seeds`` of ``config`` together; member ``i`` writes into ``out_dirs[i]``.

    Args:
        config: the configuration (its ``seed`` is replaced by each member's).
        seeds: the members' seeds (distinct).
        out_dirs: one output folder per member (the single trainer's layout).
        device: torch device of the networks and updates ('cpu' or 'cuda').
        sim_config: simulator configuration.
        bc_alpha: TD3+BC weight (ddpg and t_ddpg only).
        tensorboard: write each member's TensorBoard events into its ``tb`` folder.

    A folder holding a ``train_state.pt`` resumes that member (all members must then be
    at the same episode, as a population checkpoints them together).
    """

    def __init__(self, config: TrainConfig, seeds: Sequence[int], out_dirs: Sequence[Path],
                 device: str | torch.device = 'cpu', sim_config: SimConfig | None = None,
                 bc_alpha: float = 0.0, tensorboard: bool = False) -> None:
        """Build the members and the stacked agent; resume from the folders when possible."""
        if len(seeds) < 1 or len(set(seeds)) != len(seeds) or len(out_dirs) != len(seeds):
            raise ValueError(f'need distinct seeds and one output folder per seed, got '
                             f'seeds {list(seeds)} and {len(out_dirs)} folders')
        self.cfg = config
        self.device = torch.device(device)
        apply_torch_settings(config)
        self.sim_config = training_sim_config(config, sim_config)
        dim = state_dim(config.frames)
        self.members = [_Member(replace(config, seed=int(s)), Path(o), dim)
                        for s, o in zip(seeds, out_dirs, strict=True)]
        self.agent = PopulationAgent(config.algorithm, dim, config.ddpg, seeds, self.device,
                                     bc_alpha=bc_alpha, maml=config.maml)
        self.task_critic = (config.algorithm == 't_maml_ddpg'
                            and config.maml.adaptation == 'task_critic')
        if self.task_critic:
            for m, ag in zip(self.members, self.agent.shadows, strict=True):
                assert isinstance(ag, MAMLDDPG)
                m.task_meta = TaskMetaIteration(ag, m.rng)
        # Trainer's task families (train_tasks): each member draws from its generator.
        self.tasks = task_set('train', config.train_tasks)
        self._scenarios: dict[int, ScenarioConfig] = {}
        self.resumed = self._maybe_resume()
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter
            for m in self.members:
                m.writer = SummaryWriter(str(m.out / 'tb'))

    @property
    def n(self) -> int:
        """Members."""
        return len(self.members)

    @property
    def episodes(self) -> int:
        """Episodes each member has trained (they advance together)."""
        return self.members[0].state.episodes

    # -- persistence ------------------------------------------------------------------------
    def _finish_interrupted_save(self) -> None:
        """Complete or undo a :meth:`save_state` that a kill interrupted.

        Its first phase writes every member's ``train_state.next.pt``, its second renames
        them over ``train_state.pt``. If some member's ``train_state.pt`` is already at the
        new episode, the second phase was under way: finish it. Otherwise the first phase
        did not end: drop what it wrote, every member still has the previous state.
        """
        pending = [m for m in self.members if m.next_path.exists()]
        if not pending:
            return

        def episode(path: Path) -> int | None:
            if not path.exists():
                return None
            return int(load_checkpoint(path)['counters']['episodes'])

        new = episode(pending[0].next_path)
        renamed = any(episode(m.state_path) == new for m in self.members
                      if not m.next_path.exists())
        for m in pending:
            if renamed:
                m.next_path.replace(m.state_path)
            else:
                m.next_path.unlink()

    def _maybe_resume(self) -> bool:
        self._finish_interrupted_save()
        have = [m.state_path.exists() for m in self.members]
        if not any(have):
            for m in self.members:
                for name in ('progress.csv', 'tests.csv'):
                    (m.out / name).unlink(missing_ok=True)
            return False
        if not all(have):
            missing = [str(m.out) for m, h in zip(self.members, have, strict=True) if not h]
            raise ValueError(f'some members have no train_state.pt ({missing}); resume a '
                             f'population with the seeds and folders it was started with')
        for m, ag in zip(self.members, self.agent.shadows, strict=True):
            data = load_checkpoint(m.state_path)
            if not config_matches(data['metadata'].get('train_config'), m.cfg):
                raise ValueError(f'{m.state_path} was written by a run with another config; '
                                 f'use new output folders or the same config to resume')
            ag.load_state_dict(data['agent'])
            m.replay.load_state_dict(data['replay'])
            m.rng.bit_generator.state = data['rng']
            m.state = TrainState(**data['counters'])
            m.queue.extend((s, q) for s, q in data.get('task_queue', []))
            if m.task_meta is not None:
                m.task_meta.load_state_dict(data.get('task_bank', []))
            for name in ('progress.csv', 'tests.csv'):
                _truncate_csv(m.out / name, 'episode', m.state.episodes)
        counts = {m.state.episodes for m in self.members}
        if len(counts) != 1:
            raise ValueError(f'the members were checkpointed at different episodes '
                             f'{sorted(counts)}: these folders were not written by one '
                             f'population; resume each with the single trainer, or use new '
                             f'folders')
        self.agent.from_shadows()
        return True

    def save_state(self) -> None:
        """Write every member's resumable state (the single trainer's format).

        In two phases, so that a kill at any point leaves the members resumable at one
        episode: every member's state is written (atomically) to ``train_state.next.pt``
        first, then each is renamed over ``train_state.pt``
        (:meth:`_finish_interrupted_save` completes or undoes an interrupted save).
        """
        self.agent.to_shadows()
        for m, ag in zip(self.members, self.agent.shadows, strict=True):
            meta = make_metadata(m.cfg.algorithm, m.cfg.frames, m.cfg.ddpg.hidden,
                                 m.cfg.ddpg.activation, kind='train_state',
                                 train_config=_jsonable(asdict(m.cfg)))
            save_checkpoint(m.next_path, meta, {
                'agent': ag.state_dict(), 'replay': m.replay.state_dict(),
                'rng': m.rng.bit_generator.state, 'torch_rng': torch.get_rng_state(),
                'counters': asdict(m.state), 'task_queue': [list(t) for t in m.queue],
                'task_bank': m.task_meta.state_dict() if m.task_meta is not None else []})
        for m in self.members:
            m.next_path.replace(m.state_path)

    def save_policy(self, i: int, path: Path, name: str | None = None) -> Path:
        """Write member ``i``'s actor as a planner checkpoint (as ``Trainer.save_policy``)."""
        self.agent.to_shadows()
        m = self.members[i]
        meta = make_metadata(m.cfg.algorithm, m.cfg.frames, m.cfg.ddpg.hidden,
                             m.cfg.ddpg.activation, name=name or m.cfg.algorithm,
                             episodes=m.state.episodes, env_steps=m.state.env_steps,
                             seed=m.cfg.seed, stable_slots=m.cfg.stable_slots,
                             train_config=_jsonable(asdict(m.cfg)))
        return save_checkpoint(path, meta, {'actor': self.agent.shadows[i].actor.state_dict()})

    # -- acting -----------------------------------------------------------------------------
    def _member_actions(self, states: np.ndarray, owner: np.ndarray,
                        members: Sequence[int], width: int) -> dict[int, np.ndarray]:
        """Deterministic float32 actions of ``members`` for their rows of ``states``.

        Each member's rows are padded to ``width`` (its episodes in the batch): the batched
        product's kernel, and so its rounding, depends on the row count, which must not
        depend on how many episodes the other members still run.
        """
        if not members:
            return {}
        rows = {i: np.flatnonzero(owner == i) for i in members}
        pad = np.zeros((self.n, width, states.shape[1]), dtype=np.float32)
        for i, r in rows.items():
            pad[i, :len(r)] = states[r]
        a = self.agent.act(torch.from_numpy(pad))
        return {i: a[i, :len(r)].astype(np.float32) for i, r in rows.items()}

    def _exploration(self) -> list[Exploration]:
        """One :class:`Exploration` per member for a batch of episodes (as the single run)."""
        dt = (self.sim_config or SimConfig()).limits.dt * self.cfg.action_repeat  # a decision
        return [Exploration.of(self.cfg.ddpg, dt) for _ in self.members]

    def _explore_policy(self, per_member: int) -> Any:
        noise = self._exploration()
        warm = [WarmUp(m.cfg.warmup_policy) for m in self.members]

        def policy(states: np.ndarray, snaps: Any) -> np.ndarray:
            episode = np.asarray(snaps.episode_indices)
            owner = episode // per_member
            learned = [i for i, m in enumerate(self.members)
                       if m.state.env_steps >= m.cfg.warmup_steps and (owner == i).any()]
            acts = self._member_actions(states, owner, learned, per_member)
            out = np.empty(len(states))
            for i, m in enumerate(self.members):
                r = np.flatnonzero(owner == i)
                if len(r) == 0:
                    continue
                if i not in acts:
                    out[r] = warm[i].actions(snaps, r, m.rng, noise[i])
                    continue
                out[r] = noise[i].noisy(acts[i], episode[r], m.rng).astype(np.float32)
            return out
        return policy

    def _greedy_policy(self, per_member: int) -> Any:
        def policy(states: np.ndarray, snaps: Any) -> np.ndarray:
            owner = np.asarray(snaps.episode_indices) // per_member
            acts = self._member_actions(states, owner, sorted(set(owner.tolist())),
                                        per_member)
            out = np.empty(len(states))
            for i, a in acts.items():
                out[owner == i] = a
            return out
        return policy

    def evaluate(self, seeds: list[int]) -> list[list[Episode]]:
        """Each member's deterministic episodes on ``seeds`` (nothing is learned)."""
        eps = run_episodes([s for _ in self.members for s in seeds],
                           self._greedy_policy(len(seeds)), self.cfg.frames,
                           config=self.sim_config, stable_slots=self.cfg.stable_slots,
                           gate=training_gate(self.cfg))
        k = len(seeds)
        return [eps[i * k:(i + 1) * k] for i in range(self.n)]

    # -- learning ---------------------------------------------------------------------------
    def _sample(self, mask: np.ndarray) -> Batch:
        """One minibatch from each member in ``mask``'s own replay, ``(M, batch, ...)``."""
        bs = self.cfg.ddpg.batch_size
        parts: list[list[np.ndarray]] = [[], [], [], [], []]
        for m, use in zip(self.members, mask, strict=True):
            if use:
                for j, t in enumerate(m.replay.sample(bs)):
                    parts[j].append(t.numpy())
        dev = self.device
        return Batch(*(torch.from_numpy(np.stack(p)).to(dev) for p in parts))

    def _collect(self, seeds: list[list[int]],
                 adapted: list[Params] | None = None) -> list[list[Episode]]:
        """Run member ``i``'s episodes ``seeds[i]``, all side by side; add them to its data.

        ``adapted`` (T-MAML-DDPG's query episodes): one parameter set per task, episode
        ``t`` of each member acting with its actor adapted to task ``t``. With task
        families, each seed's generator is the one :meth:`_task_seeds` kept.
        """
        per = len(seeds[0])
        policy = (self._explore_policy(per) if adapted is None
                  else self._query_policy(per, adapted))
        flat = [s for mine in seeds for s in mine]
        scenarios = [self._scenarios.pop(s) for s in flat] if self.tasks else None
        eps = run_episodes(flat, policy, self.cfg.frames, config=self.sim_config, record=True,
                           stable_slots=self.cfg.stable_slots, scenarios=scenarios,
                           gate=training_gate(self.cfg), hold=self.cfg.action_repeat)
        out = [eps[i * per:(i + 1) * per] for i in range(self.n)]
        for m, mine in zip(self.members, out, strict=True):
            for ep in mine:
                m.replay.add(ep.states, ep.actions, ep.rewards * m.cfg.reward_scale,
                             ep.next_states, ep.terminals)
                m.state.env_steps += ep.steps
        return out

    def _td_updates(self, counts: np.ndarray, update_actor: bool) -> None:
        """Member ``i``'s next ``counts[i]`` updates, masked side by side."""
        for u in range(int(counts.max(initial=0))):
            mask = counts > u
            self.agent.update(self._sample(mask), mask, update_actor=update_actor)

    def _task_seeds(self, m: _Member, tasks: list[TrafficTask], first: int,
                    stride: int = 1) -> list[int]:
        """Trainer._task_seed for member ``m``: seeds of its episodes on ``tasks``."""
        base = (self.sim_config or SimConfig()).scenario
        seeds = []
        for i, t in enumerate(tasks):
            seed = task_episode_seed(t, m.cfg.seed, first + stride * i)
            self._scenarios[seed] = t.scenario_config(base)
            seeds.append(seed)
        return seeds

    def _iteration(self) -> list[list[Episode]]:
        """Every member collects its next episodes and learns from them."""
        if self.task_critic:
            return self._task_meta_iteration()
        if isinstance(self.agent.shadows[0], MAMLDDPG):
            return self._meta_iteration()
        cfg = self.cfg
        n = min(cfg.parallel_episodes, cfg.episodes - self.episodes)
        if self.tasks:
            seeds = [self._task_seeds(m, draw_tasks(m.rng, self.tasks, n), m.state.episodes)
                     for m in self.members]
        else:
            seeds = [[training_seed(m.cfg.seed, m.state.episodes + j) for j in range(n)]
                     for m in self.members]
        per = self._collect(seeds)
        counts = [m.updates_for(sum(e.steps for e in mine))
                  for m, mine in zip(self.members, per, strict=True)]
        self._td_updates(np.asarray(counts, dtype=np.int64), update_actor=True)
        return per

    # -- T-MAML-DDPG ------------------------------------------------------------------------
    def _query_policy(self, per_member: int, adapted: list[Params]) -> Any:
        """Trainer._explore_policy with each task's adapted actor (MAML's query episodes)."""
        noise = self._exploration()
        warm = [WarmUp(m.cfg.warmup_policy) for m in self.members]

        def policy(states: np.ndarray, snaps: Any) -> np.ndarray:
            idx = np.asarray(snaps.episode_indices)
            owner, task = idx // per_member, idx % per_member
            a = np.zeros(len(states))
            for t, params in enumerate(adapted):
                rows = np.flatnonzero(task == t)
                if len(rows) == 0:
                    continue
                # One row per member and task, as the single trainer acts (batch of one).
                pad = np.zeros((self.n, 1, states.shape[1]), dtype=np.float32)
                pad[owner[rows], 0] = states[rows]
                with torch.no_grad():
                    acts = self.agent.act_fn(params, torch.from_numpy(pad).to(self.device))
                a[rows] = acts[:, 0, 0].cpu().numpy()[owner[rows]]
            out = np.empty(len(states))
            for i, m in enumerate(self.members):
                r = np.flatnonzero(owner == i)
                if len(r) == 0:
                    continue
                if m.state.env_steps < m.cfg.warmup_steps:
                    out[r] = warm[i].actions(snaps, r, m.rng, noise[i])
                    continue
                out[r] = noise[i].noisy(a[r], idx[r], m.rng)
            return out
        return policy

    def _draw(self, m: _Member, states: np.ndarray) -> torch.Tensor:
        """:meth:`MetaIteration.draw_states` from the member's generator."""
        idx = m.rng.integers(0, len(states), size=self.agent.maml.task_states)
        return torch.from_numpy(states[idx])

    def _stack_tasks(self, tasks: list[list[Task]], mask: np.ndarray
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(N, T, S, D)`` supports and queries and ``(N, T)`` weights (0: padding)."""
        width = max(len(t) for t, use in zip(tasks, mask, strict=True) if use)
        shape = (self.n, width, self.agent.maml.task_states, self.agent.dim)
        sup, qry, w = torch.zeros(shape), torch.zeros(shape), torch.zeros(self.n, width)
        for i, mine in enumerate(tasks):
            if not mask[i]:
                continue
            for t, (su, qu) in enumerate(mine):
                sup[i, t], qry[i, t], w[i, t] = su, qu, 1.0
        dev = self.device
        return sup.to(dev), qry.to(dev), w.to(dev)

    def _tasks_per_iteration(self) -> int:
        """Tasks of the next meta-iteration (Trainer's): two episodes each, within budget."""
        return max(1, min(self.agent.maml.tasks_per_meta_update,
                          (self.cfg.episodes - self.episodes) // 2))

    def _meta_tasks(self) -> tuple[list[list[TrafficTask]], list[list[int]], list[list[int]]]:
        """Each member's drawn tasks and their support and query seeds (Trainer's)."""
        ntask = self._tasks_per_iteration()
        drawn = [draw_tasks(m.rng, self.tasks, ntask) for m in self.members]
        seeds = [self._task_seeds(m, d, m.state.episodes, 2)
                 for m, d in zip(self.members, drawn, strict=True)]
        query_seeds = [self._task_seeds(m, d, m.state.episodes + 1, 2)
                       for m, d in zip(self.members, drawn, strict=True)]
        return drawn, seeds, query_seeds

    def _pairs_and_updates(self, supports: list[list[Episode]], queries: list[list[Episode]]
                           ) -> tuple[list[list[Episode]], np.ndarray]:
        """Each member's episodes in order (support, query, ...) and the updates they buy."""
        eps = [[e for pair in zip(su, qu, strict=True) for e in pair]
               for su, qu in zip(supports, queries, strict=True)]
        counts = np.asarray([m.updates_for(sum(e.steps for e in mine))
                             for m, mine in zip(self.members, eps, strict=True)],
                            dtype=np.int64)
        return eps, counts

    def _meta_iteration(self) -> list[list[Episode]]:
        """Trainer's T-MAML-DDPG iteration (MetaIteration's schedule) for every member."""
        cfg, maml = self.cfg, self.agent.maml
        ntask = self._tasks_per_iteration()
        if self.tasks:
            # Trainer's task families: support and query, two episodes of each drawn task.
            _, seeds, query_seeds = self._meta_tasks()
        else:
            # A task is a scenario: its support and its query episode share the seed.
            seeds = [[training_seed(m.cfg.seed, m.state.episodes + 2 * t)
                      for t in range(ntask)] for m in self.members]
            query_seeds = seeds
        supports = self._collect(seeds)
        s_states = [[self._draw(m, ep.states) for ep in mine]
                    for m, mine in zip(self.members, supports, strict=True)]
        stacked = torch.stack([torch.stack(mine) for mine in s_states]).to(self.device)
        adapted = [self.agent.adapted_params(stacked[:, t]) for t in range(ntask)]
        queries = self._collect(query_seeds, adapted)
        tasks = [[(s, self._draw(m, q.states)) for s, q in zip(ss, mine, strict=True)]
                 for m, ss, mine in zip(self.members, s_states, queries, strict=True)]
        eps, counts = self._pairs_and_updates(supports, queries)
        # MetaIteration.learn, member by member: TD steps, one meta-update on the new
        # tasks, then (matched) counts - 1 more from each member's queue.
        self._td_updates(counts, update_actor=False)
        learn = counts >= 1
        if not learn.any():
            return eps
        self.agent.meta_update(*self._stack_tasks(tasks, learn), learn)
        for m, mine, use in zip(self.members, tasks, learn, strict=True):
            if use:
                m.queue.extend(mine)
        if maml.matched_updates:
            # MetaIteration.meta_updates_for: one per policy_frequency TD steps, >= 1.
            extra = np.where(learn, np.maximum(counts // cfg.ddpg.policy_frequency, 1) - 1, 0)
            for u in range(int(extra.max(initial=0))):
                mask = extra > u
                picked: list[list[Task]] = []
                for m, use in zip(self.members, mask, strict=True):
                    if not use:
                        picked.append([])
                        continue
                    size = min(maml.tasks_per_meta_update, len(m.queue))
                    pick = m.rng.choice(len(m.queue), size=size, replace=False)
                    picked.append([m.queue[int(i)] for i in pick])
                self.agent.meta_update(*self._stack_tasks(picked, mask), mask)
        return eps

    def _task_meta_iteration(self) -> list[list[Episode]]:
        """Trainer's task-critic iteration (:class:`TaskMetaIteration`) for every member.

        What runs on one member's data alone runs on its plain agent, with the single
        run's functions: the returns to go, the task critics' fits and the adaptation of
        the query actors. The TD steps and the meta-updates, where the time goes, are
        batched over the members; a meta-update's tasks and drawn states come from each
        member's bank and generator (:meth:`TaskMetaIteration.meta_batch`), its critics
        are the tasks' own.
        """
        maml, agent = self.agent.maml, self.agent
        drawn, seeds, query_seeds = self._meta_tasks()
        ntask = len(drawn[0])
        supports = self._collect(seeds)
        # Adapt each member's actor to each task from its support episode, with the
        # networks as they were before this iteration's TD steps (Trainer's order).
        agent.nets_to_shadows()
        sdata = [[task_data(ag, [ep], m.cfg.reward_scale) for ep in mine]
                 for m, ag, mine in zip(self.members, agent.shadows, supports, strict=True)]
        actors: list[list[Params]] = [
            [{k: v.detach() for k, v in adapt_policy(ag, d, maml).named_parameters()}
             for d in mine] for ag, mine in zip(agent.shadows, sdata, strict=True)]
        adapted = [agent.stack_params([a[t] for a in actors]) for t in range(ntask)]
        queries = self._collect(query_seeds, adapted)
        # The queries' returns with the same networks (a truncated episode's tail).
        qdata = [[task_data(ag, [ep], m.cfg.reward_scale) for ep in mine]
                 for m, ag, mine in zip(self.members, agent.shadows, queries, strict=True)]
        eps, counts = self._pairs_and_updates(supports, queries)
        self._td_updates(counts, update_actor=False)
        learn = counts >= 1
        if not learn.any():
            return eps
        # TaskMetaIteration.learn, member by member: the new tasks into the bank, their
        # critics fitted from the shared critic after the TD steps; then the meta-updates.
        idx = np.flatnonzero(learn).tolist()
        agent.nets_to_shadows(idx)
        n_meta = np.zeros(self.n, dtype=np.int64)
        names: list[list[str]] = [[] for _ in self.members]
        keys: list[list[str]] = [[] for _ in self.members]
        for i in idx:
            m = self.members[i]
            assert m.task_meta is not None
            for t, s, q in zip(drawn[i], sdata[i], qdata[i], strict=True):
                m.task_meta.add(t.name, s, q)
            names[i] = [t.name for t in drawn[i]]
            keys[i] = list(m.task_meta.bank)
            n_meta[i] = m.task_meta.meta_updates_for(int(counts[i]))
        for u in range(int(n_meta.max(initial=0))):
            mask = n_meta > u
            tasks: list[list[Task]] = [[] for _ in self.members]
            critics: list[list[tuple[Params, Params]]] = [[] for _ in self.members]
            for i in np.flatnonzero(mask).tolist():
                tm = self.members[i].task_meta
                assert tm is not None
                pairs, crit = tm.meta_batch(names[i] if u == 0 else None, keys[i])
                tasks[i] = [(s.state, q.state) for s, q in pairs]
                critics[i] = crit
            sup, qry, w = self._stack_tasks(tasks, mask)
            agent.meta_update(sup, qry, w, mask, self._stack_critics(critics, sup.shape[1]))
        return eps

    def _stack_critics(self, critics: list[list[tuple[Params, Params]]], width: int
                       ) -> list[tuple[Params, Params]]:
        """Per task slot, the members' support and query critics stacked ``(N, ...)``.

        A member without a task in the slot (masked out, or fewer tasks) gets the shared
        critic there: its weight is 0 in the meta-loss.
        """
        shared = self.agent.shadows
        out = []
        for t in range(width):
            pair = []
            for j in range(2):
                per = [mine[t][j] if t < len(mine) else
                       {k: v.detach() for k, v in shared[i].critic.named_parameters()}
                       for i, mine in enumerate(critics)]
                pair.append(self.agent.stack_params(per))
            out.append((pair[0], pair[1]))
        return out

    # -- the loop ---------------------------------------------------------------------------
    def train(self, progress: bool = True, stop_after: int | None = None) -> list[TrainState]:
        """Train every member to the budget (or ``stop_after`` episodes); log, test, save.

        Returns:
            each member's counters at the end.
        """
        cfg = self.cfg
        test_seeds = [TEST_BANK_SEED + i for i in range(cfg.test_bank_size)]
        bar = None
        if progress:
            from tqdm import tqdm
            seeds = ','.join(str(m.cfg.seed) for m in self.members)
            bar = tqdm(total=cfg.episodes, initial=self.episodes, unit='ep',
                       desc=f'{cfg.algorithm} seeds {seeds}', dynamic_ncols=True)
        for m in self.members:
            m.prog = _CsvLog(m.out / 'progress.csv', PROGRESS_HEADER)
            m.tests = _CsvLog(m.out / 'tests.csv', TESTS_HEADER)
        if self.episodes == 0 and self.members[0].state.tests == 0:
            self._test(test_seeds)
        t_start = time.monotonic() - self.members[0].state.wall_time
        last_ckpt = self.episodes
        while self.episodes < cfg.episodes:
            if stop_after is not None and self.episodes >= stop_after:
                break
            per = self._iteration()
            for j in range(len(per[0])):
                wall = time.monotonic() - t_start
                for i, m in enumerate(self.members):
                    ep = per[i][j]
                    m.state.episodes += 1
                    m.state.recent_outcomes = (m.state.recent_outcomes + [ep.outcome])[-50:]
                    m.state.wall_time = wall
                    assert m.prog is not None
                    m.prog.write([m.state.episodes, m.state.env_steps, round(wall, 2),
                                  ep.seed, ep.outcome, ep.steps, round(ep.episode_return, 3),
                                  int(self.agent.updates[i]), int(self.agent.actor_updates[i])])
                    if m.writer is not None:
                        m.writer.add_scalar('train/return', ep.episode_return, m.state.episodes)
                if self.episodes % cfg.eval_every == 0:
                    self._test(test_seeds)
            if bar is not None:
                recent = [o for m in self.members for o in m.state.recent_outcomes]
                rate = sum(o == Outcome.PASSED for o in recent) / max(len(recent), 1)
                bar.n = self.episodes
                bar.set_postfix(pass_rate=f'{rate:.2f}',
                                steps=sum(m.state.env_steps for m in self.members))
                bar.refresh()
            if self.episodes - last_ckpt >= cfg.checkpoint_every:
                self.save_state()
                last_ckpt = self.episodes
        self.save_state()
        if bar is not None:
            bar.close()
        for m in self.members:
            if m.writer is not None:
                m.writer.flush()
        return [m.state for m in self.members]

    def _test(self, seeds: list[int]) -> None:
        for m, eps in zip(self.members, self.evaluate(seeds), strict=True):
            row = bank_metrics(eps)
            assert m.tests is not None
            m.tests.write([m.state.tests, m.state.episodes, m.state.env_steps,
                           round(m.state.wall_time, 2)] + [round(v, 4) for v in row.values()])
            if m.writer is not None:
                for key, v in row.items():
                    m.writer.add_scalar(f'test/{key}', v, m.state.episodes)
            m.state.tests += 1

"""Adaptation that carries task signal: a task critic fitted on K episodes, then the actor.

The inner step of :class:`~tmaml_planner.learning.agents.MAMLDDPG` (``shared_critic``)
steps the actor on the shared critic. Every task sees the same critic, so two tasks
with the same states adapt the same way, whatever their drivers did. Here
(``MAMLConfig.adaptation = 'task_critic'``) adapting to a task uses what happened in its
episodes:

1. **Task data** (:func:`task_data`): the transitions of the task's K episodes, each
   with its discounted return to go. A truncated episode (the time limit) is closed by
   the target networks' value of its last state. The returns are on the replay's reward
   scale.
2. **Task critic** (:func:`fit_task_critic`): a copy of the shared critic fitted to
   those returns by ``critic_fit_steps`` Adam steps at ``critic_fit_lr`` on the mean
   squared error. The fit does not depend on the actor's parameters. It is a
   constant of the meta-gradient, and nothing flows back into the shared critic.
3. **Actor step** (:meth:`~tmaml_planner.learning.agents.MAMLDDPG.adapt`): the same SGD
   step of size ``inner_lr`` as before, on the support states, with the task critic.

The meta-loss (:func:`task_meta_loss`) is the query loss of each task after that step,
scored by a critic fitted on the support *and* query episodes (the best estimate of the
task's values that the meta-learner has; the adaptation itself never sees the query).
It is second order unless ``first_order``. :class:`TaskMetaIteration` schedules it over
a bank of up to ``task_bank`` tasks, the latest data of each with its two critics fitted
when the data came in. Each meta-update draws its ``tasks_per_meta_update`` tasks
uniformly from the whole bank, not from a queue of the last few.

Online, a task's query episode is driven by the actor adapted as at deployment
(:func:`adapt_policy` on all its support states, with the critic as it was before the
iteration's TD steps). The meta-loss's inner step then takes ``task_states`` of those
states and the critics fitted after the TD steps. The actor that collected the query
and the one the meta-loss scores are therefore close but not the same.

:func:`adapt_policy` is the deployment step: K episodes of a new task in, an adapted
actor out. Meta-training runs the same procedure. It applies to any DDPG-family agent,
so "T-DDPG fine-tuned on the same K episodes with the same number of gradient steps" is
the same function on T-DDPG's networks.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import NamedTuple, Protocol

import numpy as np
import torch
from torch.func import functional_call

from tmaml_planner.learning.agents import (
    DDPG,
    MAMLDDPG,
    Batch,
    MAMLConfig,
    Params,
    critic_td_steps,
)
from tmaml_planner.learning.networks import Actor


class TaskData(NamedTuple):
    """The transitions of a task's episodes: states, actions and returns to go."""

    state: torch.Tensor     # (n, state_dim)
    action: torch.Tensor    # (n, 1)
    ret: torch.Tensor       # (n, 1)

    def __len__(self) -> int:  # type: ignore[override]
        """Return the number of transitions."""
        return int(self.state.shape[0])


class RecordedEpisode(Protocol):
    """What :func:`task_data` reads of an episode (a rollout's recorded episode)."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_states: np.ndarray
    terminals: np.ndarray


def task_data(agent: DDPG, episodes: Sequence[RecordedEpisode],
              reward_scale: float = 1.0) -> TaskData:
    """Return the task data of ``episodes``: each step with its discounted return to go.

    ``G_t = r_t + gamma * G_{t+1}``. The last step of an episode that ended without a
    terminal state (the time limit) adds ``gamma * Q'(s', pi'(s'))`` of the target
    networks (with TD3, the smaller of the two target critics, as its TD target). Rewards
    are multiplied by ``reward_scale``, as they are in the replay.
    """
    gamma = agent.config.gamma
    states, actions, rets = [], [], []
    for ep in episodes:
        if len(ep.states) == 0:
            continue
        r = np.asarray(ep.rewards, dtype=np.float64) * reward_scale
        tail = 0.0
        if not ep.terminals[-1]:
            with torch.no_grad():
                last = torch.as_tensor(ep.next_states[-1:], dtype=torch.float32)
                a = agent.actor_target(last)
                q = agent.critic_target(last, a)
                if agent.critic2_target is not None:
                    q = torch.min(q, agent.critic2_target(last, a))
                tail = float(q[0, 0])
        g = np.empty_like(r)
        acc = tail
        for t in range(len(r) - 1, -1, -1):
            acc = r[t] + gamma * acc
            g[t] = acc
        states.append(np.asarray(ep.states, dtype=np.float32))
        actions.append(np.asarray(ep.actions, dtype=np.float32).reshape(-1, 1))
        rets.append(g.astype(np.float32).reshape(-1, 1))
    if not states:
        raise ValueError('task_data needs at least one episode with a step')
    return TaskData(torch.from_numpy(np.concatenate(states)),
                    torch.from_numpy(np.concatenate(actions)),
                    torch.from_numpy(np.concatenate(rets)))


def join(a: TaskData, b: TaskData) -> TaskData:
    """Return the transitions of both."""
    return TaskData(*(torch.cat([x, y]) for x, y in zip(a, b, strict=True)))


def fit_task_critic(agent: DDPG, data: TaskData, steps: int, lr: float) -> Params:
    """Fit a copy of ``agent.critic`` to the returns of ``data``; return its parameters.

    ``steps`` Adam steps at ``lr`` on ``mean (Q(s, a) - G)^2`` over all of ``data``,
    starting from the shared critic. The result is detached: a constant for any
    gradient taken later, and the shared critic is not touched.
    """
    params = {k: v.detach().clone().requires_grad_(True)
              for k, v in agent.critic.named_parameters()}
    opt = torch.optim.Adam(list(params.values()), lr=lr)
    for _ in range(steps):
        q = functional_call(agent.critic, params, (data.state, data.action))
        loss = torch.mean((q - data.ret) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return {k: v.detach() for k, v in params.items()}


def critic_error(agent: DDPG, critic: Params | None, data: TaskData) -> float:
    """Mean squared error of a critic (None: the shared one) on the returns of ``data``."""
    with torch.no_grad():
        params: Params = critic if critic is not None else \
            {k: v.detach() for k, v in agent.critic.named_parameters()}
        q = functional_call(agent.critic, params, (data.state, data.action))
        return float(torch.mean((q - data.ret) ** 2))


def _inner_loss(agent: DDPG, params: Params, states: torch.Tensor,
                critic: Params) -> torch.Tensor:
    actions = functional_call(agent.actor, params, (states,))
    q = functional_call(agent.critic, critic, (states, actions))
    return -q.mean() / (q.abs().mean().detach() + 1e-6)


def adapt_params(agent: DDPG, params: Params, states: torch.Tensor, critic: Params,
                 inner_lr: float, steps: int, create_graph: bool) -> Params:
    """Take ``steps`` SGD steps of size ``inner_lr`` from ``params`` on the states' actor loss.

    The loss is MAML's inner loss, ``-mean Q(s, pi(s)) / mean|Q|`` with ``critic``
    frozen (:meth:`~tmaml_planner.learning.agents.MAMLDDPG.inner_loss`).
    """
    for _ in range(steps):
        loss = _inner_loss(agent, params, states, critic)
        grads = torch.autograd.grad(loss, list(params.values()), create_graph=create_graph)
        params = {k: p - inner_lr * g for (k, p), g in zip(params.items(), grads, strict=True)}
    return params


def _actor_of(agent: DDPG, params: Params) -> Actor:
    actor = Actor(agent.state_dim, agent.config.hidden, agent.config.activation)
    actor.load_state_dict({k: v.detach() for k, v in params.items()}, strict=False)
    return actor


def adapt_policy(agent: DDPG, data: TaskData | None, maml: MAMLConfig,
                 steps: int = 1) -> Actor:
    """Adapt ``agent``'s actor to a task from its data: the deployment step.

    Fits the task critic on ``data`` (:func:`fit_task_critic` with ``maml``'s
    ``critic_fit_steps`` and ``critic_fit_lr``), then ``steps`` SGD steps of the actor on
    it (:func:`adapt_params` at ``maml.inner_lr``). ``data`` None (K = 0): the actor
    itself, copied. Works for every DDPG-family agent: on T-DDPG it is the fine-tuning
    baseline, with the same number of gradient steps.
    """
    params = {k: v.detach().clone() for k, v in agent.actor.named_parameters()}
    if data is None or len(data) == 0:
        return _actor_of(agent, params)
    critic = fit_task_critic(agent, data, maml.critic_fit_steps, maml.critic_fit_lr)
    params = {k: v.requires_grad_(True) for k, v in params.items()}
    new = adapt_params(agent, params, data.state, critic, maml.inner_lr, steps,
                       create_graph=False)
    return _actor_of(agent, new)


def gradient_steps(maml: MAMLConfig, steps: int = 1) -> int:
    """Gradient steps :func:`adapt_policy` takes with data: the critic's and the actor's."""
    return maml.critic_fit_steps + steps


TaskPair = tuple[TaskData, TaskData]
"""One meta-training task: its support data and its query data."""


class BankedTask(NamedTuple):
    """A task in the bank: its data and its two critics, fitted when it came in."""

    support: TaskData
    query: TaskData
    support_critic: Params      # fitted on the support (the inner step)
    query_critic: Params        # fitted on support and query (scores the adapted actor)


def task_meta_loss(agent: MAMLDDPG, tasks: Sequence[TaskPair],
                   critics: Callable[[int], tuple[Params, Params]]) -> torch.Tensor:
    """Sum over tasks of the query loss after the task-critic inner step.

    ``critics(i)`` gives task ``i``'s support critic (the inner step) and query critic
    (fitted on support and query; it scores the adapted actor). Plus the saturation term
    of the deployed actor on the query states and its own query loss (query critic) at
    ``maml.unadapted_weight``, as in ``shared_critic``.
    """
    maml = agent.maml
    params: Params = dict(agent.actor.named_parameters())
    total = torch.zeros(())
    for i, (support, query) in enumerate(tasks):
        c_support, c_query = critics(i)
        adapted = adapt_params(agent, params, support.state, c_support, maml.inner_lr, 1,
                               create_graph=not maml.first_order)
        total = total + _inner_loss(agent, adapted, query.state, c_query)
        total = total + agent.saturation_loss(agent.actor.net(query.state))
        if maml.unadapted_weight:
            total = total + maml.unadapted_weight * _inner_loss(agent, params, query.state,
                                                                c_query)
    return total


class TaskMetaIteration:
    """The meta-iteration schedule with task critics and a bank of tasks.

    :meth:`learn` gets the iteration's new tasks (name, support, query) and the number
    ``n`` of critic updates their data bought. It runs the ``n`` TD steps of the shared
    critic, fits each new task's two critics from the shared critic as it is then, and
    puts the new tasks into the bank (a task seen again replaces its old entry; the
    oldest task leaves when the bank is full). Then it takes the meta-updates. With
    ``matched_updates`` there are ``max(1, n // policy_frequency)`` of them, as T-DDPG's
    actor updates; without, one. The first is on the new tasks. Each later one draws
    ``tasks_per_meta_update`` tasks from the whole bank without replacement, with the
    critics fitted when they came in. Each meta-update's losses take ``task_states``
    support and query states of each task (:meth:`draw`), as with the shared critic; the
    fits use all of a task's transitions. Refitting the whole bank every iteration would
    cost ``2 * task_bank * critic_fit_steps`` critic steps per iteration, several
    times the rest of it.
    """

    def __init__(self, agent: MAMLDDPG, rng: np.random.Generator) -> None:
        """Schedule ``agent``'s updates; draw meta-batches from ``rng``."""
        if agent.maml.adaptation != 'task_critic':
            raise ValueError("TaskMetaIteration needs maml.adaptation = 'task_critic'")
        self.agent = agent
        self.rng = rng
        self.bank: OrderedDict[str, BankedTask] = OrderedDict()

    def add(self, name: str, support: TaskData, query: TaskData) -> None:
        """Fit a task's critics on its latest data and put it into the bank."""
        agent, maml = self.agent, self.agent.maml
        entry = BankedTask(
            support, query,
            fit_task_critic(agent, support, maml.critic_fit_steps, maml.critic_fit_lr),
            fit_task_critic(agent, join(support, query), maml.critic_fit_steps,
                            maml.critic_fit_lr))
        self.bank.pop(name, None)
        self.bank[name] = entry
        while len(self.bank) > maml.task_bank:
            self.bank.popitem(last=False)

    def learn(self, tasks: Sequence[tuple[str, TaskData, TaskData]], critic_updates: int,
              sample: Callable[[], Batch]) -> dict[str, list[float]]:
        """One meta-iteration: TD steps, the bank updated, then the meta-updates.

        Returns:
            the losses in order, under ``critic_loss`` and ``meta_loss``.
        """
        agent = self.agent
        losses: dict[str, list[float]] = {'critic_loss': [], 'meta_loss': []}
        if critic_updates < 1:
            return losses
        losses['critic_loss'] = critic_td_steps(agent, critic_updates, sample)
        for name, s, q in tasks:
            self.add(name, s, q)
        if not tasks:
            return losses
        names = [name for name, _, _ in tasks]
        keys = list(self.bank)
        for u in range(self.meta_updates_for(critic_updates)):
            pairs, critics = self.meta_batch(names if u == 0 else None, keys)
            loss = task_meta_loss(agent, pairs, critics.__getitem__)
            agent.actor_opt.zero_grad()
            loss.backward()
            agent.actor_opt.step()
            agent.actor_updates += 1
            agent.meta_updates += 1
            losses['meta_loss'].append(float(loss.detach()))
        return losses

    def meta_updates_for(self, critic_updates: int) -> int:
        """Meta-updates of an iteration of ``critic_updates`` (>= 1) TD steps.

        ``max(1, critic_updates // policy_frequency)`` with ``matched_updates``, else 1.
        """
        if not self.agent.maml.matched_updates:
            return 1
        return max(1, critic_updates // self.agent.config.policy_frequency)

    def meta_batch(self, names: Sequence[str] | None, keys: Sequence[str]
                   ) -> tuple[list[TaskPair], list[tuple[Params, Params]]]:
        """Return the tasks of one meta-update: drawn states, and each task's two critics.

        ``names`` (the iteration's new tasks, for its first meta-update) or, when None,
        ``tasks_per_meta_update`` of ``keys`` (the bank's names) drawn without replacement.
        Then ``task_states`` support and query states of each task (:meth:`draw`), in
        that order. The population trainer calls this per member, so its draws are the
        single run's.
        """
        if names is None:
            size = min(self.agent.maml.tasks_per_meta_update, len(keys))
            names = [keys[int(i)] for i in self.rng.choice(len(keys), size=size,
                                                            replace=False)]
        entries = [self.bank[n] for n in names]
        return ([(self.draw(e.support), self.draw(e.query)) for e in entries],
                [(e.support_critic, e.query_critic) for e in entries])

    def draw(self, data: TaskData) -> TaskData:
        """``task_states`` transitions of ``data`` drawn uniformly with replacement."""
        idx = torch.from_numpy(self.rng.integers(0, len(data), size=self.agent.maml.task_states))
        return TaskData(data.state[idx], data.action[idx], data.ret[idx])

    def state_dict(self) -> list[list[object]]:
        """Return the bank, oldest first: name, support, query and the two critics."""
        return [[name, *e.support, *e.query, e.support_critic, e.query_critic]
                for name, e in self.bank.items()]

    def load_state_dict(self, rows: list[list[object]]) -> None:
        """Restore from :meth:`state_dict`."""
        self.bank.clear()
        for row in rows:
            name, r = str(row[0]), row[1:]
            self.bank[name] = BankedTask(TaskData(*r[0:3]), TaskData(*r[3:6]),  # type: ignore[arg-type]
                                         r[6], r[7])  # type: ignore[arg-type]

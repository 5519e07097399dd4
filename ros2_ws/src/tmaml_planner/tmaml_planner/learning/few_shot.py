"""The deployment protocol of meta-learning: K episodes of a new task, adapt, evaluate.

For a trained agent (a run's ``train_state.pt`` or ``networks.pt``: actor, critic and
targets) and a held-out task (:mod:`intersection_sim.tasks`):

1. **Support.** ``max(shots)`` episodes of the task (its episodes ``0, 1, ...``) are
   driven by the agent's actor with its exploration noise (the training noise, seeded
   per task). K-shot adaptation uses the first K of them, so the K = 2 set holds the
   K = 1 set. They are counted: K is the number of episodes the adaptation saw.
2. **Adapt** (:func:`~tmaml_planner.learning.task_adaptation.adapt_policy`). A task
   critic is fitted on the K episodes, then the actor takes ``steps`` SGD steps on it.
   T-MAML-DDPG is meta-trained for exactly this step. T-DDPG and DDPG get the same step
   with the same settings and the same number of gradient steps: that is the fine-tuning
   baseline. K = 0 is the unadapted actor.
3. **Evaluate.** The adapted actor drives ``eval_episodes`` fresh episodes of the task
   (from :data:`~intersection_sim.tasks.EVAL_EPISODE_OFFSET` on, never adapted on),
   deterministically.

:func:`few_shot` returns one row per K: the summary of the evaluation episodes
(:func:`tmaml_planner.metrics.summarize`) plus the support episodes' count and steps.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from intersection_sim.engine import SimConfig
from intersection_sim.tasks import TrafficTask
from tmaml_planner.checkpoint import load_checkpoint, save_checkpoint
from tmaml_planner.learning.agents import DDPG, Exploration, MAMLConfig, make_agent
from tmaml_planner.learning.networks import Actor
from tmaml_planner.learning.sim_training import (
    TrainConfig,
    config_from_dict,
    training_gate,
    training_sim_config,
)
from tmaml_planner.learning.task_adaptation import adapt_policy, gradient_steps, task_data
from tmaml_planner.metrics import summarize
from tmaml_planner.rollout import Episode, run_episodes, state_dim, task_episodes

SHOTS = (0, 1, 2, 5, 10)
"""The issue's K values: support episodes per adaptation."""


def load_trained(path: str | Path) -> tuple[DDPG, TrainConfig]:
    """Load a run's agent for adaptation: its ``train_state.pt`` or its ``networks.pt``.

    A ``networks.pt`` (:func:`export_networks`) holds every network an adaptation reads:
    the actor, the critics and the target networks (the tail value of a support episode
    cut by the time limit). Adapting from it gives what adapting from the training state
    gives; the optimisers, which no adaptation uses, are freshly built.

    Raises:
        ValueError: the file is a planner checkpoint (it has no critic to adapt with), a
            ``networks.pt`` exported without the target networks, or it has no training
            config.
    """
    data = load_checkpoint(path)
    meta = data['metadata']
    if meta.get('kind') == 'networks' and 'agent' in data:
        missing = [t for n, t in zip(NETWORKS, TARGETS, strict=True)
                   if n in data['agent'] and t not in data['agent']]
        if missing:
            raise ValueError(
                f'{path} holds no target networks ({", ".join(missing)} missing): it was '
                f'exported before networks.pt kept them, and adaptation needs them. Export '
                f"it again from the run's train_state.pt (few_shot.export_networks), or "
                f'adapt from that train_state.pt')
        agent, cfg = _untrained_agent(path, meta)
        _load_nets(agent, data['agent'], (*NETWORKS, *TARGETS), path)
        return agent, cfg
    if meta.get('kind') != 'train_state' or 'agent' not in data:
        raise ValueError(f'{path} is not a training state of the online trainer '
                         f'(train_state.pt, kind {meta.get("kind")!r}) nor its networks.pt: '
                         f'adaptation needs the critic and the training config, which '
                         f'planner checkpoints do not hold')
    agent, cfg = _untrained_agent(path, meta)
    agent.load_state_dict(data['agent'])
    return agent, cfg


def _untrained_agent(path: str | Path, meta: dict[str, Any]) -> tuple[DDPG, TrainConfig]:
    """Build the agent a run's metadata describes, with fresh weights, and its config."""
    saved = meta.get('train_config')
    if not isinstance(saved, dict):
        raise ValueError(f'{path} has no train_config in its metadata')
    cfg = config_from_dict(saved)
    return make_agent(cfg.algorithm, state_dim(cfg.frames), ddpg=cfg.ddpg, maml=cfg.maml,
                      seed=cfg.seed), cfg


def _load_nets(agent: DDPG, nets: dict[str, Any], names: Sequence[str],
               path: str | Path) -> None:
    """Load the networks ``names`` that ``agent`` has from ``nets`` (each must be there)."""
    for name in names:
        net = getattr(agent, name, None)
        if net is None:
            continue
        if name not in nets:
            raise ValueError(f'{path} has no {name} network, but its config builds one')
        net.load_state_dict(nets[name])


NETWORKS = ('actor', 'critic', 'critic2')
"""The online networks of an agent: the actor and its (one or two) critics."""
TARGETS = ('actor_target', 'critic_target', 'critic2_target')
"""Their target networks, which an adaptation reads too (:func:`task_data`)."""


def export_networks(state: str | Path, out: str | Path) -> Path:
    """Write the networks of a run's ``train_state.pt`` into ``out`` (``networks.pt``).

    Kept: the metadata (``kind`` ``networks``, the training config), the networks of
    :data:`NETWORKS` and their targets (:data:`TARGETS`); left out: the replay buffer, the
    optimisers and the random generators. About 1.4 MB instead of 0.6 GB, so that a
    finished run can be kept in git and looked at (``scripts/critic_gap.py``) or adapted
    (:func:`load_trained`, the few-shot report) again without training it again. Not
    enough to resume training.

    Raises:
        ValueError: ``state`` is not a training state of the online trainer.
    """
    data = load_checkpoint(state)
    meta = data['metadata']
    if meta.get('kind') != 'train_state' or 'agent' not in data:
        raise ValueError(f'{state} is not a training state of the online trainer '
                         f'(train_state.pt, kind {meta.get("kind")!r})')
    agent = {k: v for k, v in data['agent'].items() if k in (*NETWORKS, *TARGETS)}
    return save_checkpoint(out, {**meta, 'kind': 'networks'}, {'agent': agent})


def has_targets(path: str | Path) -> bool:
    """Whether a ``networks.pt`` holds the target networks (those exported since it does)."""
    data = load_checkpoint(path)
    return 'actor_target' in data.get('agent', {})


def load_networks(path: str | Path) -> tuple[DDPG, TrainConfig]:
    """Load a run's actor and critics from its ``networks.pt`` or its ``train_state.pt``.

    The targets too where the file holds them; the agent's other parts (optimisers, and
    the targets of a ``networks.pt`` exported before they were kept) are freshly built,
    so use it to evaluate its actor and critics, not to train it; to adapt it, use
    :func:`load_trained`.

    Raises:
        ValueError: the file holds neither (a planner checkpoint has no critic), or no
            training config.
    """
    data = load_checkpoint(path)
    meta = data['metadata']
    if meta.get('kind') not in ('train_state', 'networks') or 'agent' not in data:
        raise ValueError(f'{path} holds no critic (kind {meta.get("kind")!r}): pass a '
                         f"run's networks.pt or train_state.pt, not a planner checkpoint")
    agent, cfg = _untrained_agent(path, meta)
    _load_nets(agent, data['agent'], NETWORKS, path)
    if 'actor_target' in data['agent']:
        _load_nets(agent, data['agent'], TARGETS, path)
    return agent, cfg


def run_task(actor: torch.nn.Module, cfg: TrainConfig, task: TrafficTask, js: Sequence[int],
             noise: tuple[Exploration, np.random.Generator] | None = None,
             sim_config: SimConfig | None = None) -> list[Episode]:
    """Episodes ``js`` of ``task`` driven by ``actor``; with ``noise``, recorded and noisy.

    ``sim_config`` None: the simulator the run trained in (its reward among others). A run
    trained behind the gate (``train_gate``) is adapted and evaluated behind it too.
    """
    sim = sim_config if sim_config is not None else training_sim_config(cfg, None)
    seeds, scenarios = task_episodes([(task, j) for j in js],
                                     None if sim is None else sim.scenario)

    def act(states: np.ndarray, snaps: Any) -> np.ndarray:
        with torch.no_grad():
            a = actor(torch.as_tensor(states))[:, 0].numpy().astype(np.float64)
        if noise is None:
            return a
        return noise[0].noisy(a, snaps.episode_indices, noise[1])

    return run_episodes(seeds, act, cfg.frames, config=sim, record=noise is not None,
                        stable_slots=cfg.stable_slots, scenarios=scenarios,
                        gate=training_gate(cfg))


def _period(cfg: TrainConfig) -> float:
    """s, the decision period of the simulator the run trained in."""
    return (training_sim_config(cfg, None) or SimConfig()).limits.dt


def few_shot(agent: DDPG, cfg: TrainConfig, task: TrafficTask, *,
             shots: Sequence[int] = SHOTS, eval_episodes: int = 200,
             adaptation: MAMLConfig | None = None, steps: int = 1,
             seed: int = 0) -> list[dict[str, Any]]:
    """Adapt ``agent`` to ``task`` from K support episodes for each K; evaluate each.

    Args:
        agent: the trained agent (actor and critic).
        cfg: its training config (frames, stable slots, reward scale, exploration).
        task: a held-out task.
        shots: the K values.
        eval_episodes: fresh episodes of the task per evaluation.
        adaptation: the adaptation settings (inner learning rate, critic fit); default
            ``cfg.maml``, the meta-trained model's. Pass the meta-trained model's to
            fine-tune a T-DDPG with the same steps.
        steps: actor steps of each adaptation.
        seed: seeds the support episodes' exploration noise (with the task's seed).

    Returns:
        one row per K: ``shots``, ``support_steps``, ``gradient_steps`` and the
        evaluation's :func:`~tmaml_planner.metrics.summarize` keys.
    """
    maml = adaptation or cfg.maml
    kmax = max(shots)
    supports: list[Episode] = []
    if kmax:
        rng = np.random.default_rng([seed, task.seed])
        supports = run_task(agent.actor, cfg, task, range(kmax),
                            noise=(Exploration.of(cfg.ddpg, _period(cfg)), rng))
    evals = task.eval_episodes(eval_episodes)
    rows = []
    for k in shots:
        data = task_data(agent, supports[:k], cfg.reward_scale) if k else None
        actor: Actor = adapt_policy(agent, data, maml, steps)
        eps = run_task(actor, cfg, task, evals)
        row = summarize([e.as_dict() for e in eps], policy=f'{cfg.algorithm} K={k}')
        row.update(task=task.name, shots=k, support_steps=sum(e.steps for e in supports[:k]),
                   gradient_steps=gradient_steps(maml, steps) if k else 0,
                   mean_return=float(np.mean([e.episode_return for e in eps])))
        rows.append(row)
    return rows


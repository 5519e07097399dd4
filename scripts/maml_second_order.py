"""How much the second-order term changes T-MAML-DDPG's task-critic meta-gradient.

    python scripts/maml_second_order.py runs/experiments/meta/<t_maml_ddpg task-critic run>

Loads the run's ``train_state.pt`` with its task bank, draws ``--batches`` meta-batches of
``tasks_per_meta_update`` banked tasks (``task_states`` states each, as a meta-update
does), and prints, as JSON, the relative size ``|g2 - g1| / |g1|`` of the difference
between the second-order meta-gradient ``g2`` and the first-order one ``g1`` of the actor.
It does so for the trained agent, and for a fresh agent of the same config with the
bank's critics refitted from its own critic (what the term is worth at initialisation).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
import tyro

from tmaml_planner.checkpoint import load_checkpoint
from tmaml_planner.learning.agents import MAMLDDPG, make_agent
from tmaml_planner.learning.few_shot import load_trained
from tmaml_planner.learning.task_adaptation import (
    TaskMetaIteration,
    fit_task_critic,
    join,
    task_meta_loss,
)
from tmaml_planner.rollout import state_dim


@dataclass(frozen=True)
class Options:
    """The run to measure.

    Attributes:
        run: run folder holding train_state.pt (a T-MAML-DDPG task-critic run).
        batches: meta-batches drawn.
        seed: seed of the draws.
    """

    run: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar='RUN')]
    batches: int = 16
    seed: int = 0


def relative_second_order(agent: MAMLDDPG, meta: TaskMetaIteration, batches: int,
                          rng: np.random.Generator, refit: bool) -> list[float]:
    """``|g2 - g1| / |g1|`` per drawn meta-batch (``refit``: fit the critics afresh)."""
    keys = list(meta.bank)
    out = []
    for _ in range(batches):
        names = [keys[int(i)] for i in rng.choice(len(keys), replace=False,
                                                  size=min(agent.maml.tasks_per_meta_update,
                                                           len(keys)))]
        entries = [meta.bank[n] for n in names]
        pairs = [(meta.draw(e.support), meta.draw(e.query)) for e in entries]
        if refit:
            m = agent.maml
            critics = [(fit_task_critic(agent, e.support, m.critic_fit_steps, m.critic_fit_lr),
                        fit_task_critic(agent, join(e.support, e.query), m.critic_fit_steps,
                                        m.critic_fit_lr)) for e in entries]
        else:
            critics = [(e.support_critic, e.query_critic) for e in entries]
        grads = []
        for first_order in (False, True):
            agent.maml = replace(agent.maml, first_order=first_order)
            agent.actor_opt.zero_grad()
            task_meta_loss(agent, pairs, critics.__getitem__).backward()
            grads.append(torch.cat([p.grad.flatten() for p in agent.actor.parameters()
                                    if p.grad is not None]))
        g2, g1 = grads
        out.append(float((g2 - g1).norm() / g1.norm()))
    return out


def main(argv: Sequence[str] | None = None) -> None:
    """Print the measurement of one run folder as JSON."""
    args = tyro.cli(Options, description=__doc__, args=argv)
    path = args.run / 'train_state.pt'
    agent, cfg = load_trained(path)
    if not isinstance(agent, MAMLDDPG) or cfg.maml.adaptation != 'task_critic':
        raise SystemExit(f'{path}: not a T-MAML-DDPG task-critic run')
    rows = load_checkpoint(path).get('task_bank', [])
    if not rows:
        raise SystemExit(f'{path}: the task bank is empty (a run before its first meta-update)')
    torch.manual_seed(args.seed)
    meta = TaskMetaIteration(agent, np.random.default_rng(args.seed))
    meta.load_state_dict(rows)
    trained = relative_second_order(agent, meta, args.batches,
                                    np.random.default_rng(args.seed), refit=False)
    fresh = make_agent('t_maml_ddpg', state_dim(cfg.frames), ddpg=cfg.ddpg, maml=cfg.maml,
                       seed=cfg.seed)
    assert isinstance(fresh, MAMLDDPG)
    fresh_meta = TaskMetaIteration(fresh, np.random.default_rng(args.seed))
    fresh_meta.bank = meta.bank
    init = relative_second_order(fresh, fresh_meta, args.batches,
                                 np.random.default_rng(args.seed), refit=True)
    print(json.dumps({'run': str(args.run), 'batches': args.batches,
                      'tasks_in_bank': len(meta.bank),
                      'trained_rel_second_order': [float(np.mean(trained)),
                                                   float(np.min(trained)),
                                                   float(np.max(trained))],
                      'init_rel_second_order': [float(np.mean(init)), float(np.min(init)),
                                                float(np.max(init))]}))


if __name__ == '__main__':
    main()

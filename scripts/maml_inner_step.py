"""Diagnose a T-MAML-DDPG training state: actor saturation and the size of the inner step.

    python scripts/maml_inner_step.py runs/experiments/full/t_maml_ddpg-episodes2000-s0

Loads ``train_state.pt`` of a run folder, draws replay states, and prints the quantiles of
the actor's pre-tanh output (|z| far above 2 means a saturated actor) and, for inner
learning rates 0.05 and 0.01, the mean absolute change of the actions that one inner step
on a task of 64 states makes (over 8 tasks).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
import tyro

from tmaml_planner.checkpoint import load_checkpoint
from tmaml_planner.learning.agents import MAMLDDPG, MAMLConfig, ReplayBuffer, make_agent
from tmaml_planner.learning.sim_training import TrainConfig, config_from_dict
from tmaml_planner.rollout import state_dim


@dataclass(frozen=True)
class DiagnoseOptions:
    """The run to diagnose.

    Attributes:
        run: run folder holding train_state.pt.
        seed: seed of the replay states drawn.
    """

    run: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar='RUN')]
    seed: int = 0


def main(argv: Sequence[str] | None = None) -> None:
    """Print the diagnostics of one run folder."""
    args = tyro.cli(DiagnoseOptions, description=__doc__, args=argv)
    data = load_checkpoint(args.run / 'train_state.pt')
    saved = dict(data['metadata']['train_config'])
    cfg: TrainConfig = config_from_dict(saved)
    dim = state_dim(cfg.frames)
    # The inner step of T-MAML-DDPG, applied to the run's actor (whatever its algorithm).
    agent = make_agent('t_maml_ddpg', dim, ddpg=cfg.ddpg, maml=cfg.maml)
    assert isinstance(agent, MAMLDDPG)
    agent.load_state_dict(data['agent'])
    replay = ReplayBuffer(dim, cfg.replay_size, args.seed)
    replay.load_state_dict(data['replay'])
    replay.rng = np.random.default_rng(args.seed)
    states = replay.sample(1024).state
    with torch.no_grad():
        pre = agent.actor.net(states)[:, 0].numpy()
    q = np.quantile(pre, [0, 0.1, 0.5, 0.9, 1])
    print(f'{args.run}: {replay.size} transitions in the replay')
    print('pre-tanh output quantiles (0, 10, 50, 90, 100 %):', np.round(q, 2).tolist())
    for lr in (0.05, 0.01):
        agent.maml = MAMLConfig(inner_lr=lr)
        changes = []
        for i in range(8):
            adapted = agent.adapted_actor(states[i * 64:(i + 1) * 64])
            with torch.no_grad():
                changes.append(float((adapted(states) - agent.actor(states)).abs().mean()))
        print(f'inner lr {lr}: mean |a_adapted - a| per task (m/s^2):',
              np.round(changes, 3).tolist())


if __name__ == '__main__':
    main()

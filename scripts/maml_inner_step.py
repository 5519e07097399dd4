"""Diagnose a T-MAML-DDPG training state: actor saturation and the size of the inner step.

    python scripts/maml_inner_step.py runs/experiments/full/t_maml_ddpg-episodes2000-s0

Loads ``train_state.pt`` of a run folder, draws replay states, and prints the quantiles of
the actor's pre-tanh output (|z| far above 2 means a saturated actor) and, for inner
learning rates 0.05 and 0.01, the mean absolute change of the actions that one inner step
on a task of 64 states makes (over 8 tasks). At the run's own inner learning rate it also
prints, per task, the mean action before and after the step, the share of actions at full
acceleration after it, and the mean |Q| of the support (the inner loss divides by it).

With ``--save-adapted DIR`` the 8 adapted actors are written as checkpoints beside the
run's ``policy.pt`` metadata (``DIR/adapted_0.pt`` ...), so that the actor MAML's query loss
optimises can be driven like the deployed one, e.g. behind the gate by
``scripts/gated_proposals.py --policies RUN/policy.pt DIR/adapted_0.pt ...``. Its replay
states stand in for a task's support states (in training, the states of one scenario's
support episode).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
import tyro

from intersection_sim.reward import ACTION_MAX
from tmaml_planner.checkpoint import load_checkpoint, save_checkpoint
from tmaml_planner.learning.agents import MAMLDDPG, MAMLConfig, ReplayBuffer, make_agent
from tmaml_planner.learning.sim_training import TrainConfig, config_from_dict
from tmaml_planner.rollout import state_dim

TASKS = 8           # tasks of 64 replay states each


@dataclass(frozen=True)
class DiagnoseOptions:
    """The run to diagnose.

    Attributes:
        run: run folder holding train_state.pt.
        seed: seed of the replay states drawn.
        save_adapted: folder to write the adapted actors to as checkpoints (none if unset).
    """

    run: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar='RUN')]
    seed: int = 0
    save_adapted: Path | None = None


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
        for i in range(TASKS):
            adapted = agent.adapted_actor(states[i * 64:(i + 1) * 64])
            with torch.no_grad():
                changes.append(float((adapted(states) - agent.actor(states)).abs().mean()))
        print(f'inner lr {lr}: mean |a_adapted - a| per task (m/s^2):',
              np.round(changes, 3).tolist())
    agent.maml = cfg.maml
    tasks = [states[i * 64:(i + 1) * 64] for i in range(TASKS)]
    adapted = [agent.adapted_actor(t) for t in tasks]
    with torch.no_grad():
        base = agent.actor(states)
        after = [a(states) for a in adapted]
        q = [float(agent.critic(t, agent.actor(t)).abs().mean()) for t in tasks]
    full = ACTION_MAX - 0.1
    print(f'inner lr {cfg.maml.inner_lr} (as trained): mean action before the step '
          f'{float(base.mean()):+.2f} m/s^2, at full acceleration '
          f'{100 * float((base >= full).double().mean()):.1f} %')
    print('  after, per task: mean action (m/s^2)',
          np.round([float(a.mean()) for a in after], 2).tolist())
    print('  after, per task: at full acceleration (%)',
          np.round([100 * float((a >= full).double().mean()) for a in after], 1).tolist())
    print('  mean |Q| of each support (the inner loss divides by it)',
          np.round(q, 4).tolist())
    if args.save_adapted is not None:
        meta = load_checkpoint(args.run / 'policy.pt')['metadata']
        for i, actor in enumerate(adapted):
            path = save_checkpoint(args.save_adapted / f'adapted_{i}.pt',
                                   {**meta, 'adapted_on': f'replay task {i}, seed {args.seed}'},
                                   {'actor': actor.state_dict()})
            print(f'wrote {path}')


if __name__ == '__main__':
    main()

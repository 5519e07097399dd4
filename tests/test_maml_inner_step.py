"""scripts/maml_inner_step.py: the inner step's size, and the adapted actors it saves."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from script_loader import load_script

from tmaml_planner.checkpoint import load_checkpoint
from tmaml_planner.learning.agents import MAMLDDPG, ReplayBuffer, make_agent
from tmaml_planner.learning.sim_training import Trainer, config_from_dict
from tmaml_planner.policies import ActorPolicy, make_policy
from tmaml_planner.rollout import state_dim

TINY = {'episodes': 4, 'warmup_steps': 200, 'eval_every': 4, 'test_bank_size': 2,
        'parallel_episodes': 2, 'replay_size': 5_000, 'updates_per_step': 0.05,
        'algorithm': 't_maml_ddpg', 'ddpg': {'hidden': [16, 16], 'batch_size': 16},
        'maml': {'task_states': 8}}


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp('inner')
    tr = Trainer(config_from_dict(TINY), d, tensorboard=False)
    tr.train(progress=False)
    tr.save_policy(d / 'policy.pt')
    return d


def test_saved_adapted_actors_are_the_inner_step_of_the_runs_actor(run, tmp_path, capsys):
    script = load_script('maml_inner_step')
    out = tmp_path / 'adapted'
    script.main([str(run), '--save-adapted', str(out), '--seed', '3'])
    printed = capsys.readouterr().out
    assert 'mean action before the step' in printed and 'mean |Q| of each support' in printed
    paths = sorted(out.glob('adapted_*.pt'))
    assert [p.name for p in paths] == [f'adapted_{i}.pt' for i in range(script.TASKS)]
    # The same inner step by hand: the run's agent, the replay drawn with the same seed.
    data = load_checkpoint(run / 'train_state.pt')
    cfg = config_from_dict(data['metadata']['train_config'])
    agent = make_agent('t_maml_ddpg', state_dim(cfg.frames), ddpg=cfg.ddpg, maml=cfg.maml)
    assert isinstance(agent, MAMLDDPG)
    agent.load_state_dict(data['agent'])
    replay = ReplayBuffer(agent.state_dim, cfg.replay_size, 3)
    replay.load_state_dict(data['replay'])
    replay.rng = np.random.default_rng(3)
    states = replay.sample(1024).state
    want = agent.adapted_actor(states[64:128])          # task 1
    policy = make_policy(str(paths[1]))
    assert isinstance(policy, ActorPolicy)              # a planner checkpoint
    meta = load_checkpoint(paths[1])['metadata']
    base = load_checkpoint(run / 'policy.pt')['metadata']
    assert meta == {**base, 'adapted_on': 'replay task 1, seed 3'}
    with torch.no_grad():
        got, expected = policy.actor(states), want(states)
        assert torch.allclose(got, expected, atol=1e-6)
        assert not torch.allclose(got, agent.actor(states), atol=1e-4)   # it did move

"""scripts/critic_gap.py: a trained critic's values of the actor's and a held rusher's action."""

from __future__ import annotations

import json

import numpy as np
import pytest
from script_loader import load_script

from tmaml_planner.learning.sim_training import Trainer, config_from_dict

TINY = {'episodes': 4, 'warmup_steps': 200, 'eval_every': 4, 'test_bank_size': 2,
        'parallel_episodes': 2, 'replay_size': 5_000, 'updates_per_step': 0.05,
        'algorithm': 't_ddpg', 'reward': 'product', 'reward_scale': 0.01,
        'train_gate': True, 'ddpg': {'hidden': [16, 16], 'batch_size': 16, 'td3': True}}


@pytest.fixture(scope='module')
def cg():
    return load_script('critic_gap')


@pytest.fixture(scope='module')
def state(tmp_path_factory):
    d = tmp_path_factory.mktemp('gap')
    tr = Trainer(config_from_dict(TINY), d, tensorboard=False)
    tr.train(progress=False)
    tr.save_policy(d / 'policy.pt')
    return d


def test_the_figures_by_hand(cg):
    pi = np.array([1.0, 2.9, 0.0, 3.0])
    rush = cg.held_rusher(np.array([2.0, 6.0, 9.8, 10.0]), 10.0)
    assert rush == pytest.approx([3.0, 3.0, 2.0, 0.0])
    q_pi = np.array([0.5, 0.0, -1.0, 0.0])
    q_rush = np.array([0.1, 0.0, -0.5, 9.0])
    best = np.array([1.0, 3.0, 1.0, 3.0])
    f = cg.gap_figures(pi, rush, q_pi, q_rush, best, np.array([2.0, 6.0, 9.8, 10.0]), 100.0)
    # The rusher is more than 0.5 above the actor in states 0 and 2; the critic prefers the
    # actor in state 0 only, by 0.4 there and 0.5 in state 2 (median 0.45, 45 s at 100 s/Q).
    assert f['states'] == 4 and f['rusher_above_share'] == 0.5
    assert f['critic_prefers_actor_share'] == 0.5
    assert f['median_q_gap'] == pytest.approx(0.45) and f['median_q_gap_s'] == pytest.approx(45)
    assert f['critic_best_above_share'] == 0.25                  # state 2: best 1.0, pi 0.0
    # Between 5 and 9.5 m/s only state 1, where the rusher is not above the actor.
    assert f['mid_speed_rusher_above_share'] == 0.0
    assert f['mid_speed_critic_prefers_actor_share'] is None
    none = cg.gap_figures(pi, pi, q_pi, q_pi, pi, np.zeros(4), None)
    assert none['median_q_gap'] is None and none['median_q_gap_s'] is None


def test_seconds_per_q_follow_the_reward(cg, state):
    from tmaml_planner.learning.few_shot import load_trained
    _, cfg = load_trained(state / 'train_state.pt')
    # The product reward costs 1 per second; at x0.01 a second is 0.01 of Q.
    assert cg.seconds_per_q(cfg) == pytest.approx(100.0)
    from dataclasses import replace
    assert cg.seconds_per_q(replace(cfg, reward='paper')) is None    # no time cost


def test_a_trained_state_on_two_scenarios(cg, state, capsys):
    path = str(state / 'train_state.pt')
    out = cg.main(['--states', path, '--scenarios', '2'])
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == json.loads(
        json.dumps(out))
    f = out['runs'][path]
    assert f['states'] > 2 and 0 <= f['rusher_above_share'] <= 1
    assert 0 <= f['critic_best_above_share'] <= 1


def test_bad_input_is_refused_with_the_problem_named(cg, state):
    with pytest.raises(SystemExit, match='nothing to look at'):
        cg.main([])
    with pytest.raises(SystemExit, match='no_such/train_state.pt does not exist'):
        cg.main(['--states', str(state / 'no_such' / 'train_state.pt')])
    with pytest.raises(SystemExit, match='holds no critic'):
        cg.main(['--states', str(state / 'policy.pt')])
    with pytest.raises(SystemExit, match='--speed-limit must be a speed above 0'):
        cg.main(['--states', str(state / 'train_state.pt'), '--speed-limit', '-1'])


def test_the_archived_networks_give_the_figures_of_the_training_state(cg, state, tmp_path):
    """networks.pt (about 1.4 MB for a real run) stands in for train_state.pt (0.6 GB)."""
    from tmaml_planner.checkpoint import load_checkpoint
    from tmaml_planner.learning.few_shot import export_networks
    full = str(state / 'train_state.pt')
    slim = str(export_networks(full, tmp_path / 'networks.pt'))
    kept = load_checkpoint(slim)
    assert kept['metadata']['kind'] == 'networks'
    assert sorted(kept) == ['agent', 'metadata']
    assert sorted(kept['agent']) == ['actor', 'actor_target', 'critic', 'critic2',
                                     'critic2_target', 'critic_target']
    a = cg.main(['--states', full, '--scenarios', '2'])['runs'][full]
    b = cg.main(['--states', slim, '--scenarios', '2'])['runs'][slim]
    assert a == b
    with pytest.raises(ValueError, match='not a training state'):
        export_networks(slim, tmp_path / 'again.pt')

"""Adaptation from recorded bags (issue 11, item 5): the product path of few-shot adaptation.

A tiny task-critic T-MAML-DDPG is trained on the task families. Bags of a held-out
layout-C task are recorded in-process (what sim_node writes with ``bag_path``), driven by
its actor with exploration noise. The adapted policy from the bags must be the one the
simulator protocol gives for the same episodes, and it must load in the planner.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs')

from exploration_bags import foreign_bag, record_bag  # noqa: E402

from intersection_sim.tasks import make_task  # noqa: E402
from tmaml_planner.features import FrameBuffer, make_frame_ids  # noqa: E402
from tmaml_planner.learning.agents import Exploration  # noqa: E402
from tmaml_planner.learning.bag_adaptation import AdaptationSession, BagAdapter  # noqa: E402
from tmaml_planner.learning.few_shot import load_trained  # noqa: E402
from tmaml_planner.learning.sim_training import Trainer, config_from_dict  # noqa: E402
from tmaml_planner.learning.task_adaptation import adapt_policy, task_data  # noqa: E402
from tmaml_planner.policies import ActorPolicy  # noqa: E402
from tmaml_planner.rollout import run_episodes, task_episodes  # noqa: E402

TINY = {'episodes': 8, 'warmup_steps': 300, 'eval_every': 8, 'test_bank_size': 2,
        'parallel_episodes': 2, 'replay_size': 20_000, 'updates_per_step': 0.05,
        'train_tasks': 6, 'algorithm': 't_maml_ddpg',
        'ddpg': {'hidden': [32, 32], 'batch_size': 32},
        'maml': {'tasks_per_meta_update': 2, 'task_states': 16, 'critic_fit_steps': 3,
                 'inner_lr': 0.5, 'adaptation': 'task_critic'}}


@pytest.fixture(scope='module')
def state(tmp_path_factory):
    d = tmp_path_factory.mktemp('meta')
    tr = Trainer(config_from_dict(TINY), d, tensorboard=False)
    tr.train(progress=False)
    tr.save_policy(d / 'policy.pt')
    return d / 'train_state.pt'


def _record(state_path, path, js):
    """Record episodes ``js`` of a layout-C task driven by the actor plus its exploration."""
    agent, cfg = load_trained(state_path)
    task = make_task('C', 0)
    seeds, scenarios = task_episodes([(task, j) for j in js])
    bufs = [FrameBuffer(cfg.frames) for _ in js]
    noise = Exploration.of(cfg.ddpg, 0.1)
    rng = np.random.default_rng(3)

    def act(running, snaps):
        states = []
        for i, snap in zip(running, snaps, strict=True):
            frame, ids = make_frame_ids(snap)
            states.append(bufs[i].push(frame, snap.episode_id, ids))
        states = np.stack(states)
        with torch.no_grad():
            a = agent.actor(torch.as_tensor(states))[:, 0].numpy().astype(np.float64)
        return noise.noisy(a, running, rng)

    return record_bag(path, seeds, act, 't_maml_ddpg', scenarios=scenarios), seeds, scenarios


def test_bags_adapt_as_the_simulator_protocol_does(state, tmp_path):
    recorded, seeds, scenarios = _record(state, tmp_path / 'bag_c', [0, 1, 2])
    adapter = BagAdapter(state)
    report = adapter.add_bag(tmp_path / 'bag_c')
    assert report.ok and report.episodes == adapter.episodes == 3
    assert adapter.transitions == sum(r['steps'] for r in recorded)
    actor = adapter.adapt()
    # The same episodes in the simulator: the recorded actions replayed step by step.
    agent, cfg = load_trained(state)
    actions = [r['actions'] for r in recorded]
    t = {i: 0 for i in range(3)}

    def replay(states, snaps):
        out = []
        for i in snaps.episode_indices:
            out.append(actions[i][t[i]])
            t[i] += 1
        return np.array(out)

    eps = run_episodes(seeds, replay, cfg.frames, record=True, scenarios=scenarios)
    want = adapt_policy(agent, task_data(agent, eps, cfg.reward_scale), adapter.maml)
    s = torch.as_tensor(eps[0].states)
    with torch.no_grad():
        assert torch.allclose(actor(s), want(s), atol=1e-4)
        assert float((actor(s) - agent.actor(s)).abs().max()) > 1e-3   # it did adapt
    out = adapter.save_policy(tmp_path / 'adapted.pt')
    policy = ActorPolicy(out)
    assert policy.metadata['support_episodes'] == 3 and policy.name == 't_maml_ddpg_adapted_k3'
    assert policy.metadata['adapted_from'] == str(state)
    # It keeps the run's training configuration, so the planner knows which gate (here
    # none) the actor it came from was trained behind.
    assert policy.metadata['train_config']['algorithm'] == 't_maml_ddpg'
    assert policy.trained_gate is None
    with torch.no_grad():
        assert torch.allclose(policy.actor(s), actor(s))


def test_adaptation_session_reports_every_bag(state, tmp_path):
    _record(state, tmp_path / 'a', [0, 1])
    _record(state, tmp_path / 'b', [2])
    foreign_bag(tmp_path / 'chatter')
    session = AdaptationSession(BagAdapter(state), tmp_path / 'policy.pt')
    session.queue([tmp_path / 'a', tmp_path / 'chatter', tmp_path / 'b', tmp_path / 'a'])
    events = []
    while not session.idle:
        events += session.step()
    kinds = [e['event'] for e in events]
    assert kinds == ['bag_added', 'checkpoint', 'bag_skipped', 'bag_added', 'checkpoint',
                     'bag_skipped']
    assert events[2]['error'] and events[-1]['duplicate']
    assert events[4]['episodes_total'] == 3 and events[4]['name'] == 't_maml_ddpg_adapted_k3'
    assert ActorPolicy(tmp_path / 'policy.pt').metadata['support_episodes'] == 3


def test_what_cannot_be_adapted_is_refused_clearly(state, tmp_path):
    with pytest.raises(ValueError, match='planner checkpoints do not hold'):
        BagAdapter(state.parent / 'policy.pt')
    adapter = BagAdapter(state)
    with pytest.raises(ValueError, match='no support episode'):
        adapter.adapt()
    with pytest.raises(ValueError, match='nothing adapted yet'):
        adapter.save_policy(tmp_path / 'x.pt')
    assert adapter.add_bag(tmp_path / 'missing').error

"""The inner loop that carries task signal (issue 11, item 2), and its online schedule."""

import copy
import csv
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from script_loader import load_script
from torch.func import functional_call

from tmaml_planner.learning.agents import DDPG, MAMLDDPG, DDPGConfig, MAMLConfig
from tmaml_planner.learning.networks import Critic
from tmaml_planner.learning.sim_training import (
    TASK_EPISODES_PER_SEED,
    Trainer,
    config_from_dict,
)
from tmaml_planner.learning.task_adaptation import (
    TaskData,
    TaskMetaIteration,
    adapt_params,
    adapt_policy,
    critic_error,
    fit_task_critic,
    gradient_steps,
    join,
    task_data,
    task_meta_loss,
)

DIM = 12
SMALL = DDPGConfig(hidden=(32, 32), batch_size=64, activation='silu')
TASK = MAMLConfig(inner_lr=0.5, adaptation='task_critic', critic_fit_steps=20,
                  critic_fit_lr=1e-2, task_bank=4)


def _episode(n, terminal, seed=0):
    g = np.random.default_rng(seed)
    term = np.zeros(n, np.float32)
    term[-1] = float(terminal)
    return SimpleNamespace(states=g.normal(size=(n, DIM)).astype(np.float32),
                           actions=g.uniform(-6, 3, n).astype(np.float32),
                           rewards=g.normal(size=n).astype(np.float32),
                           next_states=g.normal(size=(n, DIM)).astype(np.float32),
                           terminals=term)


def _data(seed, n=48, ret_shift=0.0):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, DIM, generator=g)
    a = torch.rand(n, 1, generator=g) * 9 - 6
    return TaskData(s, a, -10.0 * (a > 0).float() + ret_shift)


def test_task_data_returns_to_go_by_hand():
    agent = DDPG(DIM, SMALL, seed=0)
    done, cut = _episode(3, True, 1), _episode(2, False, 2)
    data = task_data(agent, [done, cut], reward_scale=0.5)
    g = agent.config.gamma
    r = done.rewards.astype(np.float64) * 0.5
    want = [r[0] + g * r[1] + g * g * r[2], r[1] + g * r[2], r[2]]
    with torch.no_grad():
        last = torch.as_tensor(cut.next_states[-1:])
        tail = float(agent.critic_target(last, agent.actor_target(last))[0, 0])
    rc = cut.rewards.astype(np.float64) * 0.5
    want += [rc[0] + g * (rc[1] + g * tail), rc[1] + g * tail]
    np.testing.assert_allclose(data.ret[:, 0].numpy(), want, rtol=1e-5, atol=1e-5)
    assert len(data) == 5 and data.action.shape == (5, 1)
    assert torch.equal(data.state[:3], torch.from_numpy(done.states))
    with pytest.raises(ValueError, match='at least one episode'):
        task_data(agent, [])


def test_td3_closes_a_truncated_episode_with_the_smaller_target_critic():
    agent = DDPG(DIM, replace(SMALL, td3=True), seed=0)
    cut = _episode(1, False, 3)
    data = task_data(agent, [cut])
    with torch.no_grad():
        last = torch.as_tensor(cut.next_states[-1:])
        a = agent.actor_target(last)
        q1, q2 = agent.critic_target(last, a), agent.critic2_target(last, a)
    assert float(q1) != float(q2)
    want = cut.rewards[0] + agent.config.gamma * min(float(q1), float(q2))
    assert float(data.ret[0, 0]) == pytest.approx(want, rel=1e-5)


def test_task_critic_fits_the_returns_and_leaves_the_shared_critic_alone():
    agent = DDPG(DIM, SMALL, seed=1)
    before = copy.deepcopy(agent.critic.state_dict())
    data = _data(0)
    fitted = fit_task_critic(agent, data, steps=50, lr=1e-2)
    assert critic_error(agent, fitted, data) < 0.5 * critic_error(agent, None, data)
    assert all(not v.requires_grad for v in fitted.values())
    for k, v in agent.critic.state_dict().items():
        assert torch.equal(before[k], v)
    assert all(p.grad is None for p in agent.critic.parameters())


def test_first_order_task_step_equals_a_manual_sgd_step_on_the_fitted_critic():
    agent = MAMLDDPG(DIM, SMALL, replace(TASK, first_order=True), seed=2)
    data = _data(1)
    critic = fit_task_critic(agent, data, TASK.critic_fit_steps, TASK.critic_fit_lr)
    # The same fitted critic as a module, and a manual SGD step of a copy of the actor.
    module = Critic(DIM, SMALL.hidden, SMALL.activation)
    module.load_state_dict(critic)
    manual = copy.deepcopy(agent.actor)
    q = module(data.state, manual(data.state))
    loss = -q.mean() / (q.abs().mean().detach() + 1e-6)
    loss.backward()
    with torch.no_grad():
        for p in manual.parameters():
            p -= TASK.inner_lr * p.grad
    adapted = adapt_policy(agent, data, agent.maml)
    for (name, a), m in zip(adapted.state_dict().items(), manual.state_dict().values(),
                            strict=True):
        assert torch.allclose(a, m, atol=1e-6), name
    assert gradient_steps(agent.maml) == TASK.critic_fit_steps + 1


def test_task_signal_reaches_the_inner_step():
    """Same states and actions, other returns: other adapted actors; K = 0: the actor."""
    agent = MAMLDDPG(DIM, SMALL, TASK, seed=3)
    calm, harsh = _data(2), _data(2)
    harsh = TaskData(harsh.state, harsh.action, harsh.ret * 20.0 - 5.0)
    a, b = adapt_policy(agent, calm, agent.maml), adapt_policy(agent, harsh, agent.maml)
    s = calm.state
    with torch.no_grad():
        assert not torch.allclose(a(s), b(s), atol=1e-4)
        assert torch.equal(adapt_policy(agent, None, agent.maml)(s), agent.actor(s))
    # The shared-critic step sees only the states: the same adapted actor for both.
    shared = MAMLDDPG(DIM, SMALL, MAMLConfig(inner_lr=0.5), seed=3)
    x, y = shared.adapted_actor(calm.state), shared.adapted_actor(harsh.state)
    with torch.no_grad():
        assert torch.equal(x(s), y(s))


def _pairs(n=3):
    return [(_data(10 + i), _data(20 + i, ret_shift=-3.0)) for i in range(n)]


def _critics(agent, pairs):
    fits = [(fit_task_critic(agent, s, 5, 1e-2), fit_task_critic(agent, join(s, q), 5, 1e-2))
            for s, q in pairs]
    return lambda i: fits[i]


def test_meta_gradient_reaches_the_actor_only_and_second_order_changes_it():
    def grads(first_order):
        agent = MAMLDDPG(DIM, SMALL, replace(TASK, first_order=first_order), seed=4)
        pairs = _pairs()
        agent.actor_opt.zero_grad()
        task_meta_loss(agent, pairs, _critics(agent, pairs)).backward()
        assert all(p.grad is None for net in (agent.critic, agent.critic_target,
                                              agent.actor_target) for p in net.parameters())
        g = [p.grad for p in agent.actor.parameters()]
        assert all(x is not None and torch.any(x != 0) for x in g)
        return torch.cat([x.flatten() for x in g])

    g2, g1 = grads(False), grads(True)
    assert float((g2 - g1).norm() / g1.norm()) > 1e-4


def _query_loss(agent, params, critic, states):
    """Return the inner loss by hand: ``-mean Q / mean|Q|`` of ``params`` under ``critic``."""
    qv = functional_call(agent.critic, critic,
                         (states, functional_call(agent.actor, params, (states,))))
    return -qv.mean() / (qv.abs().mean().detach() + 1e-6)


def test_unadapted_weight_adds_the_unadapted_actors_loss_under_the_query_critic():
    agent = MAMLDDPG(DIM, SMALL, TASK, seed=6)
    pairs = _pairs(2)
    critics = _critics(agent, pairs)
    paper = float(task_meta_loss(agent, pairs, critics))
    params = dict(agent.actor.named_parameters())
    own = sum(float(_query_loss(agent, params, critics(i)[1], q.state))
              for i, (_, q) in enumerate(pairs))
    assert abs(own) > 0.1
    agent.maml = replace(TASK, unadapted_weight=2.0)
    assert float(task_meta_loss(agent, pairs, critics)) == pytest.approx(paper + 2.0 * own,
                                                                         rel=1e-5)


def test_first_order_meta_gradient_is_the_query_gradient_at_the_adapted_actor():
    """First order: d(query loss)/d(adapted) taken as the gradient of the initial actor."""
    agent = MAMLDDPG(DIM, SMALL, replace(TASK, first_order=True), seed=5)
    pairs = _pairs(1)
    critics = _critics(agent, pairs)
    agent.actor_opt.zero_grad()
    task_meta_loss(agent, pairs, critics).backward()
    got = [p.grad.clone() for p in agent.actor.parameters()]
    (s, q), (cs, cq) = pairs[0], critics(0)
    params = {k: v.detach().requires_grad_(True) for k, v in agent.actor.named_parameters()}
    adapted = adapt_params(agent, params, s.state, cs, TASK.inner_lr, 1, create_graph=False)
    adapted = {k: v.detach().requires_grad_(True) for k, v in adapted.items()}
    loss = _query_loss(agent, adapted, cq, q.state)
    want = torch.autograd.grad(loss, list(adapted.values()))
    # Plus the saturation term of the unadapted actor (zero here: inside the margin).
    for g, w in zip(got, want, strict=True):
        assert torch.allclose(g, w, atol=1e-6)


def _sample():
    g = torch.Generator().manual_seed(0)
    from tmaml_planner.learning.agents import Batch
    return Batch(torch.randn(64, DIM, generator=g), torch.rand(64, 1, generator=g) * 9 - 6,
                 torch.randn(64, 1, generator=g), torch.randn(64, DIM, generator=g),
                 torch.zeros(64, 1))


def test_the_bank_holds_the_latest_data_of_task_bank_tasks_and_round_trips():
    agent = MAMLDDPG(DIM, SMALL, TASK, seed=6)
    meta = TaskMetaIteration(agent, np.random.default_rng(0))
    for i in range(6):
        meta.learn([(f't{i % 5}', _data(i), _data(100 + i))], 3, _sample)
    assert list(meta.bank) == ['t2', 't3', 't4', 't0']        # t0 came back, t1 fell out
    assert torch.equal(meta.bank['t0'].support.state, _data(5).state)
    # Critics are fitted when a task comes in, from the shared critic as it is then: t0
    # came back in the last iteration (after its TD steps), t2 three iterations earlier.
    def fit(d):
        return fit_task_critic(agent, d, TASK.critic_fit_steps, TASK.critic_fit_lr)

    assert all(torch.equal(fit(_data(5))[k], v)
               for k, v in meta.bank['t0'].support_critic.items())
    assert all(torch.equal(fit(join(_data(5), _data(105)))[k], v)
               for k, v in meta.bank['t0'].query_critic.items())
    assert not all(torch.equal(fit(_data(2))[k], v)
                   for k, v in meta.bank['t2'].support_critic.items())
    assert agent.meta_updates == 6 * 3 and agent.updates == 18
    other = TaskMetaIteration(MAMLDDPG(DIM, SMALL, TASK, seed=6), np.random.default_rng(0))
    other.load_state_dict(meta.state_dict())
    assert list(other.bank) == list(meta.bank)
    for k in meta.bank:
        a, b = meta.bank[k], other.bank[k]
        for x, y in zip((*a.support, *a.query, *a.support_critic.values(),
                         *a.query_critic.values()),
                        (*b.support, *b.query, *b.support_critic.values(),
                         *b.query_critic.values()), strict=True):
            assert torch.equal(x, y)
    unmatched = MAMLDDPG(DIM, SMALL, replace(TASK, matched_updates=False), seed=6)
    TaskMetaIteration(unmatched, np.random.default_rng(0)).learn(
        [('a', _data(0), _data(1))], 5, _sample)
    assert unmatched.meta_updates == 1
    with pytest.raises(ValueError, match='task_critic'):
        TaskMetaIteration(MAMLDDPG(DIM, SMALL, MAMLConfig(), seed=0), np.random.default_rng(0))


TINY = {'episodes': 12, 'warmup_steps': 300, 'eval_every': 6, 'test_bank_size': 2,
        'checkpoint_every': 4, 'parallel_episodes': 2, 'replay_size': 20_000,
        'updates_per_step': 0.05, 'train_tasks': 6,
        'ddpg': {'hidden': [32, 32], 'batch_size': 32},
        'maml': {'tasks_per_meta_update': 2, 'task_states': 16, 'critic_fit_steps': 3}}


def _seeds(path):
    with path.open() as f:
        return [int(r['seed']) for r in csv.DictReader(f)]


@pytest.mark.parametrize('adaptation', ['task_critic', 'shared_critic'])
def test_online_task_training_uses_distinct_episodes_and_resumes(tmp_path, adaptation):
    cfg = config_from_dict({**TINY, 'algorithm': 't_maml_ddpg', 'seed': 1,
                            'maml': {**TINY['maml'], 'adaptation': adaptation}})
    ref = Trainer(cfg, tmp_path / 'ref', tensorboard=False)
    ref.train(progress=False)
    assert (ref.task_meta is not None) == (adaptation == 'task_critic')
    seeds = _seeds(tmp_path / 'ref' / 'progress.csv')
    assert len(set(seeds)) == len(seeds) == 12
    tasks = {t.seed: t for t in ref.tasks}
    for support, query in zip(seeds[::2], seeds[1::2], strict=True):
        # Support and query: two episodes of one training task, this seed's episodes.
        assert support // 100_000 == query // 100_000 and support // 100_000 in tasks
        assert support % 100_000 // TASK_EPISODES_PER_SEED == 1
    part = Trainer(cfg, tmp_path / 'run', tensorboard=False)
    part.train(progress=False, stop_after=6)        # a meta-iteration is 4 episodes
    resumed = Trainer(cfg, tmp_path / 'run', tensorboard=False)
    assert resumed.resumed and resumed.state.episodes == 8
    if adaptation == 'task_critic':
        assert len(resumed.task_meta.bank) == len(part.task_meta.bank) > 0
    resumed.train(progress=False)
    for a, b in zip(ref.agent.actor.parameters(), resumed.agent.actor.parameters(), strict=True):
        assert torch.equal(a, b)
    assert _seeds(tmp_path / 'run' / 'progress.csv') == seeds


def test_task_training_config_is_checked():
    with pytest.raises(ValueError, match='set train_tasks'):
        config_from_dict({'algorithm': 't_maml_ddpg', 'maml': {'adaptation': 'task_critic'}})
    with pytest.raises(ValueError, match='maml.adaptation must be one of'):
        MAMLConfig(adaptation='own_critic')
    with pytest.raises(ValueError, match='at most 10000'):
        config_from_dict({'train_tasks': 10, 'seed': 0, 'episodes': 20_000})
    # Seed 5 would reach the tasks' evaluation episodes (50,000 on).
    with pytest.raises(ValueError, match='evaluation episodes'):
        config_from_dict({'train_tasks': 10, 'seed': 5, 'episodes': 100})
    config_from_dict({'train_tasks': 10, 'seed': 4, 'episodes': 10_000})
    # The tasks set their own share of yielding drivers: a varied share would do nothing.
    with pytest.raises(ValueError, match='with train_tasks every episode is a task'):
        config_from_dict({'train_tasks': 10, 'yield_share': [0.0, 1.0]})
    with pytest.raises(ValueError, match='task_bank >= maml.tasks_per_meta_update'):
        MAMLConfig(adaptation='task_critic', task_bank=1, tasks_per_meta_update=2)


def test_second_order_script_measures_the_term_on_a_trained_bank(tmp_path, capsys):
    import json
    cfg = config_from_dict({**TINY, 'algorithm': 't_maml_ddpg',
                            'maml': {**TINY['maml'], 'adaptation': 'task_critic'}})
    Trainer(cfg, tmp_path, tensorboard=False).train(progress=False)
    module = load_script('maml_second_order', 'maml_second_order')
    module.main([str(tmp_path), '--batches', '3'])
    out = json.loads(capsys.readouterr().out)
    assert out['tasks_in_bank'] > 0
    for key in ('trained_rel_second_order', 'init_rel_second_order'):
        mean, lo, hi = out[key]
        assert 0 < lo <= mean <= hi < 10
    with pytest.raises(SystemExit, match='not a T-MAML-DDPG task-critic run'):
        shared = tmp_path / 'shared'
        Trainer(config_from_dict({**TINY, 'algorithm': 't_maml_ddpg'}), shared,
                tensorboard=False).train(progress=False)
        module.main([str(shared)])

"""Algorithm tests of DDPG, T-DDPG and T-MAML-DDPG: what must hold, checked directly."""

import copy
import dataclasses
from collections import deque
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from tmaml_planner.learning.agents import (
    ALGORITHMS,
    DDPG,
    DDPGBC,
    MAMLDDPG,
    Batch,
    DDPGConfig,
    Exploration,
    MAMLConfig,
    MetaIteration,
    ReplayBuffer,
    make_agent,
    polyak_update,
)
from tmaml_planner.learning.networks import Actor

DIM = 12
SMALL = DDPGConfig(hidden=(32, 32), batch_size=64, activation='silu')


def fixed_batch(n=64, seed=0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(torch.randn(n, DIM, generator=g), torch.rand(n, 1, generator=g) * 9 - 6,
                 torch.randn(n, 1, generator=g), torch.randn(n, DIM, generator=g),
                 (torch.rand(n, 1, generator=g) < 0.1).float())


def test_one_critic_update_lowers_td_error_on_a_fixed_batch():
    agent = DDPG(DIM, replace_lr(SMALL, 1e-3), seed=1)
    batch = fixed_batch()
    before = float(agent.critic_loss(batch))
    agent.update_critic(batch)
    after = float(agent.critic_loss(batch))
    assert after < before


def replace_lr(cfg, lr):
    from dataclasses import replace
    return replace(cfg, critic_lr=lr, actor_lr=lr)


def test_td_target_does_not_bootstrap_terminals():
    agent = DDPG(DIM, SMALL, seed=0)
    b = fixed_batch()
    b = b._replace(done=torch.ones_like(b.done))
    assert torch.equal(agent.td_target(b), b.reward)


def test_polyak_update_is_exact():
    src, dst = Actor(DIM, (8,)), Actor(DIM, (8,))
    before = [p.detach().clone() for p in dst.parameters()]
    polyak_update(dst, src, 0.25)
    for b, s, d in zip(before, src.parameters(), dst.parameters(), strict=True):
        assert torch.allclose(d, 0.25 * s + 0.75 * b, atol=0, rtol=1e-6)
    polyak_update(dst, src, 1.0)
    for s, d in zip(src.parameters(), dst.parameters(), strict=True):
        assert torch.equal(s, d)


def test_first_order_adaptation_equals_a_manual_sgd_step():
    agent = MAMLDDPG(DIM, SMALL, MAMLConfig(inner_lr=0.1, first_order=True), seed=2)
    support = torch.randn(32, DIM)
    adapted = agent.adapted_actor(support)
    manual = copy.deepcopy(agent.actor)
    q = agent.critic(support, manual(support))
    loss = -q.mean() / (q.abs().mean().detach() + 1e-6)
    manual.zero_grad()
    loss.backward()
    with torch.no_grad():
        for p in manual.parameters():
            p -= 0.1 * p.grad
    for (name, a), m in zip(adapted.state_dict().items(), manual.state_dict().values(),
                            strict=True):
        assert torch.allclose(a, m, atol=1e-6), name


def _tasks(n=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [(torch.randn(16, DIM, generator=g), torch.randn(16, DIM, generator=g))
            for _ in range(n)]


def test_meta_gradient_reaches_the_actor_and_never_the_critic():
    agent = MAMLDDPG(DIM, SMALL, MAMLConfig(inner_lr=0.5), seed=3)
    critic_before = copy.deepcopy(agent.critic.state_dict())
    agent.actor_opt.zero_grad()
    agent.meta_loss(_tasks()).backward()
    grads = [p.grad for p in agent.actor.parameters()]
    assert all(g is not None and torch.any(g != 0) for g in grads)
    assert all(p.grad is None for p in agent.critic.parameters())
    actor_before = copy.deepcopy(agent.actor.state_dict())
    agent.meta_update(_tasks())
    assert any(not torch.equal(actor_before[k], v) for k, v in agent.actor.state_dict().items())
    for k, v in agent.critic.state_dict().items():
        assert torch.equal(critic_before[k], v)


def test_second_order_term_changes_the_meta_gradient():
    def grads(first_order):
        agent = MAMLDDPG(DIM, SMALL, MAMLConfig(inner_lr=0.5, first_order=first_order), seed=4)
        agent.actor_opt.zero_grad()
        agent.meta_loss(_tasks()).backward()
        return torch.cat([p.grad.flatten() for p in agent.actor.parameters()])

    g2, g1 = grads(False), grads(True)
    rel = float((g2 - g1).norm() / g1.norm())
    assert rel > 1e-3


def test_replay_buffer_wraps_and_round_trips():
    rb = ReplayBuffer(DIM, 10, seed=0)
    for i in range(3):
        n = 4
        rb.add(np.full((n, DIM), i, np.float32), np.full(n, i), np.full(n, i),
               np.full((n, DIM), i, np.float32), np.zeros(n))
    assert rb.size == 10 and rb.pos == 2
    assert rb.state[0, 0] == 2 and rb.state[2, 0] == 0
    other = ReplayBuffer(DIM, 10, seed=5)
    other.load_state_dict(rb.state_dict())
    a, b = rb.sample(8), other.sample(8)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_exploration_noise_is_seeded_and_clipped():
    agent = DDPG(DIM, SMALL, seed=0)
    s = np.random.default_rng(0).normal(size=(50, DIM)).astype(np.float32)
    a = agent.act(s)
    assert np.array_equal(a, agent.act(s))       # acting itself draws nothing
    noise = Exploration.of(SMALL, dt=0.1)
    a1 = noise.noisy(a, np.arange(50), np.random.default_rng(7))
    a2 = Exploration.of(SMALL, dt=0.1).noisy(a, np.arange(50), np.random.default_rng(7))
    assert np.array_equal(a1, a2)
    assert a1.min() >= -6.0 and a1.max() <= 3.0
    assert not np.array_equal(a1, a)


@pytest.mark.parametrize('cls', [DDPG, MAMLDDPG, DDPGBC])
def test_state_dict_round_trip(cls):
    a = cls(DIM, SMALL, seed=0)
    a.update(fixed_batch())
    b = cls(DIM, SMALL, seed=9)
    b.load_state_dict(a.state_dict())
    x = torch.randn(5, DIM)
    assert torch.equal(a.actor(x), b.actor(x))
    assert b.updates == a.updates


def test_saturation_penalty_is_zero_inside_the_margin_and_unsticks_a_saturated_actor():
    agent = DDPG(DIM, SMALL, seed=0)
    margin = SMALL.saturation_margin
    inside = torch.linspace(-margin, margin, 9)[:, None]
    assert float(agent.saturation_loss(inside)) == 0.0
    z = torch.tensor([[margin + 1.0], [-margin - 2.0]])
    assert float(agent.saturation_loss(z)) == pytest.approx(
        SMALL.saturation_penalty * (1.0 + 4.0) / 2)
    # Drive the actor deep into saturation: the critic's gradient vanishes through tanh,
    # the penalty's does not, so an actor step moves the pre-tanh output back.
    states = fixed_batch().state
    with torch.no_grad():
        agent.actor.net[-1].bias.fill_(25.0)
    before = agent.actor.net(states).mean().item()
    critic_only = -agent.critic(states, agent.actor(states)).mean()
    grads = torch.autograd.grad(critic_only, agent.actor.net[-1].bias)
    assert abs(float(grads[0])) < 1e-12
    agent.update_actor(fixed_batch())
    assert agent.actor.net(states).mean().item() < before


def test_meta_loss_carries_the_saturation_term_of_the_unadapted_actor():
    agent = MAMLDDPG(DIM, SMALL, MAMLConfig(first_order=True), seed=0)
    tasks = [(fixed_batch(seed=1).state, fixed_batch(seed=2).state)]
    base = agent.meta_loss(tasks).item()
    with torch.no_grad():
        agent.actor.net[-1].bias.add_(30.0)
    # Saturated: the inner and query losses barely change, the penalty dominates.
    assert agent.meta_loss(tasks).item() > base + 100.0


def test_unadapted_weight_adds_the_deployed_actors_own_query_loss():
    """maml.unadapted_weight w: the meta-loss plus w times the unadapted actor's query loss."""
    tasks = _tasks()
    paper = MAMLDDPG(DIM, SMALL, MAMLConfig(inner_lr=0.5), seed=3)
    anchored = MAMLDDPG(DIM, SMALL, MAMLConfig(inner_lr=0.5, unadapted_weight=0.7), seed=3)
    anchored.actor = paper.actor           # one actor: both losses differentiate its params
    params = dict(paper.actor.named_parameters())
    own = sum(paper.inner_loss(params, q, paper._frozen_critic()) for _, q in tasks)
    assert abs(float(own)) > 0.1          # the term is not zero here
    assert float(anchored.meta_loss(tasks)) == pytest.approx(
        float(paper.meta_loss(tasks)) + 0.7 * float(own), rel=1e-6)
    # Its gradient reaches the actor: the meta-gradient moves by w times the own loss's.
    def grad(loss):
        return torch.cat([g.flatten() for g in torch.autograd.grad(
            loss, list(params.values()), retain_graph=True)])
    own_grad = grad(own)
    assert float(own_grad.norm()) > 1e-3
    shift = grad(anchored.meta_loss(tasks)) - grad(paper.meta_loss(tasks))
    assert torch.allclose(shift, 0.7 * own_grad, atol=1e-5)
    with pytest.raises(ValueError, match='unadapted_weight'):
        MAMLConfig(unadapted_weight=-1.0)


def test_td3_bc_actor_loss_takes_the_recorded_actions_from_the_batch():
    agent = DDPGBC(DIM, SMALL, seed=0, bc_alpha=2.5)
    batch = fixed_batch()
    pre = agent.actor.net(batch.state)
    action = torch.tanh(pre) * agent.actor.action_scale + agent.actor.action_bias
    q = agent.critic(batch.state, action)
    lam = 2.5 / (q.abs().mean().detach() + 1e-6)
    bc = (((action - batch.action) / agent.actor.action_scale) ** 2).mean()
    expected = -lam * q.mean() + bc + agent.saturation_loss(pre)
    assert torch.equal(agent.actor_loss(batch), expected)
    # The recorded actions count: other actions in the batch, another loss.
    moved = batch._replace(action=batch.action + 1.0)
    assert not torch.equal(agent.actor_loss(moved), expected)
    # DDPG's loss is the same expression without lambda and the BC term.
    plain = DDPG(DIM, SMALL, seed=0)
    assert torch.equal(plain.actor_loss(batch), -q.mean() + agent.saturation_loss(pre))
    with pytest.raises(ValueError, match='bc_alpha > 0'):
        DDPGBC(DIM, SMALL, bc_alpha=0.0)


# -- make_agent ----------------------------------------------------------------------------
@pytest.mark.parametrize(('algorithm', 'bc_alpha', 'cls'), [
    ('ddpg', 0.0, DDPG), ('t_ddpg', 0.0, DDPG), ('t_maml_ddpg', 0.0, MAMLDDPG),
    ('ddpg', 1.0, DDPGBC), ('t_ddpg', 1.0, DDPGBC)])
def test_make_agent_builds_each_algorithm_as_its_constructor_does(algorithm, bc_alpha, cls):
    maml = MAMLConfig(inner_lr=0.2)
    agent = make_agent(algorithm, DIM, ddpg=SMALL, maml=maml, seed=3, bc_alpha=bc_alpha)
    assert type(agent) is cls and agent.state_dim == DIM and agent.config == SMALL
    if cls is MAMLDDPG:
        assert isinstance(agent, MAMLDDPG) and agent.maml == maml
        direct: DDPG = MAMLDDPG(DIM, SMALL, maml, seed=3)
    elif cls is DDPGBC:
        assert isinstance(agent, DDPGBC) and agent.bc_alpha == bc_alpha
        direct = DDPGBC(DIM, SMALL, seed=3, bc_alpha=bc_alpha)
    else:
        direct = DDPG(DIM, SMALL, seed=3)
    for a, b in zip(agent.actor.parameters(), direct.actor.parameters(), strict=True):
        assert torch.equal(a, b)


def test_make_agent_refuses_an_unknown_algorithm_naming_the_known_ones():
    with pytest.raises(ValueError, match='ppo') as err:
        make_agent('ppo', DIM)
    assert all(name in str(err.value) for name in ALGORITHMS)
    with pytest.raises(ValueError, match='ddpg and t_ddpg only'):
        make_agent('t_maml_ddpg', DIM, bc_alpha=1.0)
    with pytest.raises(ValueError, match='>= 0'):
        make_agent('t_ddpg', DIM, bc_alpha=-1.0)


# -- the meta-iteration --------------------------------------------------------------------
def _filled_replay(seed=0) -> ReplayBuffer:
    rb = ReplayBuffer(DIM, 500, seed=seed)
    b = fixed_batch(n=200, seed=seed)
    rb.add(b.state.numpy(), b.action.numpy(), b.reward.numpy(), b.next_state.numpy(),
           b.done.numpy())
    return rb


def _maml_agent(**maml) -> MAMLDDPG:
    return MAMLDDPG(DIM, SMALL, MAMLConfig(inner_lr=0.1, task_states=16, **maml), seed=5)


def _same_networks(a: DDPG, b: DDPG) -> bool:
    return all(torch.equal(x, y) for net in ('actor', 'critic', 'actor_target', 'critic_target')
               for x, y in zip(getattr(a, net).state_dict().values(),
                               getattr(b, net).state_dict().values(), strict=True))


@pytest.mark.parametrize('matched', [True, False])
def test_meta_iteration_is_the_hand_written_schedule(matched):
    # The schedule written out: n TD steps of the critic (actor frozen), one meta-update on
    # the new tasks, then (matched) n - 1 on tasks drawn from the queue of recent tasks.
    tasks = [_tasks(2, seed=s) for s in range(3)]
    n_updates = [0, 3, 1, 4]           # the first iteration is still in the warm-up
    meta = MetaIteration(_maml_agent(matched_updates=matched), np.random.default_rng(1))
    replay = _filled_replay()
    for new, n in zip(tasks + [_tasks(2, seed=9)], n_updates, strict=True):
        losses = meta.learn(new, n, lambda: replay.sample(32))
        assert len(losses['critic_loss']) == n
        assert len(losses['meta_loss']) == (0 if n == 0 else n if matched else 1)

    agent, rng, queue = _maml_agent(matched_updates=matched), np.random.default_rng(1), deque(
        maxlen=4 * 2)
    replay = _filled_replay()
    for new, n in zip(tasks + [_tasks(2, seed=9)], n_updates, strict=True):
        if n == 0:
            continue
        for _ in range(n):
            agent.update(replay.sample(32), update_actor=False)
        agent.meta_update(new)
        queue.extend(new)
        for _ in range(n - 1 if matched else 0):
            pick = rng.choice(len(queue), size=min(2, len(queue)), replace=False)
            agent.meta_update([queue[int(i)] for i in pick])
    assert _same_networks(meta.agent, agent)
    assert meta.agent.meta_updates == agent.meta_updates == (8 if matched else 3)
    assert len(meta.queue) == len(queue) and all(
        torch.equal(a, b)
        for x, y in zip(meta.queue, queue, strict=True) for a, b in zip(x, y, strict=True))


def test_tasks_drawn_at_will_get_the_same_meta_iteration_on_the_agents_update_count():
    # From bags (tasks at will, a meta-iteration every `period` critic updates) and online
    # (tasks per iteration) are one schedule: learn_at_will is learn on fresh tasks, and
    # the rhythm follows agent.updates, so split calls equal one call.
    fresh = iter([t for s in range(10) for t in _tasks(2, seed=s)])
    period = 3
    at_will = MetaIteration(_maml_agent(matched_updates=False), np.random.default_rng(2))
    replay = _filled_replay()
    for updates in (2, 5, 4):              # 11 critic updates: meta-updates after 3, 6, 9
        at_will.learn_at_will(updates, lambda: replay.sample(32), lambda: next(fresh), period)
    assert at_will.agent.updates == 11 and at_will.agent.meta_updates == 3

    fresh = iter([t for s in range(10) for t in _tasks(2, seed=s)])
    per_iteration = MetaIteration(_maml_agent(matched_updates=False), np.random.default_rng(2))
    replay = _filled_replay()
    for _ in range(3):
        per_iteration.learn([next(fresh), next(fresh)], period, lambda: replay.sample(32))
    per_iteration.learn([], 2, lambda: replay.sample(32))
    assert _same_networks(at_will.agent, per_iteration.agent)
    assert at_will.critic_updates_per_iteration(50.0, 0.25) == round(2 * 2 * 50 * 0.25)
    matched = MetaIteration(_maml_agent(), np.random.default_rng(0))
    assert matched.critic_updates_per_iteration(50.0, 0.25) == 1


def test_draw_states_takes_task_states_rows_from_the_generator():
    meta = MetaIteration(_maml_agent(), np.random.default_rng(4))
    states = np.arange(40 * DIM, dtype=np.float32).reshape(40, DIM)
    drawn = meta.draw_states(states)
    idx = np.random.default_rng(4).integers(0, 40, size=16)
    assert torch.equal(drawn, torch.from_numpy(states[idx]))


def test_support_and_query_runs_each_query_with_the_actor_adapted_on_its_support():
    meta = MetaIteration(_maml_agent(), np.random.default_rng(3))
    calls = []

    def collect(seeds, actors):
        calls.append((list(seeds), actors))
        g = np.random.default_rng(len(calls))
        return [SimpleNamespace(states=g.normal(size=(30, DIM)).astype(np.float32))
                for _ in seeds]

    tasks, eps = meta.support_and_query([7, 8], collect)
    assert [seeds for seeds, _ in calls] == [[7, 8], [7, 8]] and calls[0][1] is None
    supports, queries, actors = eps[0::2], eps[1::2], calls[1][1]
    rng = np.random.default_rng(3)      # all supports are drawn before the queries run
    drawn = [ep.states[rng.integers(0, 30, size=16)] for ep in supports + queries]
    x = torch.from_numpy(supports[0].states)
    for i, (support, query) in enumerate(tasks):
        assert torch.equal(support, torch.from_numpy(drawn[i]))
        assert torch.equal(query, torch.from_numpy(drawn[2 + i]))
        assert torch.equal(actors[i](x), meta.agent.adapted_actor(support)(x))
        assert not torch.equal(actors[i](x), meta.agent.actor(x))


# ==== TD3's base ===========================================================================
TD3 = dataclasses.replace(SMALL, td3=True, policy_frequency=2)


def test_td3_leaves_actor_and_critic_initialisation_and_plain_ddpg_unchanged():
    plain, td3 = DDPG(DIM, SMALL, seed=5), DDPG(DIM, TD3, seed=5)
    assert plain.critic2 is None and 'critic2' not in plain.state_dict()
    assert td3.critic2 is not None and td3.critic2_target is not None
    for net in ('actor', 'critic'):
        for a, b in zip(getattr(plain, net).parameters(), getattr(td3, net).parameters(),
                        strict=True):
            assert torch.equal(a, b)
    # The second critic is another network, its target a copy of it.
    assert not torch.equal(next(td3.critic.parameters()), next(td3.critic2.parameters()))
    for a, b in zip(td3.critic2.parameters(), td3.critic2_target.parameters(), strict=True):
        assert torch.equal(a, b)


def test_td3_target_is_the_smaller_target_q_of_a_smoothed_target_action():
    agent = DDPG(DIM, TD3, seed=0)
    b = fixed_batch()
    gen_state = agent.noise_gen.get_state()
    y = agent.td_target(b)
    # By hand: the same noise draw, clipped, the action range, the minimum of both Qs.
    agent.noise_gen.set_state(gen_state)
    a = agent.actor_target(b.next_state)
    scale = agent.actor.action_scale
    noise = (torch.randn(a.shape, generator=agent.noise_gen) * 0.2 * scale).clamp(
        -0.5 * scale, 0.5 * scale)
    a = (a + noise).clamp(agent.actor.action_bias - scale, agent.actor.action_bias + scale)
    q = torch.min(agent.critic_target(b.next_state, a), agent.critic2_target(b.next_state, a))
    assert torch.allclose(y, b.reward + 0.99 * (1 - b.done) * q)
    assert not torch.allclose(y, DDPG(DIM, SMALL, seed=0).td_target(b))
    # The noise is clipped: a huge std still moves the action by at most the clip.
    wide = DDPG(DIM, dataclasses.replace(TD3, target_noise=100.0), seed=0)
    a0 = wide.actor_target(b.next_state).detach()
    moved = (wide.smoothed(a0) - a0).abs()
    assert float(moved.max()) <= 0.5 * scale + 1e-5 and float(moved.min()) > 0


def test_td3_updates_actor_and_targets_every_policy_frequency_critic_updates():
    agent = DDPG(DIM, TD3, seed=0)

    def snapshot():
        return [p.detach().clone() for net in ('actor', 'actor_target', 'critic_target',
                                                'critic2_target')
                for p in getattr(agent, net).parameters()]

    before = snapshot()
    c1 = next(agent.critic.parameters()).detach().clone()
    c2 = next(agent.critic2.parameters()).detach().clone()
    m = agent.update(fixed_batch(seed=1))
    assert 'actor_loss' not in m
    assert all(torch.equal(x, y) for x, y in zip(before, snapshot(), strict=True))
    # Both critics stepped on the first update.
    assert not torch.equal(c1, next(agent.critic.parameters()))
    assert not torch.equal(c2, next(agent.critic2.parameters()))
    m = agent.update(fixed_batch(seed=2))
    assert 'actor_loss' in m and agent.actor_updates == 1
    assert all(not torch.equal(x, y) for x, y in zip(before, snapshot(), strict=True))


def test_td3_state_round_trips_and_refuses_a_state_without_its_second_critic():
    a = DDPG(DIM, TD3, seed=0)
    for i in range(3):
        a.update(fixed_batch(seed=i))
    b = DDPG(DIM, TD3, seed=9)
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    for i in range(3, 6):
        ma, mb = a.update(fixed_batch(seed=i)), b.update(fixed_batch(seed=i))
        assert ma == mb      # the same second critic, Adams and target noise draws
    with pytest.raises(ValueError, match='no second critic.*ddpg.td3'):
        DDPG(DIM, TD3, seed=0).load_state_dict(DDPG(DIM, SMALL, seed=0).state_dict())


def test_td3_delays_t_maml_ddpgs_matched_meta_updates():
    agent = MAMLDDPG(DIM, TD3, MAMLConfig(task_states=8), seed=0)
    it = MetaIteration(agent, np.random.default_rng(0))
    assert [it.meta_updates_for(n) for n in (1, 2, 5, 8)] == [1, 1, 2, 4]
    assert it.critic_updates_per_iteration(50.0, 0.25) == 2
    plain = MetaIteration(MAMLDDPG(DIM, SMALL, seed=0), np.random.default_rng(0))
    assert [plain.meta_updates_for(n) for n in (1, 2, 5)] == [1, 2, 5]


# ==== Exploration: white or Ornstein-Uhlenbeck =============================================
def test_white_exploration_is_gaussian_noise_of_the_configured_std_clipped():
    agent = DDPG(DIM, SMALL, seed=0)
    s = np.random.default_rng(0).normal(size=(50, DIM)).astype(np.float32)
    noise = Exploration.of(SMALL, dt=0.1)
    assert noise.c == 0.0
    assert noise.std == pytest.approx((3.0 - -6.0) * SMALL.exploration_noise)
    mine = noise.noisy(agent.act(s), np.arange(50), np.random.default_rng(7))
    by_hand = np.clip(agent.act(s) + np.random.default_rng(7).normal(0.0, noise.std, size=50),
                      -6.0, 3.0)
    assert np.array_equal(mine, by_hand)


def test_ou_exploration_is_the_exact_ar1_per_episode_and_restarts_per_episode():
    std, tau, dt = 0.9, 2.0, 0.1
    noise, rng = Exploration(std, tau, dt), np.random.default_rng(3)
    c = np.exp(-dt / tau)
    e = np.random.default_rng(3)
    # Two episodes interleaved, then a third that starts later: each its own process.
    x = {0: None, 1: None, 2: None}
    for keys in ([0, 1], [0, 1], [1, 0, 2], [2]):
        got = noise.noise(keys, rng)
        draws = e.normal(0.0, std, size=len(keys))
        for j, k in enumerate(keys):
            x[k] = draws[j] if x[k] is None else c * x[k] + np.sqrt(1 - c * c) * draws[j]
            assert got[j] == pytest.approx(x[k], abs=1e-12)
    # Stationary std and the correlation of the process (long sample, one episode).
    long = Exploration(std, tau, dt)
    r = np.random.default_rng(0)
    xs = np.array([long.noise([0], r)[0] for _ in range(40_000)])
    assert xs.std() == pytest.approx(std, rel=0.05)
    lag = int(round(tau / dt))      # one correlation time: corr = 1/e
    assert np.corrcoef(xs[:-lag], xs[lag:])[0, 1] == pytest.approx(np.exp(-1), abs=0.05)
    # What the option buys: the speed change over 3 s grows from ~0.5 m/s to ~2 m/s.
    def speed_change(ex: Exploration) -> float:
        r, n = np.random.default_rng(1), 2000
        return float(np.std([ex_sum(ex, k, r) for k in range(n)]))

    def ex_sum(ex: Exploration, key: int, r: np.random.Generator) -> float:
        return sum(ex.noise([key], r)[0] * dt for _ in range(30))
    assert speed_change(Exploration(std, 0.0, dt)) == pytest.approx(0.49, rel=0.1)
    assert speed_change(Exploration(std, tau, dt)) == pytest.approx(2.16, rel=0.1)
    with pytest.raises(ValueError, match='correlation_s >= 0'):
        Exploration(std, -1.0, dt)


def test_exploration_actions_stay_in_the_range():
    noise = Exploration(50.0, 2.0, 0.1)
    a = noise.noisy(np.zeros(1000), np.arange(1000), np.random.default_rng(0))
    assert a.min() == -6.0 and a.max() == 3.0

"""Algorithm tests of DDPG, T-DDPG and T-MAML-DDPG: what must hold, checked directly."""

import copy

import numpy as np
import pytest
import torch

from tmaml_planner.learning.agents import (
    DDPG,
    MAMLDDPG,
    Batch,
    DDPGConfig,
    MAMLConfig,
    ReplayBuffer,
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
    a1 = agent.act(s, np.random.default_rng(7))
    a2 = agent.act(s, np.random.default_rng(7))
    assert np.array_equal(a1, a2)
    assert a1.min() >= -6.0 and a1.max() <= 3.0
    assert not np.array_equal(a1, agent.act(s))


@pytest.mark.parametrize('cls', [DDPG, MAMLDDPG])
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

"""scripts/pg_adaptation.py: the policy-gradient step it measures, and its table."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from script_loader import load_script

from intersection_sim.reward import ACTION_MAX, ACTION_MIN
from intersection_sim.tasks import make_task
from tmaml_planner.learning.agents import DDPGConfig, Exploration, make_agent
from tmaml_planner.learning.few_shot import run_task

script = load_script('pg_adaptation')


def test_the_log_density_is_the_ou_processs_gaussian_up_to_a_constant():
    c, std = 0.8, 0.6
    lengths = (5, 3)
    first = torch.zeros(sum(lengths), dtype=torch.bool)
    first[0] = first[lengths[0]] = True
    gen = torch.Generator().manual_seed(3)
    x1, x2 = torch.randn(8, generator=gen, dtype=torch.float64), \
        torch.randn(8, generator=gen, dtype=torch.float64)

    def exact(x: torch.Tensor) -> float:
        total, o = 0.0, 0
        for n in lengths:
            cov = torch.tensor([[std ** 2 * c ** abs(i - j) for j in range(n)]
                                for i in range(n)], dtype=torch.float64)
            mvn = torch.distributions.MultivariateNormal(torch.zeros(n, dtype=torch.float64),
                                                         covariance_matrix=cov)
            total += float(mvn.log_prob(x[o:o + n]))
            o += n
        return total

    got = float(script.log_density(x1, first, c, std).sum()
                - script.log_density(x2, first, c, std).sum())
    assert got == pytest.approx(exact(x1) - exact(x2), rel=1e-9)


def test_recorded_noise_draws_what_the_exploration_draws():
    base = Exploration(0.5, 1.0, 0.1)
    rec = script.RecordedNoise(Exploration(0.5, 1.0, 0.1))
    r1, r2 = np.random.default_rng(7), np.random.default_rng(7)
    keys = [0, 1, 2]
    want = [base.noise(keys[:3 - t // 2], r1) for t in range(4)]
    got = [rec.noise(keys[:3 - t // 2], r2) for t in range(4)]
    for w, g in zip(want, got, strict=True):
        np.testing.assert_array_equal(w, g)
    assert [len(rec.history[k]) for k in keys] == [4, 4, 2]
    assert rec.history[2] == [float(got[0][2]), float(got[1][2])]


def test_recorded_noise_is_the_proposal_minus_the_actor_before_clipping(gated_networks):
    agent, cfg = script.ga.load_adaptable(gated_networks)
    noise = script.RecordedNoise(Exploration.of(cfg.ddpg, 0.1))
    assert noise.c > 0     # the config's 1 s correlation
    eps = run_task(agent.actor, cfg, make_task('C', 0), range(2),
                   noise=(noise, np.random.default_rng(0)))
    for j, e in enumerate(eps):
        x = np.asarray(noise.history[j])
        assert len(x) == len(e.states)
        with torch.no_grad():
            mu = agent.actor(torch.as_tensor(e.states))[:, 0].numpy().astype(np.float64)
        np.testing.assert_allclose(np.asarray(e.actions).ravel(),
                                   np.clip(mu + x, ACTION_MIN, ACTION_MAX), atol=1e-5)


def _tiny_agent():
    agent = make_agent('ddpg', 6, ddpg=DDPGConfig(hidden=(8, 8)), seed=1)
    params = {k: p.detach().clone().requires_grad_(True)
              for k, p in agent.actor.named_parameters()}
    gen = torch.Generator().manual_seed(0)
    states = torch.randn(12, 6, generator=gen)
    return agent, params, states, gen


def test_with_white_noise_the_direction_is_reinforces_mean_of_a_x_over_var_grad_mu():
    agent, params, states, gen = _tiny_agent()
    std = 0.7
    x = std * torch.randn(12, generator=gen)
    adv = torch.randn(12, generator=gen)
    first = torch.zeros(12, dtype=torch.bool)
    first[0] = first[6] = True
    with torch.no_grad():
        mu0 = agent.actor(states)[:, 0]
    got = script.pg_direction(agent, params, states, mu0 + x, first, adv, 0.0, std)
    # d/dmu of -(a - mu)^2 / (2 std^2) is (a - mu) / std^2 = x / std^2.
    mu = torch.func.functional_call(agent.actor, params, (states,))[:, 0]
    want = torch.autograd.grad(torch.mean(adv * x / std ** 2 * mu), list(params.values()))
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w)


def test_the_step_moves_the_actions_by_the_asked_rms():
    agent, params, states, gen = _tiny_agent()
    direction = [torch.randn(p.shape, generator=gen) for p in params.values()]
    for delta in (0.05, 0.4):
        new = script.step_along(agent, params, direction, states, delta)
        with torch.no_grad():
            a = torch.func.functional_call(agent.actor, new, (states,))[:, 0]
            b = agent.actor(states)[:, 0]
        assert float(torch.sqrt(torch.mean((a - b) ** 2))) == pytest.approx(delta, rel=1e-3)
    with pytest.raises(ValueError, match='direction is zero'):
        script.step_along(agent, params, [torch.zeros_like(d) for d in direction], states, 0.1)


def test_returns_that_follow_the_noise_make_the_actor_accelerate(gated_networks):
    # Support episodes whose returns grow with the noise they were driven with: the step
    # must raise the actions (the advantage is the return minus the critic's value, so
    # the rewards are made large enough to dominate it).
    agent, cfg = script.ga.load_adaptable(gated_networks)
    noise = script.RecordedNoise(Exploration.of(cfg.ddpg, 0.1))
    eps = run_task(agent.actor, cfg, make_task('C', 0), range(4),
                   noise=(noise, np.random.default_rng(1)))
    xs = [np.asarray(noise.history[j]) for j in range(len(eps))]
    for e, x in zip(eps, xs, strict=True):
        e.rewards = (1e3 * x).astype(np.float32)
        e.terminals = np.ones_like(e.terminals)
    out = script.pg_actors(agent, cfg, eps, xs, noise, (0.1,))
    actor, shift = out[0.1]
    assert shift > 0.0
    with pytest.raises(ValueError, match='noise values for'):
        script.pg_actors(agent, cfg, eps, xs[:-1], noise, (0.1,))


def test_one_run_gives_every_actor_with_its_shift(gated_networks):
    rows = script.study_run(gated_networks, tasks=1, shots=2, eval_episodes=3)
    names = {r['policy'] for r in rows}
    assert names == {script.ga.UNADAPTED, script.ga.ALWAYS_GO,
                     *(script.variant(s, d) for s in ('C', 'control') for d in script.DELTAS)}
    assert all(r['scenarios'] == 3 for r in rows)
    by = {r['policy']: r for r in rows}
    assert by[script.ga.UNADAPTED]['mean_shift'] == 0.0
    assert by[script.variant('C', 0.4)]['mean_shift'] != 0.0


def test_the_table_counts_the_steps_that_accelerate():
    def run(shift_c: float, shift_ctrl: float) -> list[dict[str, object]]:
        rows = []
        for t in ('C/0', 'C/1'):
            for p, v, s in ((script.ga.UNADAPTED, 10.0, 0.0), (script.ga.ALWAYS_GO, 9.0, 0.0),
                            *((script.variant('C', d), 9.9, shift_c) for d in script.DELTAS),
                            *((script.variant('control', d), 9.95, shift_ctrl)
                              for d in script.DELTAS)):
                rows.append({'task': t, 'policy': p, 'mean_episode_time_s': v,
                             'pass_rate': 1.0, 'collision_rate': 0.0,
                             'support_timeouts': 0, 'mean_shift': s})
        return rows

    table = script.summarise({'X': [run(0.1, 0.2), run(-0.1, 0.0), run(0.2, 0.1)]})
    assert [r['delta'] for r in table] == list(script.DELTAS)
    r = table[0]
    assert r['shift_positive'] == [4, 6]
    assert r['mean_shift'][0] == pytest.approx(0.2 / 3)
    assert r['control_mean_shift'][0] == pytest.approx(0.1)
    assert r['time_saved_s'][0] == pytest.approx(0.1)
    assert r['saved_beyond_control_s'][0] == pytest.approx(0.05)
    assert 'PG step, 0.1 m/s^2 RMS' in script.markdown(
        {'tasks': 2, 'shots': 10, 'eval': 200, 'table': table, 'wall_time_s': 1.0})

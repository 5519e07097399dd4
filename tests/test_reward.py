"""Reward and outcome: array functions, and the same on consecutive snapshots."""

import math
from dataclasses import replace

import numpy as np
import pytest

from intersection_sim.engine import SimConfig
from intersection_sim.env import IntersectionEnv
from intersection_sim.geometry import box_corners, boxes_overlap
from intersection_sim.layout import ROUTE_STRAIGHT, get_layout
from intersection_sim.reward import (
    PRODUCT_DISCOUNTED_REWARD,
    PRODUCT_REWARD,
    REWARD_TERMS,
    REWARDS,
    EpisodeLimits,
    RewardConfig,
    collides,
    outcome_codes,
    outcome_of,
    reward,
    reward_term_arrays,
    reward_terms,
    total,
)
from intersection_sim.scenario import Driver, Task, VehicleSpec
from intersection_sim.state import Outcome, VehicleSnap

V_DES = 15.0 / 3.6


def rollout(env: IntersectionEnv, seed: int, policy, task: Task | None = None):
    """Return the snapshots, the rewards and the infos of one episode."""
    snaps = [env.reset(seed=seed, options={'task': task} if task else None)[0]]
    rewards, infos = [], []
    for t in range(400):
        snap, r, term, trunc, info = env.step(policy(t))
        snaps.append(snap)
        rewards.append(r)
        infos.append(info)
        if term or trunc:
            return snaps, rewards, infos
    raise AssertionError('episode did not end')


def collision_task() -> Task:
    """Build a task where a non-yielding straight driver meets an ego entering the zone."""
    zone = get_layout('A').conflicts[(0, ROUTE_STRAIGHT)]
    driver = Driver(desired_speed=10.0, speed_noise=0.0, headway=1.5, a_max=1.5, b_comf=2.0,
                    min_gap=2.0, yields=False, reaction_distance=30.0)
    veh = VehicleSpec(lane=0, route=ROUTE_STRAIGHT, path_s=zone.other_in - 12.3, speed=8.0,
                      length=4.6, width=1.9, driver=driver)
    return Task(layout='A', ego_s=zone.ego_in - 1.0, ego_speed=6.0, vehicles=(veh,))


@pytest.mark.parametrize('seed', [0, 1, 2, 3])
def test_reward_recomputed_from_successive_snapshots_is_exact(seed):
    env = IntersectionEnv()
    snaps, rewards, infos = rollout(env, seed, lambda t: 3.0 * math.sin(0.3 * t))
    limits = env.config.limits
    for prev, cur, r, info in zip(snaps, snaps[1:], rewards, infos, strict=False):
        outcome = outcome_of(cur, limits)
        assert outcome == info['outcome']
        assert reward_terms(prev, cur, outcome) == info['reward_terms']
        assert reward(prev, cur, outcome) == r
    assert sum(rewards) == pytest.approx(infos[-1]['metrics']['return'])


def test_collision_gives_minus_1000_terminal():
    snaps, rewards, infos = rollout(IntersectionEnv(), 0, lambda t: 1.0, collision_task())
    assert infos[-1]['outcome'] == Outcome.COLLISION
    terms = infos[-1]['reward_terms']
    assert terms['terminal'] == -1000.0
    assert rewards[-1] == terms['speed'] + terms['comfort'] - 1000.0
    assert all(i['reward_terms']['terminal'] == 0.0 for i in infos[:-1])
    assert -1100.0 < sum(rewards) < -1000.0


def test_timeout_gives_minus_200_terminal():
    cfg = SimConfig(limits=EpisodeLimits(max_steps=25))
    snaps, rewards, infos = rollout(IntersectionEnv(cfg), 3, lambda t: -6.0)
    assert len(rewards) == 25
    assert infos[-1]['outcome'] == Outcome.TIMEOUT
    assert infos[-1]['reward_terms']['terminal'] == -200.0
    assert outcome_of(snaps[-1]) == Outcome.RUNNING          # default limit: 300 steps
    assert outcome_of(replace(snaps[-1], step=300)) == Outcome.TIMEOUT


def test_pass_gives_zero_terminal():
    snaps, rewards, infos = rollout(IntersectionEnv(), 0, lambda t: 3.0)
    assert infos[-1]['outcome'] == Outcome.PASSED
    assert infos[-1]['reward_terms']['terminal'] == 0.0
    assert snaps[-1].ego.path_s >= get_layout(snaps[-1].layout).ego_goal_s


def _pair(v_prev: float, a_prev: float, v: float, a: float):
    snap = IntersectionEnv().reset(seed=0)[0]
    prev = replace(snap, ego=replace(snap.ego, speed=v_prev, acceleration=a_prev))
    cur = replace(snap, step=1, ego=replace(snap.ego, speed=v, acceleration=a))
    return prev, cur


def test_speed_term_is_zero_at_exactly_15_kmh_and_linear_around_it():
    assert RewardConfig().desired_speed == V_DES
    prev, cur = _pair(V_DES, 0.0, V_DES, 0.0)
    terms = reward_terms(prev, cur, Outcome.RUNNING)
    assert terms == {'speed': 0.0, 'comfort': 0.0, 'terminal': 0.0, 'time': 0.0,
                     'over_limit': 0.0}
    assert tuple(terms) == REWARD_TERMS
    for v, expected in ((0.0, -1.0), (2 * V_DES, -1.0), (0.5 * V_DES, -0.5)):
        assert reward_terms(*_pair(V_DES, 0.0, v, 0.0), Outcome.RUNNING)['speed'] == \
            pytest.approx(expected)


def test_comfort_term_scales_with_the_change_of_acceleration():
    terms = reward_terms(*_pair(V_DES, 3.0, V_DES, -6.0), Outcome.RUNNING)
    assert terms['comfort'] == pytest.approx(-0.1)
    assert reward_terms(*_pair(V_DES, 1.0, V_DES, 1.0), Outcome.RUNNING)['comfort'] == 0.0


def test_collision_check_sees_overlaps_beyond_half_the_lengths():
    # Two 4.5 x 1.8 m boxes yawed along their diagonal put their corners on the x axis:
    # they overlap 0.15 m although their centres are 4.7 m (> 4.5 m) apart.
    yaw = math.atan2(1.8, 4.5)
    ego = VehicleSnap(0, 0.0, 0.0, yaw, 0.0, 0.0, 4.5, 1.8, 0, 0, 0.0)
    for dx in (4.7, -4.7):
        other = replace(ego, id=1, x=dx)
        assert boxes_overlap(box_corners(0.0, 0.0, yaw, 4.5, 1.8),
                             box_corners(dx, 0.0, yaw, 4.5, 1.8))
        assert collides(ego, other)
        assert collides(other, ego)
    rotated = replace(ego, yaw=yaw + math.pi / 2)
    assert collides(rotated, replace(rotated, id=1, y=4.7))
    assert not collides(ego, replace(ego, id=1, x=4.9))


def test_outcome_codes_rank_collision_before_pass_before_timeout_per_scenario():
    collided = np.array([True, True, False, False, False])
    ego_s = np.array([100.0, 100.0, 100.0, 10.0, 10.0])
    steps = np.array([300, 5, 300, 300, 5])
    got = outcome_codes(collided, ego_s, np.full(5, 50.0), steps, 300)
    assert got.tolist() == [Outcome.COLLISION, Outcome.COLLISION, Outcome.PASSED,
                            Outcome.TIMEOUT, Outcome.RUNNING]


def test_reward_term_arrays_are_the_snapshot_terms_element_by_element():
    cfg = RewardConfig()
    v = np.array([0.0, V_DES, 2.0, 7.5])
    a, a_prev = np.array([3.0, 0.0, -6.0, 1.0]), np.array([-6.0, 0.0, 2.5, 1.0])
    outcome = np.array([Outcome.RUNNING, Outcome.PASSED, Outcome.COLLISION, Outcome.TIMEOUT])
    terms = reward_term_arrays(v, a, a_prev, outcome, cfg)
    assert terms['terminal'].tolist() == [0.0, cfg.passed, cfg.collision, cfg.timeout]
    totals = total(terms)
    for i in range(4):
        prev, cur = _pair(V_DES, float(a_prev[i]), float(v[i]), float(a[i]))
        single = reward_terms(prev, cur, int(outcome[i]), cfg)
        assert single == {k: float(t[i]) for k, t in terms.items()}
        assert reward(prev, cur, int(outcome[i]), cfg) == float(totals[i])


def test_product_reward_costs_time_and_speed_over_the_limit_and_makes_risk_not_pay():
    cfg = PRODUCT_REWARD
    slow = reward_terms(*_pair(2.0, 0.0, 2.0, 0.0), Outcome.RUNNING, cfg)
    assert slow == {'speed': 0.0, 'comfort': 0.0, 'terminal': 0.0, 'time': -0.1,
                    'over_limit': 0.0}
    fast = reward_terms(*_pair(12.0, 0.0, 12.0, 0.0), Outcome.RUNNING, cfg)
    assert fast['over_limit'] == pytest.approx(-(12.0 - 10.0) / 10.0)
    assert reward_terms(*_pair(10.0, 0.0, 10.0, 0.0), Outcome.RUNNING, cfg)['over_limit'] == 0
    assert reward_terms(*_pair(5.0, 3.0, 5.0, -6.0), Outcome.RUNNING, cfg)['comfort'] == \
        pytest.approx(-0.1)
    # The most a risk can buy is the whole time limit and the timeout penalty; a 0.5 %
    # collision risk costs more than that.
    limits = EpisodeLimits()
    most_time = limits.max_steps * cfg.time_cost - cfg.timeout
    assert 0.005 * -cfg.collision > most_time
    # In the simulator: the episode's return is its terms' sum, the time cost per step.
    env = IntersectionEnv(SimConfig(reward=cfg))
    env.reset(seed=4)
    _, r, *_, info = env.step(0.0)
    assert r == pytest.approx(sum(info['reward_terms'].values()))
    assert info['reward_terms']['time'] == -0.1 and info['reward_terms']['speed'] == 0.0


def test_reward_stakes_are_the_summed_series():
    """scripts/reward_stakes.py: closed forms against the series, and the break-even risk."""
    from script_loader import load_script
    st = load_script('reward_stakes', 'script_reward_stakes')
    g = 0.99
    assert st.discounted_sum(-0.1, 7, 30, g) == pytest.approx(
        sum(-0.1 * g ** i for i in range(7, 37)))
    assert st.discounted_sum(2.0, 0, 5, 1.0) == 10.0
    assert st.discounted_sum(2.0, 3, 0, g) == 0.0
    r = PRODUCT_REWARD
    s = st.stakes(r, g, pass_s=8.0, wait_s=3.0, collision_s=3.0)
    # By hand: going costs the time of 80 steps; waiting 30 more; a collision after 30.
    assert s['go'] == pytest.approx(sum(-0.1 * g ** i for i in range(80)))
    assert s['wait'] == pytest.approx(sum(-0.1 * g ** i for i in range(110)))
    assert s['never'] == pytest.approx(sum(-0.1 * g ** i for i in range(20_000)))
    # The collision is the reward of the 30th step: discounted by g ** 29.
    assert s['collision'] == pytest.approx(sum(-0.1 * g ** i for i in range(30))
                                           - 20_000 * g ** 29)
    for alt in ('wait', 'never'):
        p = s[f'breakeven_{alt}']
        assert 0 < p < 1
        assert (1 - p) * s['go'] + p * s['collision'] == pytest.approx(s[alt])
    # The paper's reward: standing costs its speed term (1 per step), driving nothing.
    paper = st.stakes(RewardConfig(), g, 8.0, 3.0, 3.0)
    assert paper['go'] == 0.0
    assert paper['wait'] == pytest.approx(-sum(g ** i for i in range(30)))
    assert paper['breakeven_wait'] > 100 * s['breakeven_wait']
    with pytest.raises(ValueError, match='gamma must be in'):
        st.stakes(PRODUCT_REWARD, 1.0, 8.0, 3.0, 3.0)
    # The figures the README quotes.
    assert (100 * paper['breakeven_wait'], 100 * s['breakeven_wait'],
            100 * s['breakeven_never']) == pytest.approx((3.48, 0.0078, 0.030), abs=5e-3)
    # The product reward sized on discounted returns: a 0.5 % risk still never pays, even
    # against never going; the risks its critic must resolve are over ten times larger.
    d = st.stakes(PRODUCT_DISCOUNTED_REWARD, g, 8.0, 3.0, 3.0)
    assert d['breakeven_never'] < 0.005
    assert d['breakeven_never'] > 10 * s['breakeven_never']
    assert d['breakeven_wait'] > 10 * s['breakeven_wait']
    assert (100 * d['breakeven_wait'], 100 * d['breakeven_never']) == pytest.approx(
        (0.104, 0.400), abs=5e-3)
    assert PRODUCT_DISCOUNTED_REWARD == replace(PRODUCT_REWARD, collision=-1500.0)
    assert REWARDS['product_discounted'] is PRODUCT_DISCOUNTED_REWARD

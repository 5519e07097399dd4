"""Simulator physics and rules with closed-form answers."""

import math
from dataclasses import replace

import numpy as np
import pytest

from intersection_sim.behavior import idm_acceleration, yield_trigger
from intersection_sim.engine import SimConfig
from intersection_sim.env import IntersectionEnv
from intersection_sim.layout import NAMED_LAYOUTS, ROUTE_STRAIGHT, get_layout
from intersection_sim.rules import (
    EXIT_MARGIN,
    advance_ego,
    collisions,
    ego_on_merged_path,
    integrate,
    min_time_to_collision,
    shares_ego_exit,
    time_to_collision,
)
from intersection_sim.scenario import Driver, Task, VehicleSpec
from intersection_sim.state import Outcome

DRIVER = Driver(desired_speed=10.0, speed_noise=0.0, headway=1.5, a_max=1.5, b_comf=2.0,
                min_gap=2.0, yields=True, reaction_distance=30.0)


def test_constant_speed_20_mps_for_2_s_is_40_m():
    s, v = np.array([0.0]), np.array([20.0])
    for _ in range(20):
        s, v = integrate(s, v, np.array([0.0]), 0.1)
    assert s[0] == pytest.approx(40.0)
    assert v[0] == pytest.approx(20.0)


def test_braking_stops_at_v_squared_over_2a():
    s, v = np.array([0.0]), np.array([10.0])
    for _ in range(50):
        s, v = integrate(s, v, np.array([-4.0]), 0.1)
    assert v[0] == 0.0
    assert s[0] == pytest.approx(10.0 ** 2 / (2 * 4.0))


def test_idm_free_road_and_equilibrium():
    one = np.array([1.0])
    a = idm_acceleration(np.array([0.0]), 10 * one, np.array([np.inf]), 0 * one, 1.5 * one,
                         2 * one, 2 * one, 1.5 * one)
    assert a[0] == pytest.approx(1.5)
    a = idm_acceleration(np.array([10.0]), 10 * one, np.array([np.inf]), 0 * one,
                         1.5 * one, 2 * one, 2 * one, 1.5 * one)
    assert a[0] == pytest.approx(0.0)


def test_idm_stops_behind_stopped_leader_at_minimum_gap():
    s, v = np.array([0.0]), np.array([10.0])
    leader_rear = 120.0
    one = np.array([1.0])
    for _ in range(3000):
        gap = np.array([leader_rear - s[0]])
        a = idm_acceleration(v, 10 * one, gap, v, 1.5 * one, 2 * one, 2 * one, 1.5 * one)
        s, v = integrate(s, v, a, 0.05)
    assert v[0] == pytest.approx(0.0, abs=1e-3)
    assert leader_rear - s[0] == pytest.approx(2.0, abs=0.05)   # the minimum gap s0


def test_yield_rule_triggers_only_when_most_of_the_ego_is_in_the_zone():
    kw = dict(ego_length=4.0, ego_in=50.0, ego_out=58.0, veh_front=np.array([150.0]),
              veh_in=np.array([157.0]), reaction_distance=np.array([20.0]), fraction=0.5)
    # ego front 1 m into the zone: a quarter of its body -> no yield
    assert not yield_trigger(ego_front=51.0, ego_rear=47.0, **kw)[0]
    # front 3 m in: three quarters -> yield
    assert yield_trigger(ego_front=53.0, ego_rear=49.0, **kw)[0]
    # ego cleared the zone -> no yield
    assert not yield_trigger(ego_front=63.0, ego_rear=59.0, **kw)[0]
    # vehicle beyond its reaction distance -> no yield
    far = dict(kw, veh_front=np.array([130.0]))
    assert not yield_trigger(ego_front=53.0, ego_rear=49.0, **far)[0]
    # vehicle already in the zone -> no yield
    inside = dict(kw, veh_front=np.array([158.0]))
    assert not yield_trigger(ego_front=53.0, ego_rear=49.0, **inside)[0]


def _straight_task(yields: bool, veh_dist: float, ego_dist: float) -> Task:
    lay = get_layout('A')
    zone = lay.conflicts[(0, ROUTE_STRAIGHT)]
    length = 4.6
    veh = VehicleSpec(lane=0, route=ROUTE_STRAIGHT, path_s=zone.other_in - veh_dist - length / 2,
                      speed=8.0, length=length, width=1.9,
                      driver=replace(DRIVER, yields=yields))
    return Task(layout='A', ego_s=zone.ego_in - ego_dist, ego_speed=6.0, vehicles=(veh,))


def _run(task: Task, accel: float, steps: int = 300):
    env = IntersectionEnv()
    env.reset(seed=0, options={'task': task})
    yielded = False
    info = {}
    for _ in range(steps):
        snap, _, term, trunc, info = env.step(accel)
        yielded |= any(o.yielding for o in snap.others)
        if term or trunc:
            break
    return info['outcome'], yielded


def test_yielding_driver_lets_a_committed_ego_pass():
    # ego 1 m before the zone at 6 m/s; the vehicle 10 m before it: the ego is inside first
    outcome, yielded = _run(_straight_task(True, 10.0, 1.0), accel=1.0)
    assert yielded
    assert outcome == Outcome.PASSED


def test_non_yielding_driver_hits_the_same_ego():
    outcome, yielded = _run(_straight_task(False, 10.0, 1.0), accel=1.0)
    assert not yielded
    assert outcome == Outcome.COLLISION


def test_waiting_ego_times_out():
    env = IntersectionEnv()
    env.reset(seed=3)
    info = {}
    for _ in range(400):
        _, _, term, trunc, info = env.step(-6.0)
        if term or trunc:
            break
    assert trunc and not term
    assert info['outcome'] == Outcome.TIMEOUT
    assert info['metrics']['steps'] == 300


def _rollout(seed: int, config: SimConfig | None = None):
    env = IntersectionEnv(config)
    snaps = [env.reset(seed=seed)[0]]
    rewards = []
    for t in range(400):
        snap, r, term, trunc, _ = env.step(math.sin(0.1 * t) * 2.0)
        snaps.append(snap)
        rewards.append(r)
        if term or trunc:
            break
    return snaps, rewards


def test_same_seed_same_episode_bit_for_bit():
    a, ra = _rollout(11)
    b, rb = _rollout(11)
    assert a == b           # dataclass equality compares every float exactly
    assert ra == rb
    c, _ = _rollout(12)
    assert a[0] != c[0]


@pytest.mark.parametrize('name', sorted(NAMED_LAYOUTS))
def test_every_layout_has_a_crossing_conflict_and_runs(name):
    lay = get_layout(name)
    assert any(z is not None for z in lay.conflicts.values())
    assert lay.ego_stop_line_s < lay.ego_exit_s < lay.ego_goal_s < lay.ego_path.length
    cfg = SimConfig(scenario=replace(SimConfig().scenario, layouts=(name,)))
    snaps, _ = _rollout(5, cfg)
    assert snaps[0].layout == name
    assert 3 <= len(snaps[0].others) <= 5


def test_step_rejects_non_finite_action_and_finished_episode():
    env = IntersectionEnv()
    env.reset(seed=1)
    with pytest.raises(ValueError, match='finite'):
        env.step(float('nan'))
    with pytest.raises(RuntimeError, match='reset'):
        IntersectionEnv().step(0.0)


def test_time_to_collision_head_on_and_the_slot_minimum():
    """Head-on at 10 + 5 m/s, 40 m apart, radius 0.5 (1.8 + 1.8) + 1 = 2.8 m: (40 - 2.8) / 15."""
    one = np.array([0.0])
    ttc = time_to_collision(one, one, np.array([10.0]), np.array([1.0]), one, 1.8,
                            np.array([[40.0, 1.0, 10.0]]), np.zeros((1, 3)),
                            np.array([[5.0, 0.0, 20.0]]), np.array([[-1.0, 1.0, 1.0]]),
                            np.zeros((1, 3)), np.full((1, 3), 1.8), 1.0)
    # the second is already within the disc; the third drives away faster than the ego
    assert ttc[0, 0] == pytest.approx((40.0 - 2.8) / 15.0)
    assert ttc[0, 1] == 0.0 and ttc[0, 2] == math.inf
    args = (one, one, np.array([10.0]), np.array([1.0]), one, 1.8,
            np.array([[40.0, 1.0, 10.0]]), np.zeros((1, 3)), np.array([[5.0, 0.0, 20.0]]),
            np.array([[-1.0, 1.0, 1.0]]), np.zeros((1, 3)), np.full((1, 3), 1.8))
    assert min_time_to_collision(*args, np.array([[True, False, True]]), 1.0)[0] == \
        pytest.approx((40.0 - 2.8) / 15.0)
    assert min_time_to_collision(*args, np.zeros((1, 3), bool), 1.0)[0] == math.inf


def test_collisions_per_slot_ignore_absent_vehicles():
    """Slot 0: a box 4 m ahead overlaps the 4.5 m ego; slot 1: 4.6 m ahead, apart."""
    x = np.array([[4.0, 0.0], [4.6, 0.0]])
    present = np.array([[True, False], [True, False]])     # the second vehicles sit on the ego
    zeros = np.zeros(2)
    got = collisions(zeros, zeros, zeros, 4.5, 1.8, x, np.zeros((2, 2)), np.zeros((2, 2)),
                     np.full((2, 2), 4.6), np.full((2, 2), 1.8), present)
    assert got.tolist() == [True, False]
    assert collisions(zeros, zeros, zeros, 4.5, 1.8, x, np.zeros((2, 2)), np.zeros((2, 2)),
                      np.full((2, 2), 4.6), np.full((2, 2), 1.8), np.ones((2, 2), bool)).all()


def test_advance_ego_is_the_substeps_of_integrate():
    s, v, a_cmd = np.array([5.0, 0.0]), np.array([2.0, 0.5]), np.array([1.25, -6.0])
    ss, vs, acc = advance_ego(s, v, a_cmd, 0.1, 2)
    es, ev = s, v
    for k in range(2):
        assert (ss[k] == es).all() and (vs[k] == ev).all()
        es, ev = integrate(es, ev, a_cmd, 0.05)
    assert (ss[2] == es).all() and (vs[2] == ev).all()
    assert acc.tolist() == ((ev - v) / 0.1).tolist()
    assert ev[1] == 0.0 and es[1] == pytest.approx(0.25 / 12.0)   # stops, never reverses


def test_merge_rule_in_closed_form():
    """A zone that runs to the ego's exit makes the merged ego a leader at a known place."""
    length = 40.0
    shares = shares_ego_exit(np.array([length - EXIT_MARGIN, length - 2.0, math.nan]), length)
    assert shares.tolist() == [True, False, False]          # NaN: no zone, no merge
    # Zone entry at 20 m on the ego path and at 30 m on the vehicle's path; the ego's
    # centre at 22 m (front at 24.25 m) stands at 32 m on the vehicle's path.
    merged, on_path = ego_on_merged_path(22.0, 24.25, shares, 20.0, 30.0)
    assert merged.tolist() == [True, False, False] and on_path == 32.0
    not_yet, _ = ego_on_merged_path(15.0, 17.25, shares, 20.0, 30.0)
    assert not not_yet.any()


def test_integrate_is_silent_on_subnormal_accelerations():
    """A tiny negative command (5e-324) overflows only in the unused branch: no warning."""
    import warnings

    from intersection_sim.rules import integrate

    with warnings.catch_warnings():
        warnings.simplefilter('error')
        s, v = integrate(np.array([1.0]), np.array([2.0]), np.array([-5e-324]), 0.05)
    assert np.isfinite(s).all() and v[0] == 2.0


@pytest.mark.parametrize('intrusion', [0.0, 1.5])
def test_a_yielding_driver_stops_before_the_zone_or_with_its_nose_inside_it(intrusion):
    """A yielding driver stops before the zone, or (late stopper) with its nose inside.

    The paper's driver stops margin + min gap before the zone; a late stopper (the stress
    bank's) stops with its nose ``yield_intrusion`` inside, whatever its min gap.
    """
    lay = get_layout('A')
    zone = lay.conflicts[(0, ROUTE_STRAIGHT)]
    cfg = SimConfig(yield_intrusion=intrusion)
    env = IntersectionEnv(cfg)
    env.reset(seed=0, options={'task': _straight_task(True, 10.0, 1.0)})
    for t in range(58):                 # in, then stopped inside the zone: the driver yields
        snap = env.step(1.0 if t < 8 else -6.0)[0]
    veh = snap.others[0]
    nose = veh.path_s + veh.length / 2 - zone.other_in
    assert veh.yielding and veh.speed < 0.1
    expected = intrusion if intrusion else -(cfg.yield_stop_margin + DRIVER.min_gap)
    assert nose == pytest.approx(expected, abs=0.1)


def test_yield_share_draws_each_tasks_share_of_yielding_drivers():
    from intersection_sim.scenario import ScenarioConfig, sample_task

    def shares(cfg: ScenarioConfig, n: int = 300) -> list[float]:
        rng = np.random.default_rng(0)
        tasks = [sample_task(rng, cfg) for _ in range(n)]
        return [np.mean([v.driver.yields for v in t.vehicles]) for t in tasks]

    assert max(shares(ScenarioConfig(yield_share=(0.0, 0.0)))) == 0.0
    assert min(shares(ScenarioConfig(yield_share=(1.0, 1.0)))) == 1.0
    varied, fixed = shares(ScenarioConfig(yield_share=(0.0, 1.0))), shares(ScenarioConfig())
    assert np.mean(varied) == pytest.approx(0.5, abs=0.07)
    assert np.mean(fixed) == pytest.approx(0.7, abs=0.07)
    # Tasks differ in their share much more than draws of one fixed share do.
    assert np.std(varied) > 1.3 * np.std(fixed)
    with pytest.raises(ValueError, match='yield_share'):
        ScenarioConfig(yield_share=(0.8, 0.2))

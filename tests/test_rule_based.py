"""Rule-based gap acceptance: safer than rushing, bounded output, stops for a conflict."""

import math
from dataclasses import replace

import numpy as np
import pytest

from intersection_sim.env import IntersectionEnv
from intersection_sim.layout import ROUTE_RIGHT, ROUTE_STRAIGHT, get_layout
from intersection_sim.reward import ACTION_MAX, ACTION_MIN
from intersection_sim.scenario import Driver, Task, VehicleSpec
from intersection_sim.state import Outcome
from tmaml_planner.rule_based import GapAcceptancePolicy

SEED_BANK = range(1000, 1040)
LENGTH = 4.6
EGO_HALF = 4.5 / 2
NON_YIELDING = Driver(desired_speed=8.0, speed_noise=0.0, headway=1.2, a_max=1.5, b_comf=2.0,
                      min_gap=2.0, yields=False, reaction_distance=30.0)


def run(env: IntersectionEnv, act, seed: int = 0, task: Task | None = None):
    """Run one episode; return the snapshots seen, the actions and the outcome."""
    snap, _ = env.reset(seed=seed, options={'task': task} if task else None)
    snaps, actions = [], []
    while True:
        a = act(snap)
        snaps.append(snap)
        actions.append(a)
        snap, _, term, trunc, info = env.step(a)
        if term or trunc:
            snaps.append(snap)
            return snaps, actions, info['outcome']


def test_gap_acceptance_collides_less_than_rushing_and_stays_in_range():
    env = IntersectionEnv()
    collisions = {'rule': 0, 'rush': 0}
    actions = []
    for seed in SEED_BANK:
        policy = GapAcceptancePolicy()
        _, acts, outcome = run(env, policy.act, seed)
        actions.extend(acts)
        collisions['rule'] += outcome == Outcome.COLLISION
        _, _, outcome = run(env, lambda s: 2.0, seed)
        collisions['rush'] += outcome == Outcome.COLLISION
    assert collisions['rush'] > 0                   # the bank does hold dangerous scenarios
    assert collisions['rule'] < collisions['rush']
    a = np.array(actions)
    assert np.isfinite(a).all()
    assert a.min() >= ACTION_MIN and a.max() <= ACTION_MAX
    assert a.min() < 0.0 < a.max()                  # it both brakes and accelerates


def test_output_is_clipped_on_extreme_states():
    snap = IntersectionEnv().reset(seed=1003)[0]
    zone = get_layout('A').conflicts[(0, ROUTE_STRAIGHT)]
    for speed in (0.0, 5.0, 20.0, 40.0):
        for front in (zone.ego_in - 30.0, zone.ego_in - 1.2, zone.ego_in + 1.0):
            ego = replace(snap.ego, speed=speed, path_s=front - EGO_HALF)
            a = GapAcceptancePolicy().act(replace(snap, ego=ego))
            assert math.isfinite(a) and ACTION_MIN <= a <= ACTION_MAX


def vehicle(route: int, dist_to_zone: float, speed: float = 8.0) -> VehicleSpec:
    """Place a non-yielding vehicle with its front ``dist_to_zone`` m before its zone."""
    zone = get_layout('A').conflicts[(0, route)]
    return VehicleSpec(lane=0, route=route, path_s=zone.other_in - dist_to_zone - LENGTH / 2,
                       speed=speed, length=LENGTH, width=1.9, driver=NON_YIELDING)


def test_stops_before_the_zone_when_a_non_yielding_vehicle_is_about_to_cross():
    zone = get_layout('A').conflicts[(0, ROUTE_STRAIGHT)]
    task = Task(layout='A', ego_s=34.0, ego_speed=4.0,
                vehicles=(vehicle(ROUTE_STRAIGHT, 15.0), vehicle(ROUTE_STRAIGHT, 34.6)))
    env = IntersectionEnv()
    _, _, rushed = run(env, lambda s: 2.0, task=task)
    assert rushed == Outcome.COLLISION              # going on would hit the oncoming car
    snaps, _, outcome = run(env, GapAcceptancePolicy().act, task=task)
    assert outcome == Outcome.PASSED

    def conflict_open(snap):
        return any(o.path_s - 0.5 * o.length < zone.other_out for o in snap.others)

    waiting = [s for s in snaps if conflict_open(s)]
    assert waiting, 'the oncoming vehicles never reached the zone'
    assert all(not o.yielding for s in snaps for o in s.others)
    for s in waiting:                               # never inside while they cross
        assert s.ego.path_s + EGO_HALF < zone.ego_in
    assert min(s.ego.speed for s in waiting) < 0.05  # came to a stop


def test_does_not_wait_inside_an_earlier_zone_for_a_later_one():
    # A right-turner (conflict zone further along the ego path) makes the crossing unsafe
    # while a straight-going car (the first zone) is still far: the ego must stop before
    # the first zone, not inside it, or the straight-going car hits it while it waits.
    straight = get_layout('A').conflicts[(0, ROUTE_STRAIGHT)]
    task = Task(layout='A', ego_s=30.0, ego_speed=4.0,
                vehicles=(vehicle(ROUTE_RIGHT, 60.0), vehicle(ROUTE_STRAIGHT, 110.0)))
    snaps, _, outcome = run(IntersectionEnv(), GapAcceptancePolicy().act, task=task)
    assert outcome == Outcome.PASSED
    for s in snaps:
        front, rear = s.ego.path_s + EGO_HALF, s.ego.path_s - EGO_HALF
        inside_straight_zone = front > straight.ego_in and rear < straight.ego_out
        assert not (inside_straight_zone and s.ego.speed < 0.5), (s.step, s.ego)


@pytest.mark.parametrize('seed', [1015, 1052])
def test_regression_seeds_of_waiting_inside_a_zone(seed):
    _, _, outcome = run(IntersectionEnv(), GapAcceptancePolicy().act, seed)
    assert outcome != Outcome.COLLISION

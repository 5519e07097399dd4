"""Reward and episode outcome: array functions, and the same rules on snapshots.

The engine calls :func:`outcome_codes`, :func:`reward_term_arrays` and :func:`total` for all
its scenarios at once; :func:`outcome_of`, :func:`reward_terms` and :func:`reward` call them
for one pair of snapshots, so a reward rebuilt from a bag is the simulator's, bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from intersection_sim.geometry import FloatArray
from intersection_sim.layout import get_layout
from intersection_sim.rules import collisions, min_time_to_collision
from intersection_sim.state import (
    Outcome,
    TrafficSnapshot,
    VehicleSnap,
)

ACTION_MIN = -6.0   # m/s^2
ACTION_MAX = 3.0    # m/s^2


@dataclass(frozen=True)
class RewardConfig:
    """Reward terms and weights (DESIGN.md section 3).

    Attributes:
        desired_speed: m/s, the paper's expected speed (15 km/h).
        w_speed: weight of the speed-tracking term ``-|v - v_des| / v_des``.
        w_comfort: weight of the comfort term ``-|a_t - a_{t-1}| / (a_max - a_min)``.
        collision: terminal reward on collision.
        timeout: terminal reward when the time limit is reached.
        passed: terminal reward on success.
        time_cost: reward ``-time_cost`` per decision step (0 in the paper's reward).
        speed_limit: m/s, the limit of the over-limit term.
        w_over_limit: weight of the over-limit term ``-max(v - limit, 0) / limit``.
    """

    desired_speed: float = 15.0 / 3.6
    w_speed: float = 1.0
    w_comfort: float = 0.1
    collision: float = -1000.0
    timeout: float = -200.0
    passed: float = 0.0
    time_cost: float = 0.0
    speed_limit: float = 10.0
    w_over_limit: float = 0.0


PRODUCT_REWARD = RewardConfig(w_speed=0.0, time_cost=0.1, w_over_limit=1.0,
                              collision=-20_000.0, timeout=-20.0)
"""The product's reward (issue 10): time, not a desired speed, under a speed limit.

* ``-0.1`` per 0.1 s step: 1 per second until the ego has passed; no speed-tracking term,
  so nothing punishes driving faster than the paper's 15 km/h;
* ``-max(v - 10 m/s, 0) / 10 m/s`` per step: the limit of the turn (36 km/h, the tuned
  rule's go speed and the safety gate's cap);
* the comfort term as in the paper;
* timeout ``-20`` (on top of the 30 s already paid), collision ``-20,000``. A risk only
  ever buys time: at most the 30 s limit and the timeout, 50 units, while a collision
  risk of 0.5 % costs 100. A 0.5 % risk never pays. These sums are undiscounted; discounted
  as the critic sees them (0.99 per step), going instead of timing out buys about 5 units
  against a collision of about 14,800, so any risk above about 0.03 % does not pay
  (``scripts/reward_stakes.py``).
"""

PRODUCT_DISCOUNTED_REWARD = RewardConfig(w_speed=0.0, time_cost=0.1, w_over_limit=1.0,
                                         collision=-1_500.0, timeout=-20.0)
"""The product's reward with its collision cost sized on discounted returns (issue 10).

The same terms as :data:`PRODUCT_REWARD`; the collision costs ``-1,500`` instead of
``-20,000``. Discounted as the critic sees them (0.99 per 0.1 s step), going now instead of
never going pays up to a collision risk of about 0.40 %, and instead of waiting 3 s up to
about 0.10 % (``scripts/reward_stakes.py``): a 0.5 % risk still never pays, while the
critic is asked to resolve risks ten times larger than under ``-20,000`` (0.03 %).
"""

REWARD_TERMS = ('speed', 'comfort', 'terminal', 'time', 'over_limit')
"""The names of the reward terms, in their order."""

REWARDS = {'paper': RewardConfig(), 'product': PRODUCT_REWARD,
           'product_discounted': PRODUCT_DISCOUNTED_REWARD}
"""The rewards by name (``TrainConfig.reward``)."""


@dataclass(frozen=True)
class EpisodeLimits:
    """Decision period and time limit.

    Attributes:
        dt: s, decision period.
        max_steps: decision steps before a timeout (30 s at 10 Hz).
    """

    dt: float = 0.1
    max_steps: int = 300


def clip_action(action: Any) -> Any:
    """Clip ego commands (floats or arrays) to ``[ACTION_MIN, ACTION_MAX]``."""
    return np.minimum(np.maximum(action, ACTION_MIN), ACTION_MAX)


def outcome_codes(collided: np.ndarray, ego_s: FloatArray, goal_s: FloatArray,
                  steps: np.ndarray, max_steps: int) -> np.ndarray:
    """Outcome per scenario: collision before pass before timeout, else running.

    Args:
        collided: whether the ego overlaps a vehicle (:func:`rules.collisions`).
        ego_s: m, the ego's arc length on its path.
        goal_s: m, the arc length past which the ego has passed.
        steps: decision steps taken.
        max_steps: the time limit in steps.

    Returns:
        :class:`~intersection_sim.state.Outcome` codes (int64), the broadcast shape of the
        arguments.
    """
    return np.where(collided, Outcome.COLLISION,
                    np.where(ego_s >= goal_s, Outcome.PASSED,
                             np.where(steps >= max_steps, Outcome.TIMEOUT,
                                      Outcome.RUNNING))).astype(np.int64)


def reward_term_arrays(ego_v: FloatArray, ego_a: FloatArray, prev_a: FloatArray,
                       outcome: np.ndarray,
                       cfg: RewardConfig = RewardConfig()) -> dict[str, FloatArray]:
    """Named, weighted reward terms of transitions, one entry per scenario.

    Args:
        ego_v: m/s, the ego's speed after the transition.
        ego_a: m/s^2, its acceleration after the transition.
        prev_a: m/s^2, its acceleration before.
        outcome: :class:`~intersection_sim.state.Outcome` codes after the transition.
        cfg: the weights.

    Returns:
        ``speed``, ``comfort``, ``terminal``, ``time`` and ``over_limit`` (already
        weighted); :func:`total` sums them. The last two are zero in the paper's reward.
    """
    speed = -cfg.w_speed * np.abs(ego_v - cfg.desired_speed) / cfg.desired_speed
    jerk_span = ACTION_MAX - ACTION_MIN
    comfort = -cfg.w_comfort * np.abs(ego_a - prev_a) / jerk_span
    terminal = np.where(outcome == Outcome.COLLISION, cfg.collision,
                        np.where(outcome == Outcome.TIMEOUT, cfg.timeout,
                                 np.where(outcome == Outcome.PASSED, cfg.passed, 0.0)))
    time = np.full(np.shape(ego_v), -cfg.time_cost)
    over = -cfg.w_over_limit * np.maximum(ego_v - cfg.speed_limit, 0.0) / cfg.speed_limit
    return {'speed': speed, 'comfort': comfort, 'terminal': terminal, 'time': time,
            'over_limit': over}


def total(terms: Mapping[str, Any]) -> Any:
    """Sum reward terms in their order, from 0.0 (floats or arrays)."""
    out: Any = 0.0
    for value in terms.values():
        out = out + value
    return out


# -- the same rules on snapshots (bags, planner-side checks) ----------------------------------
def _others(others: Sequence[VehicleSnap]) -> dict[str, FloatArray]:
    """Return vehicles as ``(1, N)`` arrays, with heading cosines and sines from ``math``."""
    cols = {name: np.array([[getattr(o, name) for o in others]], dtype=np.float64)
            for name in ('x', 'y', 'yaw', 'speed', 'length', 'width')}
    cols['cos'] = np.array([[math.cos(o.yaw) for o in others]], dtype=np.float64)
    cols['sin'] = np.array([[math.sin(o.yaw) for o in others]], dtype=np.float64)
    return cols


def _collided(ego: VehicleSnap, o: dict[str, FloatArray]) -> bool:
    present = np.ones(o['x'].shape, dtype=bool)
    return bool(collisions(np.array([ego.x]), np.array([ego.y]), np.array([ego.yaw]),
                           ego.length, ego.width, o['x'], o['y'], o['yaw'], o['length'],
                           o['width'], present)[0])


def collides(ego: VehicleSnap, other: VehicleSnap) -> bool:
    """Oriented bounding-box overlap of two vehicles (:func:`rules.collisions`)."""
    return _collided(ego, _others((other,)))


def min_ttc(snap: TrafficSnapshot, margin: float) -> float:
    """Smallest time to collision of the ego with a vehicle of ``snap`` (inf: none)."""
    o, ego = _others(snap.others), snap.ego
    return float(min_time_to_collision(
        np.array([ego.x]), np.array([ego.y]), np.array([ego.speed]),
        np.array([math.cos(ego.yaw)]), np.array([math.sin(ego.yaw)]), ego.width, o['x'],
        o['y'], o['speed'], o['cos'], o['sin'], o['width'],
        np.ones(o['x'].shape, dtype=bool), margin)[0])


def outcome_of(snap: TrafficSnapshot, limits: EpisodeLimits = EpisodeLimits()) -> Outcome:
    """Outcome of the episode at this snapshot (:func:`outcome_codes`)."""
    collided = _collided(snap.ego, _others(snap.others))
    goal = get_layout(snap.layout).ego_goal_s
    codes = outcome_codes(np.array([collided]), np.array([snap.ego.path_s]), np.array([goal]),
                          np.array([snap.step]), limits.max_steps)
    return Outcome(codes[0])


def reward_terms(prev: TrafficSnapshot, cur: TrafficSnapshot, outcome: int,
                 cfg: RewardConfig = RewardConfig()) -> dict[str, float]:
    """Named, weighted reward terms of the transition ``prev -> cur``.

    Returns:
        the named terms of :func:`reward_term_arrays`; their sum is the reward.
    """
    terms = reward_term_arrays(np.array([cur.ego.speed]), np.array([cur.ego.acceleration]),
                               np.array([prev.ego.acceleration]), np.array([outcome]), cfg)
    return {name: float(value[0]) for name, value in terms.items()}


def reward(prev: TrafficSnapshot, cur: TrafficSnapshot, outcome: int,
           cfg: RewardConfig = RewardConfig()) -> float:
    """Scalar reward of the transition ``prev -> cur``."""
    return float(total(reward_terms(prev, cur, outcome, cfg)))

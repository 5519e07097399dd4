"""Reward and episode outcome as pure functions of consecutive snapshots.

The same functions run in the simulator, in the online trainer and when transitions are
rebuilt from a bag, so a reward can always be recomputed from recorded states.
"""

from __future__ import annotations

from dataclasses import dataclass

from intersection_sim.geometry import bounding_reach, box_corners, boxes_overlap
from intersection_sim.layout import get_layout
from intersection_sim.state import Outcome, TrafficSnapshot, VehicleSnap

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
    """

    desired_speed: float = 15.0 / 3.6
    w_speed: float = 1.0
    w_comfort: float = 0.1
    collision: float = -1000.0
    timeout: float = -200.0
    passed: float = 0.0


@dataclass(frozen=True)
class EpisodeLimits:
    """Decision period and time limit.

    Attributes:
        dt: s, decision period.
        max_steps: decision steps before a timeout (30 s at 10 Hz).
    """

    dt: float = 0.1
    max_steps: int = 300


def collides(ego: VehicleSnap, other: VehicleSnap) -> bool:
    """Oriented bounding-box overlap of two vehicles."""
    reach = bounding_reach(ego.length, ego.width, other.length, other.width)
    if abs(ego.x - other.x) > reach or abs(ego.y - other.y) > reach:
        return False
    return boxes_overlap(box_corners(ego.x, ego.y, ego.yaw, ego.length, ego.width),
                         box_corners(other.x, other.y, other.yaw, other.length, other.width))


def outcome_of(snap: TrafficSnapshot, limits: EpisodeLimits = EpisodeLimits()) -> Outcome:
    """Outcome of the episode at this snapshot: collision before pass before timeout."""
    if any(collides(snap.ego, o) for o in snap.others):
        return Outcome.COLLISION
    if snap.ego.path_s >= get_layout(snap.layout).ego_goal_s:
        return Outcome.PASSED
    if snap.step >= limits.max_steps:
        return Outcome.TIMEOUT
    return Outcome.RUNNING


def reward_terms(prev: TrafficSnapshot, cur: TrafficSnapshot, outcome: int,
                 cfg: RewardConfig = RewardConfig()) -> dict[str, float]:
    """Named, weighted reward terms of the transition ``prev -> cur``.

    Returns:
        ``speed``, ``comfort`` and ``terminal`` (already weighted); their sum is the reward.
    """
    speed = -cfg.w_speed * abs(cur.ego.speed - cfg.desired_speed) / cfg.desired_speed
    jerk_span = ACTION_MAX - ACTION_MIN
    comfort = -cfg.w_comfort * abs(cur.ego.acceleration - prev.ego.acceleration) / jerk_span
    terminals: dict[int, float] = {Outcome.COLLISION: cfg.collision,
                                   Outcome.TIMEOUT: cfg.timeout, Outcome.PASSED: cfg.passed}
    terminal = terminals.get(outcome, 0.0)
    return {'speed': speed, 'comfort': comfort, 'terminal': terminal}


def reward(prev: TrafficSnapshot, cur: TrafficSnapshot, outcome: int,
           cfg: RewardConfig = RewardConfig()) -> float:
    """Scalar reward of the transition ``prev -> cur``."""
    return float(sum(reward_terms(prev, cur, outcome, cfg).values()))

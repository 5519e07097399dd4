"""The single-environment simulator with a Gymnasium-style ``reset`` / ``step`` API."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from intersection_sim.behavior import idm_acceleration, yield_trigger
from intersection_sim.layout import Layout, get_layout
from intersection_sim.reward import (
    ACTION_MAX,
    ACTION_MIN,
    EpisodeLimits,
    RewardConfig,
    outcome_of,
    reward_terms,
)
from intersection_sim.scenario import ScenarioConfig, Task, sample_task
from intersection_sim.state import EGO_ID, Outcome, TrafficSnapshot, VehicleSnap

EGO_LENGTH = 4.5   # m
EGO_WIDTH = 1.8    # m


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings.

    Attributes:
        scenario: the task distribution.
        limits: decision period and time limit.
        reward: reward weights.
        substeps: integration sub-steps per decision period.
        yield_fraction: share of the ego's length inside the conflict zone that makes a
            yielding driver brake (the paper's "most of the ego's body").
        yield_stop_margin: m, a yielding vehicle aims to stop this far before the zone.
        speed_noise_rate: 1/s, mean-reversion rate of drivers' desired-speed fluctuation.
        ttc_radius_margin: m, added to the half widths for the time-to-collision disc.
    """

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    limits: EpisodeLimits = field(default_factory=EpisodeLimits)
    reward: RewardConfig = field(default_factory=RewardConfig)
    substeps: int = 2
    yield_fraction: float = 0.5
    yield_stop_margin: float = 1.0
    speed_noise_rate: float = 0.5
    ttc_radius_margin: float = 1.0


def integrate(s: np.ndarray, v: np.ndarray, a: np.ndarray,
              h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact constant-acceleration step of length ``h`` that stops at zero speed."""
    v_end = v + a * h
    with np.errstate(divide='ignore', invalid='ignore'):
        t = np.where(v_end < 0.0, np.where(a < 0.0, -v / a, 0.0), h)
    return s + v * t + 0.5 * a * t * t, np.maximum(v_end, 0.0)


def time_to_collision(ego: VehicleSnap, other: VehicleSnap, margin: float) -> float:
    """Constant-velocity time until the centres come within ``(w1 + w2) / 2 + margin``.

    Returns ``inf`` when they do not, 0 when they already are.
    """
    radius = 0.5 * (ego.width + other.width) + margin
    px, py = other.x - ego.x, other.y - ego.y
    vx = other.speed * math.cos(other.yaw) - ego.speed * math.cos(ego.yaw)
    vy = other.speed * math.sin(other.yaw) - ego.speed * math.sin(ego.yaw)
    c = px * px + py * py - radius * radius
    if c <= 0.0:
        return 0.0
    a = vx * vx + vy * vy
    b = 2.0 * (px * vx + py * vy)
    disc = b * b - 4.0 * a * c
    if a < 1e-12 or b >= 0.0 or disc < 0.0:
        return math.inf
    return (-b - math.sqrt(disc)) / (2.0 * a)


class IntersectionEnv:
    """Unprotected left turn with random oncoming traffic.

    ``reset(seed=...)`` draws a task from one ``numpy.random.Generator`` seeded with
    ``seed``; the same generator then drives the desired-speed fluctuation, so the same
    seed and actions give the same episode bit for bit.
    """

    def __init__(self, config: SimConfig | None = None) -> None:
        """Create an environment; call ``reset`` before ``step``."""
        self.config = config or SimConfig()
        self._seed_source = np.random.default_rng()
        self._snap: TrafficSnapshot | None = None
        self._done = True
        self.episode_id = -1

    # -- episode set-up ------------------------------------------------------------------
    def reset(self, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[TrafficSnapshot, dict[str, Any]]:
        """Start an episode.

        Args:
            seed: seeds the episode's generator; ``None`` draws one.
            options: ``task`` (a :class:`Task` to run instead of sampling one),
                ``episode_id`` (int carried in the snapshots).

        Returns:
            the first snapshot and an info dict with ``seed`` and ``task``.
        """
        options = options or {}
        if seed is None:
            seed = int(self._seed_source.integers(2**63))
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        task = options.get('task')
        if task is None:
            task = sample_task(self.rng, self.config.scenario)
        self.task: Task = task
        self.episode_id = int(options.get('episode_id', self.episode_id + 1))
        self.layout: Layout = get_layout(task.layout)
        self._load_task(task)
        self.step_count = 0
        self._done = False
        self.metrics = {'return': 0.0, 'min_ttc': math.inf, 'max_abs_jerk': 0.0}
        self._snap = self._snapshot()
        self.metrics['min_ttc'] = self._min_ttc(self._snap)
        return self._snap, {'seed': self.seed, 'task': task}

    def _load_task(self, task: Task) -> None:
        lay = self.layout
        self.ego_s = float(task.ego_s)
        self.ego_v = float(task.ego_speed)
        self.ego_a = 0.0
        vs = task.vehicles
        n = len(vs)
        self.lane = np.array([v.lane for v in vs], dtype=np.int64)
        self.route = np.array([v.route for v in vs], dtype=np.int64)
        self.s = np.array([v.path_s for v in vs], dtype=np.float64)
        self.v = np.array([v.speed for v in vs], dtype=np.float64)
        self.a = np.zeros(n)
        self.length = np.array([v.length for v in vs], dtype=np.float64)
        self.width = np.array([v.width for v in vs], dtype=np.float64)
        d = [v.driver for v in vs]
        self.v_mean = np.array([x.desired_speed for x in d], dtype=np.float64)
        self.v_des = self.v_mean.copy()
        self.noise = np.array([x.speed_noise for x in d], dtype=np.float64)
        self.headway = np.array([x.headway for x in d], dtype=np.float64)
        self.a_max = np.array([x.a_max for x in d], dtype=np.float64)
        self.b_comf = np.array([x.b_comf for x in d], dtype=np.float64)
        self.min_gap = np.array([x.min_gap for x in d], dtype=np.float64)
        self.yields = np.array([x.yields for x in d], dtype=bool)
        self.reaction = np.array([x.reaction_distance for x in d], dtype=np.float64)
        self.paths = [lay.other_paths[(v.lane, v.route)] for v in vs]
        self.path_len = np.array([p.length for p in self.paths], dtype=np.float64)
        zones = [lay.conflicts[(v.lane, v.route)] for v in vs]
        nan = math.nan
        self.z_ego_in = np.array([z.ego_in if z else nan for z in zones])
        self.z_ego_out = np.array([z.ego_out if z else nan for z in zones])
        self.z_veh_in = np.array([z.other_in if z else nan for z in zones])
        self.yielding = np.zeros(n, dtype=bool)
        self.active = np.ones(n, dtype=bool)

    # -- dynamics ------------------------------------------------------------------------
    def _leader_gaps(self) -> tuple[np.ndarray, np.ndarray]:
        """Gap to and speed of each vehicle's leader on its lane (inf, 0 when free)."""
        n = len(self.s)
        gap = np.full(n, np.inf)
        lead_v = np.zeros(n)
        shared_until = self.layout.other_stop_line_s + 3.0
        for i in range(n):
            if not self.active[i]:
                continue
            for j in range(n):
                if j == i or not self.active[j] or self.lane[j] != self.lane[i]:
                    continue
                if self.s[j] <= self.s[i]:
                    continue
                same_path = self.route[j] == self.route[i]
                if not same_path and self.s[j] - 0.5 * self.length[j] > shared_until:
                    continue
                g = self.s[j] - self.s[i] - 0.5 * (self.length[i] + self.length[j])
                if g < gap[i]:
                    gap[i], lead_v[i] = g, self.v[j]
        # The ego is a leader once it has merged onto a vehicle's path (a right turner
        # entering the ego's exit lane follows it like any other car).
        ego_end = self.layout.ego_path.length - 0.5
        merged = (self.z_ego_out >= ego_end) & (self.ego_s + 0.5 * EGO_LENGTH > self.z_ego_in)
        ego_on_path = self.z_veh_in + (self.ego_s - self.z_ego_in)
        g_ego = ego_on_path - self.s - 0.5 * (self.length + EGO_LENGTH)
        follow = merged & self.active & (ego_on_path > self.s) & (g_ego < gap)
        gap = np.where(follow, g_ego, gap)
        lead_v = np.where(follow, self.ego_v, lead_v)
        return gap, lead_v

    def _others_acceleration(self) -> np.ndarray:
        cfg = self.config
        gap, lead_v = self._leader_gaps()
        front = self.s + 0.5 * self.length
        ego_front = self.ego_s + 0.5 * EGO_LENGTH
        ego_rear = self.ego_s - 0.5 * EGO_LENGTH
        trigger = np.zeros(len(self.s), dtype=bool)
        for zone_in in np.unique(self.z_ego_in[np.isfinite(self.z_ego_in)]):
            sel = self.z_ego_in == zone_in
            ego_out = float(self.z_ego_out[sel][0])
            trigger[sel] = yield_trigger(ego_front, ego_rear, EGO_LENGTH, float(zone_in),
                                         ego_out, front[sel], self.z_veh_in[sel],
                                         self.reaction[sel], cfg.yield_fraction)
        not_cleared = ego_rear < np.nan_to_num(self.z_ego_out, nan=-np.inf)
        self.yielding = ((self.yielding | (trigger & self.yields)) & not_cleared
                         & (front < np.nan_to_num(self.z_veh_in, nan=-np.inf)))
        yield_gap = self.z_veh_in - cfg.yield_stop_margin - front
        use_yield = self.yielding & (yield_gap < gap)
        gap = np.where(use_yield, yield_gap, gap)
        dv = np.where(use_yield, self.v, self.v - lead_v)
        return idm_acceleration(self.v, self.v_des, gap, dv, self.a_max, self.b_comf,
                                self.min_gap, self.headway)

    def step(self, action: float) -> tuple[TrafficSnapshot, float, bool, bool, dict[str, Any]]:
        """Advance one decision period with the ego's longitudinal acceleration ``action``.

        Args:
            action: m/s^2; clipped to [-6, 3]. Non-finite values raise ``ValueError``
                (the ROS node rejects them before they get here).

        Returns:
            snapshot, reward, terminated (collision or pass), truncated (timeout), info with
            ``outcome``, ``reward_terms`` and, at the end, ``metrics``.
        """
        if self._done or self._snap is None:
            raise RuntimeError('step() called on a finished episode; call reset() first')
        if not math.isfinite(action):
            raise ValueError(f'action must be a finite acceleration, got {action!r}')
        cfg = self.config
        a_cmd = min(max(float(action), ACTION_MIN), ACTION_MAX)
        dt = cfg.limits.dt
        h = dt / cfg.substeps
        v_start = self.ego_v
        for _ in range(cfg.substeps):
            acc = self._others_acceleration()
            self.a = acc
            s_new, v_new = integrate(self.s, self.v, acc, h)
            self.s = np.where(self.active, s_new, self.s)
            self.v = np.where(self.active, v_new, self.v)
            es, ev = integrate(np.array([self.ego_s]), np.array([self.ego_v]),
                               np.array([a_cmd]), h)
            self.ego_s, self.ego_v = float(es[0]), float(ev[0])
        self.ego_a = (self.ego_v - v_start) / dt
        # Desired speeds fluctuate (Ornstein-Uhlenbeck); one draw per vehicle per step.
        k = cfg.speed_noise_rate
        z = self.rng.standard_normal(len(self.s))
        self.v_des = (self.v_des + k * (self.v_mean - self.v_des) * dt
                      + self.noise * math.sqrt(2.0 * k * dt) * z)
        self.v_des = np.maximum(self.v_des, 1.0)
        self.active &= self.s + 0.5 * self.length < self.path_len
        self.step_count += 1
        prev = self._snap
        snap = self._snapshot()
        outcome = outcome_of(snap, cfg.limits)
        terms = reward_terms(prev, snap, outcome, cfg.reward)
        r = float(sum(terms.values()))
        self._snap = snap
        m = self.metrics
        m['return'] += r
        m['min_ttc'] = min(m['min_ttc'], self._min_ttc(snap))
        jerk = abs(snap.ego.acceleration - prev.ego.acceleration) / dt
        m['max_abs_jerk'] = max(m['max_abs_jerk'], jerk)
        terminated = outcome in (Outcome.PASSED, Outcome.COLLISION)
        truncated = outcome == Outcome.TIMEOUT
        self._done = terminated or truncated
        info: dict[str, Any] = {'outcome': outcome, 'reward_terms': terms}
        if self._done:
            info['metrics'] = dict(m, steps=self.step_count,
                                   duration=self.step_count * dt, outcome=outcome)
        return snap, r, terminated, truncated, info

    # -- observation ---------------------------------------------------------------------
    def _min_ttc(self, snap: TrafficSnapshot) -> float:
        margin = self.config.ttc_radius_margin
        return min((time_to_collision(snap.ego, o, margin) for o in snap.others),
                   default=math.inf)

    def _snapshot(self) -> TrafficSnapshot:
        lay = self.layout
        ex, ey, eyaw = lay.ego_path.pose(self.ego_s)
        ego = VehicleSnap(id=EGO_ID, x=float(ex), y=float(ey), yaw=float(eyaw),
                          speed=self.ego_v, acceleration=self.ego_a, length=EGO_LENGTH,
                          width=EGO_WIDTH, route=0, lane=0, path_s=self.ego_s)
        others = []
        for i in np.nonzero(self.active)[0]:
            x, y, yaw = self.paths[i].pose(self.s[i])
            others.append(VehicleSnap(
                id=int(i) + 1, x=float(x), y=float(y), yaw=float(yaw), speed=float(self.v[i]),
                acceleration=float(self.a[i]), length=float(self.length[i]),
                width=float(self.width[i]), route=int(self.route[i]), lane=int(self.lane[i]),
                path_s=float(self.s[i]), yielding=bool(self.yielding[i])))
        return TrafficSnapshot(step=self.step_count, episode_id=self.episode_id,
                               layout=lay.name, sim_time=self.step_count * self.config.limits.dt,
                               ego=ego, others=tuple(others))

    @property
    def snapshot(self) -> TrafficSnapshot:
        """The current snapshot."""
        if self._snap is None:
            raise RuntimeError('call reset() first')
        return self._snap

    @property
    def done(self) -> bool:
        """Whether the episode has ended."""
        return self._done

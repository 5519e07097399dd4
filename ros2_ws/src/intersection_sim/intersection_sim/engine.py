"""The simulator engine: many unprotected-left-turn scenarios stepped at once with numpy.

``BatchedIntersectionEnv`` holds ``num_envs`` slots. Slot ``b`` is reset on its own with
``reset(b, seed)``: the task comes from ``sample_task`` on a fresh
``np.random.default_rng(seed)``, and the same generator draws the slot's desired-speed
noise, so a seed and its actions give the same episode bit for bit, whatever the other
slots do. ``step(actions)`` advances every running slot at once. It is the only engine:
:class:`intersection_sim.env.IntersectionEnv` is a view of one slot, and every rule it
applies is an array function of :mod:`~intersection_sim.behavior` (IDM, yield trigger),
:mod:`~intersection_sim.rules` (integration, collision, time to collision) and
:mod:`~intersection_sim.reward` (outcome, reward terms), which the bag replay and the
reward rebuilt from bags call too.

State lives in arrays: shape ``(B,)`` for the ego and per-slot values, ``(B, N)`` for the
environmental vehicles, ``N = config.scenario.max_vehicles``; slots with fewer vehicles
are padded (``present`` and ``active`` False, benign values that never reach a result).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from intersection_sim.behavior import idm_acceleration, yield_trigger
from intersection_sim.geometry import FloatArray, Path
from intersection_sim.layout import Layout, get_layout
from intersection_sim.reward import (
    REWARD_TERMS,
    EpisodeLimits,
    RewardConfig,
    clip_action,
    outcome_codes,
    reward_term_arrays,
    total,
)
from intersection_sim.rules import (
    abs_jerk,
    advance_ego,
    collisions,
    ego_on_merged_path,
    integrate,
    min_time_to_collision,
    shares_ego_exit,
)
from intersection_sim.scenario import ScenarioConfig, Task, sample_task
from intersection_sim.state import (
    EGO_ID,
    Outcome,
    TrafficSnapshot,
    VehicleSnap,
)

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
        yield_intrusion: m; > 0: yielding drivers brake late and stop with their nose this
            far inside the conflict zone (a stress test, the gate's fourth stress bank);
            0: they stop ``yield_stop_margin`` before it, as the paper's.
        speed_noise_rate: 1/s, mean-reversion rate of drivers' desired-speed fluctuation.
        ttc_radius_margin: m, added to the half widths for the time-to-collision disc.
    """

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    limits: EpisodeLimits = field(default_factory=EpisodeLimits)
    reward: RewardConfig = field(default_factory=RewardConfig)
    substeps: int = 2
    yield_fraction: float = 0.5
    yield_stop_margin: float = 1.0
    yield_intrusion: float = 0.0
    speed_noise_rate: float = 0.5
    ttc_radius_margin: float = 1.0

    def with_period(self, dt: float) -> SimConfig:
        """Return these settings with decision period ``dt`` s (sim_node off 10 Hz).

        The time limit stays the same in seconds (``max_steps`` scales), and integration
        sub-steps stay at most :data:`MAX_SUBSTEP_S` long. Rewards are per step, so an
        episode's return is on another scale at another period.

        Raises:
            ValueError: ``dt`` outside :data:`PERIOD_RANGE`.
        """
        lo, hi = PERIOD_RANGE
        if not (lo <= dt <= hi):
            raise ValueError(f'decision period {dt:g} s is outside [{lo:g}, {hi:g}] s')
        limit_s = self.limits.max_steps * self.limits.dt
        substeps = max(self.substeps, math.ceil(dt / MAX_SUBSTEP_S - 1e-9))
        return replace(self, limits=EpisodeLimits(dt=dt, max_steps=round(limit_s / dt)),
                       substeps=substeps)


# Decision periods with_period accepts, s, and the longest integration sub-step it makes.
PERIOD_RANGE = (0.01, 1.0)
MAX_SUBSTEP_S = 0.05

# Per-vehicle arrays that stay fixed during an episode (gathered once per step).
_STATIC = ('present', 'lane', 'route', 'pid', 'length', 'width', 'v_mean', 'noise',
           'headway', 'a_max', 'b_comf', 'min_gap', 'yields', 'reaction', 'path_len',
           'z_ego_in', 'z_ego_out', 'z_trigger_out', 'z_veh_in', 'z_veh_out')
# Per-vehicle arrays that change, with the value padding slots hold.
_PAD = {'s': 0.0, 'v': 0.0, 'a': 0.0, 'v_des': 1.0, 'x': 0.0, 'y': 0.0, 'yaw': 0.0,
        'cos_yaw': 1.0, 'sin_yaw': 0.0, 'present': False, 'active': False, 'yielding': False,
        'lane': -1, 'route': -1, 'pid': -1, 'length': 1.0, 'width': 1.0, 'v_mean': 1.0,
        'noise': 0.0, 'headway': 1.0, 'a_max': 1.0, 'b_comf': 1.0, 'min_gap': 1.0,
        'yields': False, 'reaction': 0.0, 'path_len': 1.0, 'z_ego_in': math.nan,
        'z_ego_out': math.nan, 'z_trigger_out': math.nan, 'z_veh_in': math.nan,
        'z_veh_out': math.nan}


@dataclass(frozen=True)
class _PathTable:
    """A path with cos and sin of its per-vertex headings (computed with ``math``)."""

    path: Path
    cos: FloatArray
    sin: FloatArray

    @classmethod
    def of(cls, path: Path) -> _PathTable:
        return cls(path, np.array([math.cos(y) for y in path.yaw]),
                   np.array([math.sin(y) for y in path.yaw]))


@dataclass
class BatchedStep:
    """What one ``step`` returns; every array has shape ``(B,)``.

    Attributes:
        stepped: slots that were running and advanced this step (the others are
            untouched and report reward 0, not terminated, not truncated).
        reward: reward of the transition, :func:`reward.total` of the terms.
        terminated: collision or pass.
        truncated: timeout.
        outcome: outcome at the new state (``Outcome.RUNNING`` while going on).
        terms: ``speed``, ``comfort`` and ``terminal`` reward terms.
    """

    stepped: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    outcome: np.ndarray
    terms: dict[str, np.ndarray]


class BatchedIntersectionEnv:
    """``num_envs`` independent unprotected-left-turn scenarios stepped together.

    Public arrays (read them, do not write them): ``ego_s``, ``ego_v``, ``ego_a``,
    ``ego_x``, ``ego_y``, ``ego_yaw``, ``ego_cos``, ``ego_sin``, ``layout_index`` (into
    ``layout_names``), ``num_vehicles``, ``step_count``, ``episode_id``, ``running``,
    ``outcome``, ``episode_return``, ``min_ttc``, ``max_abs_jerk`` of shape ``(B,)``, and
    ``s``, ``v``, ``a``, ``x``, ``y``, ``yaw``, ``cos_yaw``, ``sin_yaw``, ``length``,
    ``width``, ``lane``, ``route``, ``active``, ``yielding``, ``z_ego_in``, ``z_veh_in``,
    ``z_veh_out`` (conflict zone on the ego path / the vehicle's path, NaN without one)
    of shape ``(B, N)``.
    """

    def __init__(self, num_envs: int, config: SimConfig | None = None) -> None:
        """Create ``num_envs`` slots; ``reset`` each before stepping it."""
        if num_envs < 1:
            raise ValueError(f'num_envs must be >= 1, got {num_envs}')
        self.config = config or SimConfig()
        self.num_envs = nb = int(num_envs)
        self.max_vehicles = int(self.config.scenario.max_vehicles)
        self._seed_source = np.random.default_rng()
        self._rngs: list[np.random.Generator | None] = [None] * nb
        self.seeds: list[int | None] = [None] * nb
        self.tasks: list[Task | None] = [None] * nb
        # Layouts, their paths and per-path heading tables, registered on first use.
        self.layout_names: list[str] = []
        self._layouts: list[Layout] = []
        self._ego_tables: list[_PathTable] = []
        self._paths: list[_PathTable] = []
        self._pid: dict[tuple[int, int, int], int] = {}
        for name in self.config.scenario.layouts:
            self._register_layout(name)
        i8 = np.int64
        # Per slot.
        self.ego_s = np.zeros(nb)
        self.ego_v = np.zeros(nb)
        self.ego_a = np.zeros(nb)
        self.ego_x = np.zeros(nb)
        self.ego_y = np.zeros(nb)
        self.ego_yaw = np.zeros(nb)
        self.ego_cos = np.ones(nb)
        self.ego_sin = np.zeros(nb)
        self.layout_index = np.full(nb, -1, dtype=i8)
        self.shared_until = np.zeros(nb)
        self.ego_path_len = np.zeros(nb)
        self.goal_s = np.zeros(nb)
        self.num_vehicles = np.zeros(nb, dtype=i8)
        self.step_count = np.zeros(nb, dtype=i8)
        self.episode_id = np.full(nb, -1, dtype=i8)
        self.running = np.zeros(nb, dtype=bool)
        self.outcome = np.full(nb, Outcome.RUNNING, dtype=i8)
        self.episode_return = np.zeros(nb)
        self.min_ttc = np.full(nb, math.inf)
        self.max_abs_jerk = np.zeros(nb)
        # Per vehicle (padding values from _PAD).
        pad = self._padded
        self.s = pad('s')
        self.v = pad('v')
        self.a = pad('a')
        self.v_des = pad('v_des')
        self.x = pad('x')
        self.y = pad('y')
        self.yaw = pad('yaw')
        self.cos_yaw = pad('cos_yaw')
        self.sin_yaw = pad('sin_yaw')
        self.present = pad('present')
        self.active = pad('active')
        self.yielding = pad('yielding')
        self.lane = pad('lane')
        self.route = pad('route')
        self.pid = pad('pid')
        self.length = pad('length')
        self.width = pad('width')
        self.v_mean = pad('v_mean')
        self.noise = pad('noise')
        self.headway = pad('headway')
        self.a_max = pad('a_max')
        self.b_comf = pad('b_comf')
        self.min_gap = pad('min_gap')
        self.yields = pad('yields')
        self.reaction = pad('reaction')
        self.path_len = pad('path_len')
        self.z_ego_in = pad('z_ego_in')
        self.z_ego_out = pad('z_ego_out')
        self.z_trigger_out = pad('z_trigger_out')
        self.z_veh_in = pad('z_veh_in')
        self.z_veh_out = pad('z_veh_out')

    def _padded(self, name: str) -> np.ndarray:
        value = _PAD[name]
        dtype = bool if isinstance(value, bool) else np.int64 if isinstance(value, int) \
            else np.float64
        return np.full((self.num_envs, self.max_vehicles), value, dtype=dtype)

    # -- layouts -------------------------------------------------------------------------
    def _register_layout(self, name: str) -> int:
        if name in self.layout_names:
            return self.layout_names.index(name)
        lay = get_layout(name)
        li = len(self._layouts)
        self.layout_names.append(name)
        self._layouts.append(lay)
        self._ego_tables.append(_PathTable.of(lay.ego_path))
        for (lane, route), path in lay.other_paths.items():
            self._pid[(li, lane, route)] = len(self._paths)
            self._paths.append(_PathTable.of(path))
        return li

    def layout(self, index: int) -> Layout:
        """Return the layout of slot ``index``."""
        return self._layouts[int(self.layout_index[index])]

    # -- episode set-up ------------------------------------------------------------------
    def reset(self, index: int, seed: int | None = None, *, task: Task | None = None,
              episode_id: int | None = None,
              scenario: ScenarioConfig | None = None) -> dict[str, Any]:
        """Start an episode in slot ``index``.

        Args:
            index: the slot.
            seed: seeds the slot's generator; ``None`` draws one.
            task: run this task instead of sampling one (the generator is still seeded).
            episode_id: id carried in the snapshots; default: the slot's previous id + 1.
            scenario: sample the task from this generator instead of the config's, with
                the slot's seeded generator as usual (a task family's episode,
                :class:`~intersection_sim.tasks.TrafficTask`).

        Returns:
            an info dict with ``seed`` and ``task``.
        """
        b = int(index)
        if not 0 <= b < self.num_envs:
            raise IndexError(f'slot {index} out of range for {self.num_envs} slots')
        if seed is None:
            seed = int(self._seed_source.integers(2**63))
        seed = int(seed)
        rng = np.random.default_rng(seed)
        if task is None:
            task = sample_task(rng, scenario or self.config.scenario)
        vs = task.vehicles
        n = len(vs)
        if n > self.max_vehicles:
            raise ValueError(f'task has {n} vehicles, more than max_vehicles='
                             f'{self.max_vehicles} of this batched env')
        li = self._register_layout(task.layout)
        lay = self._layouts[li]
        self._rngs[b], self.seeds[b], self.tasks[b] = rng, seed, task
        self.episode_id[b] = self.episode_id[b] + 1 if episode_id is None else int(episode_id)
        self.layout_index[b] = li
        self.shared_until[b] = lay.other_stop_line_s + 3.0
        self.ego_path_len[b] = lay.ego_path.length
        self.goal_s[b] = lay.ego_goal_s
        self.ego_s[b] = float(task.ego_s)
        self.ego_v[b] = float(task.ego_speed)
        self.ego_a[b] = 0.0
        for name, pad in _PAD.items():
            getattr(self, name)[b] = pad
        self.num_vehicles[b] = n
        if n:
            zones = [lay.conflicts[(v.lane, v.route)] for v in vs]
            d = [v.driver for v in vs]
            cols = {
                'lane': [v.lane for v in vs], 'route': [v.route for v in vs],
                'pid': [self._pid[(li, v.lane, v.route)] for v in vs],
                's': [v.path_s for v in vs], 'v': [v.speed for v in vs],
                'length': [v.length for v in vs], 'width': [v.width for v in vs],
                'v_mean': [x.desired_speed for x in d], 'v_des': [x.desired_speed for x in d],
                'noise': [x.speed_noise for x in d], 'headway': [x.headway for x in d],
                'a_max': [x.a_max for x in d], 'b_comf': [x.b_comf for x in d],
                'min_gap': [x.min_gap for x in d], 'yields': [x.yields for x in d],
                'reaction': [x.reaction_distance for x in d],
                'path_len': [self._paths[self._pid[(li, v.lane, v.route)]].path.length
                             for v in vs],
                'z_ego_in': [z.ego_in if z else math.nan for z in zones],
                'z_ego_out': [z.ego_out if z else math.nan for z in zones],
                'z_veh_in': [z.other_in if z else math.nan for z in zones],
                'z_veh_out': [z.other_out if z else math.nan for z in zones],
            }
            for name, values in cols.items():
                getattr(self, name)[b, :n] = values
            # Yielding triggers per distinct zone entry on the ego path, with the zone exit
            # of the first vehicle that has that entry.
            ego_in = self.z_ego_in[b, :n]
            for i in range(n):
                if math.isfinite(ego_in[i]):
                    first = int(np.flatnonzero(ego_in == ego_in[i])[0])
                    self.z_trigger_out[b, i] = self.z_ego_out[b, first]
            self.present[b, :n] = True
            self.active[b, :n] = True
        self.step_count[b] = 0
        self.running[b] = True
        self.outcome[b] = Outcome.RUNNING
        self.episode_return[b] = 0.0
        self.max_abs_jerk[b] = 0.0
        rows = np.array([b])
        self._update_poses(rows)
        self.min_ttc[b] = self._min_ttc(rows)[0]
        return {'seed': seed, 'task': task}

    # -- dynamics ------------------------------------------------------------------------
    @staticmethod
    def _step_constants(st: dict[str, np.ndarray], active: np.ndarray) -> None:
        """Add to ``st`` what stays fixed during the substeps of one step."""
        length, lane = st['length'], st['lane']
        # Pairs (i, j) that may be follower and leader: both active, same lane (i == j is
        # excluded by s_j > s_i).
        st['pair'] = (active[:, :, None] & active[:, None, :]
                      & (lane[:, :, None] == lane[:, None, :]))
        st['same_route'] = st['route'][:, :, None] == st['route'][:, None, :]
        st['half_sum'] = 0.5 * (length[:, :, None] + length[:, None, :])
        st['half_len'] = 0.5 * length
        st['ego_gap_off'] = 0.5 * (length + EGO_LENGTH)
        st['may_follow'] = shares_ego_exit(st['z_ego_out'], st['ego_path_len'][:, None]) & active
        st['rows'] = np.arange(len(active))[:, None]

    def _others_acceleration(self, st: dict[str, np.ndarray], ego_s: np.ndarray,
                             ego_v: np.ndarray, s: np.ndarray, v: np.ndarray,
                             v_des: np.ndarray,
                             yielding: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the IDM accelerations and the updated yield latch of the given slots."""
        cfg = self.config
        # Leader on the same lane: the nearest vehicle ahead (first smallest j on ties).
        s_i, s_j = s[:, :, None], s[:, None, :]
        rear_j = s - st['half_len']
        cand = st['pair'] & (s_j > s_i) & (
            st['same_route'] | ~(rear_j[:, None, :] > st['shared_until'][:, None, None]))
        g = np.where(cand, s_j - s_i - st['half_sum'], np.inf)
        gap = g.min(axis=2)
        lead_v = np.where(gap < np.inf, v[st['rows'], np.argmin(g, axis=2)], 0.0)
        # The ego is a leader once it has merged onto a vehicle's path.
        z_ego_in, z_veh_in = st['z_ego_in'], st['z_veh_in']
        ego_front = (ego_s + 0.5 * EGO_LENGTH)[:, None]
        ego_rear = (ego_s - 0.5 * EGO_LENGTH)[:, None]
        merged, ego_on_path = ego_on_merged_path(ego_s[:, None], ego_front, st['may_follow'],
                                                 z_ego_in, z_veh_in)
        g_ego = ego_on_path - s - st['ego_gap_off']
        follow = merged & (ego_on_path > s) & (g_ego < gap)
        gap = np.where(follow, g_ego, gap)
        lead_v = np.where(follow, ego_v[:, None], lead_v)
        # Yield rule and its latch.
        front = s + st['half_len']
        trigger = yield_trigger(ego_front, ego_rear, EGO_LENGTH, z_ego_in, st['z_trigger_out'],
                                front, z_veh_in, st['reaction'], cfg.yield_fraction)
        if cfg.yield_intrusion > 0:
            # Late stoppers: the nose comes to rest yield_intrusion inside the zone (IDM
            # stops min_gap short of its target, so the target lies that much further).
            stop_at = z_veh_in + cfg.yield_intrusion
            ahead = front < stop_at
            yield_target = stop_at + st['min_gap']
        else:
            ahead = front < z_veh_in
            yield_target = z_veh_in - cfg.yield_stop_margin
        yielding = (yielding | (trigger & st['yields'])) & (ego_rear < st['z_ego_out']) & ahead
        yield_gap = yield_target - front
        use_yield = yielding & (yield_gap < gap)
        gap = np.where(use_yield, yield_gap, gap)
        dv = np.where(use_yield, v, v - lead_v)
        acc = idm_acceleration(v, v_des, gap, dv, st['a_max'], st['b_comf'], st['min_gap'],
                               st['headway'])
        return acc, yielding

    def step(self, actions: np.ndarray) -> BatchedStep:
        """Advance every running slot one decision period.

        Args:
            actions: ``(B,)`` ego accelerations, m/s^2, clipped to [-6, 3]; entries of
                slots that are not running are ignored. Non-finite actions of running
                slots raise ``ValueError``.
        """
        nb = self.num_envs
        cfg = self.config
        acts = np.asarray(actions, dtype=np.float64)
        if acts.shape != (nb,):
            raise ValueError(f'actions must have shape ({nb},), got {acts.shape}')
        result = BatchedStep(stepped=self.running.copy(), reward=np.zeros(nb),
                             terminated=np.zeros(nb, dtype=bool),
                             truncated=np.zeros(nb, dtype=bool), outcome=self.outcome.copy(),
                             terms={k: np.zeros(nb) for k in REWARD_TERMS})
        rows = np.flatnonzero(self.running)
        if rows.size == 0:
            return result
        a_run = acts[rows]
        if not np.all(np.isfinite(a_run)):
            bad = rows[~np.isfinite(a_run)]
            raise ValueError(f'actions must be finite accelerations; slots {bad.tolist()} '
                             f'got {acts[bad].tolist()}')
        a_cmd = clip_action(a_run)
        sel: slice | np.ndarray = slice(None) if rows.size == nb else rows
        st = {name: getattr(self, name)[sel] for name in _STATIC}
        for name in ('shared_until', 'ego_path_len'):
            st[name] = getattr(self, name)[sel]
        s, v, v_des = self.s[sel], self.v[sel], self.v_des[sel]
        active, yielding = self.active[sel], self.yielding[sel]
        ego_s, ego_v = self.ego_s[sel], self.ego_v[sel]
        a_prev = self.ego_a[sel].copy()
        dt = cfg.limits.dt
        h = dt / cfg.substeps
        # The ego does not react to the others: its whole period first, then theirs.
        ego_ss, ego_vs, ego_a = advance_ego(ego_s, ego_v, a_cmd, dt, cfg.substeps)
        acc = self.a[sel]
        self._step_constants(st, active)
        for sub in range(cfg.substeps):
            acc, yielding = self._others_acceleration(st, ego_ss[sub], ego_vs[sub], s, v, v_des,
                                                      yielding)
            s_new, v_new = integrate(s, v, acc, h)
            s = np.where(active, s_new, s)
            v = np.where(active, v_new, v)
        ego_s, ego_v = ego_ss[-1], ego_vs[-1]
        # Desired speeds fluctuate (Ornstein-Uhlenbeck); one draw per vehicle per step,
        # from each slot's own generator.
        k = cfg.speed_noise_rate
        z = np.zeros_like(s)
        nveh = self.num_vehicles
        for j, b in enumerate(rows.tolist()):
            rng = self._rngs[b]
            assert rng is not None
            z[j, :nveh[b]] = rng.standard_normal(int(nveh[b]))
        v_des = (v_des + k * (st['v_mean'] - v_des) * dt
                 + st['noise'] * math.sqrt(2.0 * k * dt) * z)
        v_des = np.maximum(v_des, 1.0)
        active = active & (s + 0.5 * st['length'] < st['path_len'])
        # Write the state back, then observe.
        self.s[sel], self.v[sel], self.a[sel], self.v_des[sel] = s, v, acc, v_des
        self.active[sel], self.yielding[sel] = active, yielding
        self.ego_s[sel], self.ego_v[sel], self.ego_a[sel] = ego_s, ego_v, ego_a
        self.step_count[sel] += 1
        self._update_poses(rows)
        steps = self.step_count[sel]
        collided = self._collisions(rows)
        outcome = outcome_codes(collided, ego_s, self.goal_s[sel], steps, cfg.limits.max_steps)
        terms = reward_term_arrays(ego_v, ego_a, a_prev, outcome, cfg.reward)
        r = total(terms)
        self.episode_return[sel] += r
        self.min_ttc[sel] = np.minimum(self.min_ttc[sel], self._min_ttc(rows))
        jerk = abs_jerk(ego_a, a_prev, dt)
        self.max_abs_jerk[sel] = np.maximum(self.max_abs_jerk[sel], jerk)
        terminated = (outcome == Outcome.PASSED) | (outcome == Outcome.COLLISION)
        truncated = outcome == Outcome.TIMEOUT
        self.outcome[sel] = outcome
        self.running[sel] = ~(terminated | truncated)
        result.reward[rows] = r
        result.terminated[rows] = terminated
        result.truncated[rows] = truncated
        result.outcome[rows] = outcome
        for name, term in terms.items():
            result.terms[name][rows] = term
        return result

    # -- observation ---------------------------------------------------------------------
    def _update_poses(self, rows: np.ndarray) -> None:
        """Recompute positions and headings of the slots ``rows`` from the paths."""
        li = self.layout_index[rows]
        ego_s = self.ego_s[rows]
        layouts = set(li.tolist())
        for lay in layouts:
            m = li == lay if len(layouts) > 1 else slice(None)
            tab = self._ego_tables[lay]
            x, y, yaw, idx = tab.path.pose_index(ego_s[m])
            r = rows[m]
            self.ego_x[r], self.ego_y[r], self.ego_yaw[r] = x, y, yaw
            self.ego_cos[r], self.ego_sin[r] = tab.cos[idx], tab.sin[idx]
        # Active vehicles only (the others are never observed), grouped by path.
        r_idx, v_idx = np.nonzero(self.active[rows])
        r_idx = rows[r_idx]
        pid = self.pid[r_idx, v_idx]
        s = self.s[r_idx, v_idx]
        for p in set(pid.tolist()):
            m = pid == p
            tab = self._paths[p]
            x, y, yaw, idx = tab.path.pose_index(s[m])
            r, i = r_idx[m], v_idx[m]
            self.x[r, i], self.y[r, i], self.yaw[r, i] = x, y, yaw
            self.cos_yaw[r, i], self.sin_yaw[r, i] = tab.cos[idx], tab.sin[idx]

    def _collisions(self, rows: np.ndarray) -> np.ndarray:
        """Whether the ego overlaps any active vehicle, per slot in ``rows``."""
        return collisions(self.ego_x[rows], self.ego_y[rows], self.ego_yaw[rows], EGO_LENGTH,
                          EGO_WIDTH, self.x[rows], self.y[rows], self.yaw[rows],
                          self.length[rows], self.width[rows], self.active[rows])

    def _min_ttc(self, rows: np.ndarray) -> np.ndarray:
        """Smallest time to collision with any active vehicle, per slot (``inf``: none)."""
        return min_time_to_collision(
            self.ego_x[rows], self.ego_y[rows], self.ego_v[rows], self.ego_cos[rows],
            self.ego_sin[rows], EGO_WIDTH, self.x[rows], self.y[rows], self.v[rows],
            self.cos_yaw[rows], self.sin_yaw[rows], self.width[rows], self.active[rows],
            self.config.ttc_radius_margin)

    def snapshot(self, index: int) -> TrafficSnapshot:
        """Return the current snapshot of slot ``index``."""
        b = int(index)
        if self.layout_index[b] < 0:
            raise RuntimeError(f'slot {b}: call reset() first')
        ego = VehicleSnap(id=EGO_ID, x=float(self.ego_x[b]), y=float(self.ego_y[b]),
                          yaw=float(self.ego_yaw[b]), speed=float(self.ego_v[b]),
                          acceleration=float(self.ego_a[b]), length=EGO_LENGTH,
                          width=EGO_WIDTH, route=0, lane=0, path_s=float(self.ego_s[b]))
        others = tuple(
            VehicleSnap(id=i + 1, x=float(self.x[b, i]), y=float(self.y[b, i]),
                        yaw=float(self.yaw[b, i]), speed=float(self.v[b, i]),
                        acceleration=float(self.a[b, i]), length=float(self.length[b, i]),
                        width=float(self.width[b, i]), route=int(self.route[b, i]),
                        lane=int(self.lane[b, i]), path_s=float(self.s[b, i]),
                        yielding=bool(self.yielding[b, i]))
            for i in np.flatnonzero(self.active[b]).tolist())
        steps = int(self.step_count[b])
        return TrafficSnapshot(step=steps, episode_id=int(self.episode_id[b]),
                               layout=self.layout_names[int(self.layout_index[b])],
                               sim_time=steps * self.config.limits.dt, ego=ego, others=others)

    def episode_metrics(self, index: int) -> dict[str, Any]:
        """Return the metrics of slot ``index`` (the one-slot env's final ``info['metrics']``)."""
        b = int(index)
        steps = int(self.step_count[b])
        return {'return': float(self.episode_return[b]), 'min_ttc': float(self.min_ttc[b]),
                'max_abs_jerk': float(self.max_abs_jerk[b]), 'steps': steps,
                'duration': steps * self.config.limits.dt, 'outcome': int(self.outcome[b])}

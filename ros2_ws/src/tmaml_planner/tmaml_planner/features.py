"""The observation frame layout (one module owns it) and the k-frame buffer.

A frame is a fixed-size float32 vector computed from one TrafficSnapshot:

* ego block (``EGO_FEATURES``): progress along the path, speed, acceleration, distance
  from the ego's front to its nearest conflict zone still ahead, distance to the goal;
* ``MAX_SLOTS`` vehicle slots of ``SLOT_FEATURES`` each, padded with zeros (presence 0).

Slots are sorted by the vehicle's time to reach its conflict zone with the ego path
(distance of its front to the zone entry divided by ``max(speed, 0.5 m/s)``); vehicles
without a conflict, or already past it, come after, ordered by distance to the ego.
Every feature is divided by the fixed bound in ``BOUNDS`` and clipped to [-1, 1].
Change anything here and bump ``FRAME_LAYOUT_VERSION``: checkpoints record it.

A k-frame state stacks frames whose slots are each sorted on their own, so a slot may hold
another vehicle from one frame to the next. With ``stable_slots`` (:class:`FrameBuffer`, a
training option recorded in checkpoints) the newest frame's order holds for the whole
state: each older frame's slot ``j`` shows the vehicle of the newest frame's slot ``j``
(zeros if it was not seen then). The frames themselves do not change.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from intersection_sim.engine import EGO_LENGTH, BatchedIntersectionEnv
from intersection_sim.layout import Layout, get_layout
from intersection_sim.state import TrafficSnapshot, VehicleSnap

FRAME_LAYOUT_VERSION = 1
MAX_SLOTS = 5

EGO_FEATURES = ('ego_progress', 'ego_speed', 'ego_accel', 'ego_to_conflict', 'ego_to_goal')
SLOT_FEATURES = ('present', 'rel_x', 'rel_y', 'rel_vx', 'rel_vy', 'cos_yaw', 'sin_yaw',
                 'route_left', 'route_straight', 'route_right', 'has_conflict',
                 'veh_to_zone', 'ego_to_zone', 'speed', 'time_to_zone')
FRAME_SIZE = len(EGO_FEATURES) + MAX_SLOTS * len(SLOT_FEATURES)

# Normalisation bounds (physical units of each feature).
BOUNDS = {
    'distance': 50.0,   # m: positions, distances to zones
    'speed': 15.0,      # m/s
    'accel': 6.0,       # m/s^2
    'time': 10.0,       # s
    'path': 100.0,      # m: progress and distance to goal
}
_NO_CONFLICT_TIME = 1e3     # s, sort key offset for vehicles without a pending conflict


def _clip(x: float) -> float:
    return max(-1.0, min(1.0, x))


def _slot(snap: TrafficSnapshot, lay: Layout, o: VehicleSnap) -> tuple[float, list[float]]:
    ego = snap.ego
    b = BOUNDS
    zone = lay.conflicts.get((o.lane, o.route))
    front = o.path_s + 0.5 * o.length
    rear = o.path_s - 0.5 * o.length
    pending = zone is not None and rear < zone.other_out
    if zone is not None and pending:
        veh_to_zone = zone.other_in - front
        ego_to_zone = zone.ego_in - (ego.path_s + 0.5 * ego.length)
        ttz = max(veh_to_zone, 0.0) / max(o.speed, 0.5)
        key = ttz
    else:
        veh_to_zone = ego_to_zone = b['distance']
        ttz = b['time']
        key = _NO_CONFLICT_TIME + math.hypot(o.x - ego.x, o.y - ego.y)
    c, s = math.cos(o.yaw), math.sin(o.yaw)
    ec, es = math.cos(ego.yaw), math.sin(ego.yaw)
    feats = [
        1.0,
        _clip((o.x - ego.x) / b['distance']), _clip((o.y - ego.y) / b['distance']),
        _clip((o.speed * c - ego.speed * ec) / b['speed']),
        _clip((o.speed * s - ego.speed * es) / b['speed']),
        c, s,
        float(o.route == 0), float(o.route == 1), float(o.route == 2),
        float(pending),
        _clip(veh_to_zone / b['distance']), _clip(ego_to_zone / b['distance']),
        _clip(o.speed / b['speed']), _clip(ttz / b['time']),
    ]
    return key, feats


NO_VEHICLE = -1
"""The vehicle id of an empty slot (:func:`make_frame_ids`)."""


def make_frame(snap: TrafficSnapshot) -> np.ndarray:
    """Compute the observation frame of one snapshot (float32, ``FRAME_SIZE``)."""
    return make_frame_ids(snap)[0]


def make_frame_ids(snap: TrafficSnapshot) -> tuple[np.ndarray, np.ndarray]:
    """Compute the frame of one snapshot and the vehicle id in each of its slots.

    Returns:
        the frame (float32, ``FRAME_SIZE``) and ``MAX_SLOTS`` ids (int64,
        :data:`NO_VEHICLE` for an empty slot).
    """
    lay = get_layout(snap.layout)
    ego = snap.ego
    b = BOUNDS
    keyed = sorted(((*_slot(snap, lay, o), o.id) for o in snap.others), key=lambda kv: kv[0])
    slots = [(key, feats) for key, feats, _ in keyed]
    ids = np.full(MAX_SLOTS, NO_VEHICLE, dtype=np.int64)
    ids[:min(len(keyed), MAX_SLOTS)] = [vid for _, _, vid in keyed[:MAX_SLOTS]]
    ego_front = ego.path_s + 0.5 * ego.length
    ahead = [z.ego_in - ego_front for z in lay.conflicts.values()
             if z is not None and ego.path_s - 0.5 * ego.length < z.ego_out]
    to_conflict = min((d for d in ahead), default=b['distance'])
    frame = [
        _clip((ego.path_s - lay.ego_stop_line_s) / b['path']),
        _clip(ego.speed / b['speed']),
        _clip(ego.acceleration / b['accel']),
        _clip(to_conflict / b['distance']),
        _clip((lay.ego_goal_s - ego.path_s) / b['path']),
    ]
    for _, feats in slots[:MAX_SLOTS]:
        frame.extend(feats)
    frame.extend([0.0] * (FRAME_SIZE - len(frame)))
    return np.asarray(frame, dtype=np.float32), ids


def _clip_unit(x: np.ndarray) -> np.ndarray:
    """Clip to [-1, 1] elementwise, as ``_clip`` does (and faster than ``np.clip``)."""
    return np.minimum(np.maximum(x, -1.0), 1.0)


@lru_cache(maxsize=64)
def _layout_table(names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                   np.ndarray]:
    """Stop line, goal and conflict zones on the ego path of each layout, as arrays.

    Returns:
        ``stop (L,)``, ``goal (L,)``, ``zone_in (L, K)``, ``zone_out (L, K)``; missing
        zones have ``zone_out = -inf`` (never ahead).
    """
    lays = [get_layout(n) for n in names]
    zones = [[z for z in lay.conflicts.values() if z is not None] for lay in lays]
    k = max(1, max(len(z) for z in zones))
    zone_in = np.zeros((len(lays), k))
    zone_out = np.full((len(lays), k), -np.inf)
    for i, zs in enumerate(zones):
        zone_in[i, :len(zs)] = [z.ego_in for z in zs]
        zone_out[i, :len(zs)] = [z.ego_out for z in zs]
    stop = np.array([lay.ego_stop_line_s for lay in lays])
    goal = np.array([lay.ego_goal_s for lay in lays])
    return stop, goal, zone_in, zone_out


def make_frames(env: BatchedIntersectionEnv,
                indices: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
    """Compute the frames of slots ``indices`` (all by default) of a batched env at once.

    Row ``j`` equals ``make_frame(env.snapshot(indices[j]))``: the same features, slot
    order and clipping, computed from the env's arrays.

    Returns:
        float32 array ``(len(indices), FRAME_SIZE)``.
    """
    return make_frames_ids(env, indices)[0]


def make_frames_ids(env: BatchedIntersectionEnv,
                    indices: Sequence[int] | np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`make_frames` and the slots' vehicle ids, ``(len(indices), MAX_SLOTS)``.

    Row ``j`` equals ``make_frame_ids(env.snapshot(indices[j]))``.
    """
    rows = (np.arange(env.num_envs) if indices is None
            else np.asarray(indices, dtype=np.intp).reshape(-1))
    b = BOUNDS
    stop, goal, zone_in, zone_out = _layout_table(tuple(env.layout_names))
    li = env.layout_index[rows]
    ego_s, ego_v = env.ego_s[rows], env.ego_v[rows]
    ego_front = ego_s + 0.5 * EGO_LENGTH
    ahead = (ego_s - 0.5 * EGO_LENGTH)[:, None] < zone_out[li]
    to_conflict = np.where(ahead.any(axis=1),
                           np.where(ahead, zone_in[li] - ego_front[:, None], np.inf).min(axis=1),
                           b['distance'])
    ego = np.stack([(ego_s - stop[li]) / b['path'], ego_v / b['speed'],
                    env.ego_a[rows] / b['accel'], to_conflict / b['distance'],
                    (goal[li] - ego_s) / b['path']], axis=1)
    # Vehicle slots.
    active = env.active[rows]
    s, v, length = env.s[rows], env.v[rows], env.length[rows]
    veh_in, veh_out = env.z_veh_in[rows], env.z_veh_out[rows]
    pending = np.isfinite(veh_in) & (s - 0.5 * length < veh_out)
    veh_to_zone = np.where(pending, veh_in - (s + 0.5 * length), b['distance'])
    ego_to_zone = np.where(pending, env.z_ego_in[rows] - ego_front[:, None], b['distance'])
    ttz = np.where(pending, np.maximum(veh_to_zone, 0.0) / np.maximum(v, 0.5), b['time'])
    dx = env.x[rows] - env.ego_x[rows, None]
    dy = env.y[rows] - env.ego_y[rows, None]
    key = np.where(pending, ttz, _NO_CONFLICT_TIME + np.hypot(dx, dy))
    order = np.argsort(np.where(active, key, np.inf), axis=1, kind='stable')[:, :MAX_SLOTS]
    c, sn = env.cos_yaw[rows], env.sin_yaw[rows]
    ev = ego_v[:, None]
    route = env.route[rows]
    ones = np.ones_like(s)
    unit = _clip_unit(np.stack([
        ones, dx / b['distance'], dy / b['distance'],
        (v * c - ev * env.ego_cos[rows, None]) / b['speed'],
        (v * sn - ev * env.ego_sin[rows, None]) / b['speed'],
        c, sn, (route == 0) * ones, (route == 1) * ones, (route == 2) * ones, pending * ones,
        veh_to_zone / b['distance'], ego_to_zone / b['distance'], v / b['speed'],
        ttz / b['time']], axis=2))
    r = np.arange(len(rows))[:, None]
    slots = np.where(active[r, order][:, :, None], unit[r, order], 0.0).reshape(len(rows), -1)
    frames = np.zeros((len(rows), FRAME_SIZE), dtype=np.float32)
    frames[:, :len(EGO_FEATURES)] = _clip_unit(ego)
    frames[:, len(EGO_FEATURES):len(EGO_FEATURES) + slots.shape[1]] = slots
    # The snapshot's vehicle ids are the columns' index + 1 (the ego is 0).
    ids = np.full((len(rows), MAX_SLOTS), NO_VEHICLE, dtype=np.int64)
    ids[:, :order.shape[1]] = np.where(active[r, order], order + 1, NO_VEHICLE)
    return frames, ids


_EGO = len(EGO_FEATURES)
_SLOT = len(SLOT_FEATURES)


def restack(frame: np.ndarray, ids: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``frame`` with its slots laid out as ``order`` (vehicle ids; empty: zeros).

    Slot ``j`` of the result holds the vehicle ``order[j]`` of ``frame`` (its slot whose
    id that is), or zeros when ``order[j]`` is :data:`NO_VEHICLE` or not in ``frame``.
    """
    out = np.zeros_like(frame)
    out[:_EGO] = frame[:_EGO]
    where = {int(v): i for i, v in enumerate(ids) if v != NO_VEHICLE}
    for j, v in enumerate(order):
        i = where.get(int(v))
        if i is not None:
            out[_EGO + j * _SLOT:_EGO + (j + 1) * _SLOT] = frame[_EGO + i * _SLOT:
                                                                _EGO + (i + 1) * _SLOT]
    return out


class FrameBuffer:
    """The last ``k`` frames of one episode, oldest first.

    At episode start the buffer is padded by repeating the first frame, so a state is
    always ``k * FRAME_SIZE`` long. ``push`` with a different episode id starts afresh.
    With ``stable_slots`` the older frames are laid out in the newest frame's slot order
    (:func:`restack`; ``push`` then needs the slots' vehicle ids).
    """

    def __init__(self, k: int, stable_slots: bool = False) -> None:
        """Create an empty buffer of ``k >= 1`` frames."""
        if k < 1:
            raise ValueError(f'k must be >= 1, got {k}')
        self.k = k
        self.stable_slots = bool(stable_slots)
        self._frames: deque[np.ndarray] = deque(maxlen=k)
        self._ids: deque[np.ndarray] = deque(maxlen=k)
        self.episode_id: int | None = None

    def reset(self) -> None:
        """Forget every frame."""
        self._frames.clear()
        self._ids.clear()
        self.episode_id = None

    def push(self, frame: np.ndarray, episode_id: int,
             ids: np.ndarray | None = None) -> np.ndarray:
        """Add a frame (and its slots' vehicle ids) and return the stacked state.

        Returns:
            float32, ``k * FRAME_SIZE``.

        Raises:
            ValueError: a frame of the wrong shape, or no ``ids`` with ``stable_slots``.
        """
        if frame.shape != (FRAME_SIZE,):
            raise ValueError(f'frame has shape {frame.shape}, expected ({FRAME_SIZE},)')
        if self.stable_slots and (ids is None or np.shape(ids) != (MAX_SLOTS,)):
            raise ValueError(f'a stable-slot frame buffer needs the {MAX_SLOTS} slot vehicle '
                             f'ids of each frame (make_frame_ids), got {ids!r}')
        if episode_id != self.episode_id:
            self.reset()
            self.episode_id = episode_id
        pad = 1 if self._frames else self.k     # the first frame stands in for the older
        self._frames.extend([frame] * pad)
        if self.stable_slots:                   # only then are the ids read
            self._ids.extend([np.asarray(ids)] * pad)
        return self.state()

    def state(self) -> np.ndarray:
        """Return the stacked state of the frames held."""
        if not self._frames:
            raise RuntimeError('the frame buffer is empty')
        frames = list(self._frames)
        if self.stable_slots:
            order = self._ids[-1]
            frames = [restack(f, i, order) for f, i in zip(frames[:-1], list(self._ids)[:-1],
                                                           strict=True)] + [frames[-1]]
        return np.concatenate(frames).astype(np.float32, copy=False)

    def __len__(self) -> int:
        """Return the number of frames held (``k`` once anything was pushed)."""
        return len(self._frames)

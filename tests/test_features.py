"""Observation frame layout and the k-frame buffer."""

from dataclasses import replace

import numpy as np
import pytest

from intersection_sim.env import IntersectionEnv
from intersection_sim.layout import ROUTE_LEFT, ROUTE_RIGHT, ROUTE_STRAIGHT, get_layout
from intersection_sim.state import VehicleSnap
from tmaml_planner.features import (
    EGO_FEATURES,
    FRAME_SIZE,
    MAX_SLOTS,
    NO_VEHICLE,
    SLOT_FEATURES,
    FrameBuffer,
    make_frame,
    make_frame_ids,
)

N_EGO = len(EGO_FEATURES)
N_SLOT = len(SLOT_FEATURES)
SPEED = SLOT_FEATURES.index('speed')
PRESENT = SLOT_FEATURES.index('present')
HAS_CONFLICT = SLOT_FEATURES.index('has_conflict')


def slot(frame: np.ndarray, i: int) -> np.ndarray:
    return frame[N_EGO + i * N_SLOT:N_EGO + (i + 1) * N_SLOT]


def first_snapshot(seed: int = 4):
    return IntersectionEnv().reset(seed=seed)[0]


def vehicle(vid: int, route: int, path_s: float, speed: float, length: float = 4.6,
            lane: int = 0) -> VehicleSnap:
    """Place a vehicle on its real path of layout A (position and heading from the path)."""
    x, y, yaw = get_layout('A').other_paths[(lane, route)].pose(path_s)
    return VehicleSnap(id=vid, x=float(x), y=float(y), yaw=float(yaw), speed=speed,
                       acceleration=0.0, length=length, width=1.9, route=route, lane=lane,
                       path_s=path_s)


def test_frame_size_and_dtype():
    frame = make_frame(first_snapshot())
    assert FRAME_SIZE == N_EGO + MAX_SLOTS * N_SLOT == 80
    assert frame.shape == (FRAME_SIZE,)
    assert frame.dtype == np.float32


def test_every_value_is_within_unit_bounds_on_real_episodes():
    for seed in range(3):
        env = IntersectionEnv()
        snap, _ = env.reset(seed=seed)
        frames = [make_frame(snap)]
        for t in range(120):
            snap, _, term, trunc, _ = env.step(3.0 if t % 20 < 10 else -6.0)
            frames.append(make_frame(snap))
            if term or trunc:
                break
        allf = np.stack(frames)
        assert np.isfinite(allf).all()
        assert allf.min() >= -1.0 and allf.max() <= 1.0


def test_extreme_values_are_clipped():
    snap = first_snapshot()
    ego = replace(snap.ego, speed=90.0, acceleration=-40.0, path_s=-500.0)
    far = vehicle(1, ROUTE_STRAIGHT, 0.0, 80.0)       # 300 m before its stop line, very fast
    frame = make_frame(replace(snap, ego=ego, others=(far,)))
    assert frame.min() >= -1.0 and frame.max() <= 1.0
    assert frame[EGO_FEATURES.index('ego_speed')] == 1.0
    assert frame[EGO_FEATURES.index('ego_accel')] == -1.0
    assert slot(frame, 0)[SPEED] == 1.0


def test_padding_slots_are_zero_with_presence_zero():
    snap = first_snapshot()
    assert len(snap.others) >= 2
    frame = make_frame(replace(snap, others=snap.others[:2]))
    for i in range(2):
        assert slot(frame, i)[PRESENT] == 1.0
    for i in range(2, MAX_SLOTS):
        assert not slot(frame, i).any()
    empty = make_frame(replace(snap, others=()))
    assert not empty[N_EGO:].any()
    assert empty[:N_EGO].any()


def _sort_bank() -> list[VehicleSnap]:
    lay = get_layout('A')
    straight = lay.conflicts[(0, ROUTE_STRAIGHT)]
    right = lay.conflicts[(0, ROUTE_RIGHT)]
    assert lay.conflicts[(0, ROUTE_LEFT)] is None
    half = 4.6 / 2
    # time to the zone = distance of the front to the zone entry / speed
    a = vehicle(1, ROUTE_STRAIGHT, straight.other_in - 10.0 - half, 10.0)   # 1 s
    b = vehicle(2, ROUTE_RIGHT, right.other_in - 5.0 - half, 1.0)           # 5 s, but nearest
    c = vehicle(3, ROUTE_STRAIGHT, straight.other_in - 48.0 - half, 12.0)   # 4 s
    d = vehicle(4, ROUTE_STRAIGHT, straight.other_out + 15.0, 7.0)          # past its zone
    e = vehicle(5, ROUTE_LEFT, 100.0, 3.0)                                  # no conflict, far
    return [e, b, d, c, a]                    # expected slot order: a, c, b, d, e


def test_slots_are_sorted_by_time_to_conflict_zone_then_no_conflict_last():
    snap = first_snapshot()
    frame = make_frame(replace(snap, others=tuple(_sort_bank())))
    speeds = [round(float(slot(frame, i)[SPEED]) * 15.0, 3) for i in range(MAX_SLOTS)]
    assert speeds == [10.0, 12.0, 1.0, 7.0, 3.0]
    assert [slot(frame, i)[HAS_CONFLICT] for i in range(MAX_SLOTS)] == [1, 1, 1, 0, 0]


def test_only_the_first_five_by_the_sort_key_are_kept():
    snap = first_snapshot()
    lay = get_layout('A')
    urgent = vehicle(6, ROUTE_STRAIGHT, lay.conflicts[(0, ROUTE_STRAIGHT)].other_in - 4.3, 9.0)
    frame = make_frame(replace(snap, others=tuple(_sort_bank()) + (urgent,)))
    speeds = [round(float(slot(frame, i)[SPEED]) * 15.0, 3) for i in range(MAX_SLOTS)]
    assert speeds == [9.0, 10.0, 12.0, 1.0, 7.0]          # the far no-conflict one is dropped


def _frames(n: int) -> list[np.ndarray]:
    return [np.full(FRAME_SIZE, float(i), dtype=np.float32) for i in range(n)]


def test_buffer_pads_by_repeating_the_first_frame():
    buf = FrameBuffer(4)
    f = _frames(1)[0]
    state = buf.push(f, episode_id=0)
    assert state.shape == (4 * FRAME_SIZE,)
    assert state.dtype == np.float32
    np.testing.assert_array_equal(state, np.concatenate([f] * 4))
    assert len(buf) == 4


def test_buffer_keeps_the_last_k_frames_oldest_first():
    buf = FrameBuffer(4)
    f = _frames(6)
    states = [buf.push(x, episode_id=7) for x in f]
    np.testing.assert_array_equal(states[2], np.concatenate([f[0], f[0], f[1], f[2]]))
    np.testing.assert_array_equal(states[5], np.concatenate(f[2:6]))
    np.testing.assert_array_equal(buf.state(), states[5])


def test_buffer_resets_on_a_new_episode_id():
    buf = FrameBuffer(3)
    f = _frames(4)
    buf.push(f[0], episode_id=1)
    buf.push(f[1], episode_id=1)
    state = buf.push(f[3], episode_id=2)
    np.testing.assert_array_equal(state, np.concatenate([f[3]] * 3))
    assert buf.episode_id == 2


def test_buffer_rejects_a_wrong_frame_shape_and_keeps_its_frames():
    buf = FrameBuffer(2)
    f = _frames(1)[0]
    before = buf.push(f, episode_id=0)
    for bad in (np.zeros(FRAME_SIZE - 1, np.float32), np.zeros((1, FRAME_SIZE), np.float32),
                np.zeros(2 * FRAME_SIZE, np.float32)):
        with pytest.raises(ValueError, match='shape'):
            buf.push(bad, episode_id=0)
    np.testing.assert_array_equal(buf.state(), before)
    with pytest.raises(ValueError):
        FrameBuffer(0)
    with pytest.raises(RuntimeError):
        FrameBuffer(1).state()


# ==== Stable slots: a vehicle keeps its slot across the frames of a state ==================
def _swapping_episode(seed_range=range(0, 60)):
    """Snapshots of an episode in which two consecutive frames order their vehicles apart."""
    for seed in seed_range:
        env = IntersectionEnv()
        snaps = [env.reset(seed=seed)[0]]
        for _ in range(120):
            snap, _, term, trunc, _ = env.step(0.5)
            snaps.append(snap)
            if term or trunc:
                break
        ids = [make_frame_ids(s)[1] for s in snaps]
        for t in range(1, len(snaps)):
            shared = set(ids[t].tolist()) & set(ids[t - 1].tolist()) - {NO_VEHICLE}
            moved = [v for v in shared
                     if list(ids[t]).index(v) != list(ids[t - 1]).index(v)]
            if moved:
                return snaps, t, moved
    raise AssertionError('no episode swapped two vehicles: the test needs another seed range')


def test_make_frame_ids_names_each_slots_vehicle():
    snap = first_snapshot()
    frame, ids = make_frame_ids(snap)
    np.testing.assert_array_equal(frame, make_frame(snap))
    assert ids.shape == (MAX_SLOTS,) and ids.dtype == np.int64
    n = min(len(snap.others), MAX_SLOTS)
    assert set(ids[:n].tolist()) <= {o.id for o in snap.others}
    assert (ids[n:] == NO_VEHICLE).all()
    # Slot j's speed is its vehicle's.
    speeds = {o.id: o.speed for o in snap.others}
    for j in range(n):
        assert slot(frame, j)[SPEED] == pytest.approx(min(speeds[int(ids[j])] / 15.0, 1.0),
                                                      abs=1e-6)


def test_stable_slots_keep_each_vehicle_in_its_slot_across_the_frames():
    snaps, t, moved = _swapping_episode()
    (f0, i0), (f1, i1) = make_frame_ids(snaps[t - 1]), make_frame_ids(snaps[t])
    # Per frame (the paper's stacking): the older frame is as it is, a vehicle elsewhere.
    plain = FrameBuffer(2)
    plain.push(f0, 0)
    np.testing.assert_array_equal(plain.push(f1, 0), np.concatenate([f0, f1]))
    stable = FrameBuffer(2, stable_slots=True)
    stable.push(f0, 0, i0)
    state = stable.push(f1, 0, i1)
    older, newest = state[:FRAME_SIZE], state[FRAME_SIZE:]
    np.testing.assert_array_equal(newest, f1)
    np.testing.assert_array_equal(older[:N_EGO], f0[:N_EGO])
    for j, v in enumerate(i1.tolist()):
        if v in i0.tolist():        # the same vehicle, as the older frame saw it
            np.testing.assert_array_equal(slot(older, j), slot(f0, i0.tolist().index(v)))
        else:                       # not seen then (or an empty slot): zeros
            np.testing.assert_array_equal(slot(older, j), np.zeros(N_SLOT))
    j = i1.tolist().index(moved[0])
    assert not np.array_equal(slot(older, j), slot(f0, j))     # it did move
    # A stable buffer needs the ids.
    with pytest.raises(ValueError, match='slot vehicle ids'):
        FrameBuffer(2, stable_slots=True).push(f0, 0)

"""The engine's slots against its one-slot view, and make_frames against make_frame, per seed.

A slot of a multi-slot ``BatchedIntersectionEnv`` must run exactly (bit for bit) the episode
the one-slot ``IntersectionEnv`` runs for the same seed and actions, whatever the other slots
do and whenever they reset; frames of ``make_frames`` match ``make_frame`` within float32
rounding. ``test_engine_reference.py`` ties both to the single env before the engine merge.
"""

import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from intersection_sim.engine import EGO_LENGTH, EGO_WIDTH, BatchedIntersectionEnv, SimConfig
from intersection_sim.env import IntersectionEnv
from intersection_sim.reward import EpisodeLimits, collides
from intersection_sim.scenario import ScenarioConfig
from intersection_sim.state import Outcome, TrafficSnapshot, VehicleSnap
from tmaml_planner.features import (
    FRAME_SIZE,
    MAX_SLOTS,
    make_frame,
    make_frame_ids,
    make_frames,
    make_frames_ids,
)
from tmaml_planner.rollout import Episode, held_transitions, run_episodes
from tmaml_planner.rule_based import GapAcceptancePolicy

ROOT = Path(__file__).resolve().parents[1]
FRAME_TOL = 1e-6


# -- action sources: reproducible per (seed, step) -------------------------------------------
class Sine:
    """A fixed sinusoid per seed: mean, amplitude, frequency and phase drawn from the seed."""

    def __init__(self, seed: int) -> None:
        r = np.random.default_rng(seed + 12345)
        self.mean, self.amp = r.uniform(-0.5, 2.5), r.uniform(1.0, 5.0)
        self.freq, self.phase = r.uniform(0.05, 0.6), r.uniform(0.0, 2 * math.pi)

    def __call__(self, t: int) -> float:
        return self.mean + self.amp * math.sin(self.freq * t + self.phase)


class Random:
    """Uniform actions beyond the action range (clipping is exercised), seeded per seed."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed + 999)

    def __call__(self, t: int) -> float:
        return float(self.rng.uniform(-4.0, 7.0))


# -- comparisons -----------------------------------------------------------------------------
def assert_snapshot_equal(a: TrafficSnapshot, b: TrafficSnapshot) -> None:
    """Field by field, exactly (floats compared with ==)."""
    assert (a.step, a.episode_id, a.layout, a.sim_time) == (b.step, b.episode_id, b.layout,
                                                            b.sim_time)
    assert a.ego == b.ego
    assert [o.id for o in a.others] == [o.id for o in b.others]
    for x, y in zip(a.others, b.others, strict=True):
        assert x == y, (x, y)


def reference(cfg: SimConfig, seed: int, actions, episode_id: int = 0) -> dict:
    """Run one episode of the one-slot view; record every snapshot, frame and reward."""
    env = IntersectionEnv(cfg)
    snap, _ = env.reset(seed=seed, options={'episode_id': episode_id})
    snaps, frames, rewards, outcomes = [snap], [make_frame(snap)], [], []
    t = 0
    while True:
        snap, r, term, trunc, info = env.step(actions(t))
        t += 1
        snaps.append(snap)
        frames.append(make_frame(snap))
        rewards.append(r)
        outcomes.append(info['outcome'])
        if term or trunc:
            return {'snaps': snaps, 'frames': frames, 'rewards': rewards,
                    'outcomes': outcomes, 'metrics': info['metrics'], 'terminated': term}


def assert_metrics_equal(a: dict, b: dict) -> None:
    assert a == b


def run_batched_against_reference(cfg: SimConfig, seeds: list[int], action_cls,
                                  num_envs: int, start_at: dict[int, int] | None = None) -> list:
    """Run ``seeds`` through ``num_envs`` slots (finished slots take the next seed).

    ``start_at[slot]`` delays a slot's first reset by that many steps, so slots reset at
    different times. Every step of every episode is compared with its reference.
    """
    start_at = start_at or {}
    env = BatchedIntersectionEnv(num_envs, cfg)
    queue = list(seeds)
    live: dict[int, dict] = {}          # slot -> episode bookkeeping
    finished = []
    episode_counter = 0

    def start(slot: int) -> None:
        nonlocal episode_counter
        seed = queue.pop(0)
        info = env.reset(slot, seed, episode_id=episode_counter)
        acts = action_cls(seed)
        ref = reference(cfg, seed, action_cls(seed), episode_id=episode_counter)
        episode_counter += 1
        assert info['seed'] == seed
        assert len(info['task'].vehicles) == int(env.num_vehicles[slot])
        live[slot] = {'seed': seed, 'acts': acts, 't': 0, 'ref': ref}
        assert_snapshot_equal(env.snapshot(slot), ref['snaps'][0])

    clock = 0
    while queue or live:
        for slot in range(num_envs):
            if slot not in live and queue and clock >= start_at.get(slot, 0):
                start(slot)
        if live:
            frames = make_frames(env)
            for slot, ep in live.items():
                np.testing.assert_allclose(frames[slot], ep['ref']['frames'][ep['t']],
                                           rtol=0.0, atol=FRAME_TOL)
            actions = np.full(num_envs, np.nan)      # idle slots get NaN: ignored
            for slot, ep in live.items():
                actions[slot] = ep['acts'](ep['t'])
            res = env.step(actions)
            assert set(np.flatnonzero(res.stepped)) == set(live)
            for slot in list(live):
                ep = live[slot]
                ref = ep['ref']
                ep['t'] += 1
                t = ep['t']
                assert t <= len(ref['rewards']), 'batched episode runs longer'
                assert res.outcome[slot] == ref['outcomes'][t - 1]
                assert res.reward[slot] == ref['rewards'][t - 1]
                assert_snapshot_equal(env.snapshot(slot), ref['snaps'][t])
                done = bool(res.terminated[slot] or res.truncated[slot])
                assert done == (t == len(ref['rewards']))
                if done:
                    assert bool(res.terminated[slot]) == ref['terminated']
                    np.testing.assert_allclose(make_frames(env, [slot])[0], ref['frames'][t],
                                               rtol=0.0, atol=FRAME_TOL)
                    assert_metrics_equal(env.episode_metrics(slot), ref['metrics'])
                    finished.append((ep['seed'], ref['metrics']['outcome'], t))
                    del live[slot]
        clock += 1
    assert sorted(s for s, _, _ in finished) == sorted(seeds)
    return finished


LAYOUT_CONFIGS = {
    'A': SimConfig(scenario=ScenarioConfig(layouts=('A',))),
    'B': SimConfig(scenario=ScenarioConfig(layouts=('B',))),
    'C': SimConfig(scenario=ScenarioConfig(layouts=('C',))),
}


@pytest.mark.parametrize('name', sorted(LAYOUT_CONFIGS))
def test_sine_actions_match_single_env_per_layout(name):
    seeds = list(range(100, 110))
    done = run_batched_against_reference(LAYOUT_CONFIGS[name], seeds, Sine, len(seeds))
    assert len({o for _, o, _ in done}) >= 2, 'the episodes should not all end alike'


def test_random_actions_dense_traffic_mixed_layouts():
    # More vehicles than frame slots, and a shorter time limit.
    cfg = SimConfig(scenario=ScenarioConfig(layouts=('A', 'B', 'C'), min_vehicles=4,
                                            max_vehicles=8),
                    limits=EpisodeLimits(max_steps=120))
    assert cfg.scenario.max_vehicles > MAX_SLOTS
    seeds = list(range(200, 210))
    done = run_batched_against_reference(cfg, seeds, Random, len(seeds))
    assert {o for _, o, _ in done} == {Outcome.PASSED, Outcome.COLLISION, Outcome.TIMEOUT}


def test_staggered_resets_with_new_seeds_stay_identical():
    cfg = SimConfig(scenario=ScenarioConfig(layouts=('A', 'B', 'C')))
    seeds = list(range(300, 312))
    done = run_batched_against_reference(cfg, seeds, Sine, 3, start_at={1: 7, 2: 31})
    assert {o for _, o, _ in done} == {Outcome.PASSED, Outcome.COLLISION, Outcome.TIMEOUT}


def test_make_frames_subset_and_shape():
    env = BatchedIntersectionEnv(4, SimConfig(scenario=ScenarioConfig(layouts=('B', 'C'))))
    for i in range(4):
        env.reset(i, 40 + i)
    for _ in range(25):
        env.step(np.full(4, 1.5))
    frames = make_frames(env)
    assert frames.shape == (4, FRAME_SIZE) and frames.dtype == np.float32
    sub = make_frames(env, [3, 1])
    np.testing.assert_array_equal(sub, frames[[3, 1]])
    for i in range(4):
        np.testing.assert_allclose(frames[i], make_frame(env.snapshot(i)), atol=FRAME_TOL)
    # The slots' vehicle ids, as make_frame_ids reads them from the snapshots.
    both, ids = make_frames_ids(env, [3, 1])
    np.testing.assert_array_equal(both, sub)
    for j, i in enumerate([3, 1]):
        np.testing.assert_array_equal(ids[j], make_frame_ids(env.snapshot(i))[1])
    assert (ids >= 0).sum() > 4         # vehicles present, not only empty slots


def test_step_checks_actions_and_ignores_idle_slots():
    env = BatchedIntersectionEnv(3)
    env.reset(0, 1)
    env.reset(2, 2)
    with pytest.raises(ValueError, match='shape'):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match='finite'):
        env.step(np.array([0.0, 0.0, np.inf]))
    res = env.step(np.array([0.0, np.nan, 0.0]))       # slot 1 was never reset
    assert res.stepped.tolist() == [True, False, True]
    assert res.outcome[1] == Outcome.RUNNING and res.reward[1] == 0.0
    with pytest.raises(RuntimeError):
        env.snapshot(1)
    with pytest.raises(IndexError):
        env.reset(3, 0)


def test_corner_overlap_beyond_the_half_lengths_is_a_collision_on_snapshots_and_slots():
    """Two boxes at yaw atan(W/L), L + 0.1 m apart along x: they overlap (closed form).

    In the box frame the offset is (d cos t, d sin t) with d = L + 0.1, inside (L, W);
    a prefilter on half lengths (d > L) would wrongly rule the pair out.
    """
    length, width = EGO_LENGTH, EGO_WIDTH
    yaw = math.atan2(width, length)
    d = length + 0.1
    assert d * math.cos(yaw) < length and d * math.sin(yaw) < width
    ego = VehicleSnap(id=0, x=0.0, y=0.0, yaw=yaw, speed=0.0, acceleration=0.0,
                      length=length, width=width, route=0, lane=0, path_s=0.0,
                      yielding=False)
    other = replace(ego, id=1, x=d)
    assert collides(ego, other)
    assert not collides(ego, replace(other, x=length + width))   # clearly apart
    env = BatchedIntersectionEnv(1)
    env.reset(0, 0)
    for x, expected in ((d, True), (length + width, False)):
        env.ego_x[0], env.ego_y[0], env.ego_yaw[0] = 0.0, 0.0, yaw
        env.x[0, 0], env.y[0, 0], env.yaw[0, 0] = x, 0.0, yaw
        env.length[0, 0], env.width[0, 0] = length, width
        env.active[0, 1:] = False
        assert env._collisions(np.array([0])).tolist() == [expected]


def test_reset_rejects_tasks_larger_than_the_batch():
    big = IntersectionEnv(SimConfig(scenario=ScenarioConfig(min_vehicles=7, max_vehicles=7)))
    task = big.reset(seed=0)[1]['task']
    with pytest.raises(ValueError, match='max_vehicles'):
        BatchedIntersectionEnv(1).reset(0, 0, task=task)


def test_simulator_does_not_import_the_planner():
    code = ('import sys; import intersection_sim.engine, intersection_sim.env; '
            'assert not [m for m in sys.modules if m.startswith("tmaml_planner")]')
    src = str(ROOT / 'ros2_ws' / 'src' / 'intersection_sim')
    subprocess.run([sys.executable, '-c', code], check=True,
                   env=dict(os.environ, PYTHONPATH=src))


# -- run_episodes on the batched env vs the former loop over IntersectionEnvs ---------------
def run_episodes_single(seeds, policy, k, config=None, reset_hook=None, stable_slots=False):
    """Run the loop run_episodes had before the batched env (one IntersectionEnv per seed).

    Its states are built as the planner core builds them (make_frame_ids on snapshots).
    """
    from tmaml_planner.features import FrameBuffer
    from tmaml_planner.rollout import _episode
    envs = [IntersectionEnv(config) for _ in seeds]
    bufs = [FrameBuffer(k, stable_slots) for _ in seeds]
    snaps, nveh = [], []
    for i, (env, seed) in enumerate(zip(envs, seeds, strict=True)):
        snap, info = env.reset(seed=int(seed), options={'episode_id': i})
        snaps.append(snap)
        nveh.append(len(info['task'].vehicles))
        if reset_hook is not None:
            reset_hook(i)
    states = [bufs[i].push(*frame_of(s, i)) for i, s in enumerate(snaps)]
    traj = [[] for _ in seeds]
    out = [None] * len(seeds)
    running = list(range(len(seeds)))
    while running:
        batch = np.stack([states[i] for i in running])
        actions = np.asarray(policy(batch, [snaps[i] for i in running]), dtype=np.float64)
        still = []
        for j, i in enumerate(running):
            a = float(actions[j])
            snap, r, term, trunc, info = envs[i].step(a)
            nxt = bufs[i].push(*frame_of(snap, i))
            traj[i].append((states[i], a, r, nxt, float(term)))
            snaps[i], states[i] = snap, nxt
            if term or trunc:
                out[i] = _episode(int(seeds[i]), info['metrics'], traj[i], nveh[i],
                                  snap.layout)
            else:
                still.append(i)
        running = still
    return out


def frame_of(snap, i):
    frame, ids = make_frame_ids(snap)
    return frame, i, ids


def assert_episodes_close(a: Episode, b: Episode) -> None:
    assert (a.seed, a.outcome, a.steps, a.num_vehicles, a.layout) == \
        (b.seed, b.outcome, b.steps, b.num_vehicles, b.layout)
    for key in ('duration', 'episode_return', 'min_ttc', 'max_abs_jerk'):
        assert getattr(a, key) == pytest.approx(getattr(b, key), rel=1e-12, abs=1e-9), key
    for key in ('states', 'next_states'):
        np.testing.assert_allclose(getattr(a, key), getattr(b, key), atol=FRAME_TOL)
    for key in ('actions', 'rewards', 'terminals'):
        np.testing.assert_allclose(getattr(a, key), getattr(b, key), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize('stable_slots', [False, True])
def test_run_episodes_matches_the_single_env_loop_for_a_state_policy(stable_slots):
    k = 3
    w = np.random.default_rng(0).normal(size=k * FRAME_SIZE)

    def policy(states, snaps):
        return 4.0 * np.tanh(states @ w)

    cfg = SimConfig(scenario=ScenarioConfig(layouts=('A', 'B', 'C')))
    seeds = list(range(500, 506))
    new = run_episodes(seeds, policy, k, config=cfg, record=True, stable_slots=stable_slots)
    old = run_episodes_single(seeds, policy, k, config=cfg, stable_slots=stable_slots)
    assert [e.seed for e in new] == seeds
    for a, b in zip(new, old, strict=True):
        assert_episodes_close(a, b)
    if stable_slots:        # the stacking changed the states (and so this policy's driving)
        plain = run_episodes(seeds, policy, k, config=cfg, record=True)
        assert any(not np.array_equal(a.states[:len(b.states)], b.states[:len(a.states)])
                   for a, b in zip(new, plain, strict=True))


def test_run_episodes_rule_based_policy_reads_snapshots():
    seeds = list(range(600, 606))

    def make():
        pols = [GapAcceptancePolicy() for _ in seeds]
        order: list[int] = []

        def hook(i):
            pols[i].reset()
            order.append(i)

        def policy(states, snaps):
            # Running episodes are passed in index order; map them back by episode id.
            return np.array([pols[s.episode_id].act(s) for s in snaps])
        return policy, hook

    p_new, h_new = make()
    p_old, h_old = make()
    new = run_episodes(seeds, p_new, 1, record=True, reset_hook=h_new)
    old = run_episodes_single(seeds, p_old, 1, reset_hook=h_old)
    for a, b in zip(new, old, strict=True):
        assert_episodes_close(a, b)
    assert any(e.outcome == Outcome.PASSED for e in new)


def test_held_transitions_merge_each_decision_by_hand():
    steps = [(np.full(2, float(t)), 1.0 + (t // 3), -0.5 * t, np.full(2, t + 1.0),
              float(t == 6)) for t in range(7)]
    held = held_transitions(steps, 3)
    assert len(held) == 3                              # decisions of 3, 3 and 1 steps
    assert [h[0][0] for h in held] == [0.0, 3.0, 6.0]  # the decision's first state
    assert [h[1] for h in held] == [1.0, 2.0, 3.0]     # its (held) action
    assert [h[2] for h in held] == [-1.5, -6.0, -3.0]  # its steps' rewards summed
    assert [h[3][0] for h in held] == [3.0, 6.0, 7.0]  # the state after its last step
    assert [h[4] for h in held] == [0.0, 0.0, 1.0]     # whether that step ended it
    assert held_transitions(steps, 1) == steps


def test_a_held_decision_is_the_policy_asked_every_hold_steps():
    """hold=3 drives as a policy that answers anew every third step; one transition each."""
    k = 2
    w = np.random.default_rng(1).normal(size=k * FRAME_SIZE)

    def policy(states, snaps):
        return 3.0 * np.tanh(states @ w)

    calls = []

    def counted(states, snaps):
        calls.append(len(states))
        return policy(states, snaps)

    step, last = [0], {}

    def every_third(states, snaps):       # asked every step, answers anew every third
        ids = [snaps[j].episode_id for j in range(len(states))]
        if step[0] % 3 == 0:
            last.update(zip(ids, policy(states, snaps), strict=True))
        step[0] += 1
        return np.array([last[i] for i in ids])

    seeds = list(range(700, 705))
    held = run_episodes(seeds, counted, k, record=True, hold=3)
    per_step = run_episodes(seeds, every_third, k, record=True)
    assert len(calls) == math.ceil(max(e.steps for e in held) / 3)
    for h, p in zip(held, per_step, strict=True):
        assert (h.outcome, h.steps, h.duration, h.episode_return) == (
            p.outcome, p.steps, p.duration, p.episode_return)
        steps = list(zip(p.states, p.actions, p.rewards, p.next_states, p.terminals,
                         strict=True))
        merged = held_transitions(steps, 3)
        assert len(h.actions) == len(merged) == math.ceil(p.steps / 3)
        np.testing.assert_array_equal(h.states, np.stack([m[0] for m in merged]))
        np.testing.assert_array_equal(h.next_states, np.stack([m[3] for m in merged]))
        np.testing.assert_allclose(h.actions, [m[1] for m in merged], rtol=1e-6)
        np.testing.assert_allclose(h.rewards, [m[2] for m in merged], rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(h.terminals, [m[4] for m in merged])
    with pytest.raises(ValueError, match='hold must be a whole number'):
        run_episodes(seeds, policy, k, hold=0)

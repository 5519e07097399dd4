"""Task families (issue 11, item 1): disjoint sets, their generators, hidden parameters."""

from dataclasses import replace

import numpy as np
import pytest

from intersection_sim.engine import SimConfig
from intersection_sim.scenario import ScenarioConfig
from intersection_sim.state import Outcome
from intersection_sim.tasks import (
    EPISODES_PER_TASK,
    EVAL_EPISODE_OFFSET,
    HELD_OUT_SETS,
    TASK_SET_SEEDS,
    WINDOW,
    TrafficTask,
    make_task,
    task_set,
)
from tmaml_planner.rollout import (
    FINAL_BANK_3000_SEED,
    STRESS_BANK_SEED,
    run_episodes,
    task_episodes,
    training_seed,
)


def test_sets_are_disjoint_and_deterministic() -> None:
    sets = {name: task_set(name, 50) for name in TASK_SET_SEEDS}
    assert task_set('train', 50) == sets['train']              # same seed, same tasks
    # Disjoint at any size a set may have (10,000 tasks): the seed ranges, and so the
    # episode seed ranges, of two sets do not overlap.
    ranges = sorted((make_task(name, 0).episode_seed(0),
                     make_task(name, 9_999).episode_seed(EPISODES_PER_TASK - 1), name)
                    for name in TASK_SET_SEEDS)
    for (_, hi, a), (lo, _, b) in zip(ranges, ranges[1:], strict=False):
        assert hi < lo, (a, b)
    # The parameters are each task's own draws: no held-out task repeats a training one.
    train = {(t.yield_share, t.reaction, t.headway, t.speed, t.aggressiveness)
             for t in sets['train']}
    for name in HELD_OUT_SETS:
        held = {(t.yield_share, t.reaction, t.headway, t.speed, t.aggressiveness)
                for t in sets[name]}
        assert len(held) == 50 and not held & train, name
    assert {t.layout for t in sets['B']} == {'B'} and {t.layout for t in sets['C']} == {'C'}
    assert {t.vehicles for t in sets['density']} == {(5, 5)}
    assert {(t.layout, t.vehicles) for t in sets['train']} == {('A', (3, 4))}


def test_episode_seeds_never_meet() -> None:
    a, b = make_task('train', 0), make_task('train', 1)
    last_a = a.episode_seed(EPISODES_PER_TASK - 1)
    assert last_a < b.episode_seed(0)
    # Above every scenario bank and every training seed of the earlier trainers.
    assert a.episode_seed(0) > max(STRESS_BANK_SEED + 100_000, FINAL_BANK_3000_SEED,
                                   training_seed(1000, 10**6))
    assert a.eval_episodes(3) == [EVAL_EPISODE_OFFSET + i for i in range(3)]
    with pytest.raises(ValueError, match='episode index'):
        a.episode_seed(EPISODES_PER_TASK)
    with pytest.raises(ValueError, match='unknown task set'):
        make_task('D', 0)
    with pytest.raises(ValueError, match='yield_share'):
        replace(a, yield_share=1.5)


def test_scenarios_follow_the_task_generator() -> None:
    task = make_task('density', 3)
    base = ScenarioConfig()
    cfg = task.scenario_config()
    width = WINDOW * (base.reaction_distance[1] - base.reaction_distance[0])
    assert cfg.reaction_distance[1] - cfg.reaction_distance[0] == pytest.approx(width)
    n_yield = n_drivers = 0
    for j in range(200):
        sc = task.scenario(j)
        assert sc.layout == 'A' and len(sc.vehicles) == 5
        for v in sc.vehicles:
            d = v.driver
            assert cfg.reaction_distance[0] <= d.reaction_distance <= cfg.reaction_distance[1]
            assert cfg.headway[0] <= d.headway <= cfg.headway[1]
            assert cfg.a_max[0] <= d.a_max <= cfg.a_max[1]
            assert cfg.min_gap[0] <= d.min_gap <= cfg.min_gap[1]
            n_yield += d.yields
            n_drivers += 1
    assert n_yield / n_drivers == pytest.approx(task.yield_share, abs=0.05)
    # The aggressive end: high acceleration and braking, small gaps.
    agg = replace(task, aggressiveness=1.0).scenario_config()
    assert agg.a_max[1] == pytest.approx(base.a_max[1])
    assert agg.min_gap[0] == pytest.approx(base.min_gap[0])


def test_hidden_parameters_do_not_show_in_the_first_frame() -> None:
    """Tasks that differ only in yielding and aggressiveness start from the same frames.

    Their episodes then part: only driving tells the tasks apart.
    """
    base = make_task('train', 7)
    meek = replace(base, yield_share=1.0, aggressiveness=0.0)
    bold = replace(base, yield_share=0.0, aggressiveness=1.0)
    js = list(range(40))

    def go(states: np.ndarray, snaps: object) -> np.ndarray:
        return np.full(len(states), 0.5)   # creep into the conflict zone

    firsts, outcomes = [], []
    for task in (meek, bold):
        seeds, scenarios = task_episodes([(task, j) for j in js])
        eps = run_episodes(seeds, go, 1, record=True, scenarios=scenarios)
        firsts.append(np.stack([e.states[0] for e in eps]))
        outcomes.append([e.outcome for e in eps])
    np.testing.assert_array_equal(firsts[0], firsts[1])
    assert outcomes[0] != outcomes[1]
    # Every driver yields in the meek task; with none yielding the bold one collides more.
    assert (sum(o == Outcome.COLLISION for o in outcomes[1])
            > sum(o == Outcome.COLLISION for o in outcomes[0]))


def test_task_episodes_run_their_scenarios() -> None:
    task = make_task('C', 2)
    seeds, scenarios = task_episodes([(task, 5), (task, 6)])
    assert seeds == [task.episode_seed(5), task.episode_seed(6)]
    eps = run_episodes(seeds, lambda s, _: np.zeros(len(s)), 4, scenarios=scenarios)
    assert [e.layout for e in eps] == ['C', 'C']
    assert [e.num_vehicles for e in eps] == [len(task.scenario(j).vehicles) for j in (5, 6)]
    # The engine draws the episode with the slot's own generator, which then drives the
    # drivers' speed noise as in every other episode: a bank episode of a simulator whose
    # default generator is the task's is the same episode.
    same = run_episodes(seeds, lambda s, _: np.zeros(len(s)), 4,
                        config=SimConfig(scenario=task.scenario_config()))
    assert [e.episode_return for e in same] == [e.episode_return for e in eps]
    with pytest.raises(ValueError, match='scenarios for'):
        run_episodes(seeds, lambda s, _: np.zeros(len(s)), 4, scenarios=scenarios[:1])


def test_task_is_a_value() -> None:
    """A task is frozen and compares by its parameters: usable as a key, rebuilt equal."""
    t = make_task('population', 0)
    assert isinstance(t, TrafficTask) and t.name == 'population/0'
    assert t == make_task('population', 0) and t != make_task('population', 1)
    assert {t: 1}[make_task('population', 0)] == 1
    with pytest.raises(AttributeError):
        t.yield_share = 0.5  # type: ignore[misc]
    moved = replace(t, yield_share=0.5)
    assert moved != t and moved.scenario_config() != t.scenario_config()

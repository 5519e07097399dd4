"""SimRunner: episode seeds, command checks, fallbacks and restarts."""

import math

import pytest

from intersection_sim.env import IntersectionEnv, SimConfig
from intersection_sim.runner import COMFORTABLE_STOP, SimRunner


def run_to_end(runner: SimRunner, accel: float = 3.0, limit: int = 400):
    for _ in range(limit):
        _, res = runner.advance(accel, policy='rush')
        if res is not None:
            return res
    raise AssertionError('episode did not end')


def test_episode_i_gets_seed_base_plus_i_and_the_run_stops_after_num_episodes():
    runner = SimRunner(SimConfig(), seed=100, num_episodes=3)
    for i in range(3):
        assert not runner.finished
        snap, res = runner.start_episode()
        assert (res.seed, res.episode_id, snap.episode_id, snap.step) == (100 + i, i, i, 0)
        expected, info = IntersectionEnv().reset(seed=100 + i, options={'episode_id': i})
        assert snap == expected
        assert res.num_vehicles == len(info['task'].vehicles)
        end = run_to_end(runner)
        assert end is res and end.policy == 'rush' and end.steps > 0
    assert runner.finished
    with pytest.raises(RuntimeError, match='all episodes are done'):
        runner.start_episode()


def test_check_command_refuses_wrong_ids_and_unusable_values():
    runner = SimRunner(SimConfig(), seed=5, num_episodes=1)
    assert runner.check_command(0, 0, 0.0) == 'no episode running'
    runner.start_episode()
    runner.advance(0.0)
    assert runner.snapshot.step == 1
    assert runner.check_command(0, 1, 1.0) == ''
    assert runner.check_command(0, 1, -6.0) == ''
    assert runner.check_command(0, 1, 3.0) == ''
    assert 'step 0' in runner.check_command(0, 0, 1.0)
    assert 'step 2' in runner.check_command(0, 2, 1.0)
    assert 'episode 1' in runner.check_command(1, 1, 1.0)
    for bad in (math.nan, math.inf, -math.inf):
        assert 'non-finite' in runner.check_command(0, 1, bad)
    for bad in (3.01, -6.01, 100.0):
        assert 'outside' in runner.check_command(0, 1, bad)
    runner.reject()
    assert runner.result.rejected_commands == 1


def test_advance_none_counts_a_fallback_and_applies_a_comfortable_stop():
    assert COMFORTABLE_STOP == -1.0
    runner = SimRunner(SimConfig(), seed=0, num_episodes=0)
    snap, res = runner.start_episode()
    while snap.ego.speed < 1.0:          # find an episode that starts moving
        snap, res = runner.start_episode()
    reference = IntersectionEnv()
    reference.reset(seed=res.seed, options={'episode_id': res.episode_id})
    for i in range(5):
        v_before = snap.ego.speed
        snap, end = runner.advance(None)
        assert end is None
        assert snap.ego.speed == pytest.approx(v_before - 0.1, abs=1e-12)
        assert snap.ego.acceleration == pytest.approx(-1.0)
        assert snap == reference.step(-1.0)[0]
        assert res.fallback_steps == i + 1
    assert res.policy == ''
    runner.advance(0.5, policy='actor')
    assert res.fallback_steps == 5 and res.policy == 'actor'


def test_restart_episode_reproduces_the_first_snapshot():
    runner = SimRunner(SimConfig(), seed=42, num_episodes=2)
    runner.start_episode()
    run_to_end(runner)                                  # episode 0 done
    first, res = runner.start_episode()                 # episode 1, seed 43
    for _ in range(10):
        runner.advance(None)
    assert runner.snapshot != first
    again, res2 = runner.restart_episode()
    assert again == first
    assert (res2.episode_id, res2.seed) == (1, 43)
    assert res2 is not res and res2.fallback_steps == 0
    assert not runner.finished
    end = run_to_end(runner)
    assert end.episode_id == 1 and runner.finished

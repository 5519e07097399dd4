"""Transitions rebuilt from recorded states and commands equal the online trainer's."""

from dataclasses import replace

import numpy as np
import pytest

from intersection_sim.env import IntersectionEnv
from intersection_sim.state import COMFORTABLE_STOP
from tmaml_planner.recorded.transitions import (
    RecordedEpisode,
    RecordingError,
    concatenate,
    episode_return,
    episode_transitions,
)
from tmaml_planner.rollout import run_episodes

K = 4


def schedule(seed: int, step: int) -> float:
    """Return fixed actions per (seed, step), some outside the usable range."""
    a = 2.5 * np.sin(0.21 * step + seed) + 0.4
    return 50.0 if step % 37 == 36 else float(a)


def record(seed: int) -> RecordedEpisode:
    """Record one lockstep episode as a bag holds it: every state, every command."""
    env = IntersectionEnv()
    snap, _ = env.reset(seed=seed, options={'episode_id': 0})
    ep = RecordedEpisode(episode_id=0, states=[snap])
    while True:
        a = schedule(seed, snap.step)
        ep.commands[snap.step] = a
        applied = a if abs(a) < 10 else COMFORTABLE_STOP      # what the simulator does
        snap, _, term, trunc, _ = env.step(applied)
        ep.states.append(snap)
        if term or trunc:
            return ep


@pytest.mark.parametrize('seed', [3, 11, 24])
def test_rebuilt_transitions_equal_the_online_ones(seed):
    ep = record(seed)
    tr = episode_transitions(ep, K)

    def policy(states, snaps):
        return np.array([schedule(seed, s.step) if abs(schedule(seed, s.step)) < 10
                         else COMFORTABLE_STOP for s in snaps[:len(states)]])

    online = run_episodes([seed], policy, K, record=True)[0]
    assert len(tr) == online.steps and tr.outcome == online.outcome
    np.testing.assert_allclose(tr.states, online.states, atol=1e-6)
    np.testing.assert_allclose(tr.next_states, online.next_states, atol=1e-6)
    np.testing.assert_allclose(tr.actions, online.actions, atol=1e-6)
    np.testing.assert_allclose(tr.rewards, online.rewards, atol=1e-5)
    np.testing.assert_array_equal(tr.terminals, online.terminals)
    assert episode_return(tr) == pytest.approx(online.episode_return, abs=1e-3)
    assert tr.fallback_steps == sum(schedule(seed, t) == 50.0 for t in range(len(tr)))


def test_missing_and_late_commands_are_the_comfortable_stop():
    ep = record(5)
    del ep.commands[2]
    ep.late.add(4)
    tr = episode_transitions(ep, 1)
    assert tr.actions[2] == COMFORTABLE_STOP and tr.actions[4] == COMFORTABLE_STOP
    assert tr.actions[3] == pytest.approx(schedule(5, 3))


def test_gaps_extra_states_and_short_episodes_are_refused():
    ep = record(7)
    gap = RecordedEpisode(0, ep.states[:5] + ep.states[6:], ep.commands, source='x.bag')
    with pytest.raises(RecordingError, match='consecutive steps.*x.bag|x.bag.*consecutive'):
        episode_transitions(gap, K)
    with pytest.raises(RecordingError, match='at least 2'):
        episode_transitions(RecordedEpisode(0, ep.states[:1]), K)
    late_start = RecordedEpisode(0, ep.states[3:], ep.commands)
    with pytest.raises(RecordingError, match='first 3'):
        episode_transitions(late_start, K)
    other = record(8)
    glued = RecordedEpisode(0, ep.states + [replace(s, step=len(ep.states) + i)
                                            for i, s in enumerate(other.states[:2])],
                            ep.commands)
    with pytest.raises(RecordingError, match='ended at step'):
        episode_transitions(glued, K)
    with pytest.raises(RecordingError, match='no complete episode'):
        concatenate([])

"""Transitions rebuilt from recorded episodes, and training on them (no ROS, no bag format).

A recorded episode is the sequence of traffic states the simulator published and the
acceleration commands it received. The transitions are rebuilt with the code the online
trainer uses: :func:`tmaml_planner.features.make_frame` and a
:class:`~tmaml_planner.features.FrameBuffer` for the k-frame states,
:func:`intersection_sim.reward.outcome_of` and :func:`intersection_sim.reward.reward`
for outcomes and rewards. The action of step t is the command that answered state t when
the simulator could use it, else the comfortable stop the simulator applied instead.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from intersection_sim.conversions import check_acceleration
from intersection_sim.reward import EpisodeLimits, RewardConfig, outcome_of, reward
from intersection_sim.state import COMFORTABLE_STOP, Outcome, TrafficSnapshot
from tmaml_planner.features import FRAME_SIZE, FrameBuffer, make_frame_ids


class RecordingError(ValueError):
    """A recorded episode that cannot be turned into transitions (the message says why)."""


@dataclass
class RecordedEpisode:
    """The states of one episode in step order and the commands that answered them.

    Attributes:
        episode_id: the simulator's episode id.
        states: snapshots of steps 0..n, consecutive.
        commands: step -> commanded acceleration (m/s^2) as received by the simulator.
        late: steps whose command arrived after the next state was published (real-time
            mode); the simulator applied the comfortable stop instead.
        source: where the episode came from (a bag path), for messages.
        log_times: ns, the log time of each state (its first copy) when read from a bag.
    """

    episode_id: int
    states: list[TrafficSnapshot]
    commands: dict[int, float] = field(default_factory=dict)
    late: set[int] = field(default_factory=set)
    source: str = ''
    log_times: list[int] = field(default_factory=list)


@dataclass
class Transitions:
    """Arrays of transitions, in the layout of the agents' ``ReplayBuffer``."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_states: np.ndarray
    terminals: np.ndarray
    outcome: int = Outcome.RUNNING
    fallback_steps: int = 0

    def __len__(self) -> int:
        """Return the number of transitions."""
        return len(self.actions)


def applied_action(ep: RecordedEpisode, step: int) -> tuple[float, bool]:
    """Acceleration the simulator applied at ``step`` and whether it was a fallback."""
    cmd = ep.commands.get(step)
    if cmd is None or step in ep.late or check_acceleration(cmd):
        return COMFORTABLE_STOP, True
    return float(cmd), False


def _frame(snap: TrafficSnapshot, episode_id: int) -> tuple[np.ndarray, int, np.ndarray]:
    frame, ids = make_frame_ids(snap)
    return frame, episode_id, ids


def episode_transitions(ep: RecordedEpisode, k: int,
                        reward_config: RewardConfig | None = None,
                        limits: EpisodeLimits | None = None,
                        stable_slots: bool = False) -> Transitions:
    """Rebuild the k-frame transitions of a recorded episode.

    ``stable_slots``: stack the frames as :class:`~tmaml_planner.features.FrameBuffer`
    does with it (the newest frame's slot order).

    Raises:
        RecordingError: no states, a gap in the steps, or a state recorded after the
            episode had ended.
    """
    reward_config = reward_config or RewardConfig()
    limits = limits or EpisodeLimits()
    snaps = ep.states
    where = f'episode {ep.episode_id}' + (f' of {ep.source}' if ep.source else '')
    if len(snaps) < 2:
        raise RecordingError(f'{where}: {len(snaps)} state(s) recorded, at least 2 are needed')
    steps = [s.step for s in snaps]
    if steps != list(range(steps[0], steps[0] + len(steps))) or steps[0] != 0:
        gaps = [b for a, b in zip(steps, steps[1:], strict=False) if b != a + 1]
        raise RecordingError(f'{where}: states are not the consecutive steps 0..n '
                             f'(first {steps[0]}, breaks before {gaps[:5]}); a dropped '
                             f'message or a partial recording')
    buf = FrameBuffer(k, stable_slots)
    state = buf.push(*_frame(snaps[0], ep.episode_id))
    n = len(snaps) - 1
    out_s = np.zeros((n, k * FRAME_SIZE), np.float32)
    out_n = np.zeros_like(out_s)
    acts = np.zeros(n, np.float32)
    rews = np.zeros(n, np.float32)
    terms = np.zeros(n, np.float32)
    outcome = Outcome.RUNNING
    fallbacks = 0
    for t in range(n):
        prev, cur = snaps[t], snaps[t + 1]
        outcome = outcome_of(cur, limits)
        nxt = buf.push(*_frame(cur, ep.episode_id))
        a, fell_back = applied_action(ep, t)
        fallbacks += fell_back
        out_s[t], out_n[t], acts[t] = state, nxt, a
        rews[t] = reward(prev, cur, outcome, reward_config)
        terms[t] = float(outcome in (Outcome.PASSED, Outcome.COLLISION))
        state = nxt
        if outcome != Outcome.RUNNING and t + 1 < n:
            raise RecordingError(f'{where}: the episode ended at step {t + 1} but '
                                 f'{n - t - 1} more state(s) were recorded')
    return Transitions(out_s, acts, rews, out_n, terms, outcome, fallbacks)


def episode_return(tr: Transitions) -> float:
    """Undiscounted return of the rebuilt transitions."""
    return float(np.sum(tr.rewards, dtype=np.float64)) if len(tr) else math.nan


def concatenate(parts: Sequence[Transitions]) -> Transitions:
    """All transitions of several episodes in one set of arrays."""
    if not parts:
        raise RecordingError('no transitions: no complete episode was recorded')
    cat = np.concatenate
    return Transitions(cat([p.states for p in parts]), cat([p.actions for p in parts]),
                       cat([p.rewards for p in parts]), cat([p.next_states for p in parts]),
                       cat([p.terminals for p in parts]), Outcome.RUNNING,
                       sum(p.fallback_steps for p in parts))

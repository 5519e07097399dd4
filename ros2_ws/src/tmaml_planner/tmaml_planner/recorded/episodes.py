"""Recorded episodes from bags: the states the simulator published, the commands it used.

A bag of ``traffic_state``, ``accel_cmd`` and ``episode_event`` (``sim_node`` with
``bag_path``, or ``ros2 bag record -s mcap`` of the same topics) is cut into episodes: the
states of one episode id in log-time order, a new episode whenever the id changes or the
step goes back to 0 (a restarted simulator); a state published again (a lockstep
resend) counts once. The command of step t is the first
``accel_cmd`` for that (episode, step) logged before the state of step t + 1, as the
simulator applies it; a later one was too late and the simulator applied its comfortable
stop (:func:`~tmaml_planner.recorded.transitions.applied_action`). Episodes that did not
end inside the bag (recording started or stopped mid-episode, a truncated bag) are left
out and counted.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from intersection_sim.bags import BagContents, BagWarning, read_bag, state_to_snapshot
from intersection_sim.conversions import InvalidMessageError
from intersection_sim.reward import EpisodeLimits, outcome_of
from intersection_sim.state import Outcome
from tmaml_planner.recorded.transitions import (
    RecordedEpisode,
    RecordingError,
    Transitions,
    concatenate,
    episode_transitions,
)


@dataclass
class BagEpisodes:
    """The complete episodes of one or more bags and what was left out, with reasons.

    Attributes:
        episodes: the complete episodes, bag after bag.
        skipped: why each left-out episode was left out.
        bags: the bags read.
        truncated: the bags recovered from a truncation.
        warnings: what the bags lost (:attr:`intersection_sim.bags.BagContents.warnings`).
    """

    episodes: list[RecordedEpisode] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    bags: list[str] = field(default_factory=list)
    truncated: list[str] = field(default_factory=list)
    warnings: list[BagWarning] = field(default_factory=list)

    def extend(self, other: BagEpisodes) -> None:
        """Append the episodes, reasons, bags and warnings of ``other``."""
        self.episodes += other.episodes
        self.skipped += other.skipped
        self.bags += other.bags
        self.truncated += other.truncated
        self.warnings += other.warnings

    def summary(self) -> str:
        """One line for logs."""
        steps = sum(len(e.states) - 1 for e in self.episodes)
        line = (f'{len(self.bags)} bag(s): {len(self.episodes)} complete episodes, '
                f'{steps} transitions')
        if self.skipped:
            line += f'; {len(self.skipped)} left out ({self.skipped[0]}'
            line += ', ...)' if len(self.skipped) > 1 else ')'
        if self.truncated:
            line += f'; truncated: {", ".join(self.truncated)}'
        return line


def episodes_from_contents(contents: BagContents,
                           limits: EpisodeLimits | None = None) -> BagEpisodes:
    """Cut one read bag into recorded episodes (see the module docstring)."""
    limits = limits or EpisodeLimits()
    src = str(contents.path)
    out = BagEpisodes(bags=[src], truncated=[] if contents.complete else [src],
                      warnings=list(contents.warnings))
    segments: list[RecordedEpisode] = []
    for m in contents['traffic_state']:
        try:
            snap = state_to_snapshot(m.msg)
        except InvalidMessageError as exc:
            out.skipped.append(f'{src}: a state at log time {m.log_time_ns} is invalid '
                               f'({exc}); its episode is left out')
            if segments:
                segments[-1].states.clear()
                segments[-1].log_times.clear()
            continue
        cur = segments[-1] if segments else None
        if cur is not None and cur.states and snap.episode_id == cur.episode_id and (
                snap.step == cur.states[-1].step):
            continue     # the simulator republished a state that got no command
        if cur is None or snap.episode_id != cur.episode_id or snap.step == 0 or (
                cur.states and snap.step != cur.states[-1].step + 1):
            cur = RecordedEpisode(episode_id=snap.episode_id, states=[], source=src)
            segments.append(cur)
        cur.states.append(snap)
        cur.log_times.append(m.log_time_ns)
    # Commands by (episode id, step), each list in log-time order: one lookup per step.
    by_step: dict[tuple[int, int], list[tuple[int, float]]] = {}
    for c in sorted(contents['accel_cmd'], key=lambda c: c.log_time_ns):
        key = (int(c.msg.episode_id), int(c.msg.step))
        by_step.setdefault(key, []).append((c.log_time_ns, float(c.msg.acceleration)))
    for ep in segments:
        if not ep.states:
            continue
        if ep.states[0].step != 0:
            out.skipped.append(f'{src}: episode {ep.episode_id} starts at step '
                               f'{ep.states[0].step} (recording started mid-episode)')
            continue
        if outcome_of(ep.states[-1], limits) == Outcome.RUNNING:
            out.skipped.append(f'{src}: episode {ep.episode_id} has no end in the bag '
                               f'(last step {ep.states[-1].step})')
            continue
        times = ep.log_times
        first, last = times[0], times[-1]
        for step in range(len(ep.states) - 1):
            # The first command of this run of the simulator (inside the segment's span).
            got = next(((t, a) for t, a in by_step.get((ep.episode_id, step), ())
                        if first <= t <= last), None)
            if got is None:
                continue
            if got[0] > times[step + 1]:
                ep.late.add(step)
            else:
                ep.commands[step] = got[1]
        out.episodes.append(ep)
    return out


def load_episodes(paths: Iterable[str | os.PathLike[str]],
                  limits: EpisodeLimits | None = None) -> BagEpisodes:
    """Read every bag and collect its complete episodes.

    A truncated bag is used up to its last complete chunk: its :class:`BagWarning` is kept on
    the result's ``warnings``. Errors of unusable bags (:class:`intersection_sim.bags.BagError`)
    propagate.
    """
    total = BagEpisodes()
    for p in paths:
        total.extend(episodes_from_contents(read_bag(Path(p)), limits))
    return total


def transitions_of(data: BagEpisodes, k: int) -> Transitions:
    """All k-frame transitions of the loaded episodes.

    Raises:
        RecordingError: no usable episode.
    """
    parts = [episode_transitions(ep, k) for ep in data.episodes]
    if not parts:
        why = f' ({data.skipped[0]})' if data.skipped else ''
        raise RecordingError(f'no complete episode in {", ".join(data.bags) or "no bags"}'
                             f'{why}; record whole episodes (sim_node bag_path) and retry')
    return concatenate(parts)

"""The simulator node's stepping logic, without ROS.

The runner owns the environment, the seed of every episode (``seed + episode index``,
so a run of N episodes is a fixed bank of scenarios), command checking and the
per-episode metrics that go into an EpisodeEvent. It decides what happens on a command
(:meth:`SimRunner.on_command`), a realtime tick (:meth:`SimRunner.on_tick`), a lockstep
resend check (:meth:`SimRunner.on_resend_check`) and a reset (:meth:`SimRunner.on_reset`),
and returns a :class:`Decision`; sim_node only turns decisions into publishes and logs.

Lockstep: a usable command answering the current step steps the simulator at once; a
refused one (non-finite, out of range) steps with a comfortable stop; a command for another
step is ignored, and so is a planner fallback answering a copy of the state that a newer copy
superseded (the newer copy gets its own answer). When no command came for ``resend_s``, the
current state is published again. Realtime: the first usable command for the current step
is held (a second one is ignored, as in lockstep), and every tick steps with the held
command or, without one, with a comfortable stop.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from intersection_sim.conversions import check_acceleration
from intersection_sim.engine import SimConfig
from intersection_sim.env import IntersectionEnv
from intersection_sim.state import (
    COMFORTABLE_STOP,
    Command,
    EpisodeResult,
    Outcome,
    TrafficSnapshot,
)


class Mode(enum.Enum):
    """How the simulator steps: on each command, or on a timer."""

    LOCKSTEP = 'lockstep'
    REALTIME = 'realtime'


class Kind(enum.Enum):
    """What a :class:`Decision` asks the node to do."""

    IGNORE = 'ignore'   # nothing (``reason`` says why, for a debug log)
    REJECT = 'reject'   # realtime: a refused command, counted; the next tick stops comfortably
    HOLD = 'hold'       # realtime: the command is kept for the next tick
    STEP = 'step'       # the simulator stepped: publish ``state`` (and what ended / started)
    RESEND = 'resend'   # lockstep: publish ``state`` again, no command came for it
    WAIT = 'wait'       # a timer with nothing to do yet
    START = 'start'     # an episode (re)started: publish ``start``


@dataclass(frozen=True)
class EpisodeStart:
    """An episode's start: its EpisodeEvent (outcome STARTED) and its first state."""

    result: EpisodeResult
    state: TrafficSnapshot


@dataclass(frozen=True)
class Decision:
    """What to publish and log after a command, a timer or a reset.

    Attributes:
        kind: what happened.
        reason: IGNORE: why the command was ignored.
        rejected: REJECT, or STEP with a comfortable stop: the refused command's step and
            why it was refused (``'step 3: non-finite acceleration nan'``).
        missed: STEP on a realtime tick without a command: the ticks missed so far.
        state: STEP: the new state (the terminal one too); RESEND: the state again.
        ended: STEP: the episode that ended with this step (publish its event after
            ``state``).
        start: START, or STEP when the next episode began: publish it after ``ended``.
        finished: STEP: the last episode ended; nothing more will happen.
    """

    kind: Kind
    reason: str = ''
    rejected: str = ''
    missed: int = 0
    state: TrafficSnapshot | None = None
    ended: EpisodeResult | None = None
    start: EpisodeStart | None = None
    finished: bool = False


class SimRunner:
    """Runs episodes ``0 .. num_episodes - 1`` (``0`` = forever) one step at a time."""

    def __init__(self, config: SimConfig, seed: int, num_episodes: int, *,
                 mode: Mode = Mode.LOCKSTEP, resend_s: float = 1.0) -> None:
        """Create the runner; ``start_episode`` (or :meth:`on_start`) begins episode 0."""
        self.env = IntersectionEnv(config)
        self.base_seed = int(seed)
        self.num_episodes = int(num_episodes)
        self.mode = mode
        self.resend_s = float(resend_s)
        self.episode_index = -1
        self.result: EpisodeResult | None = None
        self.snapshot: TrafficSnapshot | None = None
        self.missed = 0                               # realtime ticks without a command
        self.all_done = False                         # the last episode ended
        self._pending: Command | None = None      # realtime: the command for the next tick
        self._last_stamp: tuple[int, int] | None = None   # stamp of the last state published
        self._last_pub = -float('inf')                # monotonic time of that publish

    @property
    def finished(self) -> bool:
        """All requested episodes are done."""
        return (self.num_episodes > 0 and self.episode_index >= self.num_episodes - 1
                and self.env.done)

    def seed_of(self, index: int) -> int:
        """Return the seed of episode ``index``."""
        return self.base_seed + index

    def start_episode(self) -> tuple[TrafficSnapshot, EpisodeResult]:
        """Reset the environment for the next episode; return its first state."""
        if self.num_episodes > 0 and self.episode_index >= self.num_episodes - 1:
            raise RuntimeError('all episodes are done')
        self.episode_index += 1
        seed = self.seed_of(self.episode_index)
        snap, info = self.env.reset(seed=seed, options={'episode_id': self.episode_index})
        self.snapshot = snap
        self.result = EpisodeResult(episode_id=self.episode_index, seed=seed,
                                    outcome=Outcome.STARTED,
                                    layout=snap.layout,
                                    num_vehicles=len(info['task'].vehicles), policy='')
        return snap, self.result

    def restart_episode(self) -> tuple[TrafficSnapshot, EpisodeResult]:
        """Run the current episode again from its start (same seed, same id)."""
        self.episode_index = max(self.episode_index - 1, -1)
        return self.start_episode()

    def _not_current(self, episode_id: int, step: int) -> str:
        """Why a command for ``(episode_id, step)`` answers no running step ('' if it does)."""
        snap = self.snapshot
        if snap is None or self.env.done:
            return 'no episode running'
        if episode_id != snap.episode_id or step != snap.step:
            return (f'answers episode {episode_id} step {step}, current is episode '
                    f'{snap.episode_id} step {snap.step}')
        return ''

    def reject(self) -> None:
        """Count a refused command."""
        if self.result is not None:
            self.result.rejected_commands += 1

    def advance(self, acceleration: float | None,
                policy: str = '') -> tuple[TrafficSnapshot, EpisodeResult | None]:
        """Step with ``acceleration``, or a comfortable stop when it is ``None``.

        Returns:
            the new state, and the finished episode's result when the episode ended.
        """
        res = self.result
        if res is None or self.env.done:
            raise RuntimeError('no episode running; call start_episode()')
        if acceleration is None:
            res.fallback_steps += 1
            acceleration = COMFORTABLE_STOP
        elif policy:
            res.policy = policy
        snap, _, term, trunc, info = self.env.step(acceleration)
        self.snapshot = snap
        if not (term or trunc):
            return snap, None
        m = info['metrics']
        res.outcome = Outcome(info['outcome'])
        res.steps = int(m['steps'])
        res.duration = float(m['duration'])
        res.episode_return = float(m['return'])
        res.min_ttc = float(m['min_ttc'])
        res.max_abs_jerk = float(m['max_abs_jerk'])
        return snap, res

    # -- decisions -----------------------------------------------------------------------
    def published(self, stamp: tuple[int, int], now: float) -> None:
        """Note that the current state went out with header ``stamp`` at monotonic ``now``."""
        self._last_stamp = stamp
        self._last_pub = now

    def on_start(self) -> Decision:
        """Start the next episode (the first one when the node comes up)."""
        return Decision(Kind.START, start=self._start())

    def on_reset(self) -> Decision:
        """Run the current episode again from its start (the node's ``~/reset`` service)."""
        snap, res = self.restart_episode()
        self._pending = None
        return Decision(Kind.START, start=EpisodeStart(res, snap))

    def on_command(self, cmd: Command) -> Decision:
        """Decide what a received command does (see the module docstring)."""
        if self.all_done:
            return Decision(Kind.IGNORE, reason='all episodes are done')
        why = self._not_current(cmd.episode_id, cmd.step)
        if why:
            return Decision(Kind.IGNORE, reason=why)
        refused = check_acceleration(cmd.acceleration)
        if refused:
            refused = f'step {cmd.step}: {refused}'
            self.reject()
            if self.mode is Mode.REALTIME:
                return Decision(Kind.REJECT, rejected=refused)
            return self._step(None, rejected=refused)
        if self.mode is Mode.REALTIME:
            if self._pending is not None:
                # As in lockstep, the first command for a step is the one applied: a
                # replayed or duplicated message cannot change it.
                return Decision(Kind.IGNORE, reason=f'a second command for step {cmd.step} '
                                                    f'(the first one is kept)')
            self._pending = cmd
            return Decision(Kind.HOLD)
        if cmd.fallback and cmd.stamp != self._last_stamp:
            return Decision(Kind.IGNORE, reason=f'a fallback for step {cmd.step} answering a '
                                                f'superseded copy of the state')
        return self._step(cmd)

    def on_tick(self) -> Decision:
        """Realtime: step with the held command, or with a comfortable stop without one."""
        if self.all_done:
            return Decision(Kind.WAIT)
        cmd, self._pending = self._pending, None
        if cmd is None:
            self.missed += 1
            return self._step(None, missed=self.missed)
        return self._step(cmd)

    def on_resend_check(self, now: float) -> Decision:
        """Lockstep: publish the state again when no command came for ``resend_s``."""
        if self.all_done or self.snapshot is None or now - self._last_pub < self.resend_s:
            return Decision(Kind.WAIT)
        return Decision(Kind.RESEND, state=self.snapshot)

    def _start(self) -> EpisodeStart:
        snap, res = self.start_episode()
        self._pending = None
        return EpisodeStart(res, snap)

    def _step(self, cmd: Command | None, rejected: str = '', missed: int = 0) -> Decision:
        if cmd is None:
            snap, ended = self.advance(None)
        else:
            snap, ended = self.advance(cmd.acceleration, cmd.policy)
            if cmd.fallback and self.result is not None:
                self.result.fallback_steps += 1    # the planner's own fallback counts too
        start = None
        if ended is not None:
            self.all_done = self.finished
            start = None if self.all_done else self._start()
        return Decision(Kind.STEP, rejected=rejected, missed=missed, state=snap, ended=ended,
                        start=start, finished=self.all_done)

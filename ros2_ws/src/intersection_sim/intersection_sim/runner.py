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
current state is published again. Realtime: the first command for the current step decides
it (a usable one is held, a refused one means a comfortable stop; later ones are ignored, as
in lockstep), and every tick steps with the held command or, without one, with a
comfortable stop. A realtime run waits (up to ``planner_wait_s``) for a planner before
episode 0 (:meth:`SimRunner.on_planner_check`).

Every ignored command is counted in the running episode's result as what it is
(:class:`Ignored`): a duplicate (its step already had a command), late (its step was driven
without one, or it answers a superseded copy of the state) or mismatched (a step not reached
yet, or another episode).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace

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


class Ignored(enum.Enum):
    """Why a command was ignored; each kind has its counter in :class:`EpisodeResult`."""

    IDLE = 'idle'               # no episode running (before the first, after the last)
    DUPLICATE = 'duplicate'     # its step already had a command (the first one decides)
    LATE = 'late'               # its step was driven without it, or a superseded copy's answer
    MISMATCHED = 'mismatched'   # a step not reached yet, or another episode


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
        reason: IGNORE: why the command was ignored; START, or the first STEP of a realtime
            run: why it started now (a planner came or answered, or the wait ended).
        ignored: IGNORE of a command: what kind of command it was.
        rejected: REJECT, STEP with a comfortable stop, or IGNORE of a command that also
            answers no open step: the refused command's step and why it was refused
            (``'step 3: non-finite acceleration nan'``).
        missed: STEP on a realtime tick without a command: the ticks missed so far.
        state: STEP: the new state (the terminal one too); RESEND: the state again.
        ended: STEP: the episode that ended with this step (publish its event after
            ``state``).
        start: START, or STEP when the next episode began: publish it after ``ended``.
        finished: STEP: the last episode ended; nothing more will happen.
    """

    kind: Kind
    reason: str = ''
    ignored: Ignored | None = None
    rejected: str = ''
    missed: int = 0
    state: TrafficSnapshot | None = None
    ended: EpisodeResult | None = None
    start: EpisodeStart | None = None
    finished: bool = False


class SimRunner:
    """Runs episodes ``0 .. num_episodes - 1`` (``0`` = forever) one step at a time."""

    def __init__(self, config: SimConfig, seed: int, num_episodes: int, *,
                 mode: Mode = Mode.LOCKSTEP, resend_s: float = 1.0,
                 planner_wait_s: float = 0.0) -> None:
        """Create the runner; ``start_episode`` (or :meth:`on_start`) begins episode 0.

        ``planner_wait_s``: realtime, how long :meth:`on_planner_check` waits for a planner
        before it starts episode 0 anyway.
        """
        self.env = IntersectionEnv(config)
        self.base_seed = int(seed)
        self.num_episodes = int(num_episodes)
        self.mode = mode
        self.resend_s = float(resend_s)
        self.planner_wait_s = float(planner_wait_s)
        self.episode_index = -1
        self.result: EpisodeResult | None = None
        self.snapshot: TrafficSnapshot | None = None
        self.missed = 0                               # realtime ticks without a command
        self.all_done = False                         # the last episode ended
        self._pending: Command | None = None      # realtime: the command for the next tick
        self._answered = False                    # the current step had a command
        self._commanded: set[int] = set()         # steps of this episode driven by a command
        self._wait_start: float | None = None     # realtime: when the wait for a planner began
        self._running = mode is Mode.LOCKSTEP or self.planner_wait_s <= 0.0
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
        self._pending, self._answered, self._commanded = None, False, set()
        self.result = EpisodeResult(episode_id=self.episode_index, seed=seed,
                                    outcome=Outcome.STARTED,
                                    layout=snap.layout,
                                    num_vehicles=len(info['task'].vehicles), policy='')
        return snap, self.result

    def restart_episode(self) -> tuple[TrafficSnapshot, EpisodeResult]:
        """Run the current episode again from its start (same seed, same id)."""
        self.episode_index = max(self.episode_index - 1, -1)
        return self.start_episode()

    def _not_current(self, episode_id: int, step: int) -> tuple[Ignored, str] | None:
        """Classify a command for ``(episode_id, step)`` that answers no open step (else None)."""
        snap = self.snapshot
        if snap is None or self.env.done:
            return Ignored.IDLE, 'no episode running'
        where = (f'answers episode {episode_id} step {step}, current is episode '
                 f'{snap.episode_id} step {snap.step}')
        if episode_id == snap.episode_id and step == snap.step:
            if self._answered:
                return Ignored.DUPLICATE, (f'a second command for step {step} (the first '
                                           f'one decides the step)')
            return None
        if episode_id == snap.episode_id and 0 <= step < snap.step:
            if step in self._commanded:
                return Ignored.DUPLICATE, f'{where}: a second command for a step already driven'
            return Ignored.LATE, (f'{where}: late, that step was driven by a comfortable stop '
                                  f'before it came')
        if episode_id < snap.episode_id:
            return Ignored.LATE, f'{where}: late, that episode has ended'
        return Ignored.MISMATCHED, f'{where}: a step not reached yet or another episode'

    def _ignore(self, kind: Ignored, reason: str) -> Decision:
        """Count an ignored command in the running episode (when there is one)."""
        res = self.result
        if res is not None and kind is not Ignored.IDLE:
            if kind is Ignored.DUPLICATE:
                res.duplicate_commands += 1
            elif kind is Ignored.LATE:
                res.late_commands += 1
            else:
                res.mismatched_commands += 1
        return Decision(Kind.IGNORE, reason=reason, ignored=kind)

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
        """Run the current episode again from its start (the node's ``~/reset`` service).

        After the last episode ended this runs the last one again (it ends the run again).
        """
        snap, res = self.restart_episode()
        self.all_done = False
        return Decision(Kind.START, start=EpisodeStart(res, snap))

    def on_command(self, cmd: Command) -> Decision:
        """Decide what a received command does (see the module docstring).

        Each command of a running episode is counted once: refused (an unusable value, for
        whatever step), or ignored as a duplicate, late or mismatched, or applied.
        """
        if self.all_done:
            return Decision(Kind.IGNORE, reason='all episodes are done', ignored=Ignored.IDLE)
        why = self._not_current(cmd.episode_id, cmd.step)
        if why is not None and why[0] is Ignored.IDLE:
            return Decision(Kind.IGNORE, reason=why[1], ignored=Ignored.IDLE)
        if why is None and self.mode is Mode.LOCKSTEP and cmd.fallback and (
                cmd.stamp != self._last_stamp):
            why = Ignored.LATE, (f'a fallback for step {cmd.step} answering a superseded copy '
                                 f'of the state')
        refused = check_acceleration(cmd.acceleration)
        if refused:
            self.reject()
            refused = f'step {cmd.step}: {refused}'
            if why is not None:     # refused, and it answers no open step either
                return Decision(Kind.IGNORE, reason=f'{why[1]}; {refused}', ignored=why[0],
                                rejected=refused)
        elif why is not None:
            return self._ignore(*why)
        self._answered = True
        if refused:
            if self.mode is Mode.REALTIME:
                return Decision(Kind.REJECT, rejected=refused)
            return self._step(None, rejected=refused, commanded=True)
        if self.mode is Mode.REALTIME:
            self._pending = cmd
            return Decision(Kind.HOLD)
        return self._step(cmd)

    def on_tick(self) -> Decision:
        """Realtime: step with the held command, or with a comfortable stop without one."""
        if self.all_done:
            return Decision(Kind.WAIT)
        if self.snapshot is None:
            return Decision(Kind.WAIT)              # episode 0 has not started yet
        cmd, self._pending = self._pending, None
        if cmd is None:
            if self._answered:                      # a refused command: comfortable stop
                return self._step(None, commanded=True)
            self.missed += 1
            return self._step(None, missed=self.missed)
        return self._step(cmd)

    @property
    def waiting_for_planner(self) -> bool:
        """Realtime, before episode 0 steps: :meth:`on_planner_check` runs the timer."""
        return self.mode is Mode.REALTIME and not self._running

    def on_planner_check(self, present: bool, now: float) -> Decision:
        """Realtime, before episode 0 steps: wait (bounded) for a planner that answers.

        First, until a planner is connected (``present``), nothing is published. Then the
        first state of episode 0 goes out, again every ``resend_s`` until the first command
        for it arrives: discovery is not symmetric, so a planner the simulator sees may not
        see the simulator yet, or its first answers may not reach it. The timer steps from
        that first command on, or, when ``planner_wait_s`` has passed since the first check,
        without one (comfortable stops, counted).

        Args:
            present: a planner is connected (it subscribes to the state and publishes
                commands).
            now: monotonic time, s.

        Returns:
            START (``reason`` says whether a planner came or the wait ended), RESEND of the
            first state, STEP (the first tick of the run) or WAIT.
        """
        if self._running:
            return Decision(Kind.WAIT)
        if self._wait_start is None:
            self._wait_start = now
        waited = now - self._wait_start
        timed_out = waited >= self.planner_wait_s
        if self.episode_index < 0:
            if timed_out:
                self._running = True
                return Decision(Kind.START, reason=(
                    f'no planner after {waited:.1f} s: starting anyway; steps without a '
                    f'command get a comfortable stop (counted in fallback_steps)'),
                    start=self._start())
            if present:
                return Decision(Kind.START, reason=f'a planner is connected after '
                                                   f'{waited:.1f} s', start=self._start())
            return Decision(Kind.WAIT)
        if self._answered or timed_out:
            self._running = True
            why = (f'the planner answered after {waited:.1f} s' if self._answered else
                   f'no answer to the first state after {waited:.1f} s: running anyway')
            return replace(self.on_tick(), reason=f'episode 0: {why}')
        if now - self._last_pub >= self.resend_s and self.snapshot is not None:
            return Decision(Kind.RESEND, state=self.snapshot)
        return Decision(Kind.WAIT)

    def on_resend_check(self, now: float) -> Decision:
        """Lockstep: publish the state again when no command came for ``resend_s``."""
        if self.all_done or self.snapshot is None or now - self._last_pub < self.resend_s:
            return Decision(Kind.WAIT)
        return Decision(Kind.RESEND, state=self.snapshot)

    def _start(self) -> EpisodeStart:
        snap, res = self.start_episode()
        return EpisodeStart(res, snap)

    def _step(self, cmd: Command | None, rejected: str = '', missed: int = 0,
              commanded: bool = False) -> Decision:
        if self.snapshot is not None and (commanded or cmd is not None):
            self._commanded.add(self.snapshot.step)
        self._answered = False
        if cmd is None:
            snap, ended = self.advance(None)
        else:
            snap, ended = self.advance(cmd.acceleration, cmd.policy)
            if cmd.fallback and self.result is not None:
                self.result.fallback_steps += 1    # the planner's own fallback counts too
            if cmd.vetoed and self.result is not None:
                self.result.vetoes += 1
        start = None
        if ended is not None:
            self.all_done = self.finished
            start = None if self.all_done else self._start()
        return Decision(Kind.STEP, rejected=rejected, missed=missed, state=snap, ended=ended,
                        start=start, finished=self.all_done)

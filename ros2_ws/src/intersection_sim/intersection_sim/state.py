"""Plain snapshot types shared by the simulator, the planner, the trainer and bag I/O."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields
from typing import Any


class Outcome(enum.IntEnum):
    """How an episode stands; values 0-3 are tmaml_msgs/EpisodeEvent's ``OUTCOME_*``.

    ``LOG_ENDED`` (a bag replay whose logged traffic ended first) and ``RUNNING`` (the episode
    goes on) are never published in an EpisodeEvent.
    """

    STARTED = 0
    PASSED = 1
    COLLISION = 2
    TIMEOUT = 3
    LOG_ENDED = 4
    RUNNING = 255

    @property
    def label(self) -> str:
        """The lower-case name written as ``outcome_name`` in JSON (``'passed'``, ...)."""
        return self.name.lower()


def outcome_name(code: int) -> str:
    """Return the ``outcome_name`` of an outcome code, ``'unknown (<code>)'`` when not one."""
    try:
        return Outcome(code).label
    except ValueError:
        return f'unknown ({code})'


EGO_ID = 0


@dataclass(frozen=True)
class VehicleSnap:
    """One vehicle at one instant (fields mirror tmaml_msgs/VehicleState, SI units)."""

    id: int
    x: float
    y: float
    yaw: float
    speed: float
    acceleration: float
    length: float
    width: float
    route: int
    lane: int
    path_s: float
    yielding: bool = False


@dataclass(frozen=True)
class TrafficSnapshot:
    """The scene at one decision step (mirrors tmaml_msgs/TrafficState)."""

    step: int
    episode_id: int
    layout: str
    sim_time: float
    ego: VehicleSnap
    others: tuple[VehicleSnap, ...]


COMFORTABLE_STOP = -1.0   # m/s^2, the fallback of planner and simulator (Autoware's)
SOURCE_POLICY = 0     # tmaml_msgs/AccelCommand.SOURCE_POLICY
SOURCE_FALLBACK = 1   # tmaml_msgs/AccelCommand.SOURCE_FALLBACK


GATE_REASON_PREFIX = 'gate: '
"""How the ``reason`` of a command the planner's safety gate changed begins."""


@dataclass(frozen=True)
class Command:
    """An acceleration command for one state (mirrors tmaml_msgs/AccelCommand).

    The planner core makes them, the simulator's runner and the open-loop replay read them.

    Attributes:
        episode_id: episode of the state answered.
        step: step of the state answered.
        acceleration: m/s^2.
        source: ``SOURCE_POLICY`` or ``SOURCE_FALLBACK`` (the planner's comfortable stop).
        policy: name of the policy that answered.
        reason: why a fallback was sent (empty for a policy command).
        stamp: ``(sec, nanosec)`` of the answered state's header, as echoed (None when the
            command was not read from a message).
    """

    episode_id: int
    step: int
    acceleration: float
    source: int = SOURCE_POLICY
    policy: str = ''
    reason: str = ''
    stamp: tuple[int, int] | None = None

    @property
    def vetoed(self) -> bool:
        """Whether the planner's safety gate changed the policy's proposal."""
        return self.source == SOURCE_POLICY and self.reason.startswith(GATE_REASON_PREFIX)

    @property
    def fallback(self) -> bool:
        """Whether this is the planner's own fallback (``SOURCE_FALLBACK``)."""
        return self.source == SOURCE_FALLBACK


# How JSON files write an infinite time to collision; ``float(TTC_NONE) == math.inf``.
TTC_NONE = 'inf'


@dataclass(kw_only=True)
class EpisodeResult:
    """One finished (or just started) episode: what an EpisodeEvent carries.

    The simulator's runner, the batched rollouts (:class:`tmaml_planner.rollout.Episode`), the
    bag replay (:class:`tmaml_planner.recorded.replay.ClosedLoopResult`) and recorded episode
    events all use this record; subclasses add their own fields.

    Attributes:
        episode_id: the simulator's episode counter.
        seed: the scenario seed that reproduces the episode (None when unknown).
        outcome: an :class:`Outcome` code (a plain int when read from a foreign bag).
        layout: the layout name.
        num_vehicles: environmental vehicles at reset.
        policy: the policy named by the commands applied (the last one seen).
        steps: decision steps taken.
        duration: s of simulated time.
        episode_return: the sum of rewards.
        min_ttc: s, the smallest time to collision seen (inf if none).
        max_abs_jerk: m/s^3.
        fallback_steps: steps driven by a fallback.
        rejected_commands: commands the simulator refused: a non-finite or out-of-range
            acceleration, whatever step it named (a comfortable stop drove their step).
        duplicate_commands: commands ignored because their step already had one (the first
            command for a step decides it).
        late_commands: commands ignored because they came after their step was driven by a
            comfortable stop (or, lockstep, a fallback answering a superseded state copy).
        mismatched_commands: commands ignored because they name a step not reached yet or
            another episode.
        vetoes: steps driven by a command the planner's safety gate had changed (its
            ``reason`` starts with :data:`GATE_REASON_PREFIX`).
    """

    episode_id: int = 0
    seed: int | None = None
    outcome: int = Outcome.RUNNING
    layout: str = ''
    num_vehicles: int = 0
    policy: str = ''
    steps: int = 0
    duration: float = 0.0
    episode_return: float = 0.0
    min_ttc: float = math.inf
    max_abs_jerk: float = 0.0
    fallback_steps: int = 0
    rejected_commands: int = 0
    duplicate_commands: int = 0
    late_commands: int = 0
    mismatched_commands: int = 0
    vetoes: int = 0

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly dict of the fields above, ``outcome_name`` added.

        JSON has no infinity: an infinite ``min_ttc`` (no vehicle was ever on a collision
        course with the ego) is written as the string ``"inf"``, which ``float()`` reads back
        (:data:`TTC_NONE`).
        """
        d = {f.name: getattr(self, f.name) for f in fields(EpisodeResult)}
        d['outcome'] = int(self.outcome)
        d['outcome_name'] = outcome_name(self.outcome)
        if math.isinf(self.min_ttc):
            d['min_ttc'] = TTC_NONE
        return d

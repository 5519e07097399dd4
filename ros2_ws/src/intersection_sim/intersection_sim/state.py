"""Plain snapshot types shared by the simulator, the planner, the trainer and bag I/O."""

from __future__ import annotations

from dataclasses import dataclass

OUTCOME_STARTED = 0
OUTCOME_PASSED = 1
OUTCOME_COLLISION = 2
OUTCOME_TIMEOUT = 3
OUTCOME_RUNNING = 255          # not an EpisodeEvent value: the episode goes on
OUTCOME_NAMES = {OUTCOME_STARTED: 'started', OUTCOME_PASSED: 'passed',
                 OUTCOME_COLLISION: 'collision', OUTCOME_TIMEOUT: 'timeout',
                 OUTCOME_RUNNING: 'running'}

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

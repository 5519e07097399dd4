"""Parametric four-way intersection: arms, lanes, routes and their conflict zones.

Map frame (REP-103): x east, y north, the intersection centre at the origin. Right-hand
traffic. The ego approaches from the south arm and turns left into the west arm; the
environmental vehicles come from the north arm and go left (east), straight (south) or
right (west).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from intersection_sim.geometry import FloatArray, Path, cubic_bezier

ROUTE_LEFT = 0
ROUTE_STRAIGHT = 1
ROUTE_RIGHT = 2

# Arms, by the compass direction of the arm seen from the centre.
SOUTH, EAST, NORTH, WEST = 'south', 'east', 'north', 'west'
_TURN_TARGET = {  # (entry arm, route) -> exit arm
    (NORTH, ROUTE_LEFT): EAST, (NORTH, ROUTE_STRAIGHT): SOUTH, (NORTH, ROUTE_RIGHT): WEST,
    (SOUTH, ROUTE_LEFT): WEST, (SOUTH, ROUTE_STRAIGHT): NORTH, (SOUTH, ROUTE_RIGHT): EAST,
}


@dataclass(frozen=True)
class LayoutParams:
    """Geometry of one intersection.

    Attributes:
        name: layout name carried in every TrafficState.
        lanes: lanes per direction on every arm.
        lane_width: m.
        corner_radius: m, kerb radius; sets the distance of the stop lines from the centre.
        arm_angles_deg: direction of each arm from the centre, degrees CCW from east.
        ego_approach_m: m of ego path before the stop line.
        ego_exit_m: m of ego path after leaving the intersection (the goal lies at
            ``goal_after_exit_m``).
        goal_after_exit_m: m past the intersection exit at which the ego has passed.
        other_approach_m: m of environmental-vehicle path before the stop line.
        other_exit_m: m of environmental-vehicle path after the intersection.
        conflict_distance_m: centre-line distance below which two paths conflict.
    """

    name: str
    lanes: int = 1
    lane_width: float = 3.5
    corner_radius: float = 6.0
    arm_angles_deg: tuple[float, float, float, float] = (270.0, 0.0, 90.0, 180.0)
    ego_approach_m: float = 40.0
    ego_exit_m: float = 20.0
    goal_after_exit_m: float = 15.0
    other_approach_m: float = 300.0
    other_exit_m: float = 60.0
    conflict_distance_m: float = 2.8

    def __post_init__(self) -> None:
        """Check the parameters."""
        if self.lanes < 1 or self.lane_width <= 0 or self.corner_radius < 0:
            raise ValueError(f'layout {self.name!r}: lanes >= 1, lane_width > 0, '
                             f'corner_radius >= 0 are required')
        if self.goal_after_exit_m >= self.ego_exit_m:
            raise ValueError(f'layout {self.name!r}: goal_after_exit_m must be shorter '
                             f'than ego_exit_m')

    @property
    def stop_line_m(self) -> float:
        """Distance of every stop line from the centre, m."""
        return self.lanes * self.lane_width + self.corner_radius


NAMED_LAYOUTS: dict[str, LayoutParams] = {
    # A: one lane each way, orthogonal arms.
    'A': LayoutParams(name='A'),
    # B: two lanes each way, wider corners: two lanes of oncoming traffic to cross.
    'B': LayoutParams(name='B', lanes=2, corner_radius=8.0),
    # C: skewed: the north arm turned 15 deg, the west arm -10 deg, narrower lanes.
    'C': LayoutParams(name='C', lane_width=3.25, corner_radius=5.0,
                      arm_angles_deg=(270.0, 0.0, 105.0, 170.0)),
}


def _unit(angle: float) -> FloatArray:
    return np.array([math.cos(angle), math.sin(angle)])


def _right_of(heading: float) -> FloatArray:
    return np.array([math.sin(heading), -math.cos(heading)])


@dataclass(frozen=True)
class ConflictZone:
    """Where the ego path and another path come closer than the conflict distance.

    Attributes:
        ego_in, ego_out: arc lengths on the ego path, m.
        other_in, other_out: arc lengths on the other path, m.
    """

    ego_in: float
    ego_out: float
    other_in: float
    other_out: float


@dataclass(frozen=True)
class Layout:
    """A built intersection: the ego path, the environmental paths and their conflicts."""

    params: LayoutParams
    ego_path: Path
    ego_stop_line_s: float
    ego_exit_s: float
    ego_goal_s: float
    other_paths: dict[tuple[int, int], Path]            # (lane, route) -> path
    other_stop_line_s: float
    conflicts: dict[tuple[int, int], ConflictZone | None] = field(default_factory=dict)

    @property
    def name(self) -> str:
        """Layout name."""
        return self.params.name

    def routes_for_lane(self, lane: int) -> tuple[int, ...]:
        """Routes allowed from an entry lane (left from the inner, right from the outer)."""
        n = self.params.lanes
        routes = [ROUTE_STRAIGHT]
        if lane == 0:
            routes.insert(0, ROUTE_LEFT)
        if lane == n - 1:
            routes.append(ROUTE_RIGHT)
        return tuple(routes)


def _arm_angle(params: LayoutParams, arm: str) -> float:
    idx = (SOUTH, EAST, NORTH, WEST).index(arm)
    return math.radians(params.arm_angles_deg[idx])


def _lane_path(params: LayoutParams, entry_arm: str, entry_lane: int, route: int,
               approach_m: float, exit_m: float,
               spacing: float = 0.25) -> tuple[Path, float, float]:
    """Path of a lane through the intersection.

    Returns:
        the path, the arc length of the stop line and of the exit from the intersection.
    """
    exit_arm = _TURN_TARGET[(entry_arm, route)]
    n, w, d = params.lanes, params.lane_width, params.stop_line_m
    exit_lane = {ROUTE_LEFT: 0, ROUTE_STRAIGHT: entry_lane, ROUTE_RIGHT: n - 1}[route]
    th_in = _arm_angle(params, entry_arm)
    th_out = _arm_angle(params, exit_arm)
    h_in = th_in + math.pi                                # inbound heading
    entry = d * _unit(th_in) + (entry_lane + 0.5) * w * _right_of(h_in)
    exit_ = d * _unit(th_out) + (exit_lane + 0.5) * w * _right_of(th_out)
    # Bezier control length of a circular arc of the same turn angle and chord.
    turn = abs(math.atan2(math.sin(th_out - h_in), math.cos(th_out - h_in)))
    chord = float(np.linalg.norm(exit_ - entry))
    if turn < 1e-6:
        k = chord / 3.0
    else:
        k = (4.0 / 3.0) * math.tan(turn / 4.0) * chord / (2.0 * math.sin(turn / 2.0))
    start = entry - approach_m * _unit(h_in)
    approach = np.linspace(start, entry, max(2, int(approach_m / spacing) + 1))
    n_curve = max(8, int(chord * 1.6 / spacing))
    curve = cubic_bezier(entry, entry + k * _unit(h_in), exit_ - k * _unit(th_out), exit_,
                         n_curve)
    end = exit_ + exit_m * _unit(th_out)
    leave = np.linspace(exit_, end, max(2, int(exit_m / spacing) + 1))
    path = Path.from_points(np.concatenate([approach, curve[1:], leave[1:]]))
    stop_s = approach_m
    exit_s = path.project(exit_)
    return path, stop_s, exit_s


def _conflict(ego: Path, other: Path, threshold: float) -> ConflictZone | None:
    d = np.linalg.norm(ego.points[:, None, :] - other.points[None, :, :], axis=2)
    close = d < threshold
    if not close.any():
        return None
    ego_idx = np.nonzero(close.any(axis=1))[0]
    oth_idx = np.nonzero(close.any(axis=0))[0]
    return ConflictZone(ego_in=float(ego.s[ego_idx[0]]), ego_out=float(ego.s[ego_idx[-1]]),
                        other_in=float(other.s[oth_idx[0]]),
                        other_out=float(other.s[oth_idx[-1]]))


def build_layout(params: LayoutParams) -> Layout:
    """Build paths and conflict zones of a layout (pure, deterministic)."""
    ego_path, ego_stop, ego_exit = _lane_path(params, SOUTH, 0, ROUTE_LEFT,
                                              params.ego_approach_m, params.ego_exit_m)
    others: dict[tuple[int, int], Path] = {}
    other_stop = params.other_approach_m
    for lane in range(params.lanes):
        for route in (ROUTE_LEFT, ROUTE_STRAIGHT, ROUTE_RIGHT):
            if lane != 0 and route == ROUTE_LEFT:
                continue
            if lane != params.lanes - 1 and route == ROUTE_RIGHT:
                continue
            path, _, _ = _lane_path(params, NORTH, lane, route, params.other_approach_m,
                                    params.other_exit_m)
            others[(lane, route)] = path
    conflicts = {key: _conflict(ego_path, p, params.conflict_distance_m)
                 for key, p in others.items()}
    return Layout(params=params, ego_path=ego_path, ego_stop_line_s=ego_stop,
                  ego_exit_s=ego_exit, ego_goal_s=ego_exit + params.goal_after_exit_m,
                  other_paths=others, other_stop_line_s=other_stop, conflicts=conflicts)


def parse_layouts(text: str) -> tuple[str, ...]:
    """Return the layout names of a comma-separated list (``'A, B'`` -> ``('A', 'B')``).

    Raises:
        ValueError: an empty list or an unknown name (the message lists the known ones).
    """
    names = tuple(x.strip() for x in text.split(',') if x.strip())
    unknown = [x for x in names if x not in NAMED_LAYOUTS]
    if unknown or not names:
        raise ValueError(f'unknown {unknown}; known layouts {sorted(NAMED_LAYOUTS)} '
                         f'(comma-separated, e.g. A,B,C)')
    return names


@lru_cache(maxsize=16)
def get_layout(name: str) -> Layout:
    """Return the built named layout (cached), or raise with the known names."""
    if name not in NAMED_LAYOUTS:
        raise KeyError(f'unknown layout {name!r}; known layouts: {sorted(NAMED_LAYOUTS)}')
    return build_layout(NAMED_LAYOUTS[name])

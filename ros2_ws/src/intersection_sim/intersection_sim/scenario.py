"""Scenario (task) sampling: the ego's start and the oncoming vehicles with their drivers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from intersection_sim.layout import Layout, get_layout


@dataclass(frozen=True)
class Driver:
    """Frozen driver parameters of one environmental vehicle.

    Attributes:
        desired_speed: m/s, mean of the time-varying desired speed.
        speed_noise: m/s, stationary std of the desired-speed fluctuation.
        headway: s, IDM time headway.
        a_max: m/s^2, IDM maximum acceleration.
        b_comf: m/s^2, IDM comfortable deceleration.
        min_gap: m, IDM standstill gap.
        yields: whether this driver ever yields to the ego.
        reaction_distance: m, a yielding driver reacts only this far before the zone.
    """

    desired_speed: float
    speed_noise: float
    headway: float
    a_max: float
    b_comf: float
    min_gap: float
    yields: bool
    reaction_distance: float


@dataclass(frozen=True)
class VehicleSpec:
    """Initial state of one environmental vehicle."""

    lane: int
    route: int
    path_s: float        # m, box centre along its path
    speed: float         # m/s
    length: float        # m
    width: float         # m
    driver: Driver


@dataclass(frozen=True)
class Task:
    """One scenario: a first-class value, what meta-learning calls a task."""

    layout: str
    ego_s: float         # m, box centre along the ego path
    ego_speed: float     # m/s
    vehicles: tuple[VehicleSpec, ...]


@dataclass(frozen=True)
class ScenarioConfig:
    """Distribution the tasks are drawn from (defaults follow DESIGN.md section 2).

    Attributes:
        layouts: layouts drawn uniformly.
        min_vehicles, max_vehicles: number of oncoming vehicles, inclusive.
        ego_dist_before_stop: m, range of the ego's initial distance before the stop line.
        ego_speed: m/s, range of the ego's initial speed.
        first_dist_before_stop: m, range of the lead vehicle's distance before its stop line.
        gap: m, range of the bumper-to-bumper gap between consecutive vehicles of a lane.
        desired_speed: m/s, range of drivers' desired speeds.
        yield_probability: chance that a driver is a yielding type.
        yield_share: ``(lo, hi)``: each task draws its own chance, uniform in this range,
            in place of ``yield_probability`` (training on varied traffic); None: the
            fixed ``yield_probability`` (and the random draws of every earlier task).
    """

    layouts: tuple[str, ...] = ('A',)
    min_vehicles: int = 3
    max_vehicles: int = 5
    ego_dist_before_stop: tuple[float, float] = (10.0, 35.0)
    ego_speed: tuple[float, float] = (0.0, 5.0)
    first_dist_before_stop: tuple[float, float] = (5.0, 60.0)
    gap: tuple[float, float] = (8.0, 45.0)
    desired_speed: tuple[float, float] = (8.0, 13.9)
    speed_noise: tuple[float, float] = (0.0, 1.0)
    headway: tuple[float, float] = (0.8, 2.0)
    a_max: tuple[float, float] = (1.2, 2.5)
    b_comf: tuple[float, float] = (1.5, 3.0)
    min_gap: tuple[float, float] = (1.5, 3.0)
    yield_probability: float = 0.7
    yield_share: tuple[float, float] | None = None
    reaction_distance: tuple[float, float] = (8.0, 35.0)
    length: tuple[float, float] = (4.2, 5.0)
    width: tuple[float, float] = (1.8, 2.0)

    def __post_init__(self) -> None:
        """Check the ranges."""
        if not 1 <= self.min_vehicles <= self.max_vehicles:
            raise ValueError('need 1 <= min_vehicles <= max_vehicles, got '
                             f'{self.min_vehicles}, {self.max_vehicles}')
        if not self.layouts:
            raise ValueError('layouts must name at least one layout')
        if self.yield_share is not None and not 0 <= self.yield_share[0] <= \
                self.yield_share[1] <= 1:
            raise ValueError(f'yield_share must be (lo, hi) with 0 <= lo <= hi <= 1, got '
                             f'{self.yield_share}')


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def sample_task(rng: np.random.Generator, cfg: ScenarioConfig) -> Task:
    """Draw one task; every random number comes from ``rng`` in a fixed order."""
    layout_name = cfg.layouts[int(rng.integers(len(cfg.layouts)))]
    layout: Layout = get_layout(layout_name)
    n = int(rng.integers(cfg.min_vehicles, cfg.max_vehicles + 1))
    ego_s = layout.ego_stop_line_s - _u(rng, cfg.ego_dist_before_stop)
    ego_speed = _u(rng, cfg.ego_speed)
    p_yield = cfg.yield_probability if cfg.yield_share is None else _u(rng, cfg.yield_share)
    lanes = layout.params.lanes
    queue_end: dict[int, float] = {}          # lane -> rear of the last placed vehicle
    vehicles = []
    for _ in range(n):
        lane = int(rng.integers(lanes))
        routes = layout.routes_for_lane(lane)
        route = routes[int(rng.integers(len(routes)))]
        length = _u(rng, cfg.length)
        width = _u(rng, cfg.width)
        driver = Driver(desired_speed=_u(rng, cfg.desired_speed),
                        speed_noise=_u(rng, cfg.speed_noise), headway=_u(rng, cfg.headway),
                        a_max=_u(rng, cfg.a_max), b_comf=_u(rng, cfg.b_comf),
                        min_gap=_u(rng, cfg.min_gap),
                        yields=bool(rng.random() < p_yield),
                        reaction_distance=_u(rng, cfg.reaction_distance))
        if lane in queue_end:
            front = queue_end[lane] - _u(rng, cfg.gap)
        else:
            front = layout.other_stop_line_s - _u(rng, cfg.first_dist_before_stop)
        s = front - 0.5 * length
        queue_end[lane] = s - 0.5 * length
        speed = driver.desired_speed * float(rng.uniform(0.7, 1.0))
        vehicles.append(VehicleSpec(lane=lane, route=route, path_s=s,
                                    speed=speed, length=length, width=width, driver=driver))
    return Task(layout=layout_name, ego_s=ego_s, ego_speed=ego_speed, vehicles=tuple(vehicles))

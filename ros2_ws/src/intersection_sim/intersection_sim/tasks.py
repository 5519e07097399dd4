"""Task families for meta-learning: a task is a distribution of episodes, not one scenario.

A :class:`TrafficTask` fixes what a driver population, a traffic density and an
intersection are like, and leaves the rest of each episode random: where the vehicles
start, their routes, and every individual driver drawn from the population. Most of what
tells two tasks apart cannot be seen in one frame. Yielding, reaction distance,
aggressiveness (IDM's maximum acceleration, comfortable braking and standstill gap) and
headway only show in how the vehicles behave over time; desired speeds show a little in
the initial speeds. So a policy can only find out which task it is in by driving in it.
The paper's generalisation splits are two of the families: other intersections (trained
on layout A, tested on B and C) and denser traffic (trained with 3-4 vehicles, tested
with 5).

The parameters of a task (:class:`TrafficTask`):

* ``yield_share``: the chance that a driver yields to the ego (the default generator's
  is 0.7).
* ``reaction``, ``headway``, ``speed``, ``aggressiveness``, each in [0, 1]: where the
  task's window sits inside the default generator's range. A window is
  :data:`WINDOW` (30 %) of the default range wide: 0 is the low end, 1 the high end.
  The ranges are the reaction distance (8-35 m), the time headway (0.8-2 s) and the
  desired speed (8-13.9 m/s). ``aggressiveness`` moves three windows together: the
  maximum acceleration (1.2-2.5 m/s^2) and the comfortable deceleration (1.5-3 m/s^2) up,
  the standstill gap (1.5-3 m) down.
* ``layout`` and ``vehicles``: the intersection and the inclusive range of oncoming
  vehicles.

The task sets (:func:`task_set`) are drawn from fixed seeds, task ``i`` of a set from
``default_rng(set_seed + i)``, in disjoint seed ranges:

* ``train``: layout A, 3-4 vehicles, random populations (``yield_share`` uniform in
  [0, 1], each window uniform). The tasks meta-training draws from.
* ``population``: new populations drawn in the same way, layout A, 3-4 vehicles. The
  meta-test on new traffic.
* ``density``: new populations with exactly 5 vehicles, layout A. The paper's "learned
  with 4, adapts to 5".
* ``B`` and ``C``: new populations, 3-4 vehicles, on layouts B and C. The paper's
  "train on A, test on B and C".

Episode ``j`` of a task is the scenario that :meth:`TrafficTask.scenario` draws from
seed :meth:`TrafficTask.episode_seed` ``(j)``: the engine draws it with the episode's own
generator (``reset(seed, scenario=task.scenario_config())``), which then goes on to drive
the drivers' speed noise, as for every other episode. The seeds of different tasks never meet,
and they never meet the scenario banks of :mod:`tmaml_planner.rollout`. Episodes below
:data:`EVAL_EPISODE_OFFSET` are for training and adaptation. Those from it on are for
evaluation and are never trained or adapted on.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from intersection_sim.scenario import ScenarioConfig, Task, sample_task

WINDOW = 0.3
"""A task's window on one driver parameter: this share of the default range."""

EPISODES_PER_TASK = 100_000
"""Episode seeds reserved per task: task seeds are spaced this far apart."""
EVAL_EPISODE_OFFSET = 50_000
"""Episodes ``j >= EVAL_EPISODE_OFFSET`` of a task are its evaluation episodes."""

TASK_SET_SEEDS = {'train': 0, 'population': 10_000, 'density': 20_000, 'B': 30_000,
                  'C': 40_000}
"""First seed of each task set; a set holds at most 10,000 tasks."""
_TASK_SEED_BASE = 10_000_000
"""Task seeds start here. Episode seeds are ``task_seed * EPISODES_PER_TASK + j``,
at least 1e12, above every scenario bank's seeds."""
HELD_OUT_SETS = ('population', 'density', 'B', 'C')
"""The sets a meta-trained policy is tested on; none of their tasks is a ``train`` task."""


def _window(lo_hi: tuple[float, float], position: float) -> tuple[float, float]:
    lo, hi = lo_hi
    width = WINDOW * (hi - lo)
    start = lo + position * (hi - lo - width)
    return (start, start + width)


@dataclass(frozen=True)
class TrafficTask:
    """A task: a driver population, a traffic density and an intersection.

    Attributes:
        name: e.g. ``train/3``: the set and the index in it.
        seed: the task's seed; its episodes' seeds are derived from it.
        layout: the intersection.
        vehicles: inclusive range of oncoming vehicles.
        yield_share: chance that a driver yields to the ego.
        reaction, headway, speed, aggressiveness: in [0, 1], the position of the task's
            window inside the default range (module docstring).
    """

    name: str
    seed: int
    layout: str
    vehicles: tuple[int, int]
    yield_share: float
    reaction: float
    headway: float
    speed: float
    aggressiveness: float

    def __post_init__(self) -> None:
        """Check the parameters."""
        for key in ('yield_share', 'reaction', 'headway', 'speed', 'aggressiveness'):
            v = getattr(self, key)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f'task {self.name}: {key} must be in [0, 1], got {v}')

    def scenario_config(self, base: ScenarioConfig | None = None) -> ScenarioConfig:
        """Return the scenario generator of this task (``base``'s other ranges kept)."""
        b = base or ScenarioConfig()
        g = self.aggressiveness
        return replace(
            b, layouts=(self.layout,), min_vehicles=self.vehicles[0],
            max_vehicles=self.vehicles[1], yield_probability=self.yield_share,
            yield_share=None,
            reaction_distance=_window(b.reaction_distance, self.reaction),
            headway=_window(b.headway, self.headway),
            desired_speed=_window(b.desired_speed, self.speed),
            a_max=_window(b.a_max, g), b_comf=_window(b.b_comf, g),
            min_gap=_window(b.min_gap, 1.0 - g))

    def episode_seed(self, j: int) -> int:
        """Seed of episode ``j`` of this task (``0 <= j < EPISODES_PER_TASK``)."""
        if not 0 <= j < EPISODES_PER_TASK:
            raise ValueError(f'episode index must be in [0, {EPISODES_PER_TASK}), got {j}')
        return self.seed * EPISODES_PER_TASK + int(j)

    def scenario(self, j: int, base: ScenarioConfig | None = None) -> Task:
        """Return episode ``j``'s scenario, as the engine draws it for that episode."""
        rng = np.random.default_rng(self.episode_seed(j))
        return sample_task(rng, self.scenario_config(base))

    def eval_episodes(self, n: int) -> list[int]:
        """Return the indices of this task's first ``n`` evaluation episodes."""
        return [EVAL_EPISODE_OFFSET + i for i in range(n)]


def make_task(set_name: str, index: int) -> TrafficTask:
    """Return task ``index`` of the set ``set_name`` (:data:`TASK_SET_SEEDS`)."""
    if set_name not in TASK_SET_SEEDS:
        raise ValueError(f'unknown task set {set_name!r}; known: {sorted(TASK_SET_SEEDS)}')
    if not 0 <= index < 10_000:
        raise ValueError(f'task index must be in [0, 10000), got {index}')
    seed = _TASK_SEED_BASE + TASK_SET_SEEDS[set_name] + int(index)
    rng = np.random.default_rng(seed)
    # The draws, in a fixed order: population first, so that the held-out sets differ
    # from the training set only in the parameters their family changes.
    yield_share, reaction, headway, speed, aggressiveness = (float(x) for x in rng.random(5))
    layout = set_name if set_name in ('B', 'C') else 'A'
    vehicles = (5, 5) if set_name == 'density' else (3, 4)
    return TrafficTask(name=f'{set_name}/{index}', seed=seed, layout=layout,
                       vehicles=vehicles, yield_share=yield_share, reaction=reaction,
                       headway=headway, speed=speed, aggressiveness=aggressiveness)


def task_set(set_name: str, n: int) -> list[TrafficTask]:
    """Return the first ``n`` tasks of the set ``set_name``."""
    return [make_task(set_name, i) for i in range(n)]

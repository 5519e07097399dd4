"""Simulator throughput: one IntersectionEnv against BatchedIntersectionEnv, frames included.

A benchmark, not a test. In one process, one after another:

* single: one IntersectionEnv, ``step`` + ``make_frame`` per decision step;
* batched B: one BatchedIntersectionEnv of B slots, ``step`` + ``make_frames`` of the
  running slots per batched step, for B in ``--sizes``.

Both run the same action schedule (``ACCEL_MEAN + ACCEL_AMP * sin(0.3 t)``, ``t`` the
episode's step) on episodes seeded SEED, SEED + 1, ...; finished episodes are reset with
the next seed (resets included in the time). The figure is decision steps of one scenario
per second of wall time (a batched step of B running slots counts B).
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

# The pure core from the source tree (as the tests import it), so no rebuild is needed.
_SRC = Path(__file__).resolve().parents[1] / 'ros2_ws' / 'src'
sys.path[:0] = [str(_SRC / 'intersection_sim'), str(_SRC / 'tmaml_planner')]

from intersection_sim.batched import BatchedIntersectionEnv  # noqa: E402
from intersection_sim.env import IntersectionEnv, SimConfig  # noqa: E402
from tmaml_planner.features import make_frame, make_frames  # noqa: E402

SEED = 1000
ACCEL_MEAN, ACCEL_AMP, ACCEL_FREQ = 1.0, 2.0, 0.3
SCHEDULE = ACCEL_MEAN + ACCEL_AMP * np.sin(ACCEL_FREQ * np.arange(1000))


def bench_single(steps: int, config: SimConfig) -> dict[str, float]:
    """Run ``steps`` decision steps of one IntersectionEnv with frames."""
    env = IntersectionEnv(config)
    seed = SEED
    make_frame(env.reset(seed=seed)[0])
    t = episodes = 0
    start = time.perf_counter()
    for _ in range(steps):
        snap, _, term, trunc, _ = env.step(float(SCHEDULE[t]))
        make_frame(snap)
        t += 1
        if term or trunc:
            seed += 1
            episodes += 1
            make_frame(env.reset(seed=seed)[0])
            t = 0
    wall = time.perf_counter() - start
    return {'steps': steps, 'episodes_finished': episodes, 'wall_s': wall,
            'steps_per_s': steps / wall}


def bench_batched(num_envs: int, steps: int, config: SimConfig) -> dict[str, float]:
    """Run about ``steps`` scenario steps on ``num_envs`` slots with frames."""
    env = BatchedIntersectionEnv(num_envs, config)
    next_seed = SEED
    for i in range(num_envs):
        env.reset(i, next_seed)
        next_seed += 1
    make_frames(env)
    done = episodes = 0
    start = time.perf_counter()
    while done < steps:
        actions = SCHEDULE[env.step_count]
        res = env.step(actions)
        done += int(res.stepped.sum())
        finished = np.flatnonzero(res.stepped & ~env.running)
        for i in finished.tolist():
            env.reset(i, next_seed)
            next_seed += 1
        episodes += len(finished)
        make_frames(env)
    wall = time.perf_counter() - start
    return {'num_envs': num_envs, 'steps': done, 'episodes_finished': episodes,
            'wall_s': wall, 'steps_per_s': done / wall}


@dataclass(frozen=True)
class BenchOptions:
    """Size of the benchmark.

    Attributes:
        steps: scenario steps per run.
        sizes: batch sizes B of the batched runs.
        json: print the results as JSON too.
    """

    steps: int = 3000
    sizes: tuple[int, ...] = (1, 16, 64)
    json: bool = False


def main(argv: Sequence[str] | None = None) -> None:
    """Parse arguments, run the benchmarks, print a table and JSON."""
    args = tyro.cli(BenchOptions, description=__doc__, args=argv)
    config = SimConfig()
    # Warm up caches (layouts, numpy dispatch) outside the timed runs.
    bench_single(50, config)
    bench_batched(4, 50, config)
    single = bench_single(args.steps, config)
    # At least 150 batched steps per size, so every slot runs through several episodes.
    rows = [bench_batched(b, max(args.steps, 150 * b), config) for b in args.sizes]
    print(f'python {platform.python_version()}, numpy {np.__version__}, '
          f'{os.cpu_count()} cores, {platform.processor() or platform.machine()}')
    print(f'{"run":>12} {"steps":>8} {"episodes":>8} {"steps/s":>10} {"x single":>9}')
    print(f'{"single":>12} {single["steps"]:>8} {single["episodes_finished"]:>8} '
          f'{single["steps_per_s"]:>10.0f} {1.0:>9.2f}')
    for r in rows:
        print(f'{"batched " + str(r["num_envs"]):>12} {r["steps"]:>8} '
              f'{r["episodes_finished"]:>8} {r["steps_per_s"]:>10.0f} '
              f'{r["steps_per_s"] / single["steps_per_s"]:>9.2f}')
    if args.json:
        print(json.dumps({'single': single, 'batched': rows}))
    assert all(math.isfinite(r['steps_per_s']) for r in rows)


if __name__ == '__main__':
    main()

"""Simulator throughput: the one-slot IntersectionEnv and engine batches, frames included.

A benchmark, not a test. In one process, one after another:

* single: one IntersectionEnv (the engine's one-slot view, the sim node's engine),
  ``step`` + ``make_frame`` per decision step;
* batched B: one BatchedIntersectionEnv of B slots, ``step`` + ``make_frames`` of the
  running slots per batched step, for B in ``--sizes``;
* reference: the same ``single`` run of the separate single-scenario IntersectionEnv from
  before the engine merge (commit ``--reference``), checked out by ``git archive`` into a
  temporary directory and run in a subprocess, alternated with ``single`` ``--repeats``
  times (best of each kept: the cores are shared); the one-slot view's speed is printed
  relative to it and to real time (one step per decision period).

All run the same action schedule (``ACCEL_MEAN + ACCEL_AMP * sin(0.3 t)``, ``t`` the
episode's step) on episodes seeded SEED, SEED + 1, ...; finished episodes are reset with
the next seed (resets included in the time). The figure is decision steps of one scenario
per second of wall time (a batched step of B running slots counts B).
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tyro

# The pure core from the source tree (as the tests import it), so no rebuild is needed.
_ROOT = Path(__file__).resolve().parents[1]
_SRC = _ROOT / 'ros2_ws' / 'src'
sys.path[:0] = [str(_SRC / 'intersection_sim'), str(_SRC / 'tmaml_planner')]

from intersection_sim.engine import BatchedIntersectionEnv, SimConfig  # noqa: E402
from intersection_sim.env import IntersectionEnv  # noqa: E402
from tmaml_planner.features import make_frame, make_frames  # noqa: E402

SEED = 1000
REFERENCE = '779e394'   # the last commit with a separate single-scenario IntersectionEnv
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


_REFERENCE_RUN = """
import json, sys
sys.path.insert(0, sys.argv[1])
import bench_batched as old
config = old.SimConfig()
old.bench_single(50, config)
print(json.dumps(old.bench_single(int(sys.argv[2]), config)))
"""


class Reference:
    """The ``single`` part of this benchmark on the code of commit ``rev``, in a subprocess.

    ``git archive`` puts the commit's packages and benchmark in a temporary directory;
    :meth:`run` runs its ``bench_single`` there (its own imports, not this tree's).
    """

    def __init__(self, rev: str) -> None:
        """Check out ``rev``; ``ok`` is False (reason on stderr) without git or the commit."""
        self.rev = rev
        self._tmp = tempfile.TemporaryDirectory(prefix='bench-ref-')
        archive = subprocess.run(
            ['git', '-C', str(_ROOT), 'archive', rev, 'ros2_ws/src/intersection_sim',
             'ros2_ws/src/tmaml_planner', 'scripts/bench_batched.py'],
            capture_output=True, check=False)
        self.ok = archive.returncode == 0
        if not self.ok:
            print(f'reference {rev} skipped: git archive failed: '
                  f'{archive.stderr.decode().strip()}', file=sys.stderr)
            return
        subprocess.run(['tar', '-x', '-C', self._tmp.name], input=archive.stdout, check=True)

    def run(self, steps: int) -> dict[str, Any]:
        """Return the reference's ``bench_single(steps)`` figures."""
        out = subprocess.run(
            [sys.executable, '-c', _REFERENCE_RUN, str(Path(self._tmp.name) / 'scripts'),
             str(steps)],
            capture_output=True, text=True, check=True, env=dict(os.environ, PYTHONPATH=''))
        figures: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
        return figures

    def close(self) -> None:
        """Remove the checkout."""
        self._tmp.cleanup()


@dataclass(frozen=True)
class BenchOptions:
    """Size of the benchmark.

    Attributes:
        steps: scenario steps per run.
        sizes: batch sizes B of the batched runs.
        json: print the results as JSON too.
        reference: commit of the former single env to compare with ('' skips it).
        repeats: single and reference runs, alternated; the best of each is shown.
    """

    steps: int = 3000
    sizes: tuple[int, ...] = (1, 16, 64)
    json: bool = False
    reference: str = REFERENCE
    repeats: int = 3


def main(argv: Sequence[str] | None = None) -> None:
    """Parse arguments, run the benchmarks, print a table and JSON."""
    args = tyro.cli(BenchOptions, description=__doc__, args=argv)
    config = SimConfig()
    # Warm up caches (layouts, numpy dispatch) outside the timed runs.
    bench_single(50, config)
    bench_batched(4, 50, config)
    ref_env = Reference(args.reference) if args.reference else None
    singles, refs = [], []
    for _ in range(max(args.repeats, 1)):
        singles.append(bench_single(args.steps, config))
        if ref_env is not None and ref_env.ok:
            refs.append(ref_env.run(args.steps))
    if ref_env is not None:
        ref_env.close()
    single = max(singles, key=lambda r: r['steps_per_s'])
    ref = max(refs, key=lambda r: r['steps_per_s']) if refs else None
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
    real_time = 1.0 / config.limits.dt
    print(f'single: {single["steps_per_s"] / real_time:.0f}x real time '
          f'({real_time:.0f} decision steps/s)')
    if ref is not None:
        print(f'reference single env ({args.reference}): {ref["steps_per_s"]:.0f} steps/s; '
              f'one-slot view / reference = {single["steps_per_s"] / ref["steps_per_s"]:.2f} '
              f'(best of {len(refs)} alternated runs each)')
    if args.json:
        print(json.dumps({'single': single, 'batched': rows, 'reference': ref}))
    assert all(math.isfinite(r['steps_per_s']) for r in rows)


if __name__ == '__main__':
    main()

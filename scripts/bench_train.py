"""Training throughput: one T-DDPG run against a population of N seeds in one process.

A benchmark, not a test. In one process, one after another, each in a fresh temporary
folder, all with the same configuration (TrainConfig's defaults, T-DDPG, 1 update per
environment step, a short warm-up, tests only at the start; ``--maml``: the ``cleanrl``
grid's T-MAML-DDPG instead, second order on the shared critic at 1 update per step;
``--task-critic``: the ``meta`` preset's T-MAML-DDPG, the task-critic step on 200 training
tasks at its 0.25 updates per step unless ``--updates-per-step`` says otherwise):

* single: today's :class:`~tmaml_planner.learning.sim_training.Trainer`, seed 0;
* population 1: :class:`~tmaml_planner.learning.population.PopulationTrainer`, seed 0;
* population N: the population trainer, seeds 0 .. N-1.

Each trains ``--episodes`` episodes per seed (about 170 steps each once the policy passes;
the environment steps done are printed). The figure is gradient updates per second of
wall time, summed over the members; ``ratio`` is population N over single. The last line
printed is a JSON object.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import tyro

_ROOT = Path(__file__).resolve().parents[1]
_SRC = _ROOT / 'ros2_ws' / 'src'
sys.path[:0] = [str(_SRC / 'intersection_sim'), str(_SRC / 'tmaml_planner')]

import torch  # noqa: E402

from tmaml_planner.learning.population import PopulationTrainer  # noqa: E402
from tmaml_planner.learning.sim_training import TrainConfig, Trainer  # noqa: E402


@dataclass(frozen=True)
class BenchOptions:
    """Size of the benchmark.

    Attributes:
        seeds: members N of the population run.
        episodes: training episodes per seed.
        warmup_steps: random warm-up steps per seed (no updates during them).
        updates_per_step: gradient updates per environment step.
        threads: torch intra-op threads of the population runs.
        single_threads: torch intra-op threads of the single run (0: as ``threads``).
        flush_denormal: TrainConfig.flush_denormal for every run.
        device: torch device of the population runs ('cpu' or 'cuda'; single is on cpu).
        skip_single_population: do not run the population of one.
        profile: also profile the population-N run (cProfile) and print where its time
            goes (the functions with the most own time, as shares of the run).
        maml: benchmark T-MAML-DDPG (the shared-critic inner step, second order) instead
            of T-DDPG; updates are the critic's TD steps, and each run's meta-updates are
            printed too.
        task_critic: benchmark T-MAML-DDPG with the task-critic step (maml.adaptation
            task_critic, train_tasks 200) instead of T-DDPG, counted as ``maml`` is.
    """

    seeds: int = 5
    episodes: int = 24
    warmup_steps: int = 500
    updates_per_step: float | None = None
    threads: int = 1
    single_threads: int = 0
    flush_denormal: bool = True
    device: str = 'cpu'
    skip_single_population: bool = False
    profile: bool = False
    maml: bool = False
    task_critic: bool = False


def _timed(make: Any, profile: Any = None) -> tuple[Any, float]:
    trainer = make()
    start = time.perf_counter()
    if profile is not None:
        profile.enable()
    trainer.train(progress=False)
    if profile is not None:
        profile.disable()
    return trainer, time.perf_counter() - start


def _print_profile(profile: Any, wall: float, calls: int, top: int = 12) -> None:
    """Print the functions with the most own time: share of the run, ms per update step."""
    import pstats
    stats = pstats.Stats(profile).stats        # type: ignore[attr-defined]
    rows = sorted(((tt, nc, f) for f, (_, nc, tt, _, _) in stats.items()), reverse=True)
    print(f'profile of the population run: {wall:.1f} s, {calls} update steps '
          f'(own time per function)')
    for tt, nc, (file, line, name) in rows[:top]:
        where = name if file == '~' else f'{Path(file).name}:{line}({name})'
        print(f'  {100 * tt / wall:5.1f} %  {1e3 * tt / max(calls, 1):6.2f} ms/step  '
              f'{nc:>8} calls  {where}')


def main(argv: Sequence[str] | None = None) -> None:
    """Run the three trainings and print a table and the JSON line."""
    args = tyro.cli(BenchOptions, description=__doc__, args=argv)
    single_threads = args.single_threads or args.threads
    ups = args.updates_per_step if args.updates_per_step is not None else (
        0.25 if args.task_critic else 1.0)
    cfg = TrainConfig(algorithm='t_maml_ddpg' if args.maml or args.task_critic else 't_ddpg',
                      episodes=args.episodes,
                      warmup_steps=args.warmup_steps, updates_per_step=ups,
                      eval_every=10 * args.episodes, test_bank_size=2,
                      checkpoint_every=10 * args.episodes, torch_threads=args.threads,
                      flush_denormal=args.flush_denormal,
                      train_tasks=200 if args.task_critic else 0)
    if args.task_critic:
        cfg = replace(cfg, maml=replace(cfg.maml, adaptation='task_critic'))
    results: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory(prefix='bench-train-') as tmp:
        root = Path(tmp)
        single, wall = _timed(lambda: Trainer(replace(cfg, seed=0,
                                                      torch_threads=single_threads),
                                              root / 'single', tensorboard=False))
        results['single'] = {'updates': single.agent.updates,
                             'meta_updates': getattr(single.agent, 'meta_updates', 0),
                             'env_steps': single.state.env_steps, 'wall_s': wall}
        sizes = [args.seeds] if args.skip_single_population else [1, args.seeds]
        profile = None
        for n in sizes:
            seeds = list(range(n))
            if args.profile and n == args.seeds:
                import cProfile
                profile = cProfile.Profile()
            pop, wall = _timed(lambda seeds=seeds: PopulationTrainer(
                cfg, seeds, [root / f'pop{len(seeds)}' / f's{s}' for s in seeds],
                device=args.device), profile)
            results[f'population_{n}'] = {'updates': int(pop.agent.updates.sum()),
                                          'meta_updates': int(pop.agent.meta_updates.sum()),
                                          'env_steps': sum(m.state.env_steps
                                                           for m in pop.members),
                                          'update_steps': int(pop.agent.update_steps),
                                          'wall_s': wall}
    for r in results.values():
        r['updates_per_s'] = r['updates'] / r['wall_s']
    print(f'python {platform.python_version()}, torch {torch.__version__}, '
          f'{os.cpu_count()} cores, torch threads {single_threads} (single) / '
          f'{args.threads} (population), flush_denormal {args.flush_denormal}, '
          f'device {args.device}')
    print(f'{"run":>14} {"env steps":>10} {"updates":>8} {"meta":>7} {"wall s":>8} '
          f'{"updates/s":>10}')
    for name, r in results.items():
        print(f'{name:>14} {r["env_steps"]:>10} {r["updates"]:>8} {r["meta_updates"]:>7} '
              f'{r["wall_s"]:>8.1f} {r["updates_per_s"]:>10.0f}')
    if profile is not None:
        pop_run = results[f'population_{args.seeds}']
        _print_profile(profile, pop_run['wall_s'], int(pop_run['update_steps']))
    single_ups = results['single']['updates_per_s']
    pop_ups = results[f'population_{args.seeds}']['updates_per_s']
    print(json.dumps({'seeds': args.seeds, 'updates_per_step': ups,
                      'algorithm': cfg.algorithm, 'adaptation': cfg.maml.adaptation,
                      'single_updates_per_s': round(single_ups, 1),
                      'population_updates_per_s': round(pop_ups, 1),
                      'ratio': round(pop_ups / single_ups, 2),
                      'device': args.device, 'threads': args.threads,
                      'single_threads': single_threads,
                      'flush_denormal': args.flush_denormal,
                      'episodes_per_seed': args.episodes, 'runs': results}))


if __name__ == '__main__':
    main()

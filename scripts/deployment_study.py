"""Which deployment step adapts? Step size, step count and critic fit, chosen on training tasks.

    python scripts/deployment_study.py --preset meta      # after experiments.py train

The ``meta`` preset adapts every model with one setting, the step T-MAML-DDPG is
meta-trained for: a task critic fitted by 10 Adam steps, then one actor step at inner
learning rate 0.05. With it, adaptation does not help, and 10 actor steps at that rate
collapse the meta-trained actor on some tasks. This study asks whether another
deployment step helps, without choosing it on the tasks it is judged on:

1. Every trained run of the labels (T-MAML-DDPG with the task critic, T-DDPG) adapts
   with each setting of :data:`SETTINGS` to the first ``--tasks`` tasks of each set,
   K in :data:`SHOTS` support episodes (the protocol of
   :func:`tmaml_planner.learning.few_shot.few_shot`: the same support episodes for every
   setting, 200 fresh evaluation episodes per task, K).
2. **Selection** on the ``train`` set: tasks the runs trained on, but evaluated on their
   fresh episodes, which no run has seen. Per label, the setting with the largest mean
   gain in pass rate over the unadapted actor at the largest K.
3. **Test** on the held-out sets (``--sets``): the gain of each setting, the selected
   one marked, as a mean over seeds with a 95 % paired t-interval (per seed, the mean
   over the set's tasks of adapted minus unadapted pass rate).

Results are cached next to each run (``deployment_<set>.json``, keyed by the training
state's SHA-256, the code and the protocol) and written to
``docs/results/<preset>/deployment.{json,md}``. Every job is a Ray task of 1 CPU, as
in ``experiments.py``.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
import experiments  # noqa: E402  (the runner's presets, folders, Ray and intervals)


@dataclass(frozen=True)
class Setting:
    """One deployment step: the task critic's fit, then the actor's SGD steps."""

    inner_lr: float
    actor_steps: int
    critic_fit_steps: int

    @property
    def name(self) -> str:
        """E.g. ``lr 0.05, 1 step, fit 10``."""
        steps = 'step' if self.actor_steps == 1 else 'steps'
        return (f'lr {self.inner_lr:g}, {self.actor_steps} {steps}, '
                f'fit {self.critic_fit_steps}')


SETTINGS = (Setting(0.05, 1, 10),      # the protocol's: what T-MAML-DDPG is trained for
            Setting(0.05, 1, 100),     # the same step on a better-fitted task critic
            Setting(0.01, 1, 100),     # a fifth of the step
            Setting(0.01, 10, 100))    # ten fifth-size steps: about the protocol's distance
SHOTS = (1, 10)
SELECT_SET = 'train'
LABELS = ('T-MAML-DDPG', 'T-DDPG')
KEYS = ('task', 'shots', 'pass_rate', 'collision_rate', 'timeout_rate', 'mean_return')


def study_task(state_path: str, set_name: str, n_tasks: int,
               eval_episodes: int) -> list[dict[str, Any]]:
    """Body of one Ray task: one run adapted to ``n_tasks`` of a set with every setting."""
    import torch

    from intersection_sim.tasks import make_task
    from tmaml_planner.learning.few_shot import few_shot, load_trained
    torch.set_num_threads(experiments.EVAL_TASK_CPUS)
    agent, cfg = load_trained(state_path)
    rows: list[dict[str, Any]] = []
    for i in range(n_tasks):
        task = make_task(set_name, i)
        for row in few_shot(agent, cfg, task, shots=(0,), eval_episodes=eval_episodes,
                            seed=cfg.seed):
            rows.append({k: row[k] for k in KEYS} | {'setting': None})
        for s in SETTINGS:
            maml = replace(experiments.FEW_SHOT_ADAPTATION, inner_lr=s.inner_lr,
                           critic_fit_steps=s.critic_fit_steps)
            for row in few_shot(agent, cfg, task, shots=SHOTS, eval_episodes=eval_episodes,
                                adaptation=maml, steps=s.actor_steps, seed=cfg.seed):
                rows.append({k: row[k] for k in KEYS} | {'setting': s.name})
    return rows


def gains(rows: list[dict[str, Any]], setting: str, k: int) -> tuple[float, float]:
    """Return a run's mean over tasks of the adapted pass rate and of its gain over K = 0."""
    base = {r['task']: r['pass_rate'] for r in rows if r['setting'] is None}
    mine = [r for r in rows if r['setting'] == setting and r['shots'] == k]
    if not mine or set(base) != {r['task'] for r in mine}:
        raise ValueError(f'rows for {setting!r}, K={k} do not cover the unadapted tasks')
    return (float(np.mean([r['pass_rate'] for r in mine])),
            float(np.mean([r['pass_rate'] - base[r['task']] for r in mine])))


def summarise(per_run: dict[tuple[str, int, str], list[dict[str, Any]]],
              sets: Sequence[str]) -> dict[str, Any]:
    """Return the table (per label, setting, set, K: means and intervals) and the selection."""
    table = []
    labels = sorted({label for label, _, _ in per_run})
    for label in labels:
        for set_name in (SELECT_SET, *sets):
            seeds = sorted(s for lb, s, st in per_run if lb == label and st == set_name)
            if not seeds:
                continue
            base = [float(np.mean([r['pass_rate'] for r in per_run[(label, s, set_name)]
                                   if r['setting'] is None])) for s in seeds]
            for setting in SETTINGS:
                for k in SHOTS:
                    pg = [gains(per_run[(label, s, set_name)], setting.name, k) for s in seeds]
                    table.append({'policy': label, 'set': set_name, 'setting': setting.name,
                                  'shots': k, 'seeds': len(seeds),
                                  'unadapted': experiments.mean_ci(base),
                                  'pass_rate': experiments.mean_ci([p for p, _ in pg]),
                                  'gain': experiments.mean_ci([g for _, g in pg])})
    kmax = max(SHOTS)
    selected = {}
    for label in labels:
        cands = [r for r in table if r['policy'] == label and r['set'] == SELECT_SET
                 and r['shots'] == kmax]
        if cands:
            selected[label] = max(cands, key=lambda r: r['gain'][0])['setting']
    return {'table': table, 'selected': selected, 'select_set': SELECT_SET,
            'select_shots': kmax}


def verdict(ci: Sequence[float], seeds: int) -> str:
    """Return ``helps`` / ``hurts`` when the interval excludes zero, else ``not shown``."""
    if seeds < experiments.MIN_CLAIM_SEEDS:
        return f'not measured (fewer than {experiments.MIN_CLAIM_SEEDS} seeds)'
    if ci[1] > 0:
        return 'helps'
    if ci[2] < 0:
        return 'hurts'
    return 'not shown'


def markdown(result: dict[str, Any]) -> str:
    """Return the study as a Markdown table (the selected settings marked)."""
    def pts(ci: Sequence[float]) -> str:
        return f'{100 * ci[0]:+.1f} [{100 * ci[1]:+.1f}, {100 * ci[2]:+.1f}]'

    sel = result['selected']
    lines = [f'# Deployment study ({result["preset"]})', '',
             f'Selected on the `{result["select_set"]}` set (fresh episodes of training '
             f'tasks) at K = {result["select_shots"]}: ' +
             '; '.join(f'{label}: {s}' for label, s in sel.items()) + '.', '',
             '| model | set | setting | K | seeds | unadapted pass | adapted pass | gain, '
             'points [95 % CI] | verdict |',
             '|---|---|---|---|---|---|---|---|---|']
    for r in result['table']:
        mark = ' (selected)' if sel.get(r['policy']) == r['setting'] else ''
        lines.append(f'| {r["policy"]} | {r["set"]} | {r["setting"]}{mark} | {r["shots"]} | '
                     f'{r["seeds"]} | {100 * r["unadapted"][0]:.1f} % | '
                     f'{100 * r["pass_rate"][0]:.1f} % | {pts(r["gain"])} | '
                     f'{verdict(r["gain"], r["seeds"])} |')
    lines += ['', f'{result["tasks"]} tasks per set, {result["eval"]} evaluation episodes per '
              f'task and K; wall time {result["wall_time_s"]:.0f} s.', '']
    return '\n'.join(lines)


@dataclass(frozen=True)
class Options:
    """The study's runs and sets.

    Attributes:
        preset: the experiments preset whose trained runs are adapted.
        labels: the models (legend labels of the preset).
        sets: held-out task sets the selected setting is tested on.
        tasks: tasks per set.
        eval: fresh evaluation episodes per task and K.
        num_cpus: CPUs of the local Ray (None: this process's cores).
    """

    preset: Literal['meta', 'meta-quick'] = 'meta'
    labels: tuple[str, ...] = LABELS
    sets: tuple[str, ...] = ('C',)
    tasks: int = experiments.FEW_SHOT_TASKS
    eval: int = experiments.FEW_SHOT_EVAL
    num_cpus: int | None = None


def run(opts: Options) -> dict[str, Any]:
    """Adapt, select, test; write ``deployment.{json,md}``; return the result."""
    from intersection_sim.tasks import HELD_OUT_SETS
    from tmaml_planner.checkpoint import file_sha256
    if not set(opts.sets) <= set(HELD_OUT_SETS):
        raise SystemExit(f'--sets must be held-out sets {HELD_OUT_SETS}, got {opts.sets}')
    t0 = time.monotonic()
    preset = experiments.make_preset(opts.preset)
    runs = [r for r in preset.runs if r.label in opts.labels and r.group == 'meta'
            and (experiments.run_dir(opts.preset, r) / 'policy.pt').exists()]   # finished
    if not runs:
        raise SystemExit(f'no trained runs of {opts.labels} in the {opts.preset} preset: run '
                         f'`experiments.py train --preset {opts.preset}` first')
    code = experiments.source_fingerprint(training=True)
    protocol = {'settings': [s.name for s in SETTINGS], 'shots': list(SHOTS),
                'tasks': opts.tasks, 'eval': opts.eval,
                'adaptation': repr(experiments.FEW_SHOT_ADAPTATION)}
    where, tasks = [], []
    for r in runs:
        path = experiments.run_dir(opts.preset, r) / 'train_state.pt'
        for set_name in (SELECT_SET, *opts.sets):
            where.append((r.label, r.seed, set_name))
            tasks.append(experiments.CachedTask(
                path.parent / f'deployment_{set_name}.json',
                {'state': file_sha256(path), 'code': code, 'set': set_name, **protocol},
                (str(path), set_name, opts.tasks, opts.eval), f'{r.name} on {set_name}: done'))
    session = experiments.RaySession(None, opts.num_cpus)
    try:
        rows = experiments.run_cached(session, study_task, tasks, log='[deployment]')
    finally:
        session.close()
    per_run = dict(zip(where, rows, strict=True))
    result = {'preset': opts.preset, 'tasks': opts.tasks, 'eval': opts.eval,
              'runs': [r.name for r in runs], **summarise(per_run, opts.sets),
              'wall_time_s': round(time.monotonic() - t0, 1)}
    out = experiments.ROOT / 'docs' / 'results' / opts.preset
    out.mkdir(parents=True, exist_ok=True)
    (out / 'deployment.json').write_text(json.dumps(result, indent=2) + '\n')
    (out / 'deployment.md').write_text(markdown(result))
    print(markdown(result))
    return result


if __name__ == '__main__':
    run(tyro.cli(Options, description=__doc__))

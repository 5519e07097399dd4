"""Whether adaptation helps the product, the gated planner, at a new intersection (issue 11).

    scripts/in_env.sh python scripts/gated_adaptation.py       # needs no training

Issue 11's item 5 asks for a test in which an actor adapted from K episodes recorded at
layout C beats the unadapted one on held-out layout-C scenarios by a stated margin, with
the safety gate on. This study measures how large such a margin could be for the models
we have, before any test states one. It reads only what git keeps: the learning grid's
runs trained behind the 0 s / 0 s gate (:data:`LABELS`; their ``networks.pt``, the actor
and critics, in ``docs/results/learning/runs/``).

Each run, for each of the first ``--tasks`` tasks of the held-out set ``C``:

1. drives K support episodes of the task with its actor, its exploration noise and its
   gate (what sim_node records and trainer_node reads back), and K episodes of the
   ``train`` task with the same index (layout A, a task of the training distribution)
   the same way: the **control**;
2. adapts as trainer_node's ``adapt_from`` does (:func:`adapt_policy`, the task critic
   fitted on the episodes, then one actor step at the run's inner learning rate), with
   the run's own critic fit (:data:`FITS`: 10 Adam steps) and with the 100-step fit the
   deployment study selected, once on the layout-C episodes and once on the control's;
3. evaluates on ``--eval`` fresh episodes of the layout-C task, behind the gate the run
   was trained behind, as planner_node drives it: the unadapted actor, the adapted ones,
   and full acceleration behind the same gate (``always-go``: how fast the gate lets any
   policy go on these episodes).

Gains are per run the mean over tasks, then a 95 % t-interval over the runs (seeds) of
a label: time saved (unadapted minus adapted mean episode time, timeouts counted at the
limit) and pass rate gained. An adaptation that helps because it read the layout-C
episodes saves more time than the control's; one that saves as much from layout-A
episodes has learned nothing of the intersection.

The archived ``networks.pt`` it read were exported before they kept the target networks;
theirs are set to the online ones (a newer ``networks.pt`` brings its own). Targets are
used only for the value of the state after the last step of a support episode that timed
out (:func:`task_data`), and the study counts such episodes (``support_timeouts``).
Results are cached per run (``gated_adaptation.json`` in its run folder, keyed by the file's
SHA-256, the code and the protocol) and written to ``docs/results/gated_adaptation/``.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
import experiments  # noqa: E402  (the runner's presets, archive, Ray and intervals)
from deployment_study import verdict  # noqa: E402  (helps / hurts / not shown)
from gate_eval import write_results  # noqa: E402

PRESET = 'learning'
LABELS = {
    'T-MAML-DDPG +the gated stack +actor cap 2.98 m/s^2 +unadapted actor in the meta-loss':
        'T-MAML-DDPG, unadapted actor in the meta-loss (the default planner)',
    'T-MAML-DDPG +the gated stack +actor cap 2.98 m/s^2': "T-MAML-DDPG, the paper's meta-loss",
    'T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s gate '
    '+actor cap 2.98 m/s^2': 'T-DDPG (fine-tuned the same way)',
}
"""The learning grid's gate-trained rows studied, and their short names in the table."""
SET = 'C'
CONTROL_SET = 'train'
FITS = (10, 100)
"""Adam steps of the task critic's fit: the runs' own (trainer_node's), the study's pick."""
METRICS = ('pass_rate', 'collision_rate', 'timeout_rate', 'mean_episode_time_s',
           'mean_return')
UNADAPTED, ALWAYS_GO = 'unadapted', 'always-go'


def variant(source: str, fit: int) -> str:
    """Name of an adapted actor: ``C, fit 10`` (layout-C episodes) or ``control, fit 10``."""
    return f'{source}, fit {fit}'


def load_adaptable(path: str) -> tuple[Any, Any]:
    """Load a run's agent from ``networks.pt`` (or ``train_state.pt``) for adaptation.

    A ``networks.pt`` exported before it kept the target networks (the archived ones this
    study read) gets the online networks as its targets.
    """
    from tmaml_planner.learning.few_shot import has_targets, load_networks, load_trained
    if Path(path).name == 'train_state.pt' or has_targets(path):
        return load_trained(path)
    agent, cfg = load_networks(path)
    for online in ('actor', 'critic', 'critic2'):
        net = getattr(agent, online, None)
        if net is not None:
            getattr(agent, f'{online}_target').load_state_dict(net.state_dict())
    return agent, cfg


def study_run(path: str, tasks: int, shots: int, eval_episodes: int) -> list[dict[str, Any]]:
    """Body of one Ray task: one run on the first ``tasks`` layout-C tasks (module doc)."""
    from dataclasses import replace

    import torch

    from intersection_sim.tasks import make_task
    from tmaml_planner.learning.agents import Exploration
    from tmaml_planner.learning.few_shot import _period, run_task
    from tmaml_planner.learning.task_adaptation import adapt_policy, task_data
    torch.set_num_threads(experiments.EVAL_TASK_CPUS)
    agent, cfg = load_adaptable(path)
    rows: list[dict[str, Any]] = []
    for i in range(tasks):
        task = make_task(SET, i)
        support: dict[str, list[Any]] = {}
        for source, t in ((SET, task), ('control', make_task(CONTROL_SET, i))):
            rng = np.random.default_rng([cfg.seed, t.seed])
            support[source] = run_task(agent.actor, cfg, t, range(shots),
                                       noise=(Exploration.of(cfg.ddpg, _period(cfg)), rng))
        actors: dict[str, Any] = {UNADAPTED: agent.actor}
        for fit in FITS:
            maml = replace(cfg.maml, adaptation='task_critic', critic_fit_steps=fit)
            for source, eps in support.items():
                actors[variant(source, fit)] = adapt_policy(
                    agent, task_data(agent, eps, cfg.reward_scale), maml)
        timeouts = sum(not e.terminals[-1] for eps in support.values() for e in eps
                       if len(e.terminals))
        rows += evaluate_rows(cfg, task, actors, eval_episodes, timeouts)
    return rows


def evaluate_rows(cfg: Any, task: Any, actors: dict[str, Any], eval_episodes: int,
                  support_timeouts: int, extra: dict[str, dict[str, float]] | None = None
                  ) -> list[dict[str, Any]]:
    """Evaluate ``actors`` and always-go behind the run's gate on fresh episodes of ``task``.

    One row per actor (and :data:`ALWAYS_GO`): the summary's :data:`METRICS` over the
    task's first ``eval_episodes`` evaluation episodes, with ``support_timeouts`` and
    ``extra[name]`` (default none) added.
    """
    from tmaml_planner.learning.few_shot import run_task
    from tmaml_planner.learning.sim_training import training_gate, training_sim_config
    from tmaml_planner.metrics import summarize
    from tmaml_planner.rollout import always_go, run_episodes, task_episodes
    sim = training_sim_config(cfg, None)
    evals = task.eval_episodes(eval_episodes)
    results: dict[str, list[Any]] = {name: run_task(actor, cfg, task, evals)
                                     for name, actor in actors.items()}
    seeds, scenarios = task_episodes([(task, j) for j in evals],
                                     None if sim is None else sim.scenario)
    results[ALWAYS_GO] = run_episodes(seeds, always_go, cfg.frames, config=sim,
                                      stable_slots=cfg.stable_slots, scenarios=scenarios,
                                      gate=training_gate(cfg))
    rows = []
    for name, eps in results.items():
        s = summarize([e.as_dict() for e in eps], policy=name)
        rows.append({'task': task.name, 'policy': name, 'scenarios': len(eps),
                     'support_timeouts': support_timeouts, **(extra or {}).get(name, {}),
                     **{k: float(np.mean([e.episode_return for e in eps]))
                        if k == 'mean_return' else float(s[k]) for k in METRICS}})
    return rows


def per_task(rows: Sequence[dict[str, Any]], policy: str, key: str) -> dict[str, float]:
    """Return ``{task: value}`` of one policy's rows."""
    return {r['task']: r[key] for r in rows if r['policy'] == policy}


def run_gain(rows: Sequence[dict[str, Any]], better: str, base: str, key: str,
             sign: float = 1.0) -> float:
    """Return a run's mean over tasks of ``sign * (better - base)`` in ``key``."""
    a, b = per_task(rows, better, key), per_task(rows, base, key)
    if not a or set(a) != set(b):
        raise ValueError(f'rows of {better!r} and {base!r} do not cover the same tasks')
    return float(np.mean([sign * (a[t] - b[t]) for t in a]))


def summarise(per_run: dict[str, list[list[dict[str, Any]]]],
              settings: Sequence[Any] = FITS, name: Callable[[str, Any], str] = variant,
              column: str = 'fit') -> list[dict[str, Any]]:
    """Return the table: per label and setting, levels and gains with 95 % t-intervals.

    ``per_run``: per label, one list of rows per run (seed). ``settings``: the adaptation
    settings compared (here the critic fits); ``name(source, setting)`` names an adapted
    actor's rows, and each table row keeps its setting under ``column``.
    """
    table = []
    time_key = 'mean_episode_time_s'
    for label, runs in per_run.items():
        def level(policy: str, key: str, rs: list[list[dict[str, Any]]] = runs
                  ) -> tuple[float, float, float]:
            return experiments.mean_ci([float(np.mean(list(per_task(r, policy, key).values())))
                                        for r in rs])

        for setting in settings:
            c, ctrl = name(SET, setting), name('control', setting)
            saved = experiments.mean_ci([run_gain(r, c, UNADAPTED, time_key, -1.0)
                                         for r in runs])
            beyond = experiments.mean_ci([run_gain(r, c, ctrl, time_key, -1.0) for r in runs])
            table.append({
                'policy': label, 'name': LABELS.get(label, label), column: setting,
                'seeds': len(runs),
                'unadapted_time': level(UNADAPTED, time_key),
                'adapted_time': level(c, time_key),
                'always_go_time': level(ALWAYS_GO, time_key),
                'room_s': experiments.mean_ci([run_gain(r, UNADAPTED, ALWAYS_GO, time_key)
                                               for r in runs]),
                'unadapted_pass': level(UNADAPTED, 'pass_rate'),
                'adapted_pass': level(c, 'pass_rate'),
                'collision_rate': max(level(p, 'collision_rate')[0]
                                      for p in (UNADAPTED, c, ctrl)),
                'time_saved_s': saved,
                'control_time_saved_s': experiments.mean_ci(
                    [run_gain(r, ctrl, UNADAPTED, time_key, -1.0) for r in runs]),
                'saved_beyond_control_s': beyond,
                'pass_gain': experiments.mean_ci([run_gain(r, c, UNADAPTED, 'pass_rate')
                                                  for r in runs]),
                'support_timeouts': sum(int(x['support_timeouts']) for r in runs for x in r
                                        if x['policy'] == UNADAPTED),
                'verdict': verdict(saved, len(runs)),
                'verdict_beyond_control': verdict(beyond, len(runs)),
            })
    return table


def markdown(result: dict[str, Any], title: str = 'Adaptation behind the gate',
             setting: Callable[[dict[str, Any]], str] = lambda r: f'critic fit {r["fit"]} steps'
             ) -> str:
    """Return the study's table in Markdown; ``setting(row)`` describes a row's adaptation."""
    def s(ci: Sequence[float], unit: str = ' s') -> str:
        return f'{ci[0]:+.3f} [{ci[1]:+.3f}, {ci[2]:+.3f}]{unit}'

    table = result['table']
    per_label = max(1, len(table) // max(1, len({r['policy'] for r in table})))
    lines = [f'# {title}, layout {SET} ({result["tasks"]} tasks, '
             f'K = {result["shots"]}, {result["eval"]} evaluation episodes each)', '',
             '| model | adaptation | seeds | unadapted / adapted / always-go time (s) | '
             'time saved by adapting on C | by adapting on layout A (control) | C beyond the '
             'control | pass, unadapted -> adapted | verdict (C / beyond control) |',
             '|---|---|---|---|---|---|---|---|---|']
    for r in result['table']:
        lines.append(
            f'| {r["name"]} | {setting(r)} | {r["seeds"]} | '
            f'{r["unadapted_time"][0]:.3f} / {r["adapted_time"][0]:.3f} / '
            f'{r["always_go_time"][0]:.3f} | {s(r["time_saved_s"])} | '
            f'{s(r["control_time_saved_s"])} | {s(r["saved_beyond_control_s"])} | '
            f'{100 * r["unadapted_pass"][0]:.1f} -> {100 * r["adapted_pass"][0]:.1f} % | '
            f'{r["verdict"]} / {r["verdict_beyond_control"]} |')
    lines += ['', "Times are mean episode times (timeouts at the limit), each run's mean "
              'over the tasks; intervals are 95 % t-intervals over seeds. Highest collision '
              'rate of any row: '
              f'{100 * max(r["collision_rate"] for r in result["table"]):.2f} %. Support '
              'episodes that timed out (their last value from the online networks): '
              f'{sum(r["support_timeouts"] for r in table) // per_label}. Wall '
              f'time {result["wall_time_s"]:.0f} s.', '']
    return '\n'.join(lines)


@dataclass(frozen=True)
class Options:
    """The study's size.

    Attributes:
        tasks: layout-C tasks (the first of the set), each with its control task.
        shots: support episodes K per task (and for the control).
        eval: fresh evaluation episodes per task and actor.
        num_cpus: CPUs of the local Ray (None: this process's cores).
    """

    tasks: int = 8
    shots: int = 10
    eval: int = 200
    num_cpus: int | None = None


def run_study(name: str, study: Callable[..., list[dict[str, Any]]], opts: Any,
              protocol: dict[str, Any], summarise_runs: Callable[..., list[dict[str, Any]]],
              render: Callable[[dict[str, Any]], str],
              key: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run ``study`` on every archived run of :data:`LABELS`, cached; summarise and write.

    One Ray task per run: ``study(networks.pt, tasks, shots, eval)``, its rows cached in
    ``<name>.json`` in the run's folder under the file's SHA-256, the code's fingerprint,
    ``protocol`` and ``key``. Then ``summarise_runs(per label, per run, rows)`` makes the
    table, and ``render`` the Markdown written with it to ``docs/results/<name>/``.
    """
    from tmaml_planner.checkpoint import file_sha256
    t0 = time.monotonic()
    preset = experiments.make_preset(PRESET)
    runs = [r for r in preset.runs if r.label in LABELS
            and (experiments.archive_dir(PRESET, r) / 'networks.pt').exists()]
    if not runs:
        raise SystemExit(f'no archived run of {sorted(LABELS)} in docs/results/{PRESET}/runs')
    code = experiments.source_fingerprint(training=True)
    tasks = []
    for r in runs:
        path = experiments.archive_dir(PRESET, r) / 'networks.pt'
        tasks.append(experiments.CachedTask(
            experiments.run_dir(PRESET, r) / f'{name}.json',
            {'networks': file_sha256(path), 'code': code, **protocol, **(key or {})},
            (str(path), opts.tasks, opts.shots, opts.eval), f'{r.name}: done'))
    session = experiments.RaySession(None, opts.num_cpus)
    try:
        stored = experiments.run_cached(session, study, tasks, log=f'[{name}]')
    finally:
        session.close()
    got = {r.name: rows for r, rows in zip(runs, stored, strict=True)}
    per_run: dict[str, list[list[dict[str, Any]]]] = {
        label: [got[r.name] for r in runs if r.label == label] for label in LABELS}
    per_run = {label: rows for label, rows in per_run.items() if rows}
    result = {**protocol, 'runs': [r.name for r in runs], 'table': summarise_runs(per_run),
              'wall_time_s': round(time.monotonic() - t0, 1)}
    text = render(result)
    print(text)
    write_results(experiments.RESULTS / name, result, text)
    return result


def run(opts: Options) -> dict[str, Any]:
    """Adapt, evaluate, summarise; write ``docs/results/gated_adaptation/``."""
    protocol = {'set': SET, 'control': CONTROL_SET, 'fits': list(FITS), 'tasks': opts.tasks,
                'shots': opts.shots, 'eval': opts.eval}
    return run_study('gated_adaptation', study_run, opts, protocol, summarise, markdown)


if __name__ == '__main__':
    run(tyro.cli(Options, description=__doc__))

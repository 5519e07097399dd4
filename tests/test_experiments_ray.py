"""The experiment runner on a local Ray: a tiny grid trains, skips, resumes and evaluates.

One local Ray (2 CPUs, a few seconds to start) serves the whole module; the test checks that
its processes are gone after ``close``.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType

import pytest
from script_loader import load_script

pytestmark = pytest.mark.ray

ROOT = Path(__file__).resolve().parents[1]
# Scalar overrides only: each reaches train as a flag and the run's folder name.
TINY = (('episodes', 8), ('warmup_steps', 200), ('eval_every', 4), ('test_bank_size', 2),
        ('checkpoint_every', 2), ('parallel_episodes', 2), ('replay_size', 5000),
        ('updates_per_step', 0.05), ('ddpg.hidden', (16, 16)), ('ddpg.batch_size', 16))
# Long enough to be interrupted after its first checkpoint.
LONGER = tuple((k, 30 if k == 'episodes' else v) for k, v in TINY)


# A runner process training one run: argv script, source paths, repr of the run, root.
RUNNER = """
import ast, importlib.util, os, sys
from pathlib import Path
sys.path[:0] = sys.argv[2].split(os.pathsep)
spec = importlib.util.spec_from_file_location('ex', sys.argv[1])
ex = importlib.util.module_from_spec(spec)
sys.modules['ex'] = ex
spec.loader.exec_module(ex)
session = ex.RaySession(num_cpus=1)
try:
    ex.train_grid([ex.Run(*ast.literal_eval(sys.argv[3]))], Path(sys.argv[4]), session)
finally:
    session.close()
"""


def _experiments() -> ModuleType:
    return load_script('experiments', 'script_experiments_ray')


def _descendants(pid: int) -> set[int]:
    """PIDs of every living process below ``pid`` (from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / 'stat').read_text()
        except OSError:
            continue
        ppid = int(stat.rpartition(')')[2].split()[1])
        children.setdefault(ppid, []).append(int(entry.name))
    out: set[int] = set()
    todo = [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.add(child)
            todo.append(child)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f'/proc/{pid}/stat').read_text().rpartition(')')[2].split()[0]
    except OSError:
        return False
    return state != 'Z'


def _episodes(path: Path) -> list[int]:
    with path.open() as f:
        return [int(r['episode']) for r in csv.DictReader(f)]


def _interrupt_a_runner(run, root: Path, signum: int = signal.SIGINT) -> None:
    """Train ``run`` under ``root`` in a runner process; signal it after a checkpoint.

    The runner and every process of its local Ray are gone afterwards.
    """
    argv = [sys.executable, '-c', RUNNER, str(ROOT / 'scripts' / 'experiments.py'),
            os.pathsep.join(_src_paths()), repr((run.group, run.label, run.algorithm, run.seed,
                                                 run.overrides)), str(root)]
    state = root / run.name / 'train_state.pt'
    # Python turns SIGINT into KeyboardInterrupt only where it is not ignored at start.
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and proc.poll() is None and not state.exists():
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()[0].decode()
    below = _descendants(proc.pid)
    assert below, 'the runner has its local Ray below it'
    proc.send_signal(signum)
    out = proc.communicate(timeout=60)[0].decode()
    assert proc.returncode != 0 and 'KeyboardInterrupt' in out, out
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(_alive(p) for p in below):
        time.sleep(0.2)
    assert not [p for p in below if _alive(p)], 'the interrupted runner left Ray processes'


def _src_paths() -> list[str]:
    return [str(ROOT / 'ros2_ws' / 'src' / p) for p in ('intersection_sim', 'tmaml_planner')]


# A guard against a hang, not a timing: the test took 170 s on the 2-core machine while two
# training runs and a `make test` shared it, so 180 s failed there once.
@pytest.mark.timeout(480)
def test_tiny_grid_on_a_local_ray_trains_skips_resumes_and_evaluates(tmp_path):
    pytest.importorskip('ray')
    from tmaml_planner.evaluation import bank

    ex = _experiments()
    runs = [ex.Run('main', 'T-DDPG', 't_ddpg', 0, TINY), ex.Run('main', 'DDPG', 'ddpg', 1, LONGER)]
    interrupted = tmp_path / runs[1].name
    _interrupt_a_runner(runs[1], tmp_path)
    assert (interrupted / 'train_state.pt').exists()
    assert not (interrupted / 'policy.pt').exists()

    session = ex.RaySession(num_cpus=2)
    before = _descendants(os.getpid())
    sigterm = signal.getsignal(signal.SIGTERM)
    ray_pids: set[int] = set()
    try:
        t0 = time.monotonic()
        outcomes = {o.name: o for o in ex.train_grid(runs, tmp_path, session)}
        first_s = time.monotonic() - t0
        assert session.started
        for run in runs:
            d = tmp_path / run.name
            o = outcomes[run.name]
            assert o.rc == 0 and not o.skipped, (o, (d / 'train.log').read_text())
            assert o.torch_threads == ex.task_cpus([run]) == 1    # pinned inside the task
            assert (d / 'policy.pt').exists() and (d / 'config.json').exists()
            n = dict(run.overrides)['episodes']
            assert _episodes(d / 'progress.csv') == list(range(1, n + 1))
            assert _episodes(d / 'tests.csv') == list(range(0, n + 1, 4))
        assert not outcomes[runs[0].name].resumed
        assert outcomes[runs[1].name].resumed
        assert 'resuming' in (interrupted / 'train.log').read_text()
        assert json.loads((interrupted / 'config.json').read_text())['episodes'] == 30

        assert ex.task_cpus([ex.Run('main', 'DDPG', 'ddpg', 0, (('torch_threads', 2),))]) == 2

        # Two seeds of one configuration: one task, one population, a folder per seed.
        pop = [ex.Run('main', 'T-DDPG', 't_ddpg', s, TINY) for s in (3, 4)]
        assert ex.plan_tasks(pop + runs) == [[*pop, runs[0]], [runs[1]]]   # same config: one
        assert ex.plan_tasks(pop, population=False) == [[pop[0]], [pop[1]]]
        pop_out = {o.name: o for o in ex.train_grid(pop, tmp_path, session)}
        for run in pop:
            d = tmp_path / run.name
            o = pop_out[run.name]
            assert o.rc == 0 and o.members == 2, (o, (d / 'train.log').read_text())
            assert (d / 'policy.pt').exists()
            assert _episodes(d / 'progress.csv') == list(range(1, 9))
            assert json.loads((d / 'config.json').read_text())['seed'] == run.seed
            assert f'seed {run.seed}: 8 episodes' in (d / 'train.log').read_text()
        assert all(o.skipped for o in ex.train_grid(pop, tmp_path, session))

        # A run that fails is named once the others are done; its log says why.
        bad = ex.Run('main', 'DDPG', 'ddpg', 2, (('no_such_option', 1),))
        with pytest.raises(SystemExit, match=bad.name):
            ex.train_grid([bad], tmp_path, session)
        assert 'no-such-option' in (tmp_path / bad.name / 'train.log').read_text()

        # The evaluations of the banks: tasks, cached next to the run; the threads pinned.
        seeds = tuple(bank(500000, 3))
        jobs = [ex.EvalJob(r.label, str(tmp_path / r.name / 'policy.pt'), seeds,
                           tmp_path / r.name / 'eval_3.json') for r in runs]
        jobs.append(ex.EvalJob('Rule-based', 'rule_based', seeds, tmp_path / 'rule_based_3.json'))
        summaries = ex.evaluate_jobs(jobs, session)
        assert [s['policy'] for s in summaries] == ['T-DDPG', 'DDPG', 'Rule-based']
        assert all(s['scenarios'] == 3 for s in summaries)
        assert all(job.cache.exists() for job in jobs)
        # The learning report's selection and targets, on banks of 3 scenarios each.
        from dataclasses import replace

        from tmaml_planner.evaluation import BANKS
        small = {name: replace(b, size=3) for name, b in BANKS.items()}
        targets = ex.learning_targets(tmp_path, runs, session, banks=small)
        vals = [json.loads((tmp_path / r.name / 'eval_validation.json').read_text())['summary']
                for r in runs]
        best = min(zip(runs, vals, strict=True), key=lambda p: ex.selection_key(p[1]))[0]
        assert targets['selected']['run'] == best.name
        gvals = [json.loads((tmp_path / r.name / 'eval_validation_gated.json').read_text())[
            'summary'] for r in runs]
        gbest = min(zip(runs, gvals, strict=True),
                    key=lambda p: ex.gated_selection_key(p[1]))[0]
        assert targets['selected_gated']['run'] == gbest.name
        chosen = 1 if gbest == best else 2          # learned policies measured on the banks
        rows = targets['rows']
        assert len(rows) == (chosen + 1) * 2 * 6 and all(r['scenarios'] == 3 for r in rows)
        assert {r['bank'] for r in rows} == {'1000', '3000', 'no-yield', 'fast-ego',
                                             'slow-traffic', 'late-stop'}
        assert all(r['vetoes_per_episode'] == 0 for r in rows if not r['gated'])
        assert len(targets['checks']) == 3 * 2 + chosen * (2 * 2 + 4)
        gated = {(r['policy'], r['bank']): r for r in rows if r['gated']}
        for c in targets['checks']:
            if c['target'].startswith('gated: 0 collisions'):
                assert c['met'] == (gated[c['policy'], c['bank']]['collision_rate'] == 0)
        assert (tmp_path / 'rule_tuned' / 'eval_no-yield_gated.json').exists()
        task = session.remote(ex.eval_task, num_cpus=ex.EVAL_TASK_CPUS)
        import ray
        assert ray.get(task.remote('Rule-based', 'rule_based', seeds[:1]))['torch_threads'] == 1
        ray_pids = _descendants(os.getpid()) - before
        assert ray_pids, 'a local Ray runs below this process'
        assert signal.getsignal(signal.SIGTERM) is ex._interrupt    # a SIGTERM is a Ctrl-C
    finally:
        session.close()
    assert not session.started
    assert signal.getsignal(signal.SIGTERM) == sigterm     # and only while Ray runs

    # Ray leaves nothing behind.
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(_alive(p) for p in ray_pids):
        time.sleep(0.2)
    assert not [p for p in ray_pids if _alive(p)]

    # A second invocation skips every finished run and reuses every evaluation without Ray.
    mtimes = [(tmp_path / r.name / 'policy.pt').stat().st_mtime_ns for r in runs]
    again = ex.RaySession(num_cpus=2)
    assert all(o.skipped for o in ex.train_grid(runs, tmp_path, again))
    assert ex.evaluate_jobs(jobs, again) == [dict(s, policy=s['policy']) for s in summaries]
    assert not again.started
    assert mtimes == [(tmp_path / r.name / 'policy.pt').stat().st_mtime_ns for r in runs]
    print(f'first invocation (Ray start, 2 runs): {first_s:.1f} s')


@pytest.mark.timeout(120)
def test_one_sigterm_stops_a_runner_and_its_ray(tmp_path):
    """SIGTERM (how a grid started with nohup is stopped) acts as Ctrl-C: no Ray left over.

    ``ray.init`` makes SIGTERM a bare ``sys.exit``; the runner turns it into the interrupt
    whose cleanup shuts its local Ray down, and the run stays resumable.
    """
    pytest.importorskip('ray')
    ex = _experiments()
    run = ex.Run('main', 'T-DDPG', 't_ddpg', 5, LONGER)
    _interrupt_a_runner(run, tmp_path, signal.SIGTERM)
    assert (tmp_path / run.name / 'train_state.pt').exists()
    assert not (tmp_path / run.name / 'policy.pt').exists()

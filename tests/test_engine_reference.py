"""The engine reproduces the single env of 779e394 exactly on the reference bank.

``data/engine_reference.json`` holds, per (layout, seed, driver), the outcome, steps,
return, min TTC and max |jerk| (as ``float.hex``), a digest of the final snapshot and a
digest of the whole trace (every snapshot, reward, outcome and reward terms) of the
single-scenario ``IntersectionEnv`` before the engine merge (``data/make_engine_reference.py``).
Both the one-slot ``IntersectionEnv`` and a multi-slot batch must match bit for bit.

Bit for bit holds for one set of floating-point kernels: numpy picks its SIMD kernels by
the CPU (AVX-512 ones for sin, cos and others where the CPU has them), and their last bits
differ (a reference recorded on an earlier machine failed on an AVX2 one on every trace,
never on an outcome). The reference was recorded, and the engine is run here, in a
process with numpy's kernels pinned to the x86-64 baseline (:data:`PINNED`), so the check
is the same on every x86-64 machine; elsewhere it is skipped.
"""

import hashlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from intersection_sim.engine import BatchedIntersectionEnv, SimConfig
from intersection_sim.env import IntersectionEnv
from intersection_sim.scenario import ScenarioConfig
from intersection_sim.state import Outcome

DATA = Path(__file__).parent / 'data'
sys.path.insert(0, str(DATA))
import make_engine_reference as ref  # noqa: E402

REFERENCE = json.loads((DATA / 'engine_reference.json').read_text())['episodes']
CONFIGS = {name: SimConfig(scenario=ScenarioConfig(layouts=(name,))) for name in ref.LAYOUTS}
KEYS = ('outcome', 'steps', 'return', 'min_ttc', 'max_abs_jerk', 'final_snapshot', 'trace')
PINNED = ref.PINNED_NUMPY_KERNELS


def test_the_bank_covers_every_outcome_on_every_layout():
    assert [(e['layout'], e['seed'], e['driver']) for e in REFERENCE] == ref.bank()
    for name in ref.LAYOUTS:
        outcomes = {e['outcome'] for e in REFERENCE if e['layout'] == name}
        assert outcomes == {Outcome.PASSED, Outcome.COLLISION, Outcome.TIMEOUT}, name


def one_slot(layout: str, n: int | None = None) -> list[dict]:
    """Return the reference bank's (first ``n``) episodes of ``layout`` through one slot."""
    out = []
    for expected in [e for e in REFERENCE if e['layout'] == layout][:n]:
        got = ref.run(lambda name: IntersectionEnv(CONFIGS[name]), layout, expected['seed'],
                      expected['driver'])
        out.append({k: got[k] for k in KEYS})
    return out


def multi_slot(layout: str) -> list[dict]:
    """Return them through a batch of 16 slots; a finished slot takes the next episode.

    In the reference's order (episodes finish out of order in the batch).
    """
    queue = [e for e in REFERENCE if e['layout'] == layout]
    order = {(e['seed'], e['driver']): i for i, e in enumerate(queue)}
    env = BatchedIntersectionEnv(16, CONFIGS[layout])
    live: dict[int, dict] = {}
    done: dict[int, dict] = {}
    while queue or live:
        for slot in range(env.num_envs):
            if slot not in live and queue:
                expected = queue.pop(0)
                env.reset(slot, expected['seed'], episode_id=0)
                snap = env.snapshot(slot)
                live[slot] = {'expected': expected, 't': 0, 'snap': snap,
                              'act': ref.DRIVERS[expected['driver']](expected['seed']),
                              'trace': hashlib.sha256(repr(snap).encode())}
        actions = np.zeros(env.num_envs)
        for slot, ep in live.items():
            actions[slot] = ep['act'](ep['snap'], ep['t'])
        res = env.step(actions)
        for slot in list(live):
            ep = live[slot]
            ep['t'] += 1
            snap = ep['snap'] = env.snapshot(slot)
            terms = ref.paper_terms({k: float(v[slot]) for k, v in res.terms.items()})
            ep['trace'].update(repr((snap, float(res.reward[slot]), int(res.outcome[slot]),
                                     terms)).encode())
            if res.terminated[slot] or res.truncated[slot]:
                m = env.episode_metrics(slot)
                e = ep['expected']
                done[order[(e['seed'], e['driver'])]] = {
                    'outcome': m['outcome'], 'steps': m['steps'],
                    'return': m['return'].hex(), 'min_ttc': m['min_ttc'].hex(),
                    'max_abs_jerk': m['max_abs_jerk'].hex(),
                    'final_snapshot': ref.digest(repr(snap)),
                    'trace': ep['trace'].hexdigest()[:16]}
                del live[slot]
    return [done[i] for i in range(len(done))]


@pytest.fixture(scope='module')
def pinned_runs() -> dict:
    """Both runs of every layout, in a process whose numpy kernels are :data:`PINNED`."""
    if platform.machine().lower() not in ('x86_64', 'amd64'):
        pytest.skip(f'the reference holds x86-64 baseline kernels; this is '
                    f'{platform.machine()}')
    src = Path(__file__).resolve().parents[1] / 'ros2_ws' / 'src'
    script = (
        'import json, sys\n'
        f'sys.path[:0] = [{str(Path(__file__).parent)!r}, {str(src / "intersection_sim")!r}, '
        f'{str(src / "tmaml_planner")!r}]\n'
        'from numpy._core._multiarray_umath import __cpu_features__ as f\n'
        'import test_engine_reference as t\n'
        'print(json.dumps({"dispatch": {g: f.get(g, False) for g in t.PINNED.split()},\n'
        '                  "one": {n: t.one_slot(n) for n in t.ref.LAYOUTS},\n'
        '                  "multi": {n: t.multi_slot(n) for n in t.ref.LAYOUTS}}))\n')
    out = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                         env=dict(os.environ, NPY_DISABLE_CPU_FEATURES=PINNED),
                         timeout=300, check=True)
    runs = json.loads(out.stdout.splitlines()[-1])
    assert not any(runs['dispatch'].values()), runs['dispatch']     # really pinned
    return runs


@pytest.mark.parametrize('layout', ref.LAYOUTS)
def test_one_slot_env_reproduces_the_reference_exactly(layout, pinned_runs):
    expected = [{k: e[k] for k in KEYS} for e in REFERENCE if e['layout'] == layout]
    for got, want in zip(pinned_runs['one'][layout], expected, strict=True):
        assert got == want


@pytest.mark.parametrize('layout', ref.LAYOUTS)
def test_multi_slot_batch_reproduces_the_reference_exactly(layout, pinned_runs):
    """All episodes of a layout in one batch of 16 slots; a finished slot takes the next."""
    expected = [{k: e[k] for k in KEYS} for e in REFERENCE if e['layout'] == layout]
    assert len(expected) == ref.SEEDS_PER_LAYOUT * len(ref.DRIVERS)
    for got, want in zip(pinned_runs['multi'][layout], expected, strict=True):
        assert got == want


def test_outcomes_and_steps_match_without_pinned_kernels():
    """With this machine's own kernels the last bits may differ, not an outcome or a step.

    The first 24 episodes of each layout (every driver on 8 seeds), in this process.
    """
    for layout in ref.LAYOUTS:
        expected = [e for e in REFERENCE if e['layout'] == layout][:24]
        for got, want in zip(one_slot(layout, 24), expected, strict=True):
            assert (got['outcome'], got['steps']) == (want['outcome'], want['steps']), want

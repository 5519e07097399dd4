"""Write ``engine_reference.json``: outcomes and returns of a fixed bank of episodes.

Generated from commit 779e394 (the single-scenario ``IntersectionEnv`` of ``env.py``, before
the engine merge of issue 7); ``tests/test_engine_reference.py`` checks that the engine
reproduces every recorded value exactly. Run it again only to extend the bank, from a
checkout of that commit, with numpy's SIMD kernels pinned to the x86-64 baseline
(:data:`PINNED_NUMPY_KERNELS`: the last bits of sin, cos and others differ between the
kernels numpy picks per CPU, AVX-512 ones included)::

    git worktree add /tmp/ref 779e394
    NPY_DISABLE_CPU_FEATURES="X86_V3 X86_V4 AVX512_ICL AVX512_SPR" \
        python /tmp/ref/tests/data/make_engine_reference.py

(this file did not exist at that commit: copy it there first; the docstrings were
reworded after the JSON was written). The JSON of 2026-12-23 was written so, on numpy
2.4.6; the one before it, written unpinned on an earlier machine, failed on an AVX2 one on
every trace (likely that machine's AVX-512 kernels; its CPU is not on record). The bank:
``SEEDS_PER_LAYOUT`` seeds on each of the layouts A, B and C, each driven by every driver
of ``DRIVERS``.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT / 'ros2_ws' / 'src' / 'intersection_sim'),
                str(ROOT / 'ros2_ws' / 'src' / 'tmaml_planner')]

from intersection_sim.scenario import ScenarioConfig  # noqa: E402
from intersection_sim.state import TrafficSnapshot  # noqa: E402
from tmaml_planner.rule_based import GapAcceptancePolicy  # noqa: E402

OUT = Path(__file__).with_name('engine_reference.json')
# NPY_DISABLE_CPU_FEATURES for the reference: numpy's x86-64 baseline kernels on every CPU.
PINNED_NUMPY_KERNELS = 'X86_V3 X86_V4 AVX512_ICL AVX512_SPR'
LAYOUTS = ('A', 'B', 'C')
SEEDS_PER_LAYOUT = 40
FIRST_SEED = 7000
Driver = Callable[[TrafficSnapshot, int], float]


def rule_based(seed: int) -> Driver:
    """Drive with the gap-acceptance policy (it passes every episode of the bank)."""
    policy = GapAcceptancePolicy()
    return lambda snap, t: policy.act(snap)


def random_actions(seed: int) -> Driver:
    """Open loop: uniform accelerations beyond the action range (clipped), seeded per seed."""
    rng = np.random.default_rng(seed + 999)
    return lambda snap, t: float(rng.uniform(-4.0, 7.0))


def sine_actions(seed: int) -> Driver:
    """Open loop: one sinusoid per seed (collides, passes, or creeps into a timeout)."""
    r = np.random.default_rng(seed + 12345)
    mean, amp = r.uniform(-0.5, 2.5), r.uniform(1.0, 5.0)
    freq, phase = r.uniform(0.05, 0.6), r.uniform(0.0, 2 * math.pi)
    return lambda snap, t: mean + amp * math.sin(freq * t + phase)


DRIVERS: dict[str, Callable[[int], Driver]] = {
    'rule_based': rule_based, 'random': random_actions, 'sine': sine_actions}


def digest(text: str) -> str:
    """Short sha256 of a text."""
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def bank() -> list[tuple[str, int, str]]:
    """Return the (layout, seed, driver) triples of the bank, in order."""
    return [(layout, FIRST_SEED + 100 * li + i, driver)
            for li, layout in enumerate(LAYOUTS) for i in range(SEEDS_PER_LAYOUT)
            for driver in DRIVERS]


PAPER_TERMS = ('speed', 'comfort', 'terminal')
"""The reward terms of the reference (the terms added since are zero in its reward)."""


def paper_terms(terms: dict[str, float]) -> dict[str, float]:
    """Return the reference's terms of ``terms``; the others must be zero."""
    extra = {k: v for k, v in terms.items() if k not in PAPER_TERMS}
    assert all(v == 0.0 for v in extra.values()), extra
    return {k: terms[k] for k in PAPER_TERMS}


def run(env_factory: Callable[[str], object], layout: str, seed: int, driver: str) -> dict:
    """Run one episode of the bank on ``env_factory(layout)``; record what the test checks."""
    env = env_factory(layout)
    snap, _ = env.reset(seed=seed, options={'episode_id': 0})  # type: ignore[attr-defined]
    act = DRIVERS[driver](seed)
    trace = hashlib.sha256(repr(snap).encode())
    t = 0
    while True:
        snap, r, term, trunc, info = env.step(act(snap, t))  # type: ignore[attr-defined]
        t += 1
        trace.update(repr((snap, r, info['outcome'], paper_terms(info['reward_terms'])))
                     .encode())
        if term or trunc:
            m = info['metrics']
            return {'layout': layout, 'seed': seed, 'driver': driver,
                    'outcome': int(m['outcome']), 'steps': int(m['steps']),
                    'return': float(m['return']).hex(), 'min_ttc': float(m['min_ttc']).hex(),
                    'max_abs_jerk': float(m['max_abs_jerk']).hex(),
                    'final_snapshot': digest(repr(snap)), 'trace': trace.hexdigest()[:16]}


def main() -> None:
    """Run the bank on the single env of this checkout and write the JSON."""
    import os
    if os.environ.get('NPY_DISABLE_CPU_FEATURES') != PINNED_NUMPY_KERNELS:
        raise SystemExit(f'run with NPY_DISABLE_CPU_FEATURES="{PINNED_NUMPY_KERNELS}" '
                         f'(the kernels the reference is checked with)')
    from intersection_sim.env import IntersectionEnv, SimConfig

    def factory(layout: str) -> IntersectionEnv:
        return IntersectionEnv(SimConfig(scenario=ScenarioConfig(layouts=(layout,))))

    episodes = [run(factory, *key) for key in bank()]
    outcomes = sorted({e['outcome'] for e in episodes})
    OUT.write_text(json.dumps({'generated_from': '779e394', 'numpy': np.__version__,
                               'numpy_kernels': 'x86-64 baseline',
                               'episodes': episodes}, indent=1) + '\n')
    print(f'{len(episodes)} episodes, outcomes {outcomes} -> {OUT.name}')


if __name__ == '__main__':
    main()

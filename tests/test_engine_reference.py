"""The engine reproduces the single env of 779e394 exactly on the reference bank.

``data/engine_reference.json`` holds, per (layout, seed, driver), the outcome, steps,
return, min TTC and max |jerk| (as ``float.hex``), a digest of the final snapshot and a
digest of the whole trace (every snapshot, reward, outcome and reward terms) of the
single-scenario ``IntersectionEnv`` before the engine merge (``data/make_engine_reference.py``).
Both the one-slot ``IntersectionEnv`` and a multi-slot batch must match bit for bit.
"""

import hashlib
import json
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


def test_the_bank_covers_every_outcome_on_every_layout():
    assert [(e['layout'], e['seed'], e['driver']) for e in REFERENCE] == ref.bank()
    for name in ref.LAYOUTS:
        outcomes = {e['outcome'] for e in REFERENCE if e['layout'] == name}
        assert outcomes == {Outcome.PASSED, Outcome.COLLISION, Outcome.TIMEOUT}, name


@pytest.mark.parametrize('layout', ref.LAYOUTS)
def test_one_slot_env_reproduces_the_reference_exactly(layout):
    for expected in (e for e in REFERENCE if e['layout'] == layout):
        got = ref.run(lambda name: IntersectionEnv(CONFIGS[name]), layout, expected['seed'],
                      expected['driver'])
        assert {k: got[k] for k in KEYS} == {k: expected[k] for k in KEYS}, expected


@pytest.mark.parametrize('layout', ref.LAYOUTS)
def test_multi_slot_batch_reproduces_the_reference_exactly(layout):
    """All episodes of a layout in one batch of 16 slots; a finished slot takes the next."""
    queue = [e for e in REFERENCE if e['layout'] == layout]
    env = BatchedIntersectionEnv(16, CONFIGS[layout])
    live: dict[int, dict] = {}
    checked = 0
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
                got = {'outcome': m['outcome'], 'steps': m['steps'],
                       'return': m['return'].hex(), 'min_ttc': m['min_ttc'].hex(),
                       'max_abs_jerk': m['max_abs_jerk'].hex(),
                       'final_snapshot': ref.digest(repr(snap)),
                       'trace': ep['trace'].hexdigest()[:16]}
                expected = ep['expected']
                assert got == {k: expected[k] for k in KEYS}, expected
                checked += 1
                del live[slot]
    assert checked == ref.SEEDS_PER_LAYOUT * len(ref.DRIVERS)

"""Every shipped checkpoint loads in the planner and keeps its recorded pass rate."""

import json

import pytest

from intersection_sim.state import SOURCE_POLICY
from tmaml_planner.checkpoint import file_sha256
from tmaml_planner.evaluation import bank, evaluate, summary
from tmaml_planner.planner_core import PlannerCore
from tmaml_planner.policies import CHECKPOINT_DIR, make_policy

MANIFEST = CHECKPOINT_DIR / 'manifest.json'
ENTRIES = json.loads(MANIFEST.read_text()) if MANIFEST.exists() else {}
TOLERANCE = 0.05   # evaluation is deterministic; this absorbs benign simulator changes


def test_manifest_and_files_agree():
    assert MANIFEST.exists(), 'tmaml_planner/checkpoints/manifest.json is missing'
    files = {p.name for p in CHECKPOINT_DIR.glob('*.pt')}
    assert files == {e['file'] for e in ENTRIES.values()}
    assert {'ddpg', 't_ddpg', 't_maml_ddpg'} <= set(ENTRIES)
    for entry in ENTRIES.values():
        assert file_sha256(CHECKPOINT_DIR / entry['file']) == entry['sha256'], entry['file']


@pytest.mark.parametrize('name', sorted(ENTRIES))
def test_shipped_checkpoint_does_not_regress(name):
    entry = ENTRIES[name]
    eps = evaluate(name, bank(entry['bank_first_seed'], entry['bank_size']))
    s = summary(name, eps)
    assert s['pass_rate'] >= entry['pass_rate'] - TOLERANCE, (name, s['pass_rate'])


@pytest.mark.parametrize('name', sorted(ENTRIES))
def test_shipped_checkpoint_drives_the_planner_core(name):
    from intersection_sim.env import IntersectionEnv
    policy = make_policy(name)
    core = PlannerCore(policy)
    snap, _ = IntersectionEnv().reset(seed=3)
    cmd = core.on_state(snap)
    assert cmd is not None and cmd.source == SOURCE_POLICY
    assert -6.0 <= cmd.acceleration <= 3.0


def test_the_planner_default_is_the_shipped_t_maml_ddpg_checkpoint():
    from tmaml_planner.policies import DEFAULT_POLICY, ActorPolicy
    assert DEFAULT_POLICY == 't_maml_ddpg'
    policy = make_policy(DEFAULT_POLICY)
    assert isinstance(policy, ActorPolicy)
    assert policy.metadata['algorithm'] == 't_maml_ddpg' and policy.k == 4

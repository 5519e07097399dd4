"""Every shipped checkpoint loads in the planner and keeps its recorded pass rate."""

import json
from pathlib import Path

import pytest
import torch
from script_loader import load_script

from intersection_sim.state import SOURCE_POLICY
from tmaml_planner.checkpoint import file_sha256, load_checkpoint
from tmaml_planner.evaluation import bank, evaluate, summary
from tmaml_planner.planner_core import PlannerCore
from tmaml_planner.policies import CHECKPOINT_DIR, make_policy
from tmaml_planner.safety_gate import GateConfig, SafetyGate

ROOT = Path(__file__).resolve().parents[1]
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
    if entry.get('trained_gate') is not None:     # also behind the gate it was trained behind
        gate = SafetyGate(GateConfig(**entry['trained_gate']))
        g = summary(name, evaluate(name, bank(entry['bank_first_seed'], entry['bank_size']),
                                   gate=gate))
        assert g['pass_rate'] >= entry['gated_pass_rate'] - TOLERANCE, (name, g)
        assert g['collision_rate'] <= entry['gated_collision_rate'], (name, g)


@pytest.mark.parametrize('name', sorted(n for n, e in ENTRIES.items() if e.get('trained_gate')))
def test_a_gate_trained_checkpoint_says_its_gate(name):
    """The manifest's gate is the checkpoint's; run behind another, the planner warns."""
    entry = ENTRIES[name]
    policy = make_policy(name)
    own = GateConfig(**entry['trained_gate'])
    assert policy.trained_gate == own
    assert PlannerCore(policy, gate=SafetyGate(own)).deployment_warning() is None
    assert PlannerCore(policy, gate=SafetyGate(GateConfig())).deployment_warning()
    assert PlannerCore(policy).deployment_warning()


@pytest.mark.parametrize('name', sorted(ENTRIES))
def test_shipped_checkpoint_drives_the_planner_core(name):
    from intersection_sim.env import IntersectionEnv
    policy = make_policy(name)
    core = PlannerCore(policy)
    snap, _ = IntersectionEnv().reset(seed=3)
    cmd = core.on_state(snap)
    assert cmd is not None and cmd.source == SOURCE_POLICY
    assert -6.0 <= cmd.acceleration <= 3.0


def test_the_planner_default_is_the_shipped_gate_trained_t_maml_ddpg_checkpoint():
    from tmaml_planner.policies import DEFAULT_POLICY, ActorPolicy
    from tmaml_planner.safety_gate import GateConfig
    assert DEFAULT_POLICY == 't_maml_ddpg_gated'
    policy = make_policy(DEFAULT_POLICY)
    assert isinstance(policy, ActorPolicy)
    assert policy.metadata['algorithm'] == 't_maml_ddpg' and policy.k == 4
    # A meta-trained actor, trained behind the gate it runs behind by default.
    assert policy.trained_gate == GateConfig(margin_before=0.0, margin_after=0.0)


def _ship(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(ROOT / 'scripts'))      # ship_checkpoints imports experiments
    ship = load_script('ship_checkpoints', 'script_ship_checkpoints')
    monkeypatch.setattr(ship, 'SOURCE_DIR', tmp_path)
    return ship


def test_shipping_a_learning_run_takes_the_reports_gated_choice(monkeypatch, tmp_path):
    """From the committed report and archive: the first of the gated ranking (of a label)."""
    ship = _ship(monkeypatch, tmp_path)
    report = ROOT / 'docs/results/learning/results.json'
    ranking = json.loads(report.read_text())['targets']['selected_gated']['ranking']
    runs = {r.name: r for r in ship.make_preset('learning').runs}
    # The kept SB3 peers are ranked too (``sb3/<run>``); only the grid's runs are shipped.
    grid = [r for r in ranking if r['run'] in runs]
    assert len(grid) < len(ranking) and all(r['run'].startswith('sb3/') for r in ranking
                                            if r['run'] not in runs)
    last = runs[grid[-1]['run']]
    label_runs = [r['run'] for r in grid if runs[r['run']].label == last.label]
    (name, entry), = ship.ship_learning_run('x_gated', last.label).items()
    assert name == 'x_gated' and entry['run'] == label_runs[0] != ranking[0]['run']
    assert entry['label'] == last.label and entry['training_seed'] == runs[entry['run']].seed
    dst = tmp_path / 'x_gated.pt'
    archived = load_checkpoint(ROOT / 'docs/results/learning/runs' / entry['run'] / 'policy.pt')
    shipped = load_checkpoint(dst)
    assert shipped['metadata'] == {**archived['metadata'], 'name': 'x_gated'}
    assert set(shipped) == set(archived) and all(
        torch.equal(shipped['actor'][k], v) for k, v in archived['actor'].items())
    assert make_policy(str(dst)).name == 'x_gated'      # what the planner reports
    assert entry['sha256'] == file_sha256(dst)
    assert entry['trained_gate'] == {'margin_before': 0.0, 'margin_after': 0.0}
    assert {'gated_pass_rate', 'gated_collision_rate', 'pass_rate'} <= set(entry)
    assert ship.gated_choice(report, None, runs) == ranking[0]['run']


def test_shipping_refuses_the_reproductions_names_and_unknown_labels(monkeypatch, tmp_path):
    ship = _ship(monkeypatch, tmp_path)
    with pytest.raises(SystemExit, match='the paper reproduction'):
        ship.ship_learning_run('t_maml_ddpg', None)
    with pytest.raises(SystemExit, match='are the rules'):
        ship.ship_learning_run('rule_tuned', None)
    with pytest.raises(SystemExit, match='new lower-case name'):
        ship.ship_learning_run('Bad Name', None)
    with pytest.raises(SystemExit, match="no run of 'no such row'"):
        ship.ship_learning_run('x', 'no such row')
    with pytest.raises(SystemExit, match='needs --name'):
        ship.main(['--preset', 'learning'])
    assert not list(tmp_path.iterdir())

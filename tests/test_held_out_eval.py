"""scripts/held_out_eval.py: held-out task banks, the gate each policy runs behind, the cache."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from script_loader import load_script

from intersection_sim.engine import SimConfig
from tmaml_planner.checkpoint import make_metadata, save_checkpoint
from tmaml_planner.evaluation import TaskBank, evaluate, summary
from tmaml_planner.features import FRAME_SIZE
from tmaml_planner.learning.networks import Actor
from tmaml_planner.safety_gate import GateConfig

held = load_script('held_out_eval')


def test_a_task_bank_runs_its_tasks_scenarios() -> None:
    """Each seed is drawn from its own task's generator: layout C here, not the default A."""
    bank = TaskBank('C', tasks=1, episodes=6)
    seeds, scenarios = bank.episodes_of()
    assert len(seeds) == len(scenarios) == 6 and len(set(seeds)) == 6
    assert all(s.layouts == ('C',) for s in scenarios)
    by_task = evaluate('rule_tuned', seeds, scenarios=scenarios)
    one_config = evaluate('rule_tuned', seeds, config=SimConfig(scenario=scenarios[0]))
    assert [e.as_dict() for e in by_task] == [e.as_dict() for e in one_config]
    default = evaluate('rule_tuned', seeds)                      # layout A, default traffic
    assert [e.as_dict() for e in default] != [e.as_dict() for e in by_task]
    two = TaskBank('density', tasks=2, episodes=3).episodes_of()[1]
    assert two[0] == two[2] != two[3]                            # task after task
    with pytest.raises(ValueError, match='5 scenario generators for 6 seeds'):
        evaluate('rule_tuned', seeds, scenarios=scenarios[:5])


@pytest.fixture
def small(monkeypatch, tmp_path):
    """Run the script on small banks, cache and output in tmp_path; count the evaluations."""
    calls: list[str] = []
    for module in (held, held.gate_eval):
        real = module.evaluate

        def counting(spec, seeds, *, _real=real, **kw):
            calls.append(spec)
            return _real(spec, seeds, **kw)
        monkeypatch.setattr(module, 'evaluate', counting)
    monkeypatch.setattr(held, 'CACHE', tmp_path / 'cache')
    monkeypatch.setattr(held.gate_eval, 'CACHE', tmp_path / 'gate_cache')
    monkeypatch.setattr(held, 'OUT', tmp_path / 'out')
    monkeypatch.setattr(held, 'REFERENCE_BANK', 'small')
    monkeypatch.setitem(held.BANKS, 'small', replace(held.BANKS['100'], size=4))
    path = tmp_path / 'gated.pt'
    meta = make_metadata('t_ddpg', k=4, hidden=(8,), activation='tanh', name='gated',
                         train_config={'train_gate': True, 'gate': {'margin_before': 0.25,
                                                                    'margin_after': 0.75}})
    save_checkpoint(path, meta, {'actor': Actor(4 * FRAME_SIZE, (8,), 'tanh').state_dict()})
    return calls, path, tmp_path


def test_each_policy_runs_behind_the_gate_planner_node_gives_it(small) -> None:
    calls, path, tmp = small
    argv = ['--policies', 'rule_tuned', str(path), '--sets', 'C', 'density', '--tasks', '1',
            '--episodes', '3', '--no-write']
    assert held.main(argv) == 0
    assert len(calls) == 2 * 3 * 2          # policies x (reference + 2 sets) x (plain, gated)
    assert held.policy_gate('rule_tuned') == GateConfig()
    assert held.policy_gate(str(path)) == GateConfig(margin_before=0.25, margin_after=0.75)
    # Cached: run again, nothing is evaluated, and the files are written.
    assert held.main([*argv[:-1], '--write']) == 0 and len(calls) == 12
    results = json.loads((tmp / 'out' / 'results.json').read_text())
    rows = {(r['policy'], r['set']): r for r in results['rows']}
    assert len(rows) == 12
    gated = rows[(f'{path} + gate 0.25/0.75 s', 'C')]
    assert gated['gate']['margin_before'] == 0.25 and gated['gate']['margin_after'] == 0.75
    assert rows[('rule_tuned + gate 1/0.5 s', 'density')]['gate']['margin_before'] == 1.0
    for (policy, set_name), r in rows.items():
        n = 4 if set_name == 'small' else 3
        assert r['result']['scenarios'] == n, (policy, set_name)
    plain = rows[('rule_tuned', 'C')]['result']
    assert plain['task_pass_rates'] == [plain['pass_rate']]    # one task
    seeds, scenarios = TaskBank('C', 1, 3).episodes_of()
    assert plain['pass_rate'] == summary('x', evaluate('rule_tuned', seeds,
                                                        scenarios=scenarios))['pass_rate']
    text = (tmp / 'out' / 'results.md').read_text()
    assert '| rule_tuned + gate 1/0.5 s | C |' in text


@pytest.mark.parametrize(('argv', 'needle'), [
    (['--sets', 'train'], "--sets: ['train'] are not held-out sets"),
    (['--tasks', '0'], '--tasks and --episodes must be >= 1, got 0 and 200'),
])
def test_bad_options_are_refused_before_anything_runs(argv, needle, small, capsys) -> None:
    calls, _, _ = small
    assert held.main(argv) == 2
    assert needle in capsys.readouterr().err and calls == []

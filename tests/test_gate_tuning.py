"""scripts/tune_gate.py: the gate's margins searched on validation banks."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
from script_loader import load_script

from tmaml_planner.evaluation import BANKS
from tmaml_planner.safety_gate import GateConfig

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def tg():
    return load_script('tune_gate')


def test_grid_holds_the_default_and_banks_are_validation_ones(tg):
    configs = tg.grid()
    assert len(configs) == 12 and GateConfig() in configs
    assert len({(c.margin_before, c.margin_after) for c in configs}) == 12
    for name in (tg.DEFAULT_BANK, *tg.STRESS_VALIDATION):
        assert BANKS['validation'].first_seed <= BANKS[name].first_seed < 900_000


def test_selection_is_the_fastest_gate_safe_on_every_validation_bank(tg, monkeypatch):
    """Synthetic results: only the selection rule is under test here."""
    stressed = []

    def fake(spec, gate, bank, code):
        # Tighter margins are faster; (0, 0) lets the rusher collide in default traffic,
        # (0, 0.25) collides in fast-ego traffic only; (0.25, 0) and (0, 0.5) tie.
        t = 10.0 + 2 * gate.margin_before + gate.margin_after
        hit = ((gate.margin_before, gate.margin_after) == (0.0, 0.0) and spec == 'rusher'
               or (gate.margin_before, gate.margin_after) == (0.0, 0.25)
               and bank.changes().get('ego_speed') is not None)
        if bank.changes():
            stressed.append((gate.margin_before, gate.margin_after))
        return {'scenarios': 10, 'pass_rate': 1.0, 'collision_rate': 0.1 * hit,
                'timeout_rate': 0.0, 'mean_time_to_pass_s': t, 'mean_episode_time_s': t,
                'vetoes_per_episode': 1.0, 'collisions': int(hit)}
    monkeypatch.setattr(tg, 'measure', fake)
    out = tg.search(('t_ddpg',), BANKS, 'code', log=lambda m: None)
    # (0, 0) collides; (0, 0.25), the next fastest, collides under stress; (0.25, 0) and
    # (0, 0.5) tie at 10.5 s: the larger margin_before wins, (0, 0.5) is never stressed.
    assert out['chosen'] == {'margin_before': 0.25, 'margin_after': 0.0,
                             'learned_mean_episode_time_s': 10.5}
    assert sorted(set(stressed)) == [(0.0, 0.25), (0.25, 0.0)]
    assert out['policies'] == ['rule_tuned', 't_ddpg', 'rusher']
    out['test'] = {'rusher': {'1000': fake('rusher', GateConfig(), BANKS['1000'], 'code')}}
    text = tg.markdown(out)
    assert 'Chosen: margin_before 0.25 s, margin_after 0 s (default 1 s / 0.5 s).' in text
    assert '| rusher | 1000 | 100.0 | 0 | 0.0 | 12.50 | 12.50 | 1.0 |' in text
    # With every configuration colliding, nothing is chosen and the script says so.
    monkeypatch.setattr(tg, 'measure', lambda *a: dict(fake(*a), collisions=1))
    none = tg.search(('t_ddpg',), BANKS, 'code', log=lambda m: None)
    assert none['chosen'] is None and 'Chosen: none' in tg.markdown(none)


def test_search_on_tiny_banks_runs_the_gate_around_every_policy(tg, tmp_path, monkeypatch):
    monkeypatch.setattr(tg, 'CACHE', tmp_path)
    monkeypatch.setattr(tg, 'grid', lambda: [replace(GateConfig(), margin_before=1.0,
                                                     margin_after=0.5)])
    banks = {name: replace(BANKS[name], size=3)
             for name in (tg.DEFAULT_BANK, *tg.STRESS_VALIDATION)}
    out = tg.search(('t_ddpg',), banks, 'code', log=lambda m: None)
    row, = out['rows']
    assert set(row['validation']) == {'rule_tuned', 't_ddpg', 'rusher'}
    assert all(r['scenarios'] == 3 for r in row['validation'].values())
    # The rusher proposes full acceleration every step: the gate must veto it.
    assert row['validation']['rusher']['vetoes_per_episode'] > 0
    if out['chosen'] is not None:
        assert all(x['collisions'] == 0 for b in row['stress'].values() for x in b.values())
    cached = len(list(tmp_path.iterdir()))
    assert tg.search(('t_ddpg',), banks, 'code', log=lambda m: None)['rows'] == out['rows']
    assert len(list(tmp_path.iterdir())) == cached

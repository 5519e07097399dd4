"""scripts/gate_eval.py: the gate's margins, their checks, cache keys and output folder."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from script_loader import load_script

from tmaml_planner.safety_gate import GateConfig

gate_eval = load_script('gate_eval')


@pytest.fixture
def driven(monkeypatch, tmp_path):
    """Record the gates ``evaluate`` is handed (None: ungated); the cache goes to tmp_path."""
    seen: list[GateConfig | None] = []
    real = gate_eval.evaluate

    def recording(spec, seeds, *, config, gate):
        seen.append(None if gate is None else gate.config)
        return real(spec, seeds, config=config, gate=gate)
    monkeypatch.setattr(gate_eval, 'evaluate', recording)
    monkeypatch.setattr(gate_eval, 'CACHE', tmp_path / 'cache')
    return seen


def test_the_margins_reach_the_gate_and_the_cache_key(driven, tmp_path) -> None:
    zero = GateConfig(margin_before=0.0, margin_after=0.0)
    seeds = [600000, 600001]
    default = gate_eval.measure('rule_based', seeds, True, 'code', '1000')
    other = gate_eval.measure('rule_based', seeds, True, 'code', '1000', zero)
    plain = gate_eval.measure('rule_based', seeds, False, 'code', '1000')
    plain_again = gate_eval.measure('rule_based', seeds, False, 'code', '1000', zero)
    assert driven == [GateConfig(), zero, None]          # the last one came from the cache
    assert plain_again == plain
    assert len(list((tmp_path / 'cache').glob('*.json'))) == 3
    for r in (default, other, plain):
        assert r['scenarios'] == 2
    # Cached: measured again, nothing is evaluated.
    assert gate_eval.measure('rule_based', seeds, True, 'code', '1000', zero) == other
    assert len(driven) == 3


def test_other_margins_write_their_own_folder() -> None:
    opts = gate_eval.GateEvalOptions()
    assert opts.gate() == GateConfig() and opts.out() == gate_eval.OUT
    opts = gate_eval.GateEvalOptions(gate_margin_before=0.0, gate_margin_after=0.25)
    assert opts.gate() == GateConfig(margin_before=0.0, margin_after=0.25)
    assert opts.out() == gate_eval.OUT / 'margins-0-0.25'


@pytest.mark.parametrize(('argv', 'needle'), [
    (['--gate-margin-before', '-1'], '--gate-margin-before must be in [0, 10] s, got -1.0'),
    (['--gate-margin-after', 'inf'], '--gate-margin-after must be in [0, 10] s, got inf'),
])
def test_a_margin_out_of_range_is_refused_before_anything_runs(argv, needle, driven,
                                                                capsys) -> None:
    assert gate_eval.main([*argv, '--no-write']) == 2
    err = capsys.readouterr().err
    assert err.startswith('gate_eval: error: ') and needle in err
    assert driven == []


def test_the_results_name_the_gate_they_ran_behind(driven, monkeypatch, tmp_path,
                                                   capsys) -> None:
    monkeypatch.setattr(gate_eval, 'OUT', tmp_path / 'gate')
    monkeypatch.setitem(gate_eval.BANKS, '1000', replace(gate_eval.BANKS['1000'], size=1))
    assert gate_eval.main(['--policies', 'rule_based', '--banks', '1000',
                           '--gate-margin-before', '0', '--gate-margin-after', '0']) == 0
    out = tmp_path / 'gate' / 'margins-0-0'
    results = json.loads((out / 'results.json').read_text())
    assert (results['gate']['margin_before'], results['gate']['margin_after']) == (0, 0)
    assert "'margin_before': 0.0, 'margin_after': 0.0" in (out / 'results.md').read_text()
    assert [r['policy'] for r in results['rows']] == ['rule_based', 'rule_based + gate']
    assert driven == [None, GateConfig(margin_before=0.0, margin_after=0.0)]
    assert not (tmp_path / 'gate' / 'results.json').exists()
    capsys.readouterr()

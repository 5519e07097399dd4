"""The learning grid's report (issue 10): deltas per change, selection, targets."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
from script_loader import load_script

from tmaml_planner.evaluation import BANKS, evaluate, summary
from tmaml_planner.safety_gate import SafetyGate

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def ex():
    return load_script('experiments', 'script_experiments_learning')


def test_welch_interval_by_hand(ex):
    # Variances of the means 1/3 each: se = sqrt(2/3), Welch df = 4, t = 2.776.
    d, lo, hi = ex.diff_ci([0.0, 1.0, 2.0], [2.0, 3.0, 4.0])
    h = 2.776 * math.sqrt(2 / 3)
    assert (d, lo, hi) == pytest.approx((2.0, 2.0 - h, 2.0 + h))
    # Unequal spreads: df = (1/3 + 4/3)^2 / ((1/3)^2/2 + (4/3)^2/2) = 2.94 -> 2, t = 4.303.
    d, lo, hi = ex.diff_ci([0.0, 1.0, 2.0], [0.0, 2.0, 4.0])
    assert hi - d == pytest.approx(4.303 * math.sqrt(5 / 3))
    assert ex.diff_ci([1.0], [3.0]) == (2.0, 2.0, 2.0)
    assert ex.diff_ci([1.0, 1.0], [3.0, 3.0]) == (2.0, 2.0, 2.0)


def test_a_welch_interval_from_two_summaries_equals_the_one_from_the_seeds(ex):
    """summary_diff on mean_ci summaries gives diff_ci of the raw seed values."""
    a, b = [0.81, 0.90, 0.95, 0.88, 0.93], [0.97, 0.99, 0.92]
    got = ex.summary_diff(ex.mean_ci(a), len(a), ex.mean_ci(b), len(b))
    assert got == pytest.approx(ex.diff_ci(a, b), abs=1e-12)
    assert ex.summary_diff(ex.mean_ci([0.5]), 1, ex.mean_ci(b), 3)[1] == \
        pytest.approx(sum(b) / 3 - 0.5)


def test_the_protocol_claims_take_their_verdicts_from_the_intervals(ex):
    """protocol_claims: Welch differences, shifts against rules, every verdict."""
    def row(policy, bank, passes, collisions, times):
        return {'policy': policy, 'bank': bank, 'seeds': len(passes),
                'pass_rate': ex.mean_ci(passes), 'collision_rate': ex.mean_ci(collisions),
                'mean_time_to_pass_s': ex.mean_ci(times)}
    tddpg = ([0.95, 0.96, 0.97], [0.02, 0.03, 0.04], [12.0, 12.5, 13.0])
    ddpg = ([0.80, 0.82, 0.84], [0.00, 0.00, 0.00], [16.0, 17.0, 18.0])
    maml = ([0.70, 0.90, 0.99], [0.00, 0.00, 0.00], [12.0, 20.0, 13.0])
    table = [row(label, n, *values) for n in (100, 1000) for label, values in
             (('T-DDPG', tddpg), ('DDPG', ddpg), ('T-MAML-DDPG', maml))]
    table += [row('Rule-based', 1000, [0.98], [0.0], [15.0]),
              row('T-MAML-DDPG first order', 1000, [0.5, 0.6], [0.1, 0.1], [20.0, 21.0])]

    def curve(early, final):
        return {'early_test_return': ex.mean_ci(early), 'final_test_return': ex.mean_ci(final),
                'convergence_test_index': [1] * len(early)}
    learning = {'T-DDPG': curve([-300.0, -310.0, -320.0], [-100.0, -150.0, -200.0]),
                'DDPG': curve([-400.0, -410.0, -420.0], [-120.0, -160.0, -190.0]),
                'T-MAML-DDPG': curve([-500.0, -505.0, -510.0], [-100.0, -400.0, -150.0]),
                'T-MAML-DDPG first order': curve([-1.0, -2.0], [-1.0, -2.0])}
    got = {c['claim']: c for c in ex.protocol_claims(table, learning)}
    v = {claim: c['verdict'] for claim, c in got.items()}
    # 96 % [93.5, 98.5] holds 92 % - 0.92 above zero: better than "matched".
    assert v["T-DDPG reaches the paper's 92 % pass rate (100 bank)"] == 'holds'
    assert v['T-DDPG passes more than DDPG (Fig. 1)'] == 'holds'
    assert got['T-DDPG passes more than DDPG (Fig. 1)']['difference'] == pytest.approx(
        ex.diff_ci(ddpg[0], tddpg[0]))
    assert v['T-DDPG learns faster than DDPG (Fig. 1)'] == 'holds'
    assert v['T-DDPG ends higher than DDPG (Fig. 1)'] == 'not shown'
    assert v['T-MAML-DDPG learns faster than T-DDPG (Fig. 6; the paper: 66.7 %)'] == \
        'contradicted'
    assert v['second order matters (T-MAML-DDPG against first order)'] == \
        'not measured (fewer than 3 seeds: T-MAML-DDPG first order 2)'
    # Against the rule (one evaluation): the model's interval shifted by the rule's value.
    faster = got['T-DDPG passes faster than the rule-based baseline']
    assert faster['verdict'] == 'holds'
    m, lo, hi = ex.mean_ci(tddpg[2])
    assert faster['difference'] == pytest.approx([15.0 - m, 15.0 - hi, 15.0 - lo])
    assert v['T-MAML-DDPG passes faster than the rule-based baseline'] == 'not shown'
    assert v['T-DDPG collides no more than the rule-based baseline'] == 'contradicted'
    assert v['T-MAML-DDPG collides no more than the rule-based baseline'] == 'holds'
    # Within its interval the paper's figure is matched.
    table[0] = row('T-DDPG', 100, [0.85, 0.95, 0.99], *tddpg[1:])
    got = ex.protocol_claims(table, learning)
    assert got[0]['verdict'] == 'matched'
    text = '\n'.join(ex.claims_markdown(got))
    assert "| T-DDPG reaches the paper's 92 % pass rate (100 bank) | matched | " in text


def test_the_cleanrl_report_sets_each_model_against_the_paper_era_ratio(ex):
    """ratio_comparison: per label of both reports, largest bank, Welch deltas."""
    def row(policy, bank, seeds, passes):
        return {'policy': policy, 'bank': bank, 'seeds': len(seeds),
                'pass_rate': ex.mean_ci(seeds), 'collision_rate': ex.mean_ci([0.0] * len(seeds)),
                'timeout_rate': ex.mean_ci([1 - p for p in seeds]),
                'mean_time_to_pass_s': ex.mean_ci([10.0 + p for p in passes])}

    def curve(early):
        return {'early_test_return': ex.mean_ci(early), 'final_test_return': ex.mean_ci(early),
                'env_steps': ex.mean_ci(early), 'convergence_test_index': [1] * len(early)}
    old_p, new_p = [0.80, 0.90, 0.85], [0.95, 0.97]
    base = {'table': [row('T-DDPG', 100, old_p, old_p), row('T-DDPG', 1000, old_p, old_p),
                      row('DDPG', 1000, old_p, old_p)],
            'learning': {'T-DDPG': curve([-300.0, -320.0, -340.0]), 'DDPG': curve([-1.0])}}
    table = [row('T-DDPG', 100, [0.1, 0.2], [0.1, 0.2]), row('T-DDPG', 1000, new_p, new_p),
             row('Rule-based', 1000, [0.98], [0.98])]
    got = ex.ratio_comparison(table, {'T-DDPG': curve([-200.0, -210.0])}, base)
    assert [r['policy'] for r in got] == ['T-DDPG']     # DDPG: not in this report; rules: no curve
    r = got[0]
    assert r['bank'] == 1000 and r['seeds'] == [3, 2]
    assert r['pass_rate']['base'] == pytest.approx(0.85)
    assert r['pass_rate']['delta'] == pytest.approx(ex.diff_ci(old_p, new_p))
    assert r['early_test_return']['delta'] == pytest.approx(
        ex.diff_ci([-300.0, -320.0, -340.0], [-200.0, -210.0]))
    text = '\n'.join(ex.ratio_markdown(got, 'full'))
    assert '| T-DDPG | 3 / 2 | 85.0 to 96.0: +11.0 [' in text


def test_selection_prefers_collisions_then_passes_then_time(ex):
    def s(p, c, t):
        return {'pass_rate': p, 'collision_rate': c, 'mean_time_to_pass_s': t}
    runs = {'fast but colliding': s(0.995, 0.02, 9.0),
            'safe, slow': s(0.995, 0.004, 15.0),
            'safe, fast': s(0.991, 0.0, 12.0),
            'safe, timid': s(0.90, 0.0, 11.0),
            'never passes': s(0.0, 0.0, None)}
    order = sorted(runs, key=lambda k: ex.selection_key(runs[k]))
    assert order == ['safe, fast', 'safe, slow', 'safe, timid', 'never passes',
                     'fast but colliding']


def test_every_change_of_the_grid_is_compared(ex):
    labels = {r.label for r in ex.make_preset('learning').runs}
    triples = ex.learning_comparisons()
    pairs = [(before, after) for before, after, _ in triples]
    assert len(set(pairs)) == len(pairs)
    assert {after for _, after in pairs} == labels - {'T-DDPG'}
    assert all(before in labels for before, _ in pairs)
    steps = [label for label, _ in ex.LEARNING_STEPS]
    assert pairs[:len(steps)] == list(zip(['T-DDPG', *steps[:-1]], steps, strict=True))
    # What the stack so far bought over the baseline, from its second row on.
    assert all(('T-DDPG', label) in pairs for label in steps[1:])
    # The other models with every change are compared with T-DDPG with every change.
    assert (steps[-1], 'DDPG all changes') in pairs and steps[-1].endswith('rule warm-up')
    # Training behind a gate is compared with its starting row, both behind that gate; the
    # discounted collision cost with its starting row, ungated.
    ((gate_row, start), (cost_row, cost_start), (tuned_row, tuned_start), (go_row, go_start),
     (cap_row, cap_start), (scaled_row, scaled_start), (free_row, free_start),
     (held_row, held_start)) = (b[:2] for b in ex.LEARNING_BRANCHES)
    # The product's model on the cap branch's gated stack, against that branch, behind its
    # gate, trained with the very same overrides.
    ((maml_row, algorithm, maml_base),) = ex.LEARNING_GATED_MODELS
    assert maml_base == cap_row and algorithm == 't_maml_ddpg'
    assert ex.branch_gate(maml_row) == ex.branch_gate(cap_row)
    by_label = {r.label: r for r in ex.make_preset('learning').runs if r.seed == 0}
    assert by_label[maml_row].overrides == by_label[cap_row].overrides
    assert by_label[maml_row].algorithm == 't_maml_ddpg'
    # Its branch: the same run but for the unadapted actor's loss, behind the same gate.
    ((anchor_row, anchor_start, anchor_change),) = ex.LEARNING_MODEL_BRANCHES
    assert anchor_start == maml_row and anchor_change == (('maml.unadapted_weight', 1.0),)
    assert by_label[anchor_row].algorithm == 't_maml_ddpg'
    assert by_label[anchor_row].overrides == (*by_label[maml_row].overrides, *anchor_change)
    assert ex.branch_gate(anchor_row) == ex.branch_gate(maml_row)
    assert [t for t in triples if t[2]] == [(start, gate_row, True),
                                            (tuned_start, tuned_row, True),
                                            (tuned_row, go_row, True),
                                            (tuned_row, cap_row, True),
                                            (cap_row, scaled_row, True),
                                            (cap_row, free_row, True),
                                            (cap_row, held_row, True),
                                            (cap_row, maml_row, True),
                                            (maml_row, anchor_row, True),
                                            (cap_row, anchor_row, True)]
    assert cap_start == tuned_row and scaled_start == cap_row == free_start == held_start
    assert ex.branch_gate(scaled_row) == ex.branch_gate(tuned_row) == ex.branch_gate(free_row)
    # A branch of a branch: always-go's demonstrations against the rule's, behind the same
    # 0 s / 0 s gate.
    assert go_start == tuned_row and ex.branch_gate(go_row) == ex.branch_gate(tuned_row)
    assert (cost_start, cost_row, False) in triples and cost_start == steps[-1]
    assert ex.branch_gate(gate_row) == () and ex.branch_gate(steps[-1]) == ()
    assert ex.branch_gate(tuned_row) == (('margin_before', 0.0), ('margin_after', 0.0))


def test_deltas_are_differences_of_seed_means(ex):
    def s(p, c):
        return {'pass_rate': p, 'collision_rate': c, 'mean_time_to_pass_s': 10.0 + p,
                'mean_episode_time_s': None}
    first = ex.LEARNING_STEPS[0][0]
    evals = {'T-DDPG': {1000: [s(0.90, 0.03), s(0.92, 0.02), s(0.94, 0.01)]},
             first: {1000: [s(0.95, 0.01), s(0.97, 0.0), s(0.99, 0.0)]},
             'T-DDPG +OU noise 2 s': {100: [s(1.0, 0.0)]}}       # not on the 1000 bank
    rows = ex.learning_deltas(evals)
    assert [(r['before'], r['after']) for r in rows] == [('T-DDPG', first)]
    r = rows[0]
    assert r['seeds'] == [3, 3]
    assert r['pass_rate'][0] == pytest.approx(0.05)
    assert r['collision_rate'][0] == pytest.approx(0.01 / 3 - 0.02)
    assert r['mean_time_to_pass_s'][0] == pytest.approx(0.05)
    assert r['mean_episode_time_s'] is None
    # A gated comparison uses the gated summaries, never the ungated ones.
    gate_row, start = ex.LEARNING_BRANCHES[0][:2]
    tuned_row = ex.LEARNING_BRANCHES[2][0]
    evals[start] = evals[gate_row] = evals[tuned_row] = {1000: [s(0.5, 0.5)]}
    assert gate_row not in [r['after'] for r in ex.learning_deltas(evals)]
    gated = {(start, gate_row): ([s(0.90, 0.0), s(0.80, 0.0)], [s(0.99, 0.0), s(0.97, 0.0)]),
             (start, tuned_row): ([s(0.5, 0.0)], [s(0.6, 0.0)])}
    rows = {r['after']: r for r in ex.learning_deltas(evals, gated_evals=gated)
            if r['gated']}
    assert set(rows) == {gate_row, tuned_row}
    assert rows[gate_row]['seeds'] == [2, 2] and rows[gate_row]['gate'] == {}
    assert rows[gate_row]['pass_rate'][0] == pytest.approx(0.13)
    assert rows[tuned_row]['gate'] == {'margin_before': 0.0, 'margin_after': 0.0}
    assert rows[tuned_row]['pass_rate'][0] == pytest.approx(0.1)


def test_gated_selection_prefers_collisions_then_episode_time(ex):
    def s(c, t):
        return {'collision_rate': c, 'mean_episode_time_s': t}
    runs = {'fast, one collision': s(0.001, 8.0), 'slow': s(0.0, 20.0), 'fast': s(0.0, 9.0)}
    assert sorted(runs, key=lambda k: ex.gated_selection_key(runs[k])) == [
        'fast', 'slow', 'fast, one collision']


def test_a_stress_bank_job_runs_that_banks_traffic_through_the_gate(ex, tmp_path):
    seeds = BANKS['no-yield'].seeds()[:4]
    got = ex.eval_task('rule', 'rule_based', seeds, 'no-yield', True)
    want = summary('rule', evaluate('rule_based', seeds, config=BANKS['no-yield'].config(),
                                    gate=SafetyGate()))
    got.pop('torch_threads')
    assert got == want
    assert got != summary('rule', evaluate('rule_based', seeds))
    # Traffic and gate are part of what a cached evaluation is valid for.
    job = ex.EvalJob('rule', 'rule_based', tuple(seeds), tmp_path / 'x.json')
    keys = [ex.cache_key(j, 'code') for j in (
        job, ex.EvalJob(**{**job.__dict__, 'traffic': 'no-yield'}),
        ex.EvalJob(**{**job.__dict__, 'traffic': 'no-yield', 'gated': True}))]
    assert len({str(k) for k in keys}) == 3
    assert keys[1]['traffic'] == {'yield_probability': 0.0}
    # A rule is keyed by its name; the tuned one by its parameter file too.
    from tmaml_planner.policies import policy_digest
    assert 'rule_file' not in keys[0]
    tuned = ex.cache_key(ex.EvalJob(**{**job.__dict__, 'policy': 'rule_tuned'}), 'code')
    assert tuned['policy'] == 'rule_tuned' and tuned['rule_file'] == policy_digest('rule_tuned')


def test_markdown_states_each_target_and_what_each_change_bought(ex):
    row = {'scenarios': 1000, 'pass_rate': 0.97, 'collision_rate': 0.02, 'timeout_rate': 0.01,
           'collision_rate_upper95': 0.03, 'mean_time_to_pass_s': 12.0,
           'mean_episode_time_s': 12.5, 'mean_min_ttc_s': 2.0, 'mean_max_abs_jerk': 40.0,
           'vetoes_per_episode': 0.0}
    results = {'ablation': [{'before': 'T-DDPG', 'after': 'T-DDPG +TD3', 'bank': 1000,
                             'seeds': [3, 3], 'pass_rate': (0.02, -0.01, 0.05),
                             'collision_rate': (-0.01, -0.02, 0.0),
                             'mean_time_to_pass_s': (0.5, 0.1, 0.9),
                             'mean_episode_time_s': None}],
               'targets': {'selected': {'run': 'r', 'label': 'T-DDPG +TD3', 'seed': 2,
                                        'validation': {'pass_rate': 0.98,
                                                       'collision_rate': 0.01},
                                        'ranking': [{'run': 'r', 'key': [0.0, 0.0, 1.0]}]},
                           'rows': [dict(row, policy='T-DDPG +TD3, seed 2', bank='1000',
                                         gated=False)],
                           'checks': [{'target': 'ungated pass >= 99 %', 'bank': '1000',
                                       'value': 0.97, 'bound': 0.99, 'met': False},
                                      {'target': 'gated mean episode time 10 % below',
                                       'bank': '1000', 'value': 9.0, 'bound': 9.5,
                                       'met': True}]}}
    bought, targets = ex.learning_markdown(results)
    assert '| T-DDPG | T-DDPG +TD3 | 3 / 3 | +2.00 [-1.00, +5.00] | -1.00 [-2.00, +0.00] |' \
        in '\n'.join(bought)
    text = '\n'.join(targets)
    assert not any('T-DDPG +TD3, seed 2' in line for line in bought)
    assert '**T-DDPG +TD3, seed 2**' in text
    assert '| 20 (2.0 %, upper 3.00 %) |' in text
    assert '| T-DDPG +TD3 | ungated pass >= 99 % | 1000 | 97.00 % | 99.00 % | **no** |' in text
    assert '| 9.00 s | 9.50 s | yes |' in text


def test_learning_figures_follow_the_trained_rows(ex, tmp_path):
    import numpy as np
    rng = np.random.default_rng(0)

    def curve():
        return {k: rng.uniform(size=6) for k in ('mean_return', 'first_scenario_return',
                                                 'pass_rate', 'collision_rate')}
    curves = {label: [curve(), curve(), curve()]
              for label in ('T-DDPG', ex.LEARNING_STEPS[-1][0])}
    made = ex.make_figures(curves, tmp_path, 'learning')
    assert made == ['learning_stacked_pass_rate.png', 'learning_stacked_collision_rate.png']
    assert all((tmp_path / f).stat().st_size > 0 for f in made)
    curves['DDPG all changes'] = [curve()]
    assert 'learning_models_pass_rate.png' in ex.make_figures(curves, tmp_path, 'learning')


def test_status_reads_how_far_each_run_trained(ex, tmp_path, monkeypatch, capsys):
    """``experiments.py status``: from the run folders alone, in grid order."""
    monkeypatch.setattr(ex, 'RUNS', tmp_path)
    monkeypatch.setattr(ex, 'RESULTS', tmp_path / 'results')    # not the committed archive
    runs = ex.make_preset('learning').runs
    first, second = runs[0], runs[1]
    d = ex.run_dir('learning', first)
    d.mkdir(parents=True)
    (d / 'progress.csv').write_text('episode,return\n1,-5\n2,-4\n3,-3\n')
    (d / 'tests.csv').write_text('episode,pass_rate,collision_rate\n0,0.0,0.0\n20,0.7,0.1\n')
    (d / 'policy.pt').write_bytes(b'')
    rows = ex.run_status('learning')
    assert [r['run'] for r in rows] == [r.name for r in runs]
    assert rows[0]['trained'] and rows[0]['episodes'] == 3
    assert rows[0]['last_test'] == {'episode': 20, 'pass_rate': 0.7, 'collision_rate': 0.1}
    assert rows[1]['run'] == second.name and not rows[1]['trained']
    assert rows[1]['episodes'] == 0 and rows[1]['last_test'] is None
    ex.main(['status', '--preset', 'learning'])
    out = capsys.readouterr().out
    assert f'| {first.label} | 1 of 3 | 3 / 0 / 0 | 20: 70 / 10, -, - |' in out
    assert f'1 of {len(runs)} runs trained' in out


def test_a_run_is_measured_behind_the_gate_it_trained_behind(ex, tmp_path, monkeypatch):
    """Selection, targets and gated comparisons evaluate a run behind its own gate."""
    from dataclasses import replace

    from tmaml_planner.safety_gate import GateConfig
    tuned_row, start = ex.LEARNING_BRANCHES[2][:2]
    runs = {r.label: r for r in ex.make_preset('learning').runs if r.seed == 0}
    plain, tuned = runs[start], runs[tuned_row]
    zero = (('margin_before', 0.0), ('margin_after', 0.0))
    assert plain.gate == () and tuned.gate == zero
    for r in (plain, tuned):
        (tmp_path / r.name).mkdir()
        (tmp_path / r.name / 'policy.pt').write_bytes(r.name.encode())
    assert tuned.train_flags()[-4:] == ['--gate.margin-before', '0.0',
                                        '--gate.margin-after', '0.0']
    seen = []

    def fake(jobs, session):
        seen.extend(jobs)
        out = []
        for j in jobs:
            if not j.gated:
                c = 0.2 if j.label == tuned_row or tuned.name in j.policy else 0.001
                out.append({'pass_rate': 1 - c, 'collision_rate': c,
                            'mean_time_to_pass_s': 10.0, 'mean_episode_time_s': 10.0})
            else:
                t = 8.0 if j.gate else 12.0
                out.append({'pass_rate': 1.0, 'collision_rate': 0.0,
                            'mean_time_to_pass_s': t, 'mean_episode_time_s': t})
            out[-1].update(scenarios=3, timeout_rate=0.0, collision_rate_upper95=1.0,
                           mean_min_ttc_s=2.0, mean_max_abs_jerk=20.0, vetoes_per_episode=0.0)
        return out
    monkeypatch.setattr(ex, 'evaluate_jobs', fake)
    small = {name: replace(b, size=3) for name, b in BANKS.items()}
    targets = ex.learning_targets(tmp_path, [plain, tuned], None, banks=small)
    assert targets['selected']['run'] == plain.name
    assert targets['selected_gated']['run'] == tuned.name
    gated_jobs = [j for j in seen if j.gated]
    for j in gated_jobs:
        if tuned.name in j.policy:
            assert j.gate == zero
            assert j.cache.name.endswith('_gated-margin_before0_0-margin_after0_0.json')
        elif plain.name in j.policy:
            assert j.gate == () and j.cache.name.endswith('_gated.json')
    # The rule is measured behind both chosen runs' gates; the keys tell them apart.
    rule_gates = {j.gate for j in gated_jobs if j.policy == 'rule_tuned'}
    assert rule_gates == {(), zero}
    key = ex.cache_key(next(j for j in gated_jobs if j.gate), 'code')
    assert key['gate'] == {'margin_before': 0.0, 'margin_after': 0.0}
    assert 'gate' not in ex.cache_key(next(j for j in gated_jobs if not j.gate), 'code')
    label = f'{tuned_row}, seed 0'
    rows = [r for r in targets['rows'] if r['policy'] == label and r['gated']]
    assert len(rows) == 6 and all(r['gate'] == dict(zero) for r in rows)
    checks = [c for c in targets['checks'] if c['policy'] == label]
    assert all(c['met'] for c in checks) and len(checks) == 2 * 2 + 4
    text = '\n'.join(ex.learning_markdown({'ablation': [], 'targets': targets})[1])
    assert f'| {label} | 1000 | on, 0 s / 0 s |' in text
    assert '| Rule-based (tuned) | 1000 | on |' in text
    # A gated comparison: both rows behind the branch's gate.
    seen.clear()
    monkeypatch.setattr(ex, 'RUNS', tmp_path)
    got = ex.gated_comparison_evals('learning', [plain, tuned], None)
    assert set(got) == {(start, tuned_row)}
    assert {j.gate for j in seen} == {zero} and len(seen) == 2
    # The evaluation task drives the gate it is given.
    seeds = BANKS['validation'].seeds()[:2]
    g = ex.eval_task('rule', 'rule_based', seeds, None, True, zero)
    g.pop('torch_threads')
    assert g == summary('rule', evaluate('rule_based', seeds, gate=SafetyGate(
        replace(GateConfig(), margin_before=0.0, margin_after=0.0))))


def test_a_kept_sb3_peer_is_a_candidate_of_the_targets_selection(ex, tmp_path, monkeypatch):
    """The SB3 peers are ranked with the grid's runs; one can be the chosen policy."""
    from dataclasses import replace
    plain = next(r for r in ex.make_preset('learning').runs if r.seed == 0)
    (tmp_path / plain.name).mkdir()
    (tmp_path / plain.name / 'policy.pt').write_bytes(b'ours')
    peer = tmp_path / 'kept' / 'td3-k4-s2' / 'policy.pt'
    peer.parent.mkdir(parents=True)
    peer.write_bytes(b'sb3')
    seen = []

    def fake(jobs, session):
        seen.extend(jobs)
        out = []
        for j in jobs:
            c = 0.001 if j.policy == str(peer) else 0.02
            out.append({'pass_rate': 1 - c, 'collision_rate': 0.0 if j.gated else c,
                        'mean_time_to_pass_s': 10.0, 'mean_episode_time_s': 10.0,
                        'scenarios': 3, 'timeout_rate': 0.0, 'collision_rate_upper95': 1.0,
                        'mean_min_ttc_s': 2.0, 'mean_max_abs_jerk': 20.0,
                        'vetoes_per_episode': 0.0})
        return out
    monkeypatch.setattr(ex, 'evaluate_jobs', fake)
    small = {name: replace(b, size=3) for name, b in BANKS.items()}
    targets = ex.learning_targets(tmp_path, [plain], None, banks=small,
                                  peers=[ex.KeptPeer('SB3 TD3, k = 4', 2, peer)])
    sel = targets['selected']
    assert (sel['run'], sel['label'], sel['seed']) == ('sb3/td3-k4-s2', 'SB3 TD3, k = 4', 2)
    assert [r['run'] for r in sel['ranking']] == ['sb3/td3-k4-s2', plain.name]
    # Its evaluations are cached beside the report's SB3 rows, behind the default gate.
    peer_jobs = [j for j in seen if j.policy == str(peer)]
    assert {j.cache.parent for j in peer_jobs} == {tmp_path / 'sb3' / 'td3-k4-s2'}
    assert all(j.gate == () for j in peer_jobs)
    assert {c['policy'] for c in targets['checks']} >= {'SB3 TD3, k = 4, seed 2'}
    text = '\n'.join(ex.learning_markdown({'ablation': [], 'targets': targets})[1])
    assert 'among 1 trained runs and 1 kept SB3 peers: **SB3 TD3, k = 4, seed 2**' in text


def test_finished_runs_are_archived_and_a_fresh_checkout_restores_them(
        ex, tmp_path, monkeypatch, capsys):
    """A finished run outlives runs/: archived in git, restored, skipped by train."""
    monkeypatch.setattr(ex, 'RUNS', tmp_path / 'runs')
    monkeypatch.setattr(ex, 'RESULTS', tmp_path / 'results')
    from tmaml_planner.learning import few_shot

    def export(state, out):     # the real one is tested on a real state (test_critic_gap)
        Path(out).write_text(f'networks of {Path(state).read_text()}, with targets')
    monkeypatch.setattr(few_shot, 'export_networks', export)
    monkeypatch.setattr(few_shot, 'has_targets', lambda p: 'targets' in Path(p).read_text())
    runs = ex.make_preset('learning').runs
    done, unfinished = runs[0], runs[1]
    d = ex.run_dir('learning', done)
    d.mkdir(parents=True)
    for name, text in (('config.json', '{}\n'), ('progress.csv', 'episode,return\n1,-5\n'),
                       ('tests.csv', 'episode,pass_rate,collision_rate\n0,0.5,0.1\n'),
                       ('policy.pt', 'weights'), ('train_state.pt', 'replay'),
                       ('train.log', 'log')):
        (d / name).write_text(text)
    u = ex.run_dir('learning', unfinished)
    u.mkdir(parents=True)
    (u / 'train_state.pt').write_text('half way')
    assert ex.sync_archive('learning', runs) == ([done.name], [])
    kept = ex.archive_dir('learning', done)
    assert sorted(p.name for p in kept.iterdir()) == sorted(ex.ARCHIVE_FILES)
    assert (kept / 'policy.pt').read_text() == 'weights'
    assert (kept / 'networks.pt').read_text() == 'networks of replay, with targets'
    assert not ex.archive_dir('learning', unfinished).exists()
    assert ex.sync_archive('learning', runs) == ([], [])        # nothing new
    # Archived before networks.pt was: archived again for it, the policy unchanged.
    (kept / 'networks.pt').unlink()
    assert ex.sync_archive('learning', runs) == ([done.name], [])
    assert (kept / 'networks.pt').exists() and (kept / 'policy.pt').read_text() == 'weights'
    # Archived before networks.pt kept the target networks: exported again.
    (kept / 'networks.pt').write_text('networks of replay')
    assert ex.sync_archive('learning', runs) == ([done.name], [])
    assert (kept / 'networks.pt').read_text() == 'networks of replay, with targets'
    # The K-shot report adapts from train_state.pt while it is there, else networks.pt:
    # the archive's where the run folder has none.
    assert ex.adaptable_state('learning', done) == d / 'train_state.pt'
    (d / 'train_state.pt').rename(tmp_path / 'state')
    assert ex.adaptable_state('learning', done) == kept / 'networks.pt'
    (tmp_path / 'state').rename(d / 'train_state.pt')
    assert ex.adaptable_state('learning', unfinished) == u / 'train_state.pt'
    # Trained again: the new policy replaces the archived one.
    (d / 'policy.pt').write_text('weights 2')
    assert ex.sync_archive('learning', runs) == ([done.name], [])
    assert (kept / 'policy.pt').read_text() == 'weights 2'
    # A fresh checkout: runs/ is gone. Status reads the archive without writing anything.
    shutil.rmtree(tmp_path / 'runs')
    rows = ex.run_status('learning')
    assert rows[0]['trained'] and rows[0]['episodes'] == 1
    assert rows[0]['last_test'] == {'episode': 0, 'pass_rate': 0.5, 'collision_rate': 0.1}
    assert not rows[1]['trained']
    assert not (tmp_path / 'runs').exists()
    # Train restores it and skips it, without starting Ray (the session is never used).
    ex.cmd_train('learning', None, labels=[done.label], seeds=[done.seed])
    out = capsys.readouterr().out
    assert f'[train] {done.name}: skipped (done)' in out
    assert '1 restored' in out
    assert (d / 'policy.pt').read_text() == 'weights 2'
    assert (d / 'networks.pt').read_text() == 'networks of replay, with targets'
    assert not (d / 'train_state.pt').exists()
    assert ex.adaptable_state('learning', done) == d / 'networks.pt'


def test_a_run_archived_by_another_preset_is_not_trained_again(
        ex, tmp_path, monkeypatch, capsys):
    """The cleanrl grid's T-DDPG seed 0 is the learning grid's: shared, not retrained."""
    monkeypatch.setattr(ex, 'RUNS', tmp_path / 'runs')
    monkeypatch.setattr(ex, 'RESULTS', tmp_path / 'results')
    cleanrl = [r for r in ex.make_preset('cleanrl').runs if r.label == 'T-DDPG']
    learning = {r.name: r for r in ex.make_preset('learning').runs}
    shared = [r for r in cleanrl if r.name in learning]
    assert [r.seed for r in shared] == [0, 1, 2]      # same configuration, same names
    kept = ex.archive_dir('learning', learning[shared[0].name])
    kept.mkdir(parents=True)
    for name in ex.ARCHIVE_FILES:
        (kept / name).write_text(f'{name} of the learning run')
    # Status reads it in place, writing nothing.
    rows = {r['run']: r for r in ex.run_status('cleanrl')}
    assert rows[shared[0].name]['trained'] and not rows[shared[1].name]['trained']
    assert not (tmp_path / 'results' / 'cleanrl').exists()
    # A run of another preset that trains one run per task is not the same run.
    full = ex.archive_dir('full', cleanrl[4])
    full.mkdir(parents=True)
    (full / 'policy.pt').write_text('single trainer')
    assert ex.same_run_archive('cleanrl', cleanrl[4]) is None
    assert ex.sync_archive('cleanrl', cleanrl) == ([], [shared[0].name])
    out = capsys.readouterr().out
    assert f'the same run archived by another preset: {shared[0].name} from ' in out
    for folder in (ex.archive_dir('cleanrl', shared[0]), ex.run_dir('cleanrl', shared[0])):
        assert (folder / 'policy.pt').read_text() == 'policy.pt of the learning run'
    assert not ex.run_dir('cleanrl', cleanrl[4]).exists()
    assert ex.sync_archive('cleanrl', cleanrl) == ([], [])      # nothing new

def test_a_grid_archives_each_task_as_it_finishes(ex, tmp_path, capsys):
    """train_grid calls back with the runs of each task that ended without a failure."""
    runs = [r for r in ex.make_preset('learning').runs if r.label == 'T-DDPG +TD3']

    class Session:
        def remote(self, fn, **options):
            class Task:
                def options(self, **o):
                    return self

                def remote(self, group, root):
                    return group
            return Task()

        def wait_all(self, refs):
            for group in refs:
                yield group, [ex.TrainOutcome(r.name, 1.0, int(r.seed == 1))
                              for r, _ in group]

    seen = []
    with pytest.raises(SystemExit, match='training failed'):
        ex.train_grid(runs, tmp_path, Session(), population=True, finished=seen.append)
    assert seen == [[runs[0], runs[2]]]

    # An archive that cannot be written stops nothing: the runs stay in their folders.
    def full(done):
        raise OSError(28, 'No space left on device')
    with pytest.raises(SystemExit, match='training failed'):
        ex.train_grid(runs, tmp_path, Session(), population=True, finished=full)
    assert 'could not archive' in capsys.readouterr().out


def test_the_run_archive_is_not_ignored_by_git(ex):
    """The archive is committed with the results: .gitignore must not match it."""
    import subprocess
    if shutil.which('git') is None or not (ROOT / '.git').exists():
        pytest.skip('not a git checkout')
    run = ex.make_preset('learning').runs[0]
    kept = ex.archive_dir('learning', run) / 'policy.pt'
    check = ['git', '-C', str(ROOT), 'check-ignore', '-q', '--no-index']
    assert subprocess.run([*check, str(kept.relative_to(ROOT))]).returncode == 1
    # The work folder is (as a folder or, on a development machine, a symlink).
    work = ex.RUNS.relative_to(ROOT).parts[0]
    assert subprocess.run([*check, work]).returncode == 0


def test_a_report_removes_the_figures_it_did_not_make(ex, tmp_path):
    for name in ('kept.png', 'stale.png', 'results.md'):
        (tmp_path / name).write_text('x')
    assert ex.remove_stale_figures(tmp_path, ['kept.png']) == ['stale.png']
    assert sorted(p.name for p in tmp_path.iterdir()) == ['kept.png', 'results.md']


def test_a_partial_report_with_nothing_trained_keeps_the_committed_results(
        ex, tmp_path, monkeypatch):
    """--partial on a checkout without a run of the preset: an error, nothing overwritten."""
    monkeypatch.setattr(ex, 'RUNS', tmp_path / 'runs')
    monkeypatch.setattr(ex, 'RESULTS', tmp_path / 'results')
    committed = tmp_path / 'results' / 'full' / 'results.json'
    committed.parent.mkdir(parents=True)
    committed.write_text('{"table": "the committed one"}\n')
    with pytest.raises(SystemExit, match='no run of --preset full is trained') as err:
        ex.cmd_report('full', None, partial=True)   # the session is never used
    assert 'is left as it is' in str(err.value)
    assert committed.read_text() == '{"table": "the committed one"}\n'
    assert sorted(p.name for p in committed.parent.iterdir()) == ['results.json']


def test_a_partial_report_with_fewer_seeds_than_the_committed_results_is_refused(
        ex, tmp_path, monkeypatch):
    """--partial where the written results have more seeds of a label: an error, naming it."""
    monkeypatch.setattr(ex, 'RUNS', tmp_path / 'runs')
    monkeypatch.setattr(ex, 'RESULTS', tmp_path / 'results')
    quick = ex.make_preset('quick')
    trained = next(r for r in quick.runs if r.label == 'T-DDPG')     # seed 0 of 2
    (ex.run_dir('quick', trained)).mkdir(parents=True)
    (ex.run_dir('quick', trained) / 'policy.pt').write_bytes(b'not loaded before the check')
    committed = tmp_path / 'results' / 'quick' / 'results.json'
    committed.parent.mkdir(parents=True)
    text = json.dumps({'table': [{'policy': 'T-DDPG', 'bank': 100, 'seeds': 2},
                                 {'policy': 'T-DDPG', 'bank': 1000, 'seeds': 2},
                                 {'policy': 'Rule-based', 'bank': 100, 'seeds': 1}]})
    committed.write_text(text)
    with pytest.raises(SystemExit, match='with fewer seeds of 1 labels') as err:
        ex.cmd_report('quick', None, partial=True)   # refused before any evaluation
    assert 'T-DDPG: 2 seeds there, 1 trained now' in str(err.value)
    assert '--allow-fewer' in str(err.value)
    assert committed.read_text() == text
    # As many seeds as before (or a label the results lack, a row added since): no refusal.
    assert ex.committed_seeds(json.loads(text), quick) == {'T-DDPG': 2}
    missing = [r.name for r in quick.runs if r.label != 'T-DDPG']
    ex.check_not_fewer('quick', quick, missing)
    with pytest.raises(SystemExit, match='T-DDPG: 2 seeds there, 0 trained now'):
        ex.check_not_fewer('quick', quick, [r.name for r in quick.runs])


def test_claims_are_read_from_a_committed_results_file(ex, tmp_path, monkeypatch, capsys):
    """experiments.py claims: the verdicts of a results.json, nothing evaluated."""
    monkeypatch.setattr(ex, 'RESULTS', tmp_path / 'results')
    with pytest.raises(SystemExit, match='has no protocol claims'):
        ex.cmd_claims('learning')
    with pytest.raises(SystemExit, match='does not exist; run `experiments.py report'):
        ex.cmd_claims('full')
    row = {'policy': 'T-DDPG', 'bank': 100, 'seeds': 3, 'pass_rate': ex.mean_ci([0.9, 0.93, 0.96])}
    learning = {'T-DDPG': {'convergence_test_index': [1, 2, 3]}}
    path = tmp_path / 'results' / 'full' / 'results.json'
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({'table': [row], 'learning': learning}))
    got = ex.cmd_claims('full')
    assert got == ex.protocol_claims([row], learning)
    assert got[0]['verdict'] == 'matched'
    assert "| T-DDPG reaches the paper's 92 % pass rate (100 bank) | matched |" in \
        capsys.readouterr().out

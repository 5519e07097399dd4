"""Evaluation helpers: the learning-curve statistics and bank evaluation."""

import math
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from intersection_sim.env import IntersectionEnv
from tmaml_planner.evaluation import (
    code_of,
    convergence_test_index,
    early_test_return,
    evaluate,
    relative_improvement,
    source_fingerprint,
)
from tmaml_planner.rule_based import GapAcceptancePolicy


def test_paper_relative_improvement_formula():
    gain = relative_improvement(-500.0, -1000.0)
    assert gain['paper'] == pytest.approx(2 / 3)          # the paper's "66.7 % better"
    assert gain['vs_baseline'] == pytest.approx(0.5)


def test_early_test_return_averages_tests_1_to_5():
    curve = [-999.0, -10.0, -20.0, -30.0, -40.0, -50.0, -1.0, -1.0]
    assert early_test_return(curve) == pytest.approx(-30.0)


def test_convergence_index_finds_where_the_curve_settles():
    curve = [-1000.0] * 10 + [-500.0] * 5 + [-20.0] * 30
    idx = convergence_test_index(curve)
    # the 5-test moving average starting at i reaches the final level (-20, tol 50) at 15
    assert idx == 15
    oscillating = [-1000.0 if i % 2 else -10.0 for i in range(40)]
    assert convergence_test_index(oscillating) is None
    assert convergence_test_index([-1.0] * 3) is None


def test_rule_based_bank_evaluation_matches_a_plain_loop():
    seeds = [500_000 + i for i in range(4)]
    eps = evaluate('rule_based', seeds)
    env, pol = IntersectionEnv(), GapAcceptancePolicy()
    for seed, ep in zip(seeds, eps, strict=True):
        snap, _ = env.reset(seed=seed)
        pol.reset()
        total, done, info = 0.0, False, {}
        while not done:
            snap, r, term, trunc, info = env.step(pol.act(snap))
            total += r
            done = term or trunc
        assert ep.outcome == info['outcome']
        assert ep.steps == info['metrics']['steps']
        assert math.isclose(ep.episode_return, total, rel_tol=1e-12)


def test_rule_episodes_side_by_side_are_the_episodes_one_after_the_other():
    """Each episode of a chunk has its own rule instance: chunking changes nothing."""
    seeds = [600_000 + i for i in range(24)]
    alone = [e.as_dict() for e in evaluate('rule_based', seeds, chunk=1)]
    assert [e.as_dict() for e in evaluate('rule_based', seeds, chunk=7)] == alone
    assert [e.as_dict() for e in evaluate('rule_based', seeds)] == alone


def test_the_tuned_rule_is_the_validation_search_choice(tmp_path, monkeypatch):
    """rule_tuned reads the parameters tune_rule.py wrote; a bad file says how to fix it."""
    import json

    import tmaml_planner.rule_based as rb
    from tmaml_planner.checkpoint import CheckpointError
    from tmaml_planner.policies import make_policy
    data = json.loads(rb.TUNED_RULE_FILE.read_text())
    assert data['written_by'] == 'scripts/tune_rule.py'
    assert data['validation']['collisions'] == 0
    tuned = make_policy('rule_tuned')
    assert tuned.name == 'rule_tuned'
    assert rb.rule_params(tuned.config) == data['params']
    assert tuned.config != rb.GapAcceptanceConfig()
    bad = tmp_path / 'rule_tuned.json'
    bad.write_text('{"params": {"margin_before": 1.0, "no_such": 2}}')
    monkeypatch.setattr(rb, 'TUNED_RULE_FILE', bad)
    with pytest.raises(CheckpointError, match='no_such.*tune_rule.py'):
        make_policy('rule_tuned')
    with pytest.raises(ValueError, match='no rule policy'):
        rb.rule_config('rule_fast')


def test_named_banks_are_disjoint_and_change_only_their_traffic():
    from dataclasses import fields

    from intersection_sim.engine import SimConfig
    from intersection_sim.scenario import ScenarioConfig
    from tmaml_planner.evaluation import BANKS, STRESS_BANKS
    seeds = [set(b.seeds()) for b in BANKS.values()]
    assert sum(map(len, seeds)) == len(set().union(*seeds))     # no seed in two banks
    assert set(STRESS_BANKS) < set(BANKS)
    default_scenario, default_sim = ScenarioConfig(), SimConfig()
    for name, b in BANKS.items():
        cfg = b.config()
        changed = {f.name for f in fields(ScenarioConfig)
                   if getattr(cfg.scenario, f.name) != getattr(default_scenario, f.name)}
        changed |= {f.name for f in fields(SimConfig) if f.name != 'scenario'
                    and getattr(cfg, f.name) != getattr(default_sim, f.name)}
        # A test bank is the training traffic; a stress bank changes exactly what it names.
        assert changed == set(b.changes()), name
        stress = name.removeprefix('validation-')
        assert bool(changed) == (stress in STRESS_BANKS), name
        if stress != name:      # the stress traffic on validation seeds, for tuning
            assert b.changes() == BANKS[stress].changes() and b.size == BANKS[stress].size
            assert BANKS['validation'].first_seed < b.first_seed < BANKS['3000'].first_seed
    assert BANKS['late-stop'].config().yield_intrusion == 1.5
    assert BANKS['no-yield'].changes() == {'yield_probability': 0.0}


def test_the_fingerprint_ignores_comments_and_docstrings_not_code():
    base = code_of('"""Module."""\nimport math\n\n\ndef f(x):\n    """Doc."""\n'
                   '    return math.sqrt(x)  # root\n')
    reworded = code_of('"""Another text."""\nimport math\n\n\n# a comment\ndef f(x):\n'
                       '    """Other doc."""\n\n    return math.sqrt(x)\n')
    docless = code_of('import math\ndef f(x):\n    return math.sqrt(x)\n')
    assert base == reworded == docless
    assert code_of('import math\ndef f(x):\n    return math.sqrt(x + 1)\n') != base
    assert code_of('import math\ndef f(x):\n    return "a string"\n') != code_of(
        'import math\ndef f(x):\n    return "another string"\n')
    assert code_of('class A:\n    """Only a docstring."""\n') == code_of('class A:\n    pass\n')


def test_evaluations_import_nothing_the_fingerprint_leaves_out():
    """What each fingerprint leaves out, its caches' computations never import.

    Evaluating a policy, gated or not, imports no module of FINGERPRINT_SKIPS and of the
    training package only EVALUATED_LEARNING; a trained run's loader (the few-shot
    adaptation, keyed by the training fingerprint) none of FINGERPRINT_SKIPS.
    """
    src = Path(__file__).resolve().parents[1] / 'ros2_ws' / 'src'
    script = textwrap.dedent(f"""
        import sys
        sys.path[:0] = [{str(src / 'intersection_sim')!r}, {str(src / 'tmaml_planner')!r}]
        from tmaml_planner.evaluation import (EVALUATED_LEARNING, FINGERPRINT_SKIPS,
                                              TRAINING_PACKAGE, evaluate)
        from tmaml_planner.safety_gate import SafetyGate

        def used(training):
            skipped = [f'{{pkg}}.{{skip}}' for pkg in ('intersection_sim', 'tmaml_planner')
                       for skip in FINGERPRINT_SKIPS]
            kept = [f'tmaml_planner.{{TRAINING_PACKAGE}}.{{m.removesuffix(".py")}}'
                    for m in EVALUATED_LEARNING if m != '__init__.py']
            if not training:
                skipped.append(f'tmaml_planner.{{TRAINING_PACKAGE}}.')
            return sorted(m for m in sys.modules if m not in kept
                          and any(m.startswith(s) for s in skipped))

        for policy in ('rule_tuned', 't_maml_ddpg', 't_ddpg', 't_maml_ddpg_gated'):
            evaluate(policy, [800000, 800001])
            evaluate(policy, [800000], gate=SafetyGate())
        print(used(False))
        from tmaml_planner.learning.few_shot import load_trained  # noqa: F401
        print(used(True))
    """)
    out = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                         check=True, timeout=240)
    assert out.stdout.split('\n')[:2] == ['[]', '[]'], out.stdout + out.stderr
    # The check can fail: the loader does import training code the evaluation leaves out.
    assert 'tmaml_planner.learning.agents' in subprocess.run(
        [sys.executable, '-c', script.replace('print(used(True))', 'print(used(False))')],
        capture_output=True, text=True, check=True, timeout=240).stdout.split('\n')[1]


def test_the_fingerprint_follows_the_core_code_not_the_node_adapters(tmp_path, monkeypatch):
    import shutil

    import intersection_sim
    import tmaml_planner
    for pkg in (intersection_sim, tmaml_planner):
        copy = tmp_path / pkg.__name__
        shutil.copytree(Path(str(pkg.__file__)).parent, copy,
                        ignore=shutil.ignore_patterns('__pycache__', '*.pt', '*.json'))
        monkeypatch.setattr(pkg, '__file__', str(copy / '__init__.py'))
    base, train = source_fingerprint(), source_fingerprint(training=True)
    assert base != train
    engine = tmp_path / 'intersection_sim' / 'engine.py'
    text = engine.read_text()
    engine.write_text(text.replace('"""', '"""Reworded. ', 1) + '\n# a comment\n')
    assert (source_fingerprint(), source_fingerprint(training=True)) == (base, train)
    spin = tmp_path / 'intersection_sim' / 'nodes' / 'spin.py'
    spin.write_text(spin.read_text() + '\nPOLL_S = 0.5\n')
    assert source_fingerprint() == base              # a node adapter: no evaluation runs it
    # Training code: only the training fingerprint follows it.
    agents = tmp_path / 'tmaml_planner' / 'learning' / 'agents.py'
    agents.write_text(agents.read_text() + '\nEXTRA = 1\n')
    assert source_fingerprint() == base and source_fingerprint(training=True) != train
    train = source_fingerprint(training=True)
    # The actor's network: both.
    networks = tmp_path / 'tmaml_planner' / 'learning' / 'networks.py'
    networks.write_text(networks.read_text() + '\nEXTRA = 1\n')
    assert source_fingerprint() != base and source_fingerprint(training=True) != train
    base = source_fingerprint()
    engine.write_text(text + '\nEXTRA = 1\n')
    assert source_fingerprint() != base

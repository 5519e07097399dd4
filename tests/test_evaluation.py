"""Evaluation helpers: the learning-curve statistics and bank evaluation."""

import math

import pytest

from intersection_sim.env import IntersectionEnv
from tmaml_planner.evaluation import (
    convergence_test_index,
    early_test_return,
    evaluate,
    relative_improvement,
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

"""Deterministic evaluation of policies on fixed scenario banks, and learning-curve stats."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from intersection_sim.engine import SimConfig
from tmaml_planner.metrics import summarize
from tmaml_planner.policies import ActorPolicy, RuleBasedPolicy, make_policy
from tmaml_planner.rollout import Episode, run_episodes

EARLY_TESTS = (1, 5)          # inclusive test indices of the "early test return"
CONVERGENCE_WINDOW = 5        # tests in the moving average
CONVERGENCE_TAIL = 10         # last tests that define the final level


def bank(first_seed: int, size: int) -> list[int]:
    """Seeds of a scenario bank."""
    return [first_seed + i for i in range(size)]


def evaluate(policy_spec: str, seeds: Sequence[int], config: SimConfig | None = None,
             chunk: int = 64) -> list[Episode]:
    """Run the policy deterministically on every seed.

    A checkpointed actor runs ``chunk`` episodes side by side; the stateful rule-based
    policy runs them one after the other, reset at every start.
    """
    policy = make_policy(policy_spec, threads=None)
    out: list[Episode] = []
    if isinstance(policy, ActorPolicy):
        actor = policy.actor

        def act(states: np.ndarray, snaps: object) -> np.ndarray:
            with torch.no_grad():
                return actor(torch.as_tensor(states)).numpy()[:, 0]

        for i in range(0, len(seeds), chunk):
            out += run_episodes(list(seeds[i:i + chunk]), act, policy.k, config=config)
        return out
    assert isinstance(policy, RuleBasedPolicy)
    rules = policy

    def act_rules(states: np.ndarray, snaps: Sequence[Any]) -> np.ndarray:
        return np.array([rules.act(snaps[0], states[0])])

    for seed in seeds:
        rules.reset()
        out += run_episodes([seed], act_rules, 1, config=config)
    return out


def summary(policy_name: str, episodes: Sequence[Episode]) -> dict[str, Any]:
    """:func:`tmaml_planner.metrics.summarize` of evaluated episodes."""
    return summarize([e.as_dict() for e in episodes], policy=policy_name)


def early_test_return(test_returns: Sequence[float]) -> float:
    """Mean test return of tests ``EARLY_TESTS`` (episodes 20-100 at one test per 20)."""
    lo, hi = EARLY_TESTS
    xs = list(test_returns[lo:hi + 1])
    return float(np.mean(xs)) if xs else math.nan


def convergence_test_index(test_returns: Sequence[float]) -> int | None:
    """First test index from which the learning curve stays at its final level.

    The final level is the mean of the last ``CONVERGENCE_TAIL`` tests; the curve has
    converged at index i when the moving average over ``CONVERGENCE_WINDOW`` tests
    starting at every j >= i lies within ``max(50, 0.1 * |final|)`` of it. ``None`` when
    the curve is too short or never settles.
    """
    r = np.asarray(test_returns, dtype=np.float64)
    w = CONVERGENCE_WINDOW
    if len(r) < max(w, CONVERGENCE_TAIL):
        return None
    final = float(r[-CONVERGENCE_TAIL:].mean())
    tol = max(50.0, 0.1 * abs(final))
    ma = np.convolve(r, np.ones(w) / w, mode='valid')
    ok = np.abs(ma - final) <= tol
    for i in range(len(ok)):
        if ok[i:].all():
            return i
    return None


def relative_improvement(new: float, baseline: float) -> dict[str, float]:
    """Improvement of return ``new`` over ``baseline`` in two conventions.

    ``vs_baseline = (new - baseline) / |baseline|``; ``paper = |new - baseline| /
    (|new + baseline| / 2)``, the formula that turns -500 vs -1000 into the paper's 66.7 %.
    """
    return {'vs_baseline': (new - baseline) / abs(baseline) if baseline else math.nan,
            'paper': abs(new - baseline) / (abs(new + baseline) / 2.0)
            if new + baseline else math.nan}

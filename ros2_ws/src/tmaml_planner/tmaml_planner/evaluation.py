"""Deterministic evaluation of policies on fixed scenario banks, and learning-curve stats."""

from __future__ import annotations

import ast
import hashlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from intersection_sim.engine import SimConfig
from intersection_sim.scenario import ScenarioConfig
from intersection_sim.tasks import task_set
from tmaml_planner.metrics import summarize
from tmaml_planner.policies import ActorPolicy, RuleBasedPolicy, make_policy
from tmaml_planner.rollout import (
    FINAL_BANK_100_SEED,
    FINAL_BANK_1000_SEED,
    FINAL_BANK_3000_SEED,
    STRESS_BANK_SEED,
    VALIDATION_BANK_SEED,
    BatchPolicy,
    Episode,
    run_episodes,
    task_episodes,
)
from tmaml_planner.rule_based import GapAcceptanceConfig, GapAcceptancePolicy
from tmaml_planner.safety_gate import SafetyGate

EARLY_TESTS = (1, 5)          # inclusive test indices of the "early test return"
CONVERGENCE_WINDOW = 5        # tests in the moving average
CONVERGENCE_TAIL = 10         # last tests that define the final level


# Subpackages of the two packages that no evaluation runs: the ROS node adapters and the
# command-line front ends (tests/test_evaluation.py checks that evaluating a policy, a
# gated one and a trained run imports none of them).
FINGERPRINT_SKIPS = frozenset({'nodes', 'cli'})
# Of tmaml_planner.learning an evaluation runs only the networks (an actor checkpoint is an
# Actor); the agents, the training loops and the adaptation are left out of the evaluation
# fingerprint, so that a change to training code keeps the cached evaluations of the
# checkpoints it made (tests/test_evaluation.py checks the imports here too).
TRAINING_PACKAGE = 'learning'
EVALUATED_LEARNING = frozenset({'__init__.py', 'networks.py'})


def code_of(source: str) -> str:
    """Return the syntax tree of Python ``source`` without docstrings, as text.

    Comments, blank lines, formatting and docstrings do not change it; any change to what
    the code does does (``ast.dump`` without line numbers).
    """
    tree = ast.parse(source)
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if (body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):
                node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree)


def source_fingerprint(training: bool = False) -> str:
    """Return a SHA-256 of the code of the simulator and the planner (cache keys).

    Cached evaluations keyed by it are recomputed after any change to the code that made
    them, subpackages (the actor's network, the engine's rules) included. Hashed is each
    module's :func:`code_of`, so a change to a comment or a docstring keeps the caches, and
    the modules under :data:`FINGERPRINT_SKIPS` are left out.

    Args:
        training: also hash the training code (``tmaml_planner.learning`` beyond
            :data:`EVALUATED_LEARNING`): the key of a cached result that runs it (the
            few-shot adaptation of a trained run). Without it the key of an evaluation of
            a policy, which runs none of it.
    """
    import intersection_sim
    import tmaml_planner
    h = hashlib.sha256()
    for pkg in (intersection_sim, tmaml_planner):
        root = Path(str(pkg.__file__)).resolve().parent
        for path in sorted(root.rglob('*.py')):
            rel = path.relative_to(root)
            if rel.parts[0] in FINGERPRINT_SKIPS:
                continue
            if (not training and pkg is tmaml_planner and rel.parts[0] == TRAINING_PACKAGE
                    and rel.as_posix().removeprefix(f'{TRAINING_PACKAGE}/')
                    not in EVALUATED_LEARNING):
                continue
            h.update(f'{pkg.__name__}/{rel.as_posix()}'.encode() + b'\0')
            h.update(code_of(path.read_text()).encode())
    return h.hexdigest()


def bank(first_seed: int, size: int) -> list[int]:
    """Seeds of a scenario bank."""
    return [first_seed + i for i in range(size)]


@dataclass(frozen=True)
class NamedBank:
    """A fixed bank: its seeds and the traffic they are drawn from.

    ``scenario`` and ``sim`` are the fields of :class:`ScenarioConfig` and
    :class:`SimConfig` that differ from the defaults (a stress bank's traffic); empty for
    the test banks, whose scenarios are those of training.
    """

    first_seed: int
    size: int
    scenario: tuple[tuple[str, Any], ...] = ()
    sim: tuple[tuple[str, Any], ...] = ()

    def seeds(self) -> list[int]:
        """Return the bank's seeds."""
        return bank(self.first_seed, self.size)

    def config(self) -> SimConfig:
        """Return the simulator configuration its episodes run with."""
        return SimConfig(scenario=replace(ScenarioConfig(), **dict(self.scenario)),
                         **dict(self.sim))

    def changes(self) -> dict[str, Any]:
        """Return what differs from the default traffic, JSON-ready (for cache keys)."""
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in (*self.scenario, *self.sim)}


# Every named bank, seeds disjoint (tests/test_tasks.py). The validation bank tunes the rule
# and selects checkpoints; the 1000 and 3000 banks are test banks; the stress banks hold
# traffic no policy is trained on: no driver yields, the ego starts at 5-10 m/s instead of
# 0-5, desired speeds of 6-8 m/s instead of 8-13.9, yielding drivers that stop with their
# nose 1.5 m inside the conflict zone (SimConfig.yield_intrusion).
BANKS = {
    'validation': NamedBank(VALIDATION_BANK_SEED, 1000),
    '100': NamedBank(FINAL_BANK_100_SEED, 100),
    '1000': NamedBank(FINAL_BANK_1000_SEED, 1000),
    '3000': NamedBank(FINAL_BANK_3000_SEED, 3000),
    'no-yield': NamedBank(STRESS_BANK_SEED, 1000, scenario=(('yield_probability', 0.0),)),
    'fast-ego': NamedBank(STRESS_BANK_SEED + 10_000, 1000,
                          scenario=(('ego_speed', (5.0, 10.0)),)),
    'slow-traffic': NamedBank(STRESS_BANK_SEED + 20_000, 1000,
                              scenario=(('desired_speed', (6.0, 8.0)),)),
    'late-stop': NamedBank(STRESS_BANK_SEED + 30_000, 1000, sim=(('yield_intrusion', 1.5),)),
}
TEST_BANKS = ('1000', '3000')
STRESS_BANKS = ('no-yield', 'fast-ego', 'slow-traffic', 'late-stop')
CHECK_BANKS = (*TEST_BANKS, *STRESS_BANKS)     # what a chosen policy is measured on
# The stress traffics on validation seeds (810000-, 820000-, ...: tuning the gate,
# scripts/tune_gate.py), so that no stress test bank is looked at while tuning.
BANKS.update({f'validation-{name}': replace(BANKS[name], first_seed=VALIDATION_BANK_SEED
                                            + 10_000 * (i + 1))
              for i, name in enumerate(STRESS_BANKS)})


@dataclass(frozen=True)
class TaskBank:
    """The evaluation episodes of the first ``tasks`` tasks of a task set, ``episodes`` each.

    The episodes the meta report evaluates a run on at K = 0 (``few_shot``: each task's
    :meth:`~intersection_sim.tasks.TrafficTask.eval_episodes`), for a policy file: a held-out
    set (``intersection_sim.tasks.HELD_OUT_SETS``: new driver populations, 5 vehicles,
    layouts B and C) is traffic, or an intersection, the policy was not trained on.
    """

    set_name: str
    tasks: int = 4
    episodes: int = 200

    def episodes_of(self) -> tuple[list[int], list[ScenarioConfig]]:
        """Return the seeds and their scenario generators, task after task."""
        return task_episodes([(t, j) for t in task_set(self.set_name, self.tasks)
                              for j in t.eval_episodes(self.episodes)])


def evaluate(policy_spec: str, seeds: Sequence[int], config: SimConfig | None = None,
             chunk: int = 64, gate: SafetyGate | None = None,
             scenarios: Sequence[ScenarioConfig] | None = None) -> list[Episode]:
    """Run the policy deterministically on every seed, ``chunk`` episodes side by side.

    With ``gate``, every action goes through the safety gate first, as in the planner
    node; each episode's ``vetoes`` counts the actions it changed. ``scenarios``: one
    scenario generator per seed (the episodes of tasks, :class:`TaskBank`), in place of
    ``config``'s.
    """
    policy = make_policy(policy_spec, threads=None)
    if isinstance(policy, RuleBasedPolicy):
        return evaluate_rule(policy.config, seeds, config=config, chunk=chunk, gate=gate,
                             scenarios=scenarios)
    assert isinstance(policy, ActorPolicy)
    act = actor_policy(policy.actor)
    return run_banked(seeds, lambda n: act, policy.k, config, chunk, gate,
                      stable_slots=policy.stable_slots, scenarios=scenarios)


def actor_policy(actor: torch.nn.Module) -> BatchPolicy:
    """Return a deterministic actor network as a :data:`~tmaml_planner.rollout.BatchPolicy`."""

    def act(states: np.ndarray, snaps: Any) -> np.ndarray:
        with torch.no_grad():
            return actor(torch.as_tensor(states)).numpy()[:, 0]
    return act


def evaluate_rule(params: GapAcceptanceConfig, seeds: Sequence[int],
                  config: SimConfig | None = None, chunk: int = 64,
                  gate: SafetyGate | None = None,
                  scenarios: Sequence[ScenarioConfig] | None = None) -> list[Episode]:
    """Run the gap-acceptance rule with ``params`` on every seed, ``chunk`` side by side.

    The rule is stateful: each episode gets its own instance, so the episodes are those of
    running them one after the other, reset at every start (tested).
    """
    def make(n: int) -> Callable[[np.ndarray, Any], np.ndarray]:
        rules = [GapAcceptancePolicy(params) for _ in range(n)]

        def act(states: np.ndarray, snaps: Any) -> np.ndarray:
            return np.array([rules[e].act(snaps[j]) for j, e in enumerate(snaps.episode_indices)])
        return act

    return run_banked(seeds, make, 1, config, chunk, gate, scenarios=scenarios)


def run_banked(seeds: Sequence[int], make: Callable[[int], Callable[[np.ndarray, Any],
                                                                     np.ndarray]],
               k: int, config: SimConfig | None, chunk: int,
               gate: SafetyGate | None, stable_slots: bool = False,
               scenarios: Sequence[ScenarioConfig] | None = None) -> list[Episode]:
    """Run ``seeds`` in chunks with the policy ``make(chunk size)``, gated if asked."""
    if scenarios is not None and len(scenarios) != len(seeds):
        raise ValueError(f'{len(scenarios)} scenario generators for {len(seeds)} seeds')
    out: list[Episode] = []
    for i in range(0, len(seeds), chunk):
        part = list(seeds[i:i + chunk])
        out += run_episodes(part, make(len(part)), k, config=config, stable_slots=stable_slots,
                            gate=gate,
                            scenarios=None if scenarios is None else scenarios[i:i + chunk])
    return out


def summary(policy_name: str, episodes: Sequence[Episode]) -> dict[str, Any]:
    """:func:`tmaml_planner.metrics.summarize` of evaluated episodes (their vetoes included)."""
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

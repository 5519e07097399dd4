"""Regenerate the results: train the grid, evaluate on the fixed banks, write table and plots.

    python scripts/experiments.py all --preset full      # everything (hours on 2 cores)
    python scripts/experiments.py train --preset full    # only the training runs
    python scripts/experiments.py report --preset full   # evaluation, table, figures

Training runs are resumable: run the same command again after an interrupt and finished
runs are skipped, interrupted ones resume from their last checkpoint. Runs work in
runs/experiments/<preset>/; each finished run's policy, config and logs are also archived in
docs/results/<preset>/runs/ (kept in git), so a fresh checkout reports them and skips them
without training them again.

The grid runs as Ray tasks (requirements/experiments.txt): by default on a local Ray that the
runner starts with this machine's cores; on a cluster with ``--address`` (or ``RAY_ADDRESS``),
the same command. A training task asks for 1 CPU, an evaluation task for 1 CPU.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import logging
import math
import os
import shutil
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import tyro

from tmaml_planner.evaluation import (
    BANKS,
    CHECK_BANKS,
    EARLY_TESTS,
    STRESS_BANKS,
    TEST_BANKS,
    NamedBank,
    bank,
    convergence_test_index,
    early_test_return,
    evaluate,
    relative_improvement,
    source_fingerprint,
    summary,
)
from tmaml_planner.metrics import binomial_upper_bound, wilson_interval
from tmaml_planner.rollout import FINAL_BANK_100_SEED, FINAL_BANK_1000_SEED

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / 'runs' / 'experiments'
RESULTS = ROOT / 'docs' / 'results'
# A finished run's outputs kept in git under RESULTS/<preset>/runs/<run> (:func:`sync_archive`):
# what the report, the status and a resumed grid read of it. runs/ is a work folder that does
# not outlive the machine; these files do. Not kept: train_state.pt (the replay buffers, up to
# 0.77 GB a member), train.log and the evaluation caches; networks.pt is the actor, the
# critics and their targets taken from train_state.pt (few_shot.export_networks, about
# 1.4 MB): enough for diagnoses such as scripts/critic_gap.py and to adapt the run again (the
# K-shot report, adaptable_state). policy.pt last: a folder holding one is a finished run.
ARCHIVE_FILES = ('config.json', 'progress.csv', 'tests.csv', 'networks.pt', 'policy.pt')
# The presets whose finished runs are archived (and may be shared: :func:`same_run_archive`).
ARCHIVED_PRESETS = ('full', 'cleanrl', 'learning', 'meta')
# Resources a Ray task asks for. A training run is one process with one torch thread
# (TrainConfig.torch_threads, 1 by default; a run overriding torch_threads asks for as many
# CPUs); an evaluation of one policy on one bank is one process with one thread too.
RULES = (('Rule-based', 'rule_based'), ('Rule-based (tuned)', 'rule_tuned'))
# Issue 10, item 4: Stable-Baselines3's TD3 and DDPG (scripts/sb3_peer.py, CleanRL's ratio and
# warm-up as ours), their policies kept in PEERS/<algo>-k<k>-s<seed>/policy.pt (by the
# ``cleanrl`` grid's training, or ``sb3_peer.py eval``); rows of the tables of the presets
# trained at CleanRL's ratio. The ``cleanrl`` grid trains them (PEER_ALGOS x PEER_SEEDS, its
# budget and warm-up), each in its own task, in SB3_RUNS/<algo>-k<k>-s<seed>: sb3_peer.py's
# own folder, so a run it started resumes here and the other way round.
PEERS = RESULTS / 'sb3'
PEER_PRESETS = ('cleanrl', 'learning')
PEER_ALGOS = (('td3', 4), ('ddpg', 1))       # TD3 on T-DDPG's state, DDPG on DDPG's
PEER_SEEDS = (0, 1, 2)
SB3_RUNS = ROOT / 'runs' / 'sb3'
TRAIN_TASK_CPUS = 1
EVAL_TASK_CPUS = 1
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
        9: 2.262}


def gate_of(overrides: tuple[tuple[str, Any], ...]) -> tuple[tuple[str, Any], ...]:
    """Return the ``gate.*`` overrides as (``GateConfig`` field, value) pairs."""
    return tuple((key.partition('.')[2], value) for key, value in overrides
                 if key.startswith('gate.'))


def _name_value(value: Any) -> str:
    """Write a value as it appears in a run's folder name: ``true``, ``0_01``, ``32x32``."""
    if isinstance(value, tuple):
        return 'x'.join(map(str, value))
    return str(value).lower()


NAME_LIMIT = 255
"""Longest run folder name: the usual file-system limit (bytes; the names are ASCII)."""


@dataclass(frozen=True)
class Run:
    """One training run of the grid."""

    group: str                      # 'main' or an ablation name
    label: str                      # legend label
    algorithm: str
    seed: int
    overrides: tuple[tuple[str, Any], ...] = ()     # (TrainConfig key, value): train's flags

    @property
    def name(self) -> str:
        """Folder name, e.g. ``t_maml_ddpg-episodes2000-maml_first_ordertrue-s0``.

        A name longer than :data:`NAME_LIMIT` keeps the first and the last part of its
        overrides around a digest of all of them, so it stays unique and still shows the
        row's last changes; the folder's config.json has the whole configuration.
        """
        extra = ''.join(f'-{key}{_name_value(value)}'.replace('.', '_')
                        for key, value in self.overrides)
        name = f'{self.algorithm}{extra}-s{self.seed}'
        if len(name) <= NAME_LIMIT:
            return name
        digest = hashlib.sha256(extra.encode()).hexdigest()[:12]
        keep = NAME_LIMIT - len(f'{self.algorithm}--{digest}-s{self.seed}')
        head, tail = extra[:keep // 2].rstrip('-_'), extra[-(keep - keep // 2):].lstrip('-_')
        return f'{self.algorithm}{head}-{digest}-{tail}-s{self.seed}'

    @property
    def gate(self) -> tuple[tuple[str, Any], ...]:
        """The gate this run is deployed behind: its ``gate.*`` overrides.

        (``GateConfig`` field, value) pairs that change the planner node's default gate;
        () for the defaults.
        """
        return gate_of(self.overrides)

    def train_flags(self) -> list[str]:
        """Return the overrides as train flags: `--k 2`, `--maml.first-order`, `--maml.no-...`."""
        flags = []
        for key, value in self.overrides:
            group, dot, field_name = key.rpartition('.')
            if isinstance(value, bool):
                flag = field_name if value else 'no-' + field_name
                flags.append(f'--{group}{dot}{flag.replace("_", "-")}')
            elif isinstance(value, tuple):
                flags += [f'--{key.replace("_", "-")}', *map(str, value)]
            else:
                flags += [f'--{key.replace("_", "-")}', str(value)]
        return flags


def peer_label(algo: str, k: int) -> str:
    """Return an SB3 peer's row label, e.g. ``SB3 TD3, k = 4`` (its seeds make one row)."""
    return f'SB3 {algo.upper()}, k = {k}'


@dataclass(frozen=True)
class PeerRun:
    """One Stable-Baselines3 run a grid trains (``scripts/sb3_peer.py train``)."""

    algo: str
    k: int
    seed: int
    episodes: int
    learning_starts: int

    @property
    def name(self) -> str:
        """Return its folder name, ``sb3_peer.py``'s: ``<algo>-k<k>-s<seed>``."""
        return f'{self.algo}-k{self.k}-s{self.seed}'

    @property
    def label(self) -> str:
        """Return its row label (:func:`peer_label`)."""
        return peer_label(self.algo, self.k)


@dataclass(frozen=True)
class Preset:
    """Size of the experiment.

    ``base``: overrides every run of the preset carries (after ``episodes``);
    ``population``: train the seeds of one configuration together in one task (the
    population trainer) rather than one task per run; ``population_labels``: the rows
    trained so where ``population`` is off; ``peers``: the SB3 runs it trains.
    """

    episodes: int
    seeds: tuple[int, ...]
    ablation_seeds: tuple[int, ...]
    bank_sizes: tuple[int, ...]
    runs: list[Run] = field(default_factory=list)
    base: tuple[tuple[str, Any], ...] = ()
    population: bool = True
    peers: tuple[PeerRun, ...] = ()
    population_labels: tuple[str, ...] = ()

    def trains_population(self, run: Run) -> bool:
        """Whether ``run`` trains in a population with its row's other seeds."""
        return self.population or run.label in self.population_labels


# CleanRL's DDPG/TD3 (ddpg_continuous_action.py, td3_continuous_action.py): one update per
# environment step after learning_starts = 25,000 random steps of a 1,000,000-step budget,
# i.e. 2.5 % of it. Our budget is 2000 episodes of about 170 steps (about 340,000 steps), so
# the same share is about 8,500 steps; rounded up to 10,000 (about 60 episodes of random
# driving, against 2,000 steps at the paper's ratio).
CLEANRL = (('updates_per_step', 1.0), ('warmup_steps', 10_000), ('flush_denormal', True))


# Issue 10's learning changes at CleanRL's ratio, each an ablation row on T-DDPG (3 seeds),
# in order: what each one adds to the row before it; then all of them on every model.
LEARNING_STEPS = (
    ('T-DDPG +TD3', (('ddpg.td3', True), ('ddpg.policy_frequency', 2))),
    ('T-DDPG +TD3 +OU noise 2 s', (('ddpg.exploration_correlation_s', 2.0),)),
    ('T-DDPG +TD3 +OU +stable slots', (('stable_slots', True),)),
    ('T-DDPG +TD3 +OU +slots +reward x0.01', (('reward_scale', 0.01),)),
    ('T-DDPG +TD3 +OU +slots +product reward x0.01', (('reward', 'product'),)),
    ('T-DDPG +TD3 +OU +slots +product +varied yielding', (('yield_share', (0.0, 1.0)),)),
    # The optional rule demonstrations: the warm-up driven by the tuned rule.
    ('T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up',
     (('warmup_policy', 'rule_tuned'),)),
)
LEARNING_ALONE = (
    ('T-DDPG +OU noise 2 s', (('ddpg.exploration_correlation_s', 2.0),)),
    ('T-DDPG +reward x0.01', (('reward_scale', 0.01),)),
    ('T-DDPG +stable slots', (('stable_slots', True),)),
    ('T-DDPG +varied yielding', (('yield_share', (0.0, 1.0)),)),
)


# Rows that branch off a stacked row (or an earlier branch) with one more change, compared
# with that row alone: (label, the row it starts from, change, compared gated). Training
# behind the gate (added after the baseline's results, before any of its runs): the whole
# stack, its warm-up the rule's demonstrations, learning what to propose when the gate is
# part of its environment. It is deployed gated, so the comparison is of both rows behind
# the gate.
#
# The product reward's collision cost sized on discounted returns (added after the results of
# the first three rows, before any run of it): ``scripts/reward_stakes.py`` shows that under
# the discount the critic learns, -20,000 makes any risk above about 0.03 % not pay, so the
# whole stack's critic is asked to resolve risks it cannot tell apart and may wait; -1,500
# keeps "a 0.5 % risk never pays". It replaces the stack's reward, compared ungated.
LEARNING_BRANCHES = (
    ('T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the gate',
     LEARNING_STEPS[-1][0], (('train_gate', True),), True),
    ('T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +collision cost 1500',
     LEARNING_STEPS[-1][0], (('reward', 'product_discounted'),), False),
    # Behind the gate scripts/tune_gate.py chose on validation banks (0 s / 0 s margins; the
    # planner node's default stays 1 s / 0.5 s). Compared with the whole stack, both behind
    # that gate. Added before any run of it, after the first gate-trained results.
    ('T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s '
     'gate', LEARNING_STEPS[-1][0],
     (('train_gate', True), ('gate.margin_before', 0.0), ('gate.margin_after', 0.0)), True),
    # Behind that gate always-go is faster (9.52 s on validation, scripts/tune_gate.py) than
    # the policy trained there from the tuned rule's demonstrations (10.07 s). The
    # hypothesis: the rule's warm-up teaches waiting that the gate makes needless. This
    # branch of the 0 s / 0 s branch replaces them with always-go's (full acceleration
    # proposed, the gate vetoing); compared with it, both behind that gate. Added after the
    # 0 s / 0 s results, before any run of it.
    ('T-DDPG +TD3 +OU +slots +product +yielding +always-go warm-up +trained behind the '
     '0 s / 0 s gate',
     'T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s '
     'gate', (('warmup_policy', 'always_go'),), True),
    # scripts/gated_proposals.py: the 0 s / 0 s branch's actors propose 2.83-2.86 m/s^2 at
    # most (median 2.81-2.84), the acceleration at the saturation penalty's margin (|z| = 2:
    # tanh(2) * 4.5 - 1.5 = 2.84); a rusher proposing 2.84 instead of 3 m/s^2 loses 0.14 s of
    # the 0.6 s by which they trail always-go (300 validation scenarios). Margin
    # 3 caps the actor at 2.98 m/s^2. And behind the gate the returns the critic learns are
    # of order 0.1 at reward x0.01 (about 10 s at -0.1 a step, no collision), so 0.5 s is a
    # Q difference of 0.005; reward x0.1 makes them of order one. Each compared with the row
    # it starts from, all behind that gate. Added after that diagnosis, before any run.
    ('T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s '
     'gate +actor cap 2.98 m/s^2',
     'T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s '
     'gate', (('ddpg.saturation_margin', 3.0),), True),
    ('T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s '
     'gate +actor cap 2.98 m/s^2 +reward x0.1',
     'T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s '
     'gate +actor cap 2.98 m/s^2', (('reward_scale', 0.1),), True),
    # The cap branch's actors still brake in 6-12 % of their proposals and propose
    # 2.00-2.55 m/s^2 on average below 9.5 m/s (scripts/gated_proposals.py, 300 validation
    # scenarios behind the 0 s / 0 s gate), where a rusher held at the 10 m/s limit
    # accelerates fully. Without the saturation penalty nothing in the actor's loss but the
    # critic pulls a proposal below the range's end. Compared with the cap branch, both
    # behind that gate. Added after the fifth results, before any run of it.
    ('T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s '
     'gate +no saturation penalty',
     'T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s '
     'gate +actor cap 2.98 m/s^2', (('ddpg.saturation_penalty', 0.0),), True),
    # scripts/critic_gap.py on the cap branch's critics: where the held rusher's action is
    # more than 0.5 m/s^2 above the actor's (10-18 % of the states the actor meets behind
    # the gate), the critic values the actor's action more in 50-62 % of them, by a median
    # 0.011-0.026 s: its preference between the two is close to even. The hypothesis: one
    # 0.1 s decision changes the return by about that much, too little for the critic to
    # resolve (the action gap shrinks with the decision period: Baird 1994; Tallec et al.
    # 2019). Held
    # for 0.3 s (action_repeat 3, the discount per decision 0.99^3 for the same 10 s
    # horizon), a decision moves the return three times as much. Deployed deciding every
    # 0.1 s as trained runs are. Compared with the cap branch, both behind that gate.
    # Added after the fifth results, before any run of it.
    ('T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s '
     'gate +actor cap 2.98 m/s^2 +decisions held 0.3 s',
     'T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s '
     'gate +actor cap 2.98 m/s^2', (('action_repeat', 3), ('ddpg.gamma', 0.970299)), True),
)

# Rows trained on more seeds than the grid's three: (label, the extra seeds). The cap
# branch's gain over the 0 s / 0 s branch (-0.12 s [-0.32, +0.08] with 3 seeds, fifth
# results) is measured again with seeds 3 and 4 added (Welch, 5 seeds against 3). Added
# after those results, as a follow-up they named; the 3-seed figures stay in the README.
# The decisions-held branch's seed 1 is the best gated run of the report with 20 runs (9.83 s
# / 9.70 s on the test banks), but its gain over the cap branch is -0.04 s [-0.27, +0.19]
# on 3 seeds against 5: its seeds 3 and 4 measure that gain with 5 seeds a side. Added after
# that report, before any run of them; the 3-seed figures stay in the README, and the
# validation choices are made again among all runs.
LEARNING_MORE_SEEDS = (
    ('T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s '
     'gate +actor cap 2.98 m/s^2', (3, 4)),
    ('T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s '
     'gate +actor cap 2.98 m/s^2 +decisions held 0.3 s', (3, 4)),
)


# The product's planner is T-MAML-DDPG behind the gate (issue 10, item 7), so the gated
# stack that gave the fastest gated runs is also trained on it: T-MAML-DDPG with the cap
# branch's changes, behind the same 0 s / 0 s gate, compared with the cap branch (what
# meta-training the actor buys or costs there). The cap branch rather than the
# decisions-held one: their difference is -0.04 s [-0.27, +0.19], and the held
# transitions would be a second change to the meta-learner. Added after the report with 20
# runs, before any run of it.
LEARNING_GATED_MODELS = (
    ('T-MAML-DDPG +the gated stack +actor cap 2.98 m/s^2', 't_maml_ddpg',
     'T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind the 0 s / 0 s '
     'gate +actor cap 2.98 m/s^2'),
)


# scripts/maml_inner_step.py on that row's final training states: MAML's meta-loss scores
# only the actor after the inner step, and behind the gate one step (lr 0.05 on the loss
# normalised by mean |Q|) moves its actors most of the way to full acceleration: the adapted
# actors of its seeds 1 and 2 propose +3.00 m/s^2 in 99-100 % of the steps and drive exactly
# as always-go (100 % pass, 9.47 s on 300 validation scenarios; scripts/gated_proposals.py),
# while the actors the planner deploys, unadapted, brake in 68 % of them (mean -1.7 m/s^2;
# 44.7 % and 58.7 % pass). Nothing in the meta-loss asks the deployed actor to be a policy,
# so it drifts: the swing of its test curve. The branch adds the unadapted actor's own
# query loss to the meta-loss (weight 1, the adapted one's). Compared with the row it
# starts from, behind its gate. Added after that diagnosis, before any run of it.
LEARNING_MODEL_BRANCHES = (
    ('T-MAML-DDPG +the gated stack +actor cap 2.98 m/s^2 +unadapted actor in the meta-loss',
     'T-MAML-DDPG +the gated stack +actor cap 2.98 m/s^2',
     (('maml.unadapted_weight', 1.0),)),
)


def branch_gate(label: str) -> tuple[tuple[str, Any], ...]:
    """Return the gate changes (as :attr:`Run.gate`) of a branch row; () for other rows.

    A row of :data:`LEARNING_GATED_MODELS` has the gate of the branch whose stack it takes;
    one of :data:`LEARNING_MODEL_BRANCHES` the gate of the row it starts from.
    """
    for name, base, change, _ in LEARNING_BRANCHES:
        if name == label:       # a branch of a branch keeps its start's gate
            return tuple({**dict(branch_gate(base)), **dict(gate_of(change))}.items())
    for name, _, base in LEARNING_GATED_MODELS:
        if name == label:
            return branch_gate(base)
    for name, base, _ in LEARNING_MODEL_BRANCHES:
        if name == label:
            return branch_gate(base)
    return ()


def with_changes(overrides: tuple[tuple[str, Any], ...],
                 change: tuple[tuple[str, Any], ...]) -> tuple[tuple[str, Any], ...]:
    """Return ``overrides`` with ``change`` applied.

    A key already set keeps its place and takes the new value; a new key is appended. A
    run's flags then never set a key twice.
    """
    new = dict(change)
    out = tuple((key, new.pop(key, value)) for key, value in overrides)
    return (*out, *new.items())


def learning_runs(seeds: Sequence[int], ep: tuple[tuple[str, Any], ...]) -> list[Run]:
    """Build the ``learning`` preset's grid (issue 10, item 3).

    The baseline (T-DDPG at CleanRL's ratio); the changes stacked one by one
    (:data:`LEARNING_STEPS`), each row the one before plus one change; four changes alone
    (:data:`LEARNING_ALONE`), so that a stacked row's gain is not read as its change's
    alone; the branches off stacked rows (:data:`LEARNING_BRANCHES`); the whole stack on
    DDPG and T-MAML-DDPG; a branch's stack on another model
    (:data:`LEARNING_GATED_MODELS`) and the branches off those
    (:data:`LEARNING_MODEL_BRANCHES`). Rows of :data:`LEARNING_MORE_SEEDS` get their extra
    seeds too.
    """
    runs = []
    for s in seeds:
        runs.append(Run('learning', 'T-DDPG', 't_ddpg', s, ep))
        stack, stacks = ep, {}
        for label, change in LEARNING_STEPS:
            stack = stacks[label] = (*stack, *change)
            runs.append(Run('learning', label, 't_ddpg', s, stack))
        for label, base, change, _ in LEARNING_BRANCHES:    # from a stacked row or a branch
            stacks[label] = with_changes(stacks[base], change)
            runs.append(Run('learning', label, 't_ddpg', s, stacks[label]))
        for label, change in LEARNING_ALONE:
            runs.append(Run('learning', label, 't_ddpg', s, (*ep, *change)))
        for label, algorithm in (('T-MAML-DDPG', 't_maml_ddpg'), ('DDPG', 'ddpg')):
            runs.append(Run('learning', f'{label} all changes', algorithm, s, stack))
        for label, algorithm, base in LEARNING_GATED_MODELS:
            stacks[label] = stacks[base]
            runs.append(Run('learning', label, algorithm, s, stacks[base]))
        for label, base, change in LEARNING_MODEL_BRANCHES:
            start = next(r for r in reversed(runs) if r.label == base)
            runs.append(Run('learning', label, start.algorithm, s,
                            with_changes(stacks[base], change)))
    by_label = {r.label: r for r in runs if r.seed == seeds[0]}
    runs += [replace(by_label[label], seed=s) for label, more in LEARNING_MORE_SEEDS
             for s in more if s not in seeds]
    return runs


# Issue 11: meta-learning as the paper means it. Every run trains on the first
# META_TRAIN_TASKS tasks of the task families' train set (intersection_sim.tasks); the
# models are then adapted with K episodes of held-out tasks (few_shot_report).
META_TRAIN_TASKS = 200
META_TASK_CRITIC = (('maml.adaptation', 'task_critic'),)
FEW_SHOT_SETS = ('population', 'density', 'B', 'C')
FEW_SHOT_TASKS = 4          # held-out tasks per set
FEW_SHOT_EVAL = 200         # fresh evaluation episodes per task and K
FEW_SHOT_STEPS = (1, 10)    # actor steps of an adaptation: MAML's one, and more

# Issue 11, item 4 asks for the generalisation tables of "the best variant of the previous
# issue" too: issue 10's gated stack, trained on the same task families. The row is the
# learning grid's cap branch (TD3, OU noise, stable slots, product reward x0.01, the tuned
# rule's warm-up, trained behind the 0 s / 0 s gate, actor cap 2.98 m/s^2), at its own
# ratio (CleanRL's), adapted and evaluated behind that gate (few_shot.run_task). Not the
# decisions-held branch, whose seed 1 is the best gated run: the two rows do not differ
# (-0.04 s [-0.27, +0.19]), and its decisions held 0.3 s with the per-decision discount
# would meet support episodes that decide every 0.1 s, so its task critic would be fitted
# on returns of another horizon. Its varied yielding is left out: on the task families each
# task sets its share (TrainConfig refuses both). Trained as a population of 5; the other
# rows stay one run per task, as their results were made. Added before any run of it.
META_GATED_BASE = ('T-DDPG +TD3 +OU +slots +product +yielding +rule warm-up +trained behind '
                   'the 0 s / 0 s gate +actor cap 2.98 m/s^2')
META_GATED = 'T-DDPG +the gated stack'


def learning_row(label: str) -> tuple[tuple[str, Any], ...]:
    """Return the overrides of the ``learning`` grid's row ``label`` (its seed-0 run's)."""
    runs = learning_runs((0,), (('episodes', 2000), *CLEANRL))
    return next(r.overrides for r in runs if r.label == label)


def meta_gated_overrides(ep: tuple[tuple[str, Any], ...]) -> tuple[tuple[str, Any], ...]:
    """Return :data:`META_GATED`'s overrides: its stack, ``ep``'s budget, the train tasks."""
    stack = tuple(kv for kv in learning_row(META_GATED_BASE) if kv[0] != 'yield_share')
    return (*with_changes(stack, ep), ('train_tasks', META_TRAIN_TASKS))


def meta_runs(seeds: Sequence[int], ablation_seeds: Sequence[int],
              ep: tuple[tuple[str, Any], ...]) -> list[Run]:
    """Build the ``meta`` preset's grid (issue 11), every run on the training task set.

    T-MAML-DDPG with the task-critic inner step (the model), DDPG and T-DDPG (the
    baselines, fine-tuned by the same adaptation), T-MAML-DDPG with the paper-era
    shared-critic inner step on the same tasks, the first-order ablation, and issue 10's
    gated stack (:data:`META_GATED`).
    """
    tasks = (*ep, ('train_tasks', META_TRAIN_TASKS))
    runs = []
    for s in seeds:
        runs.append(Run('meta', 'T-MAML-DDPG', 't_maml_ddpg', s, (*tasks, *META_TASK_CRITIC)))
        runs.append(Run('meta', 'T-DDPG', 't_ddpg', s, tasks))
        runs.append(Run('meta', 'DDPG', 'ddpg', s, tasks))
        runs.append(Run('meta', 'T-MAML-DDPG shared critic', 't_maml_ddpg', s, tasks))
    runs += [Run('meta', META_GATED, 't_ddpg', s, meta_gated_overrides(ep)) for s in seeds]
    for s in ablation_seeds:
        runs.append(Run('order', 'T-MAML-DDPG first order', 't_maml_ddpg', s,
                        (*tasks, *META_TASK_CRITIC, ('maml.first_order', True))))
    return runs


def make_preset(name: str) -> Preset:
    """Build a preset: ``full``, ``cleanrl``, ``learning``, ``meta`` or ``quick``.

    ``full`` is the protocol (DESIGN.md section 5) at the paper-era ratio of 0.25 updates per
    step, ``cleanrl`` the same grid at CleanRL's ratio (ablations with 3 seeds), ``quick``
    a smoke version. ``full`` trains one run per task with the single trainer, as its
    committed results were made (the population trainer equals it only to rounding); the
    others train populations. ``learning`` is the grid of issue 10's learning changes at
    CleanRL's ratio (:func:`learning_runs`, 3 seeds). ``meta`` is issue 11's: the models
    trained on the task families at the paper-era ratio, 5 seeds, tested by K-shot
    adaptation to held-out tasks (:func:`meta_runs`, :func:`few_shot_report`).
    """
    if name == 'full':
        p = Preset(2000, (0, 1, 2, 3, 4), (0, 1), (100, 1000), population=False)
    elif name == 'cleanrl':
        p = Preset(2000, (0, 1, 2, 3, 4), (0, 1, 2), (100, 1000), base=CLEANRL)
        p = replace(p, peers=tuple(PeerRun(algo, k, seed, p.episodes,
                                           dict(p.base)['warmup_steps'])
                                   for algo, k in PEER_ALGOS for seed in PEER_SEEDS))
    elif name == 'quick':
        p = Preset(200, (0, 1), (0,), (100,))
    elif name == 'learning':
        return Preset(2000, (), (0, 1, 2), (100, 1000), base=CLEANRL,
                      runs=learning_runs((0, 1, 2), (('episodes', 2000), *CLEANRL)))
    elif name == 'meta':
        # One run per task, the single trainer for the models, as the committed results
        # were made (the population trainer runs every model here, the task-critic step
        # included, but equals the single trainer only to rounding); the gated stack,
        # added later, in a population.
        return Preset(2000, (0, 1, 2, 3, 4), (0, 1, 2), (100, 1000), population=False,
                      runs=meta_runs((0, 1, 2, 3, 4), (0, 1, 2), (('episodes', 2000),)),
                      population_labels=(META_GATED,))
    elif name == 'meta-quick':
        return Preset(100, (0, 1), (0,), (100,), population=False,
                      runs=meta_runs((0, 1), (0,), (('episodes', 100), ('warmup_steps', 500))),
                      population_labels=(META_GATED,))
    else:
        raise SystemExit(f'unknown preset {name!r}: full, cleanrl, learning or quick')
    ep = (('episodes', p.episodes), *p.base)
    for s in p.seeds:   # the longest run of a seed first, so that two jobs finish together
        p.runs.append(Run('main', 'T-MAML-DDPG', 't_maml_ddpg', s, ep))
        p.runs.append(Run('main', 'T-DDPG', 't_ddpg', s, ep))
        p.runs.append(Run('main', 'DDPG', 'ddpg', s, ep))
    for s in p.ablation_seeds:
        for k in (2, 8):
            p.runs.append(Run('k', f'T-DDPG k={k}', 't_ddpg', s, (*ep, ('k', k))))
        p.runs.append(Run('order', 'T-MAML-DDPG first order', 't_maml_ddpg', s,
                          (*ep, ('maml.first_order', True))))
        p.runs.append(Run('matched', 'T-MAML-DDPG unmatched updates', 't_maml_ddpg', s,
                          (*ep, ('maml.matched_updates', False))))
        # The inner step at lr 0.05 moves the actions by 0.35-2.35 m/s^2 (scripts/
        # maml_inner_step.py on the seed-0 run): the deployed initial actor is far from the
        # adapted ones MAML optimises.
        p.runs.append(Run('inner_lr', 'T-MAML-DDPG inner lr 0.01', 't_maml_ddpg', s,
                          (*ep, ('maml.inner_lr', 0.01))))
    return p


def run_dir(preset: str, run: Run) -> Path:
    """Where a run writes its logs and checkpoints."""
    return RUNS / preset / run.name


def archive_dir(preset: str, run: Run) -> Path:
    """Where a finished run's :data:`ARCHIVE_FILES` are kept in git."""
    return RESULTS / preset / 'runs' / run.name


def _copy_run(src: Path, dst: Path) -> None:
    """Copy the :data:`ARCHIVE_FILES` that ``src`` has into ``dst``, policy.pt last.

    networks.pt is exported from ``src``'s train_state.pt where it has one (a run folder),
    else copied (an archive). Each file is written under a temporary name and renamed, so a
    copy cut off leaves no half-written file and, without its policy.pt, no folder that
    reads as finished.
    """
    from tmaml_planner.learning.few_shot import export_networks
    dst.mkdir(parents=True, exist_ok=True)
    for name in ARCHIVE_FILES:
        tmp = dst / f'.{name}.tmp'
        if name == 'networks.pt' and (src / 'train_state.pt').exists():
            export_networks(src / 'train_state.pt', tmp)
        elif (src / name).exists():
            shutil.copyfile(src / name, tmp)
        else:
            continue
        os.replace(tmp, dst / name)


def same_run_archive(preset: str, run: Run) -> Path | None:
    """Return another preset's archive of this very run, or None.

    A run's name spells its algorithm, its overrides and its seed, so a finished run of the
    same name archived by another preset that trains the same way (populations, or one run
    per task: :meth:`Preset.trains_population`) is the same configuration and seed, and a
    population member's result does not depend on the other members
    (tests/test_population.py). The ``cleanrl`` grid's T-DDPG seeds 0-2, for one, are the
    ``learning`` grid's T-DDPG baseline.
    """
    population = make_preset(preset).trains_population(run)
    for other in ARCHIVED_PRESETS:
        if other == preset or make_preset(other).trains_population(run) != population:
            continue
        kept = archive_dir(other, run)
        if (kept / 'policy.pt').exists():
            return kept
    return None


def sync_archive(preset: str, runs: Sequence[Run]) -> tuple[list[str], list[str]]:
    """Keep finished runs both in runs/ and in the archive; return (archived, restored).

    A run finished in its run folder whose policy.pt the archive lacks or holds in other
    bytes (trained again) is archived, and so is one whose archive lacks the networks its
    train_state.pt has (archived before networks.pt was, or before it kept the target
    networks). A run finished only in the
    archive is restored into its run folder (over the logs of an unfinished run of the same
    name there), so that a fresh checkout reports it, and train skips it, without training
    it again. A run finished nowhere in this preset but archived by another
    (:func:`same_run_archive`) is copied into this preset's archive and run folder (git
    stores the identical files once).
    """
    archived, restored, shared = [], [], []
    for run in runs:
        work, kept = run_dir(preset, run), archive_dir(preset, run)
        if not (work / 'policy.pt').exists() and not (kept / 'policy.pt').exists():
            other = same_run_archive(preset, run)
            if other is not None:
                _copy_run(other, kept)
                shared.append(f'{run.name} from {_shown(other.parent.parent)}')
        if (work / 'policy.pt').exists():
            if not (kept / 'policy.pt').exists() or \
                    (kept / 'policy.pt').read_bytes() != (work / 'policy.pt').read_bytes() or \
                    ((work / 'train_state.pt').exists() and not _networks_complete(kept)):
                _copy_run(work, kept)
                archived.append(run.name)
        elif (kept / 'policy.pt').exists():
            _copy_run(kept, work)
            restored.append(run.name)
    for line in shared:
        print(f'[archive] the same run archived by another preset: {line}', flush=True)
    if archived or restored:
        print(f'[archive] {len(archived)} finished runs archived in '
              f'{_shown(RESULTS / preset / "runs")}, {len(restored)} restored from it into '
              f'{_shown(RUNS / preset)}', flush=True)
    return archived, restored


def _networks_complete(folder: Path) -> bool:
    """Whether ``folder`` has a networks.pt with the target networks (one adaptation needs)."""
    from tmaml_planner.learning.few_shot import has_targets
    return (folder / 'networks.pt').exists() and has_targets(folder / 'networks.pt')


def adaptable_state(preset: str, run: Run) -> Path:
    """Return the file to adapt a finished run from: train_state.pt, else its networks.pt.

    The run folder's training state where it is still there; else the networks.pt kept of
    it (in the run folder where :func:`sync_archive` restored it, else in the archive), which
    adapts to the same result (``few_shot.load_trained``), so a fresh checkout redoes the
    K-shot report. Neither: the missing train_state.pt (loading it names the problem).
    """
    state = run_dir(preset, run) / 'train_state.pt'
    if state.exists():
        return state
    for folder in (run_dir(preset, run), archive_dir(preset, run),
                   same_run_archive(preset, run)):
        if folder is not None and (folder / 'networks.pt').exists():
            return folder / 'networks.pt'
    return state


def _shown(path: Path) -> str:
    """Return a path as printed: relative to the checkout where it is inside it."""
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def finished_dir(preset: str, run: Run) -> Path:
    """Return the folder to read a run from: its run folder, else its finished archive.

    Else another preset's archive of the same run (:func:`same_run_archive`), where one is.
    """
    work = run_dir(preset, run)
    if (work / 'policy.pt').exists():
        return work
    if (archive_dir(preset, run) / 'policy.pt').exists():
        return archive_dir(preset, run)
    return same_run_archive(preset, run) or work


def _interrupt(signum: int, frame: Any) -> None:
    """Raise KeyboardInterrupt, as Python does for SIGINT (Ray re-raises it bare)."""
    raise KeyboardInterrupt


class RaySession:
    """The Ray the grid runs on, started (or joined) on first use, shut down by ``close``.

    ``address`` None: ``RAY_ADDRESS`` when set, else a new local Ray with ``num_cpus`` CPUs
    (None: the cores this process may run on); never another local Ray that happens to run
    here.
    """

    def __init__(self, address: str | None = None, num_cpus: int | None = None) -> None:
        """Remember where to run; nothing starts yet."""
        self.address = address or os.environ.get('RAY_ADDRESS') or 'local'
        self.num_cpus = num_cpus
        self.started = False
        self._sigterm: Any = None       # SIGTERM's handler before ray.init (close restores it)

    def remote(self, fn: Callable[..., Any], **options: Any) -> Any:
        """``fn`` as a Ray remote function with ``options`` (resources), Ray started first."""
        ray = self._init()
        return ray.remote(**options)(fn)

    def _init(self) -> Any:
        try:
            import ray
        except ImportError:
            raise SystemExit('the experiment runner needs Ray: pip install -r '
                             'requirements/experiments.txt (scripts/setup.sh does)') from None
        if self.started:
            return ray
        module = sys.modules[__name__]
        if __name__ != '__main__':
            # Imported (by a test, by another script) under a name the workers cannot
            # import: ship the task functions by value as for the __main__ script.
            ray.cloudpickle.register_pickle_by_value(module)
        # The workers import the same simulator and planner as this process.
        import intersection_sim
        import tmaml_planner
        paths = [str(Path(m.__file__).resolve().parents[1])
                 for m in (intersection_sim, tmaml_planner)]
        old = os.environ.get('PYTHONPATH')
        env_path = os.pathsep.join(paths + ([old] if old else []))
        kw: dict[str, Any] = {}
        if self.address == 'local':
            kw['num_cpus'] = self.num_cpus or len(os.sched_getaffinity(0))
            os.environ.setdefault('RAY_USAGE_STATS_ENABLED', '0')
        main_thread = threading.current_thread() is threading.main_thread()
        before = signal.getsignal(signal.SIGTERM) if main_thread else None
        ray.init(address=self.address, include_dashboard=False, log_to_driver=False,
                 logging_level=logging.WARNING,
                 runtime_env={'env_vars': {'PYTHONPATH': env_path}}, **kw)
        self.started = True
        if main_thread:
            # ray.init made SIGTERM a bare sys.exit; make it a Ctrl-C instead, so one
            # SIGTERM (the way to stop a grid started with nohup, which ignores SIGINT)
            # shuts this Ray down with its workers and says how to resume.
            signal.signal(signal.SIGTERM, _interrupt)
            self._sigterm = signal.SIG_DFL if before is None else before
        cpus = ray.cluster_resources().get('CPU', 0)
        where = 'local Ray' if self.address == 'local' else f'Ray cluster {self.address}'
        print(f'[ray] {where}: {cpus:g} CPUs', flush=True)
        return ray

    def wait_all(self, refs: list[Any]) -> Any:
        """Yield ``(index, result)`` as the tasks of ``refs`` finish; a failure re-raises."""
        import ray
        index = {ref: i for i, ref in enumerate(refs)}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield index[ref], ray.get(ref)

    def close(self) -> None:
        """Shut Ray down (this process's part of it; a local Ray goes entirely)."""
        if self.started:
            import ray
            ray.shutdown()
            self.started = False
        if self._sigterm is not None:
            signal.signal(signal.SIGTERM, self._sigterm)
            self._sigterm = None


@dataclass(frozen=True)
class TrainOutcome:
    """What one training run of a task did."""

    name: str
    wall_s: float
    rc: int
    resumed: bool = False
    skipped: bool = False
    torch_threads: int = 0
    node: str = ''
    members: int = 1            # runs trained together in one population


def train_one(run: Run, out: Path) -> TrainOutcome:
    """Train (or resume, or skip) one run in this process; its output goes to train.log."""
    import torch

    from tmaml_planner.cli import train
    if (out / 'policy.pt').exists():
        return TrainOutcome(run.name, 0.0, 0, skipped=True)
    argv = ['--algorithm', run.algorithm, '--seed', str(run.seed), '--out', str(out),
            '--no-progress', *run.train_flags()]
    out.mkdir(parents=True, exist_ok=True)
    resumed = (out / 'train_state.pt').exists()
    t0 = time.monotonic()
    with (out / 'train.log').open('a') as log, contextlib.redirect_stdout(log), \
            contextlib.redirect_stderr(log):
        try:
            rc = train.main(argv)
        except Exception:           # logged with the run; the other runs go on
            traceback.print_exc()
            rc = 1
    return TrainOutcome(run.name, time.monotonic() - t0, rc, resumed=resumed,
                        torch_threads=torch.get_num_threads(), node=socket.gethostname())


class _Tee:
    """Write to several text files at once (a population's log goes to each member's)."""

    def __init__(self, files: Sequence[Any]) -> None:
        self.files = files

    def write(self, text: str) -> int:
        for f in self.files:
            f.write(text)
        return len(text)

    def flush(self) -> None:
        for f in self.files:
            f.flush()


def train_population(runs: Sequence[Run], outs: Sequence[Path]) -> list[TrainOutcome]:
    """Train ``runs`` (the seeds of one configuration) as one population in this process.

    Each writes its own folder, as alone; the log goes to every member's train.log. Folders
    that a single trainer left at different points (some resumable, some not) are trained
    one by one instead, since a population resumes only members checkpointed together.
    """
    import torch

    from tmaml_planner.cli import train
    if all((o / 'policy.pt').exists() for o in outs):
        return [TrainOutcome(r.name, 0.0, 0, skipped=True) for r in runs]
    have = [(o / 'train_state.pt').exists() for o in outs]
    if any(have) and not all(have):
        return [train_one(r, o) for r, o in zip(runs, outs, strict=True)]
    first = runs[0]
    argv = ['--algorithm', first.algorithm, '--seeds', *[str(r.seed) for r in runs],
            '--outs', *map(str, outs), '--no-progress', *first.train_flags()]
    for o in outs:
        o.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with contextlib.ExitStack() as stack:
        logs = [stack.enter_context((o / 'train.log').open('a')) for o in outs]
        tee = _Tee(logs)
        with contextlib.redirect_stdout(tee), contextlib.redirect_stderr(tee):  # type: ignore[type-var]
            try:
                rc = train.main(argv)
            except Exception:
                traceback.print_exc()
                rc = 1
    wall = time.monotonic() - t0
    return [TrainOutcome(r.name, wall, rc, resumed=all(have),
                         torch_threads=torch.get_num_threads(), node=socket.gethostname(),
                         members=len(runs)) for r in runs]


def task_cpus(runs: Sequence[Run]) -> int:
    """Return the CPUs a training task of ``runs`` asks for: their torch threads."""
    return max(int(dict(r.overrides).get('torch_threads', TRAIN_TASK_CPUS)) for r in runs)


def _check_checkout(root: str) -> None:
    """Fail a task on a node that does not see the checkout (no shared filesystem)."""
    if not (Path(root) / 'scripts' / 'experiments.py').is_file():
        raise RuntimeError(f'node {socket.gethostname()} does not see the checkout {root}: '
                           f'the runner needs it on a filesystem shared by every node at '
                           f'the same path')


def train_task(runs: Sequence[tuple[Run, str]], root: str) -> list[TrainOutcome]:
    """Run the body of one Ray training task.

    One run, or the seeds of one configuration as one population (:func:`plan_tasks`).
    ``root`` is the checkout the folders belong to: a node that does not see it (no shared
    filesystem) fails here instead of writing the results elsewhere.
    """
    import torch
    _check_checkout(root)
    # As many threads as the task's CPUs (the trainer sets its config's, the same number).
    torch.set_num_threads(task_cpus([run for run, _ in runs]))
    if len(runs) > 1:
        return train_population([r for r, _ in runs], [Path(o) for _, o in runs])
    return [train_one(run, Path(out)) for run, out in runs]


def _sb3_peer() -> Any:
    """Import ``scripts/sb3_peer.py`` (registered, so that its dataclasses resolve)."""
    import importlib.util
    if 'sb3_peer' not in sys.modules:
        spec = importlib.util.spec_from_file_location('sb3_peer', ROOT / 'scripts' / 'sb3_peer.py')
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules['sb3_peer'] = module
        spec.loader.exec_module(module)
    return sys.modules['sb3_peer']


def peer_done(peer: PeerRun) -> bool:
    """Return whether the peer's policy is kept in :data:`PEERS` (the archive in git)."""
    return (PEERS / peer.name / 'policy.pt').exists()


def peer_task(peer: PeerRun, root: str) -> list[TrainOutcome]:
    """Run the body of one Ray task: train (or resume) an SB3 peer, then keep its policy.

    The run goes to :data:`SB3_RUNS` (``sb3_peer.py train``'s folder and checkpoints, its
    output appended to train.log there); its policy is then copied to :data:`PEERS`, where
    the reports find it. A failure, a refused checkpoint included, is logged with the run.
    """
    import torch
    _check_checkout(root)
    torch.set_num_threads(TRAIN_TASK_CPUS)
    sb3 = _sb3_peer()
    out = SB3_RUNS / peer.name
    out.mkdir(parents=True, exist_ok=True)
    resumed = (out / sb3.RESUME).exists()
    t0 = time.monotonic()
    with (out / 'train.log').open('a') as log, contextlib.redirect_stdout(log), \
            contextlib.redirect_stderr(log):
        try:
            policy = sb3.train(sb3.Train(algo=peer.algo, seed=peer.seed, episodes=peer.episodes,
                                         k=peer.k, learning_starts=peer.learning_starts,
                                         out=out, torch_threads=TRAIN_TASK_CPUS))
            print(f'kept {sb3.keep_policy(policy, PEERS)}', flush=True)
            rc = 0
        except (Exception, SystemExit):      # logged with the run; the other runs go on
            traceback.print_exc()
            rc = 1
    return [TrainOutcome(peer.name, time.monotonic() - t0, rc, resumed=resumed,
                         torch_threads=torch.get_num_threads(), node=socket.gethostname())]


def plan_tasks(runs: Sequence[Run],
               population: bool | Callable[[Run], bool] = True,
               max_members: int | None = None) -> list[list[Run]]:
    """Group the runs into Ray tasks, in the grid's order.

    A run for which ``population`` holds (True: every run; a predicate such as
    :meth:`Preset.trains_population`: those it accepts) trains in one task with the other
    seeds of its configuration (group, label, algorithm, overrides), the population
    trainer's; any other run has a task of its own. ``max_members`` splits a configuration's
    seeds into populations of at most that many, in seed order (1: every run alone): fewer
    member-updates a second in all, but each run finishes sooner, on more cores.
    """
    if max_members is not None and max_members < 1:
        raise ValueError(f'max_members must be at least 1, not {max_members}')
    groups: dict[Any, list[Run]] = {}     # a configuration's key, or a lone run
    for run in runs:
        together = population(run) if callable(population) else population
        key = (run.group, run.label, run.algorithm, run.overrides) if together else run
        groups.setdefault(key, []).append(run)
    size = max_members or max(map(len, groups.values()), default=1)
    return [group[i:i + size] for group in groups.values() for i in range(0, len(group), size)]


def train_grid(runs: Sequence[Run], root: Path, session: RaySession,
               population: bool | Callable[[Run], bool] = True,
               finished: Callable[[list[Run]], Any] | None = None,
               peers: Sequence[PeerRun] = (),
               max_members: int | None = None) -> list[TrainOutcome]:
    """Train every run not finished yet under ``root``, as Ray tasks; report as they end.

    Finished runs (a ``policy.pt``) are skipped here without starting Ray; the others start
    or resume in a task (:func:`plan_tasks`: with ``population`` the unfinished seeds of a
    configuration together, in populations of at most ``max_members``; :func:`task_cpus`:
    1 CPU by default). ``peers`` (SB3 runs)
    follow, one 1-CPU task each (:func:`peer_task`), skipped once kept. Raises SystemExit
    naming the failed runs once every task has ended. ``finished`` is called with the runs
    of each task of ``runs`` that ends without a failure, as it ends (the runner archives
    them; a peer task keeps its own policy).
    """
    by_name = {run.name: run for run in runs}
    outcomes = []
    todo = []
    for run in runs:
        if (root / run.name / 'policy.pt').exists():
            print(f'[train] {run.name}: skipped (done)', flush=True)
            outcomes.append(TrainOutcome(run.name, 0.0, 0, skipped=True))
        else:
            todo.append(run)
    peers_todo = []
    for peer in peers:
        if peer_done(peer):
            print(f'[train] sb3 {peer.name}: skipped (kept in {PEERS / peer.name})', flush=True)
            outcomes.append(TrainOutcome(peer.name, 0.0, 0, skipped=True))
        else:
            peers_todo.append(peer)
    failed = []
    if todo or peers_todo:
        # A fresh worker process per task: nothing of one run's torch state reaches the next.
        task = session.remote(train_task, num_cpus=TRAIN_TASK_CPUS, max_calls=1)
        refs = [task.options(num_cpus=task_cpus(group)).remote(
                    [(r, str(root / r.name)) for r in group], str(ROOT))
                for group in plan_tasks(todo, population, max_members)]
        if peers_todo:
            ptask = session.remote(peer_task, num_cpus=TRAIN_TASK_CPUS, max_calls=1)
            refs += [ptask.remote(peer, str(ROOT)) for peer in peers_todo]
        for _, results in session.wait_all(refs):
            for o in results:
                state = 'skipped (done)' if o.skipped else (
                    f'{o.wall_s:.0f} s' + (', resumed' if o.resumed else '')
                    + (f', in a population of {o.members}' if o.members > 1 else ''))
                print(f'[train] {o.name}: {state}' + (f' FAILED rc={o.rc}' if o.rc else ''),
                      flush=True)
                outcomes.append(o)
                if o.rc:
                    failed.append(o.name)
            if finished is not None and results and results[0].name in by_name:
                try:
                    finished([by_name[o.name] for o in results if not o.rc])
                except OSError as e:    # the runs are in their folders; the grid goes on
                    print(f'[train] could not archive {[o.name for o in results]}: {e}; '
                          f'the same command (or report) archives them later', flush=True)
    if failed:
        raise SystemExit(f'training failed: {", ".join(failed)}; see train.log in '
                         f'{root}/<run>')
    return outcomes


def cmd_train(preset_name: str, session: RaySession,
              labels: Sequence[str] | None = None,
              seeds: Sequence[int] | None = None,
              max_members: int | None = None) -> None:
    """Train every run of the preset (or those with ``labels`` and ``seeds``) as Ray tasks.

    ``max_members``: populations of at most that many seeds (:func:`plan_tasks`).
    """
    preset = make_preset(preset_name)
    runs, peers = preset.runs, list(preset.peers)
    if labels:
        known = sorted({r.label for r in runs} | {p.label for p in peers})
        bad = [label for label in labels if label not in known]
        if bad:
            raise SystemExit(f'unknown labels {bad}; the preset has {known}')
        runs = [r for r in runs if r.label in labels]
        peers = [p for p in peers if p.label in labels]
    if seeds:
        runs = [r for r in runs if r.seed in seeds]
        peers = [p for p in peers if p.seed in seeds]
    sync_archive(preset_name, runs)     # archived runs are done here too
    t0 = time.monotonic()
    train_grid(runs, RUNS / preset_name, session, population=preset.trains_population,
               finished=lambda done: sync_archive(preset_name, done), peers=peers,
               max_members=max_members)
    print(f'[train] all runs done in {time.monotonic() - t0:.0f} s', flush=True)


def run_status(preset_name: str) -> list[dict[str, Any]]:
    """Per run of the preset, in grid order: how far it trained and its last test.

    Read from the run folders only, or a run's archive where only that has it finished
    (:func:`finished_dir`; no Ray, nothing loaded, nothing written): ``trained`` (its
    policy.pt is written), ``episodes`` (training episodes logged in progress.csv; an
    interrupted run resumes from its last checkpoint at or below this), and the last
    deterministic test of tests.csv (its episode, pass and collision rates), None where
    there is none yet.
    """
    preset = make_preset(preset_name)
    rows = []
    for run in preset.runs:
        d = finished_dir(preset_name, run)
        episodes, test = 0, None
        if (d / 'progress.csv').exists():
            with (d / 'progress.csv').open() as f:
                episodes = sum(1 for _ in csv.DictReader(f))
        if (d / 'tests.csv').exists():
            with (d / 'tests.csv').open() as f:
                tests = list(csv.DictReader(f))
            if tests:
                test = {'episode': int(tests[-1]['episode']),
                        'pass_rate': float(tests[-1]['pass_rate']),
                        'collision_rate': float(tests[-1]['collision_rate'])}
        rows.append({'run': run.name, 'label': run.label, 'seed': run.seed,
                     'trained': (d / 'policy.pt').exists(), 'episodes': episodes,
                     'budget': preset.episodes, 'last_test': test})
    for peer in preset.peers:   # SB3: episodes to its last checkpoint; no test curve
        resume = SB3_RUNS / peer.name / 'resume.json'
        done = peer_done(peer)
        episodes = peer.episodes if done else (
            int(json.loads(resume.read_text()).get('episodes', 0)) if resume.exists() else 0)
        rows.append({'run': peer.name, 'label': peer.label, 'seed': peer.seed,
                     'trained': done, 'episodes': episodes, 'budget': peer.episodes,
                     'last_test': None})
    return rows


def cmd_status(preset_name: str) -> None:
    """Print :func:`run_status` as one line per label, its seeds side by side."""
    rows = run_status(preset_name)
    print(f'| label | seeds trained | episodes per seed (of {rows[0]["budget"]}) | '
          'last test: episode, pass % / collisions % per seed |')
    print('|---|---|---|---|')
    for label in dict.fromkeys(r['label'] for r in rows):
        mine = [r for r in rows if r['label'] == label]
        tests = ', '.join('-' if r['last_test'] is None else
                          f'{r["last_test"]["episode"]}: {100 * r["last_test"]["pass_rate"]:.0f}'
                          f' / {100 * r["last_test"]["collision_rate"]:.0f}' for r in mine)
        print(f'| {label} | {sum(r["trained"] for r in mine)} of {len(mine)} | '
              f'{" / ".join(str(r["episodes"]) for r in mine)} | {tests} |')
    done = sum(r['trained'] for r in rows)
    print(f'\n{done} of {len(rows)} runs trained; `experiments.py train --preset '
          f'{preset_name}` trains the rest and resumes the interrupted ones.')


def read_tests(path: Path) -> dict[str, np.ndarray]:
    """Columns of a run's tests.csv as float arrays."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def mean_ci(x: list[float]) -> tuple[float, float, float]:
    """Mean and 95 % t-interval across seeds."""
    a = np.asarray(x, dtype=np.float64)
    m = float(a.mean())
    if len(a) < 2:
        return m, m, m
    h = T975.get(len(a) - 1, 1.96) * float(a.std(ddof=1)) / math.sqrt(len(a))
    return m, m - h, m + h


def gated_comparison_evals(preset_name: str, trained: Sequence[Run], session: RaySession
                           ) -> dict[tuple[str, str], tuple[list[dict[str, Any]], ...]]:
    """Per gated comparison (before, after), both rows' gated summaries on the 1000 bank.

    Both rows are behind the same gate: the one the ``after`` row trained behind
    (:func:`branch_gate`). Only comparisons with both rows trained are evaluated, all in one
    batch. Behind a run's own gate these are the jobs (and cache files) of
    :func:`learning_targets` on that bank.
    """
    name = TEST_BANKS[0]
    plans, jobs = [], []
    for before, after, gated in learning_comparisons():
        sides = [[r for r in trained if r.label == label] for label in (before, after)]
        if not gated or not all(sides):
            continue
        gate = branch_gate(after)
        plans.append(((before, after), len(sides[0]), len(sides[0]) + len(sides[1])))
        jobs += [EvalJob(r.label, str(run_dir(preset_name, r) / 'policy.pt'),
                         tuple(BANKS[name].seeds()),
                         gated_cache(run_dir(preset_name, r), name, gate), gated=True,
                         gate=gate)
                 for side in sides for r in side]
    got = evaluate_jobs(jobs, session) if jobs else []
    out: dict[tuple[str, str], tuple[list[dict[str, Any]], ...]] = {}
    start = 0
    for pair, split, size in plans:
        out[pair] = (got[start:start + split], got[start + split:start + size])
        start += size
    return out


def committed_seeds(results: dict[str, Any], preset: Preset) -> dict[str, int]:
    """Per label of ``preset``'s runs, the seeds a written results.json reported.

    Read from its bank table (a row's ``seeds``), the most a label has on any bank; labels
    the table lacks (rows added to the preset since) are not in the answer.
    """
    labels = {r.label for r in preset.runs}
    seeds: dict[str, int] = {}
    table = results.get('table')
    for row in table if isinstance(table, list) else []:
        if isinstance(row, dict) and row.get('policy') in labels:
            seeds[row['policy']] = max(seeds.get(row['policy'], 0), int(row['seeds']))
    return seeds


def check_not_fewer(preset_name: str, preset: Preset, missing: Sequence[str]) -> None:
    """Refuse a partial report that would replace results holding more seeds of a label.

    Run folders do not outlive a work session on some machines, and a label's archive may
    hold fewer runs than its committed results were made from (runs lost before the archive
    kept them): reporting then would overwrite a 5-seed row with a 1-seed one. Raises
    SystemExit naming each such label and the fix.
    """
    written = RESULTS / preset_name / 'results.json'
    if not written.exists():
        return
    before = committed_seeds(json.loads(written.read_text()), preset)
    now: dict[str, int] = {}
    for run in preset.runs:
        if run.name not in missing:
            now[run.label] = now.get(run.label, 0) + 1
    fewer = [f'{label}: {n} seeds there, {now.get(label, 0)} trained now'
             for label, n in before.items() if now.get(label, 0) < n]
    if fewer:
        raise SystemExit(f'report --partial would replace {_shown(written)} with fewer seeds '
                         f'of {len(fewer)} labels ({"; ".join(fewer)}); train them first '
                         f'(`experiments.py train --preset {preset_name}`), or add '
                         f'--allow-fewer to replace those results anyway')


def cmd_report(preset_name: str, session: RaySession,
               partial: bool = False, allow_fewer: bool = False) -> dict[str, Any]:
    """Evaluate every run and the rule-based baseline; write the table, figures, JSON.

    With ``partial``, runs not trained yet are left out (and counted in the output)
    instead of stopping the report; unless ``allow_fewer``, it refuses to start where the
    written results.json has more seeds of a label than are trained now
    (:func:`check_not_fewer`).
    """
    import matplotlib
    matplotlib.use('Agg')
    preset = make_preset(preset_name)
    out = RESULTS / preset_name
    out.mkdir(parents=True, exist_ok=True)
    sync_archive(preset_name, preset.runs)
    t0 = time.monotonic()
    banks = {n: bank(FINAL_BANK_100_SEED if n == 100 else FINAL_BANK_1000_SEED, n)
             for n in preset.bank_sizes}
    evals: dict[str, dict[int, list[dict[str, Any]]]] = {}
    curves: dict[str, list[dict[str, np.ndarray]]] = {}
    missing = [r.name for r in preset.runs
               if not (run_dir(preset_name, r) / 'policy.pt').exists()]
    if missing and not partial:
        raise SystemExit(f'{missing[0]} is not trained; run `experiments.py train '
                         f'--preset {preset_name}` first (or report with --partial)')
    if len(missing) == len(preset.runs):
        raise SystemExit(f'no run of --preset {preset_name} is trained, so there is nothing to '
                         f'report: {_shown(out)} is left as it is (run `experiments.py train '
                         f'--preset {preset_name}` first)')
    if missing and not allow_fewer:
        check_not_fewer(preset_name, preset, missing)
    jobs: list[EvalJob] = []
    for run in preset.runs:
        d = run_dir(preset_name, run)
        if run.name in missing:
            print(f'[report] {run.name} is not trained: left out', flush=True)
            continue
        curves.setdefault(run.label, []).append(read_tests(d / 'tests.csv'))
        jobs += [EvalJob(run.label, str(d / 'policy.pt'), tuple(seeds), d / f'eval_{n}.json')
                 for n, seeds in banks.items()]
    # Both rules in every table: Autoware's margins and the parameters tuned on the
    # validation bank (scripts/tune_rule.py).
    jobs += [EvalJob(label, spec, tuple(seeds), RUNS / preset_name / f'{spec}_{n}.json')
             for label, spec in RULES for n, seeds in banks.items()]
    jobs += [EvalJob(kept.label, str(kept.policy), tuple(seeds),
                     RUNS / preset_name / 'sb3' / kept.policy.parent.name / f'eval_{n}.json')
             for kept in peer_runs(preset_name, preset.episodes)
             for n, seeds in banks.items()]
    # In the grid's order: per label and bank, the seeds' summaries as before.
    for job, s in zip(jobs, evaluate_jobs(jobs, session), strict=True):
        evals.setdefault(job.label, {}).setdefault(len(job.seeds), []).append(s)
    print(f'[report] evaluations done in {time.monotonic() - t0:.0f} s', flush=True)
    table = build_table(evals, preset)
    learning = learning_stats(curves)
    trained = [r for r in preset.runs if r.name not in missing]
    results = {'preset': preset_name, 'episodes': preset.episodes, 'table': table,
               'runs_trained': len(preset.runs) - len(missing), 'runs_missing': missing,
               'labels_missing': {label: sum(r.label == label and r.name in missing
                                             for r in preset.runs)
                                  for label in dict.fromkeys(r.label for r in preset.runs
                                                             if r.name in missing)},
               'learning': learning, 'figures': [],      # drawn last, below
               'early_tests': list(EARLY_TESTS),
               'report_wall_time_s': round(time.monotonic() - t0, 1)}
    if preset_name == 'learning' and trained:
        results['ablation'] = learning_deltas(
            evals, max(preset.bank_sizes), gated_comparison_evals(preset_name, trained, session))
        results['targets'] = learning_targets(RUNS / preset_name, trained, session,
                                              peers=peer_runs(preset_name, preset.episodes))
    if preset_name in ('full', 'cleanrl'):
        results['claims'] = protocol_claims(table, learning)
    base = RESULTS / RATIO_BASE / 'results.json'
    if preset_name == 'cleanrl' and base.exists():
        results['ratio_base'] = RATIO_BASE
        results['ratio'] = ratio_comparison(table, learning, json.loads(base.read_text()))
    if preset_name.startswith('meta'):
        few = few_shot_report(preset_name, preset, session, trained, out)
        results['few_shot'] = few
        results['claims'] = meta_claims(few, learning)
    # The figures are drawn when everything else is done, so that a report stopped on the
    # way (the K-shot part, the targets) leaves the committed ones as they are. Their time
    # counts in report_wall_time_s, as when they were drawn before it was taken.
    t_figures = time.monotonic()
    figures = make_figures(curves, out, preset_name)
    replayed = next((r for r in trained if r.label == 'T-MAML-DDPG'),
                    next((r for r in trained if r.label == 'T-DDPG'), None))
    if replayed is not None:
        figures += make_replays(str(run_dir(preset_name, replayed) / 'policy.pt'),
                                banks[min(banks)], out)
    results['figures'] = figures + results.get('few_shot', {}).get('figures', [])
    results['report_wall_time_s'] = round(results['report_wall_time_s']
                                          + time.monotonic() - t_figures, 1)
    remove_stale_figures(out, results['figures'])
    (out / 'results.json').write_text(json.dumps(results, indent=2) + '\n')
    (out / 'results.md').write_text(markdown(results))
    print(markdown(results))
    print(out / 'results.json')
    update_readme(preset_name, results)
    return results


class KeptPeer(NamedTuple):
    """An SB3 run kept in :data:`PEERS`: its row label, seed and ``policy.pt``."""

    label: str
    seed: int
    policy: Path


def peer_runs(preset_name: str, episodes: int) -> list[KeptPeer]:
    """Return the SB3 runs kept in :data:`PEERS`, for a report.

    For the :data:`PEER_PRESETS` only, and only runs of the preset's episode budget (their
    checkpoint's metadata, which also gives the seed), in (algorithm, k, seed) order; the
    label is the algorithm and k, e.g. ``SB3 TD3, k = 4``, so each algorithm's seeds make
    one row.
    """
    if preset_name not in PEER_PRESETS:
        return []
    from tmaml_planner.policies import ActorPolicy
    found = []
    for policy in PEERS.glob('*/policy.pt'):
        meta = ActorPolicy(policy).metadata
        if meta.get('peer') != 'stable-baselines3' or meta.get('episodes') != episodes:
            continue
        algo, k, seed = str(meta['name']).removeprefix('sb3_'), int(meta['k']), int(meta['seed'])
        found.append(((algo, k, seed), KeptPeer(peer_label(algo, k), seed, policy)))
    return [kept for _, kept in sorted(found)]


def remove_stale_figures(out: Path, figures: Sequence[str]) -> list[str]:
    """Remove the PNGs in ``out`` that are not ``figures``; return their names.

    A report's folder shows that report only: a figure an earlier report made from runs
    that are not in this one (not trained here, or a row no longer plotted) would otherwise
    be left next to results it does not belong to.
    """
    stale = sorted(p.name for p in out.glob('*.png') if p.name not in set(figures))
    for name in stale:
        (out / name).unlink()
        print(f'[report] removed {name}: not made by this report', flush=True)
    return stale


@dataclass(frozen=True)
class EvalJob:
    """One evaluation: ``policy`` (a policy.pt path or a rule) on a bank of seeds.

    ``traffic``: the name of a bank in ``tmaml_planner.evaluation.BANKS`` whose traffic the
    seeds are driven in (a stress bank's); None: the default traffic. ``gated``: every
    action through the safety gate, with its default parameters (as planner_node runs it)
    changed by ``gate`` (``GateConfig`` field, value pairs: a run's :attr:`Run.gate`).
    """

    label: str
    policy: str
    seeds: tuple[int, ...]
    cache: Path
    traffic: str | None = None
    gated: bool = False
    gate: tuple[tuple[str, Any], ...] = ()


def cache_key(job: EvalJob, code: str) -> dict[str, Any]:
    """Return what a cached result is valid for: policy, bank, traffic, gate, code.

    A checkpoint by its SHA-256; a rule by its name and, for the tuned rule, its parameter
    file's SHA-256 (:func:`~tmaml_planner.policies.policy_digest`), so a re-tuned rule is
    evaluated again.
    """
    from tmaml_planner.policies import policy_digest
    digest = policy_digest(job.policy)
    key: dict[str, Any] = {'policy': digest if job.policy.endswith('.pt') else job.policy,
                           'seeds': [job.seeds[0], len(job.seeds)], 'code': code}
    if digest and not job.policy.endswith('.pt'):
        key['rule_file'] = digest
    if job.traffic is not None:
        key['traffic'] = BANKS[job.traffic].changes()
    if job.gated:
        key['gated'] = True
        if job.gate:
            key['gate'] = dict(job.gate)
    return key


def gated_cache(folder: Path, bank_name: str, gate: tuple[tuple[str, Any], ...]) -> Path:
    """Cache file of a gated evaluation on a bank, behind the gate with ``gate``'s changes."""
    extra = ''.join(f'-{key}{_name_value(value)}'.replace('.', '_') for key, value in gate)
    return folder / f'eval_{bank_name}_gated{extra}.json'


def gate_margins(gate: tuple[tuple[str, Any], ...]) -> str:
    """Return a gate's margins, before / after (``1 s / 0.5 s`` for the defaults)."""
    from tmaml_planner.safety_gate import GateConfig
    g = replace(GateConfig(), **dict(gate))
    return f'{g.margin_before:g} s / {g.margin_after:g} s'


def gate_text(gate: tuple[tuple[str, Any], ...]) -> str:
    """How a table names a gate: 'on', or with its margins when they are not the defaults."""
    return f'on, {gate_margins(gate)}' if gate else 'on'


def eval_task(label: str, policy: str, seeds: Sequence[int], traffic: str | None = None,
              gated: bool = False, gate: tuple[tuple[str, Any], ...] = ()) -> dict[str, Any]:
    """Body of one Ray evaluation task: the summary of ``policy`` on ``seeds``."""
    import torch

    from tmaml_planner.safety_gate import GateConfig, SafetyGate
    torch.set_num_threads(EVAL_TASK_CPUS)
    config = None if traffic is None else BANKS[traffic].config()
    s = summary(label, evaluate(policy, list(seeds), config=config,
                                gate=SafetyGate(replace(GateConfig(), **dict(gate)))
                                if gated else None))
    return dict(s, torch_threads=torch.get_num_threads())


@dataclass(frozen=True)
class CachedTask:
    """One Ray task whose result is kept in a JSON file under a key (:func:`run_cached`).

    Attributes:
        cache: the JSON file, next to the run it belongs to.
        key: what the result depends on (the inputs' SHA-256, the code's fingerprint, the
            protocol); a stored result under another key is computed again.
        args: the task function's arguments.
        done: what the log line says when the task has finished.
    """

    cache: Path
    key: dict[str, Any]
    args: tuple[Any, ...]
    done: str


def run_cached(session: RaySession, fn: Callable[..., Any], tasks: Sequence[CachedTask],
               field: str = 'rows', log: str = '[report]') -> list[Any]:
    """Results of ``fn(*task.args)`` for ``tasks``, in order: stored ones read, the rest on Ray.

    Each result is written to its task's cache (``{"key": ..., field: result}``) as soon as
    the task ends, so an interrupted run keeps what it finished. Ray starts only when some
    result is not stored; every task asks for :data:`EVAL_TASK_CPUS` CPUs.
    """
    out: list[Any] = [None] * len(tasks)
    todo = []
    for i, t in enumerate(tasks):
        if t.cache.exists():
            stored = json.loads(t.cache.read_text())
            if stored.get('key') == t.key:
                out[i] = stored[field]
                continue
        todo.append(i)
    if todo:
        remote = session.remote(fn, num_cpus=EVAL_TASK_CPUS)
        refs = [remote.remote(*tasks[i].args) for i in todo]
        for j, result in session.wait_all(refs):
            t = tasks[todo[j]]
            t.cache.parent.mkdir(parents=True, exist_ok=True)
            t.cache.write_text(json.dumps({'key': t.key, field: result}) + '\n')
            out[todo[j]] = result
            print(f'{log} {t.done}', flush=True)
    return out


def eval_summary_task(label: str, policy: str, seeds: Sequence[int],
                      traffic: str | None = None, gated: bool = False,
                      gate: tuple[tuple[str, Any], ...] = ()) -> dict[str, Any]:
    """:func:`eval_task` without its ``torch_threads`` check: the summary a cache keeps."""
    s = eval_task(label, policy, seeds, traffic, gated, gate)
    s.pop('torch_threads', None)
    return s


def evaluate_jobs(jobs: Sequence[EvalJob], session: RaySession) -> list[dict[str, Any]]:
    """Summaries of ``jobs``, in order: cached ones read here, the others as Ray tasks.

    Each result is cached (next to the run, keyed by :func:`cache_key`) as soon as its task
    ends, so that an interrupted report keeps what it finished. Ray starts only when some
    evaluation is not cached.
    """
    code = source_fingerprint()
    tasks = [CachedTask(job.cache, cache_key(job, code),
                        (job.label, job.policy, job.seeds, job.traffic, job.gated, job.gate),
                        f'evaluated {job.label} on {len(job.seeds)} scenarios '
                        f'({job.cache.parent.name}/{job.cache.name})') for job in jobs]
    got = run_cached(session, eval_summary_task, tasks, field='summary')
    return [dict(s, policy=job.label) for job, s in zip(jobs, got, strict=True)]


def build_table(evals: dict[str, dict[int, list[dict[str, Any]]]],
                preset: Preset) -> list[dict[str, Any]]:
    """Tab. 1 rows: mean over seeds with t-intervals, and pooled Wilson intervals."""
    rows = []
    for label, by_bank in evals.items():
        for n, summaries in sorted(by_bank.items()):
            row: dict[str, Any] = {'policy': label, 'bank': n, 'seeds': len(summaries)}
            for key in ('pass_rate', 'collision_rate', 'timeout_rate'):
                row[key] = mean_ci([s[key] for s in summaries])
                hits = sum(round(s[key] * s['scenarios']) for s in summaries)
                row[key + '_pooled_wilson'] = wilson_interval(hits, n * len(summaries))
            collisions = sum(round(s['collision_rate'] * s['scenarios']) for s in summaries)
            row['collision_rate_upper95_pooled'] = binomial_upper_bound(
                collisions, n * len(summaries))
            for key in ('mean_time_to_pass_s', 'mean_episode_time_s', 'mean_min_ttc_s',
                        'mean_max_abs_jerk'):
                vals = [s[key] for s in summaries if s.get(key) is not None]
                row[key] = mean_ci(vals) if vals else None
            rows.append(row)
    return rows


def diff_ci(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    """Return ``mean(b) - mean(a)`` with a 95 % Welch t-interval (independent seeds).

    The Welch-Satterthwaite degrees of freedom are rounded down (a wider interval). With
    one value on a side there is no interval: the bounds are the difference itself.
    """
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    d = float(y.mean() - x.mean())
    if len(x) < 2 or len(y) < 2:
        return d, d, d
    return _welch(d, x.var(ddof=1) / len(x), len(x), y.var(ddof=1) / len(y), len(y))


def summary_diff(a: Sequence[float], na: int, b: Sequence[float], nb: int
                 ) -> tuple[float, float, float]:
    """Return :func:`diff_ci` of two samples known only by (mean, lo, hi) of :func:`mean_ci`.

    A t-interval over n seeds is mean +/- t(n - 1) sd / sqrt(n), so each side's squared
    standard error is ((hi - mean) / t(n - 1))^2: the Welch interval of the raw seeds,
    whose values a committed summary no longer holds.
    """
    d = float(b[0] - a[0])
    if na < 2 or nb < 2:
        return d, d, d
    return _welch(d, ((a[2] - a[0]) / T975.get(na - 1, 1.96)) ** 2, na,
                  ((b[2] - b[0]) / T975.get(nb - 1, 1.96)) ** 2, nb)


def _welch(d: float, vx: float, nx: int, vy: float, ny: int) -> tuple[float, float, float]:
    """Return ``d`` with its Welch interval from each side's squared standard error and size."""
    se = math.sqrt(vx + vy)
    if se == 0.0:
        return d, d, d
    df = (vx + vy) ** 2 / (vx ** 2 / (nx - 1) + vy ** 2 / (ny - 1))
    t = T975.get(max(1, math.floor(df)), 1.96)
    return d, d - t * se, d + t * se


# Issue 9, item 5: what the update ratio changes. The ``cleanrl`` report sets its rows
# against the ``full`` preset's (0.25 updates per step) committed results of the same label.
RATIO_BASE = 'full'
RATIO_KEYS = ('pass_rate', 'collision_rate', 'timeout_rate', 'mean_time_to_pass_s')
# Not the training wall time: a population member's is its whole population's.
RATIO_LEARNING_KEYS = ('early_test_return', 'final_test_return', 'env_steps')


def ratio_comparison(table: Sequence[dict[str, Any]], learning: dict[str, Any],
                     base: dict[str, Any]) -> list[dict[str, Any]]:
    """Per label of both reports, this report minus ``base`` (results.json of another preset).

    On the largest bank both have: the seed mean of each side and their difference with a
    Welch interval (:func:`summary_diff`), for :data:`RATIO_KEYS` and the learning curves'
    :data:`RATIO_LEARNING_KEYS`. Labels only one report has are left out.
    """
    bank_n = max((r['bank'] for r in base['table']), default=None)
    theirs = {r['policy']: r for r in base['table'] if r['bank'] == bank_n}
    rows = []
    for r in table:
        other = theirs.get(r['policy'])
        if r['bank'] != bank_n or other is None or r['policy'] not in learning:
            continue
        row: dict[str, Any] = {'policy': r['policy'], 'bank': bank_n,
                               'seeds': [other['seeds'], r['seeds']]}
        pairs = [(k, other.get(k), r.get(k), other['seeds'], r['seeds']) for k in RATIO_KEYS]
        mine, old = learning[r['policy']], base['learning'].get(r['policy'], {})
        pairs += [(k, old.get(k), mine.get(k), len(old.get('convergence_test_index', ())),
                   len(mine['convergence_test_index'])) for k in RATIO_LEARNING_KEYS]
        for key, x, y, nx, ny in pairs:
            row[key] = None if x is None or y is None else {
                'base': x[0], 'this': y[0], 'delta': summary_diff(x, nx, y, ny)}
        rows.append(row)
    return rows


def ratio_markdown(rows: Sequence[dict[str, Any]], base: str) -> list[str]:
    """Render :func:`ratio_comparison` as a Markdown table."""
    if not rows:
        return []
    lines = [f'What the update ratio changes: this preset minus `{base}` (0.25 updates per '
             f'step), seed means, Welch 95 % intervals, {rows[0]["bank"]} bank and test curve:',
             '', '| model | seeds | pass % | collision % | timeout % | time to pass (s) | '
             'early test return | final test return | environment steps |',
             '|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        cells = []
        for key in (*RATIO_KEYS, *RATIO_LEARNING_KEYS):
            v, pct = r.get(key), key.endswith('_rate')
            if v is None:
                cells.append('-')
                continue
            f = 100.0 if pct else 1.0
            d = v['delta']
            cells.append(f'{f * v["base"]:.1f} to {f * v["this"]:.1f}: '
                         f'{f * d[0]:+.1f} [{f * d[1]:+.1f}, {f * d[2]:+.1f}]')
        lines.append(f'| {r["policy"]} | {r["seeds"][0]} / {r["seeds"][1]} | '
                     + ' | '.join(cells) + ' |')
    return lines

# Issue 10, items 3, 5 and 6: what the learning grid's report measures, fixed before any of
# its runs was trained. The best learned policy is the run closest to the ungated target on
# the validation bank (selection_key); the test and stress banks only measure it.
TARGET_PASS = 0.99          # ungated: pass rate at least this ...
TARGET_COLLISIONS = 0.005   # ... at a collision rate at most this, passing faster than the rule
TARGET_TIME_CUT = 0.10      # gated: 0 collisions, mean episode time 10 % below the tuned rule's
DELTA_KEYS = ('pass_rate', 'collision_rate', 'mean_time_to_pass_s', 'mean_episode_time_s')


def selection_key(s: dict[str, Any]) -> tuple[float, float, float]:
    """Order runs by how near their validation summary ``s`` is to the ungated target.

    First the collision rate above 0.5 %, then the pass rate below 99 %, then the mean time
    to pass: among runs that meet both rates the fastest comes first.
    """
    time = s.get('mean_time_to_pass_s')
    return (max(0.0, s['collision_rate'] - TARGET_COLLISIONS),
            max(0.0, TARGET_PASS - s['pass_rate']),
            math.inf if time is None else float(time))


def gated_selection_key(s: dict[str, Any]) -> tuple[float, float]:
    """Order runs by how near their gated validation summary ``s`` is to the gated target.

    First the collision rate (the target is 0), then the mean episode time (timeouts at
    the limit).
    """
    time = s.get('mean_episode_time_s')
    return (s['collision_rate'], math.inf if time is None else float(time))


def learning_comparisons() -> list[tuple[str, str, bool]]:
    """(before, after, gated) label triples whose difference is what one change buys.

    Each stacked row against the row before it (what its change added) and, from the
    second on, against the baseline (what the stack so far bought); each change alone
    against the baseline; each branch against the stacked row it starts from (behind the
    gate where ``gated``); the whole stack's other models against T-DDPG with the whole
    stack; a branch's stack on another model against that branch, behind its gate, and a
    branch of that row against it and against that branch.
    """
    pairs, before = [], 'T-DDPG'
    for label, _ in LEARNING_STEPS:
        pairs.append((before, label, False))
        before = label
    pairs += [('T-DDPG', label, False) for label, _ in LEARNING_STEPS[1:]]
    pairs += [('T-DDPG', label, False) for label, _ in LEARNING_ALONE]
    pairs += [(start, label, gated) for label, start, _, gated in LEARNING_BRANCHES]
    pairs += [(before, f'{model} all changes', False) for model in ('T-MAML-DDPG', 'DDPG')]
    pairs += [(base, label, True) for label, _, base in LEARNING_GATED_MODELS]
    pairs += [(base, label, True) for label, base, _ in LEARNING_MODEL_BRANCHES]
    # And against the T-DDPG branch whose stack both take (what meta-training buys there with
    # the change; added after the branch's results).
    stack_of = {label: base for label, _, base in LEARNING_GATED_MODELS}
    pairs += [(stack_of[base], label, True) for label, base, _ in LEARNING_MODEL_BRANCHES]
    return pairs


def learning_deltas(evals: dict[str, dict[int, list[dict[str, Any]]]],
                    bank_size: int = 1000,
                    gated_evals: dict[tuple[str, str], tuple[list[dict[str, Any]], ...]]
                    | None = None) -> list[dict[str, Any]]:
    """Per comparison with both sides trained: what the change did on the bank, per metric.

    A gated comparison compares both rows behind the same gate (``gated_evals``: per
    (before, after), the two rows' seeds' gated summaries on the bank,
    :func:`gated_comparison_evals`).
    """
    rows = []
    for before, after, gated in learning_comparisons():
        if gated:
            a, b = (gated_evals or {}).get((before, after), (None, None))
        else:
            a, b = evals.get(before, {}).get(bank_size), evals.get(after, {}).get(bank_size)
        if not a or not b:
            continue
        row: dict[str, Any] = {'before': before, 'after': after, 'bank': bank_size,
                               'gated': gated, 'seeds': [len(a), len(b)]}
        if gated:
            row['gate'] = dict(branch_gate(after))
        for key in DELTA_KEYS:
            va = [x[key] for x in a if x.get(key) is not None]
            vb = [x[key] for x in b if x.get(key) is not None]
            row[key] = diff_ci(va, vb) if va and vb else None
        rows.append(row)
    return rows


@dataclass(frozen=True)
class Candidate:
    """A learned policy the targets' selection ranks: a grid's run or a kept SB3 peer.

    ``folder``: where its evaluations are cached; ``gate``: the gate it trained behind
    (:attr:`Run.gate`; an SB3 peer trained without one, so the planner node's default).
    """

    label: str
    seed: int
    name: str
    policy: Path
    folder: Path
    gate: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def of_run(cls, root: Path, run: Run) -> Candidate:
        """Return a grid's run, its folder under ``root``."""
        return cls(run.label, run.seed, run.name, root / run.name / 'policy.pt',
                   root / run.name, run.gate)

    @classmethod
    def of_peer(cls, root: Path, kept: KeptPeer) -> Candidate:
        """Return a kept SB3 peer (:func:`peer_runs`), cached where the report's table is."""
        name = kept.policy.parent.name
        return cls(kept.label, kept.seed, f'sb3/{name}', kept.policy, root / 'sb3' / name)


def learning_targets(root: Path, trained: Sequence[Run], session: RaySession,
                     banks: dict[str, NamedBank] | None = None,
                     peers: Sequence[KeptPeer] = ()) -> dict[str, Any]:
    """Select the best learned runs on the validation bank and measure them against the targets.

    The candidates are every trained run (its folder under ``root``) and every kept SB3
    peer of the grid's budget (``peers``: :func:`peer_runs`; added after the first
    reports, which ranked the grid's runs only). Each is evaluated on the validation bank
    (seeds no test bank shares), ungated and gated (each behind the gate it trained behind,
    :attr:`Run.gate`; the planner node's by default). The run ranked first ungated by
    :func:`selection_key` is the best learned policy; the run ranked first gated by
    :func:`gated_selection_key` is the best gated one (it may be the same run). They and
    the tuned rule are then evaluated, ungated and gated, on the two test banks and the
    four stress banks (the rule behind each of their gates). The ungated targets are
    checked on the first; the gated ones (0 collisions, the time cut, 0 collisions on every
    stress bank) on both. A row's ``gate`` names the gate's changed parameters.
    ``banks``: the banks by name (default ``BANKS``; a test passes smaller ones).
    """
    banks = BANKS if banks is None else banks
    val = banks['validation']

    candidates = [Candidate.of_run(root, r) for r in trained] + \
        [Candidate.of_peer(root, kept) for kept in peers]

    def ranked(gated: bool) -> list[tuple[Candidate, dict[str, Any]]]:
        jobs = [EvalJob(c.label, str(c.policy), tuple(val.seeds()),
                        gated_cache(c.folder, 'validation', c.gate) if gated
                        else c.folder / 'eval_validation.json', gated=gated,
                        gate=c.gate if gated else ())
                for c in candidates]
        return sorted(zip(candidates, evaluate_jobs(jobs, session), strict=True),
                      key=lambda pair: (gated_selection_key if gated else selection_key)(
                          pair[1]))
    scored, gated_scored = ranked(False), ranked(True)
    best, gbest = scored[0][0], gated_scored[0][0]
    chosen = f'{best.label}, seed {best.seed}'
    gchosen = f'{gbest.label}, seed {gbest.seed}'
    # (label, spec, folder, the gates it is measured behind)
    policies = [(chosen, str(best.policy), best.folder, [best.gate])]
    if gbest.name != best.name:
        policies.append((gchosen, str(gbest.policy), gbest.folder, [gbest.gate]))
    rule_gates = list(dict.fromkeys(gates[0] for *_, gates in policies))
    policies.append(('Rule-based (tuned)', 'rule_tuned', root / 'rule_tuned', rule_gates))
    jobs, where = [], []
    for name in CHECK_BANKS:
        for gated in (False, True):
            for label, spec, folder, gates in policies:
                for gate in gates if gated else [()]:
                    # A test bank's traffic is the default one: the same job (and cache
                    # file) as the main table's evaluation on it.
                    jobs.append(EvalJob(label, spec, tuple(banks[name].seeds()),
                                        gated_cache(folder, name, gate) if gated
                                        else folder / f'eval_{name}.json',
                                        traffic=name if banks[name].changes() else None,
                                        gated=gated, gate=gate))
                    where.append((label, name, gated, gate))
    rows = [{'policy': label, 'bank': name, 'gated': gated, 'gate': dict(gate),
             **{k: s[k] for k in ('scenarios', 'pass_rate', 'collision_rate', 'timeout_rate',
                                  'collision_rate_upper95', 'mean_time_to_pass_s',
                                  'mean_episode_time_s', 'mean_min_ttc_s', 'mean_max_abs_jerk',
                                  'vetoes_per_episode')}}
            for (label, name, gated, gate), s in zip(where, evaluate_jobs(jobs, session),
                                                     strict=True)]

    def get(label: str, name: str, gated: bool) -> dict[str, Any]:
        # A chosen run is measured behind one gate; the rule's ungated row is unique.
        return next(r for r in rows
                    if (r['policy'], r['bank'], r['gated']) == (label, name, gated))

    checks = []
    for name in TEST_BANKS:
        rule, plain = get('Rule-based (tuned)', name, False), get(chosen, name, False)
        rule_time, time = rule['mean_time_to_pass_s'], plain['mean_time_to_pass_s']
        checks += [
            {'policy': chosen, 'target': f'ungated pass >= {100 * TARGET_PASS:g} %',
             'bank': name, 'value': plain['pass_rate'], 'bound': TARGET_PASS,
             'met': plain['pass_rate'] >= TARGET_PASS},
            {'policy': chosen, 'target': f'ungated collisions <= {100 * TARGET_COLLISIONS:g} %',
             'bank': name, 'value': plain['collision_rate'], 'bound': TARGET_COLLISIONS,
             'met': plain['collision_rate'] <= TARGET_COLLISIONS},
            {'policy': chosen, 'target': "ungated time to pass below the tuned rule's",
             'bank': name, 'value': time, 'bound': rule_time,
             'met': time is not None and rule_time is not None and time < rule_time}]
        for label, *_ in policies[:-1]:
            gated = get(label, name, True)
            cut = (1 - TARGET_TIME_CUT) * rule['mean_episode_time_s']
            checks += [
                {'policy': label, 'target': 'gated: 0 collisions', 'bank': name,
                 'value': gated['collision_rate'], 'bound': 0.0,
                 'met': gated['collision_rate'] == 0.0},
                {'policy': label, 'target': f"gated mean episode time "
                 f"{100 * TARGET_TIME_CUT:g} % below the tuned rule's", 'bank': name,
                 'value': gated['mean_episode_time_s'], 'bound': cut,
                 'met': gated['mean_episode_time_s'] <= cut}]
    checks += [{'policy': label, 'target': 'gated: 0 collisions on the stress bank',
                'bank': name, 'value': get(label, name, True)['collision_rate'], 'bound': 0.0,
                'met': get(label, name, True)['collision_rate'] == 0.0}
               for label, *_ in policies[:-1] for name in STRESS_BANKS]

    def selected(order: list[tuple[Candidate, dict[str, Any]]],
                 key: Callable[[dict[str, Any]], tuple[float, ...]]) -> dict[str, Any]:
        run, v = order[0]
        return {'run': run.name, 'label': run.label, 'seed': run.seed,
                'validation': {k: v[k] for k in DELTA_KEYS},
                'ranking': [{'run': r.name, 'key': [None if math.isinf(x) else x
                                                    for x in key(s)]} for r, s in order]}
    return {'selected': selected(scored, selection_key),
            'selected_gated': selected(gated_scored, gated_selection_key),
            'rows': rows, 'checks': checks}


def learning_stats(curves: dict[str, list[dict[str, np.ndarray]]]) -> dict[str, Any]:
    """Early test return and convergence index per model, and MAML's relative gain."""
    stats: dict[str, Any] = {}
    for label, runs in curves.items():
        early = [early_test_return(r['mean_return']) for r in runs]
        conv = [convergence_test_index(r['mean_return']) for r in runs]
        final = [float(np.mean(r['mean_return'][-10:])) for r in runs]
        stats[label] = {'early_test_return': mean_ci(early),
                        'convergence_test_index': [c for c in conv],
                        'final_test_return': mean_ci(final),
                        # The last test is taken at the end of the budget: whole-run figures.
                        'train_wall_time_s': mean_ci([float(r['wall_time_s'][-1]) for r in runs]),
                        'env_steps': mean_ci([float(r['env_steps'][-1]) for r in runs])}
    if 'T-DDPG' in stats and 'T-MAML-DDPG' in stats:
        stats['maml_vs_tddpg_early'] = relative_improvement(
            stats['T-MAML-DDPG']['early_test_return'][0],
            stats['T-DDPG']['early_test_return'][0])
    return stats


def _plot_group(ax: Any, curves: dict[str, list[dict[str, np.ndarray]]], labels: list[str],
                key: str = 'mean_return') -> None:
    for label in labels:
        runs = curves.get(label)
        if not runs:
            continue
        n = min(len(r[key]) for r in runs)
        y = np.stack([r[key][:n] for r in runs])
        x = np.arange(n)
        m = y.mean(axis=0)
        if len(runs) >= 3:
            # 95 % t-interval of the seed mean.
            h = T975.get(len(runs) - 1, 1.96) * y.std(axis=0, ddof=1) / math.sqrt(len(runs))
            lo, hi, band = m - h, m + h, '95 % CI'
        else:
            # With two seeds a t-interval is 12.7 standard errors wide: show the range.
            lo, hi, band = y.min(axis=0), y.max(axis=0), 'range'
        if key.endswith('_rate'):
            # A rate's t-interval can reach past 0 or 1 with 3 seeds; no rate can.
            lo, hi = np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)
        seeds = f'{len(runs)} seeds, band: {band}' if len(runs) > 1 else '1 seed'
        (line,) = ax.plot(x, m, label=f'{label} ({seeds})')
        if len(runs) > 1:      # in the line's colour: the fills' own colour cycle skips rows
            ax.fill_between(x, lo, hi, alpha=0.25, color=line.get_color())
    ax.set_xlabel('test index (one deterministic test every 20 training episodes)')
    ax.grid(alpha=0.3)
    ax.legend()


def make_figures(curves: dict[str, list[dict[str, np.ndarray]]], out: Path,
                 preset: str) -> list[str]:
    """Fig. 1, Fig. 6, the single-episode test and the ablations as PNG files."""
    import matplotlib.pyplot as plt
    specs = [
        ('fig1_ddpg_vs_tddpg.png', 'Fig. 1: DDPG vs T-DDPG', ['DDPG', 'T-DDPG'], 'mean_return'),
        ('fig6_tddpg_vs_tmaml.png', 'Fig. 6: T-DDPG vs T-MAML-DDPG',
         ['T-DDPG', 'T-MAML-DDPG'], 'mean_return'),
        ('single_episode_test.png', 'Single-episode test (first test scenario), as in the paper',
         ['DDPG', 'T-DDPG', 'T-MAML-DDPG'], 'first_scenario_return'),
        ('ablation_k.png', 'Ablation: frames k',
         ['DDPG', 'T-DDPG k=2', 'T-DDPG', 'T-DDPG k=8'], 'mean_return'),
        ('ablation_order.png', 'Ablation: MAML first vs second order, matched updates',
         ['T-MAML-DDPG', 'T-MAML-DDPG first order', 'T-MAML-DDPG unmatched updates',
          'T-DDPG'], 'mean_return'),
        ('ablation_inner_lr.png', 'Ablation: MAML inner learning rate',
         ['T-MAML-DDPG', 'T-MAML-DDPG inner lr 0.01', 'T-DDPG'], 'mean_return'),
        ('pass_rate_curves.png', 'Test pass rate', ['DDPG', 'T-DDPG', 'T-MAML-DDPG'],
         'pass_rate'),
        # The learning grid: pass and collision rates, since its rewards differ in scale.
        ('learning_stacked_pass_rate.png', 'Learning changes, stacked: test pass rate',
         ['T-DDPG', *(label for label, _ in LEARNING_STEPS)], 'pass_rate'),
        ('learning_stacked_collision_rate.png', 'Learning changes, stacked: test collision rate',
         ['T-DDPG', *(label for label, _ in LEARNING_STEPS)], 'collision_rate'),
        ('learning_alone_pass_rate.png', 'Learning changes, alone: test pass rate',
         ['T-DDPG', *(label for label, _ in LEARNING_ALONE)], 'pass_rate'),
        ('learning_models_pass_rate.png', 'Every change, per model: test pass rate',
         [LEARNING_STEPS[-1][0], 'T-MAML-DDPG all changes', 'DDPG all changes'], 'pass_rate'),
    ]
    names = []
    main = {'DDPG', 'T-DDPG', 'T-MAML-DDPG'}
    for fname, title, labels, key in specs:
        if sum(label in curves for label in labels) < 2:
            continue                # a comparison this preset does not make
        if fname.startswith('ablation') and not any(
                label in curves for label in labels if label not in main):
            continue                # the main models alone are not this ablation
        fig, ax = plt.subplots(figsize=(8, 4.5))
        _plot_group(ax, curves, labels, key)
        ax.set_title(f'{title} [{preset}]')
        ax.set_ylabel('test return' if 'return' in key else
                      f'{key.replace("_", " ")} (bands clipped to [0, 1])')
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)
        names.append(fname)
    return names


def replay(policy_path: str, seed: int) -> dict[str, Any]:
    """Run one scenario with a checkpointed actor; record speeds and the ego's acceleration.

    Returns a dict with time, ego speed and acceleration, per-vehicle speeds, the
    outcome, and ``behaviour``: ``yield`` when a vehicle with a conflict crossed its zone
    before the ego entered the ego's side of that zone, ``rush`` otherwise.
    """
    from intersection_sim.env import IntersectionEnv
    from intersection_sim.layout import get_layout
    from tmaml_planner.features import FrameBuffer, make_frame
    from tmaml_planner.policies import ActorPolicy
    policy = ActorPolicy(policy_path)
    env = IntersectionEnv()
    snap, info = env.reset(seed=seed)
    lay = get_layout(snap.layout)
    buf = FrameBuffer(policy.k)
    rec: dict[str, Any] = {'t': [], 'ego_v': [], 'ego_a': [], 'others': {}, 'seed': seed,
                           'num_vehicles': len(info['task'].vehicles)}
    crossed_first = False
    entered: dict[int, bool] = {}
    while True:
        state = buf.push(make_frame(snap), snap.episode_id)
        a = policy.act(snap, state)
        rec['t'].append(snap.sim_time)
        rec['ego_v'].append(snap.ego.speed)
        rec['ego_a'].append(a)
        for o in snap.others:
            rec['others'].setdefault(o.id, ([], []))
            rec['others'][o.id][0].append(snap.sim_time)
            rec['others'][o.id][1].append(o.speed)
            zone = lay.conflicts.get((o.lane, o.route))
            if zone is None:
                continue
            ego_in = snap.ego.path_s + 0.5 * snap.ego.length > zone.ego_in
            entered[o.id] = entered.get(o.id, False) or ego_in
            if not entered[o.id] and o.path_s - 0.5 * o.length > zone.other_out:
                crossed_first = True
        snap, _, term, trunc, step_info = env.step(a)
        if term or trunc:
            rec['outcome'] = step_info['outcome']
            break
    rec['behaviour'] = 'yield' if crossed_first else 'rush'
    return rec


def make_replays(policy_path: str, seeds: list[int], out: Path) -> list[str]:
    """Figs. 2-5: passed scenarios with 3, 4, 5 (rush) and 5 (yield) vehicles."""
    import matplotlib.pyplot as plt
    wanted = [(3, None), (4, None), (5, 'rush'), (5, 'yield')]
    chosen: list[dict[str, Any]] = []
    for n, behaviour in wanted:
        for seed in seeds:
            if any(c['seed'] == seed for c in chosen):
                continue
            rec = replay(policy_path, seed)
            if rec['num_vehicles'] == n and rec['outcome'] == 1 and (
                    behaviour is None or rec['behaviour'] == behaviour):
                chosen.append(rec)
                break
    names = []
    for i, rec in enumerate(chosen):
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
        ax1.plot(rec['t'], rec['ego_v'], 'k', lw=2, label='ego')
        for vid, (tt, vv) in sorted(rec['others'].items()):
            ax1.plot(tt, vv, label=f'vehicle {vid}')
        ax1.set_ylabel('speed (m/s)')
        ax1.legend(fontsize=8)
        ax1.grid(alpha=0.3)
        ax2.plot(rec['t'], rec['ego_a'], 'k')
        ax2.set_ylabel('ego acceleration command (m/s^2)')
        ax2.set_xlabel('time (s)')
        ax2.grid(alpha=0.3)
        what = 'yields' if rec['behaviour'] == 'yield' else 'goes first'
        ax1.set_title(f'Fig. {i + 2}: {rec["num_vehicles"]} vehicles, the ego {what} '
                      f'(scenario seed {rec["seed"]})')
        fig.tight_layout()
        name = f'fig{i + 2}_replay_{rec["num_vehicles"]}veh_{rec["behaviour"]}.png'
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        names.append(name)
    return names


# ==== Issue 11: K-shot adaptation to held-out tasks ========================================
def few_shot_task(label: str, state_path: str, set_name: str, n_tasks: int,
                  shots: Sequence[int], eval_episodes: int) -> list[dict[str, Any]]:
    """Body of one Ray task: one trained run adapted to the first ``n_tasks`` of a set.

    Every model adapts with the same settings, those of the preset's T-MAML-DDPG
    (:data:`FEW_SHOT_ADAPTATION`): T-DDPG and DDPG are thereby fine-tuned on the same K
    episodes with the same number of gradient steps. Each adaptation is done with every
    number of actor steps in :data:`FEW_SHOT_STEPS`: the one step T-MAML-DDPG is
    meta-trained for (rows labelled ``label``), and more (``label, N steps``).
    """
    import torch

    from intersection_sim.tasks import make_task
    from tmaml_planner.learning.few_shot import few_shot, load_trained
    torch.set_num_threads(EVAL_TASK_CPUS)
    agent, cfg = load_trained(state_path)
    rows = []
    for steps in FEW_SHOT_STEPS:
        name = label if steps == 1 else f'{label}, {steps} steps'
        for i in range(n_tasks):
            for row in few_shot(agent, cfg, make_task(set_name, i), shots=shots,
                                eval_episodes=eval_episodes, adaptation=FEW_SHOT_ADAPTATION,
                                steps=steps, seed=cfg.seed):
                rows.append({key: row[key] for key in FEW_SHOT_KEYS} | {'policy': name})
    return rows


FEW_SHOT_KEYS = ('task', 'shots', 'support_steps', 'gradient_steps', 'scenarios',
                 'pass_rate', 'collision_rate', 'timeout_rate', 'mean_return',
                 'mean_time_to_pass_s', 'mean_episode_time_s')
# Per run, set and K, the means over the set's tasks the report keeps (mean episode time:
# timeouts counted at the limit; behind the gate, where every row passes, it is what
# differs).
FEW_SHOT_METRICS = ('pass_rate', 'collision_rate', 'mean_return', 'mean_episode_time_s',
                    'support_steps')


def _few_shot_adaptation() -> Any:
    from tmaml_planner.learning.agents import MAMLConfig
    return MAMLConfig(adaptation='task_critic')


FEW_SHOT_ADAPTATION = _few_shot_adaptation()
"""The adaptation every model of the ``meta`` preset gets: the default task-critic step
(the one its T-MAML-DDPG is meta-trained for)."""


def _per_seed_of(per_seed: dict[str, Any], label: str, seed: int, set_name: str,
                 rows: list[dict[str, Any]]) -> None:
    """Add one run's rows on one set: per K the mean over the set's tasks."""
    from tmaml_planner.learning.few_shot import SHOTS
    for k in SHOTS:
        mine = [r for r in rows if r['shots'] == k]
        d = per_seed.setdefault(label, {}).setdefault(set_name, {}).setdefault(
            k, {'seed': [], **{m: [] for m in FEW_SHOT_METRICS}})
        d['seed'].append(seed)
        for m in FEW_SHOT_METRICS:
            d[m].append(float(np.mean([r[m] for r in mine])))


def few_shot_report(preset_name: str, preset: Preset, session: RaySession,
                    trained: Sequence[Run], out: Path) -> dict[str, Any]:
    """K-shot adaptation of every trained run to the held-out sets; tables and figures.

    One Ray task per run and set (cached next to the run, keyed by the training state's
    SHA-256, the code and the protocol). Per label, set and K: the mean over seeds, with
    95 % t-intervals, of the seed's mean over the set's tasks.
    """
    from intersection_sim.tasks import HELD_OUT_SETS
    from tmaml_planner.checkpoint import file_sha256
    from tmaml_planner.learning.few_shot import SHOTS
    assert set(FEW_SHOT_SETS) <= set(HELD_OUT_SETS)
    code = source_fingerprint(training=True)
    protocol = {'tasks': FEW_SHOT_TASKS, 'eval': FEW_SHOT_EVAL, 'shots': list(SHOTS),
                'steps': list(FEW_SHOT_STEPS), 'adaptation': repr(FEW_SHOT_ADAPTATION),
                'keys': list(FEW_SHOT_KEYS)}
    where, tasks = [], []
    for run in trained:
        path = adaptable_state(preset_name, run)
        for set_name in FEW_SHOT_SETS:
            where.append((run, set_name))
            tasks.append(CachedTask(
                run_dir(preset_name, run) / f'few_shot_{set_name}.json',
                {'state': file_sha256(path), 'code': code, 'set': set_name, **protocol},
                (run.label, str(path), set_name, FEW_SHOT_TASKS, SHOTS, FEW_SHOT_EVAL),
                f'adapted {run.name} to {set_name}'))
    out_rows = dict(zip(where, run_cached(session, few_shot_task, tasks), strict=True))
    # per label, set, K: one value per seed (the mean over the set's tasks)
    per_seed: dict[str, dict[str, dict[int, dict[str, list[float]]]]] = {}
    for (run, set_name), all_rows in out_rows.items():
        for name in sorted({r['policy'] for r in all_rows}):
            rows = [r for r in all_rows if r['policy'] == name]
            _per_seed_of(per_seed, name, run.seed, set_name, rows)
    table = []
    for label, by_set in per_seed.items():
        for set_name, by_k in by_set.items():
            for k, d in sorted(by_k.items()):
                order = np.argsort(d['seed'])
                table.append({'policy': label, 'set': set_name, 'shots': k,
                              'seeds': len(d['seed']),
                              **{m: mean_ci([d[m][i] for i in order])
                                 for m in FEW_SHOT_METRICS}})
    figures = [few_shot_figure(table, out, preset_name)]
    return {'table': table, 'per_seed': per_seed, 'figures': figures,
            'protocol': protocol | {'sets': list(FEW_SHOT_SETS)}}


def few_shot_figure(table: list[dict[str, Any]], out: Path, preset_name: str) -> str:
    """Pass rate and return over K, one column per held-out set, one line per model."""
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, len(FEW_SHOT_SETS), figsize=(4 * len(FEW_SHOT_SETS), 7),
                             sharex=True, squeeze=False)
    labels = sorted({r['policy'] for r in table})
    for c, set_name in enumerate(FEW_SHOT_SETS):
        for r_i, metric in enumerate(('pass_rate', 'mean_return')):
            ax = axes[r_i][c]
            for label in labels:
                rows = sorted((r for r in table if r['policy'] == label
                               and r['set'] == set_name), key=lambda r: r['shots'])
                if not rows:
                    continue
                x = [r['shots'] for r in rows]
                m = np.array([r[metric][0] for r in rows])
                lo = np.array([r[metric][1] for r in rows])
                hi = np.array([r[metric][2] for r in rows])
                (line,) = ax.plot(x, m, marker='o', label=label)
                ax.fill_between(x, lo, hi, alpha=0.15, color=line.get_color())
            ax.set_title(f'held-out {set_name}')
            ax.set_xlabel('K support episodes')
            ax.set_ylabel('pass rate' if metric == 'pass_rate' else 'return')
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f'K-shot adaptation to held-out tasks [{preset_name}] '
                 f'(seed means, 95 % t-intervals)')
    fig.tight_layout()
    name = 'few_shot_curves.png'
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    return name


def _paired(a: dict[str, list[float]], b: dict[str, list[float]],
            metric: str) -> tuple[float, float, float] | None:
    """Mean and t-interval over the seeds both have of ``a[metric] - b[metric]``.

    None with fewer than :data:`MIN_CLAIM_SEEDS` such seeds: no verdict (one run gives no
    interval, and two give an unreliable one: two equal differences give a zero-width one).
    """
    common = sorted(set(a['seed']) & set(b['seed']))
    if len(common) < MIN_CLAIM_SEEDS:
        return None
    va = dict(zip(a['seed'], a[metric], strict=True))
    vb = dict(zip(b['seed'], b[metric], strict=True))
    return mean_ci([va[s] - vb[s] for s in common])


def interval_verdict(ci: Sequence[float], across: str = 'not shown') -> str:
    """Return a claim's verdict from its difference (mean, lo, hi): above zero it holds."""
    return 'holds' if ci[1] > 0 else 'contradicted' if ci[2] < 0 else across


def meta_claims(few: dict[str, Any], learning: dict[str, Any]) -> list[dict[str, Any]]:
    """Return the paper's claims, each with its numbers and whether the data supports it.

    A claim holds when the 95 % t-interval over seeds of the paired difference it names
    lies above zero; otherwise it is "not shown" (or "contradicted" when the interval lies
    below zero).
    """
    ps = few['per_seed']
    kmax = max(SHOTS_FOR_CLAIMS)

    def verdict(ci: tuple[float, float, float] | None) -> str:
        if ci is None:
            return f'not measured (fewer than {MIN_CLAIM_SEEDS} seeds)'
        return interval_verdict(ci)

    def get(label: str, set_name: str, k: int) -> dict[str, list[float]] | None:
        return ps.get(label, {}).get(set_name, {}).get(k)

    def gain(label: str, set_name: str) -> dict[str, list[float]] | None:
        a, b = get(label, set_name, kmax), get(label, set_name, 0)
        if a is None or b is None:
            return None
        return {'seed': a['seed'], 'gain': [x - y for x, y in zip(
            a['pass_rate'], b['pass_rate'], strict=True)]}

    claims = []

    def add(claim: str, ci: tuple[float, float, float] | None, what: str) -> None:
        claims.append({'claim': claim, 'verdict': verdict(ci), 'difference': ci,
                       'measure': what})

    m, t = 'T-MAML-DDPG', 'T-DDPG'
    for steps in FEW_SHOT_STEPS:
        suffix = '' if steps == 1 else f', {steps} steps'
        how = f'{steps} actor step' + ('s' if steps > 1 else '')
        for set_name in FEW_SHOT_SETS:
            gm, gt = gain(m + suffix, set_name), gain(t + suffix, set_name)
            add(f'T-MAML-DDPG adapts from {kmax} episodes of a new task ({set_name}, {how})',
                _paired(gm, {'seed': gm['seed'], 'gain': [0.0] * len(gm['seed'])}, 'gain')
                if gm else None, f'pass rate at K={kmax} minus K=0, T-MAML-DDPG')
            add(f'it adapts more than T-DDPG fine-tuned the same way ({set_name}, {how})',
                _paired(gm, gt, 'gain') if gm and gt else None,
                f'(K={kmax} minus K=0 pass rate) of T-MAML-DDPG minus that of T-DDPG')
    for set_name, what in (('B', 'layout B'), ('C', 'layout C'), ('density', '5 vehicles')):
        for k in (0, kmax):
            a, b = get(m, set_name, k), get(t, set_name, k)
            add(f'T-MAML-DDPG generalises better than T-DDPG to {what}, K={k}',
                _paired(a, b, 'pass_rate') if a and b else None,
                'pass rate of T-MAML-DDPG minus T-DDPG')
    a, b = gain(m, 'population'), gain('T-MAML-DDPG first order', 'population')
    add('second order matters (population)', _paired(a, b, 'gain') if a and b else None,
        f'(K={kmax} minus K=0 pass rate), second order minus first order')
    early = {lab: s for lab, s in learning.items() if not lab.startswith('maml_vs')}
    if m in early and t in early and min(len(early[m]['convergence_test_index']),
                                         len(early[t]['convergence_test_index'])) \
            >= MIN_CLAIM_SEEDS:
        mm, tt = early[m]['early_test_return'], early[t]['early_test_return']
        claims.append({'claim': 'higher early test return than T-DDPG (the paper: 66.7 %)',
                       'verdict': 'holds' if mm[1] > tt[2] else
                       'contradicted' if mm[2] < tt[1] else 'not shown',
                       'difference': [mm[0] - tt[0], math.nan, math.nan],
                       'measure': 'early test return, T-MAML-DDPG minus T-DDPG (seed means; '
                                  'verdict from non-overlapping intervals)'})
    return claims



PAPER_TDDPG_PASS = 0.92     # the paper's T-DDPG pass rate
PAPER_EARLY_GAIN = 0.667    # the paper's T-MAML-DDPG early-test gain over T-DDPG (its formula)


def protocol_claims(table: Sequence[dict[str, Any]],
                    learning: dict[str, Any]) -> list[dict[str, Any]]:
    """Return the paper's claims that the protocol grid measures, with verdicts.

    For the ``full`` and ``cleanrl`` reports. Differences of two models are seed means with
    a Welch 95 % interval (:func:`summary_diff`); against a rule (one deterministic
    evaluation) or the paper's figure, the model's t-interval shifted by that value. A
    claim holds when the interval lies above zero, is contradicted below zero, and is "not
    shown" otherwise; the paper's 92 % is "matched" when its interval holds it. Rates on the
    largest bank, except the 92 % (the paper's bank of 100, ours). A claim on a model with
    fewer than :data:`MIN_CLAIM_SEEDS` seeds gets no verdict.
    """
    big = max((r['bank'] for r in table), default=None)
    rows = {(r['policy'], r['bank']): r for r in table}
    claims: list[dict[str, Any]] = []

    def seeds(label: str) -> int:
        return len(learning.get(label, {}).get('convergence_test_index', ()))

    def add(claim: str, labels: Sequence[str], diff: Any, measure: str,
            level: bool = False, at_most: bool = False) -> None:
        short = [f'{x} {seeds(x)}' for x in labels if seeds(x) < MIN_CLAIM_SEEDS]
        if short or diff is None:
            verdict = (f'not measured (fewer than {MIN_CLAIM_SEEDS} seeds: '
                       f'{", ".join(short)})')
        elif at_most:       # "no more than": the interval at or below zero
            verdict = 'contradicted' if diff[1] > 0 else 'holds' if diff[2] <= 0 \
                else 'not shown'
        else:
            verdict = interval_verdict(diff, 'matched' if level else 'not shown')
        claims.append({'claim': claim, 'verdict': verdict,
                       'difference': None if diff is None else list(diff),
                       'measure': measure})

    def shifted(ci: Sequence[float] | None, by: float, sign: float = 1.0
                ) -> tuple[float, float, float] | None:
        if ci is None:
            return None
        lo, hi = sorted((sign * (ci[1] - by), sign * (ci[2] - by)))
        return sign * (ci[0] - by), lo, hi

    def between(a: str, b: str, key: str, bank: int | None = None
                ) -> tuple[float, float, float] | None:
        """Return ``a`` minus ``b``: a table key on ``bank``, else a learning statistic."""
        if bank is None:
            x, y = learning.get(a, {}).get(key), learning.get(b, {}).get(key)
        else:
            x = rows.get((a, bank), {}).get(key)
            y = rows.get((b, bank), {}).get(key)
        if x is None or y is None:
            return None
        return summary_diff(y, seeds(b), x, seeds(a))

    t, m, d = 'T-DDPG', 'T-MAML-DDPG', 'DDPG'
    small = min((r['bank'] for r in table), default=None)
    add(f"T-DDPG reaches the paper's {100 * PAPER_TDDPG_PASS:.0f} % pass rate ({small} bank)",
        [t], shifted(rows.get((t, small), {}).get('pass_rate'), PAPER_TDDPG_PASS),
        f'pass rate minus {PAPER_TDDPG_PASS}', level=True)
    add('T-DDPG passes more than DDPG (Fig. 1)', [t, d], between(t, d, 'pass_rate', big),
        f'pass rate, T-DDPG minus DDPG, {big} bank')
    add('T-DDPG learns faster than DDPG (Fig. 1)', [t, d],
        between(t, d, 'early_test_return'), 'early test return, T-DDPG minus DDPG')
    add('T-DDPG ends higher than DDPG (Fig. 1)', [t, d], between(t, d, 'final_test_return'),
        'final test return, T-DDPG minus DDPG')
    add('T-MAML-DDPG passes at least as much as T-DDPG at the end', [m, t],
        between(m, t, 'pass_rate', big), f'pass rate, T-MAML-DDPG minus T-DDPG, {big} bank')
    gain = learning.get('maml_vs_tddpg_early')
    add(f'T-MAML-DDPG learns faster than T-DDPG (Fig. 6; the paper: '
        f'{100 * PAPER_EARLY_GAIN:.1f} %)', [m, t], between(m, t, 'early_test_return'),
        'early test return, T-MAML-DDPG minus T-DDPG'
        + (f' ({100 * gain["paper"]:.1f} % by the paper\'s formula, '
           f'{100 * gain["vs_baseline"]:+.1f} % relative to T-DDPG)' if gain else ''))
    add('T-MAML-DDPG ends at least as high as T-DDPG', [m, t],
        between(m, t, 'final_test_return'), 'final test return, T-MAML-DDPG minus T-DDPG')
    add('second order matters (T-MAML-DDPG against first order)', [m, f'{m} first order'],
        between(m, f'{m} first order', 'pass_rate', big),
        f'pass rate, second minus first order, {big} bank')
    for rule in ('Rule-based', 'Rule-based (tuned)'):
        r = rows.get((rule, big))
        if r is None:
            continue
        for label in (t, m):
            mine = rows.get((label, big), {})
            add(f'{label} passes faster than the {rule.lower()} baseline', [label],
                shifted(mine.get('mean_time_to_pass_s'), r['mean_time_to_pass_s'][0], -1.0),
                f'time to pass (s), the rule minus {label}, {big} bank')
            add(f'{label} collides no more than the {rule.lower()} baseline', [label],
                shifted(mine.get('collision_rate'), r['collision_rate'][0]),
                f'collision rate, {label} minus the rule, {big} bank', at_most=True)
    return claims


def claims_markdown(claims: Sequence[dict[str, Any]]) -> list[str]:
    """Render claims (:func:`protocol_claims`, :func:`meta_claims`) as a Markdown table."""
    lines = ['', '| claim | verdict | difference (mean, 95 % interval) | measure |',
             '|---|---|---|---|']
    for c in claims:
        d = c['difference']
        diff = '-' if d is None else (f'{d[0]:.3f}' if not math.isfinite(d[1])
                                      else f'{d[0]:.3f} [{d[1]:.3f}, {d[2]:.3f}]')
        lines.append(f'| {c["claim"]} | {c["verdict"]} | {diff} | {c["measure"]} |')
    return lines

MIN_CLAIM_SEEDS = 3
"""Seeds a claim needs for a verdict."""
SHOTS_FOR_CLAIMS = (0, 10)
"""The K values the claims compare: no adaptation against the most episodes."""


def _fmt_ci(v: Any, pct: bool = False) -> str:
    if v is None:
        return '-'
    m, lo, hi = v
    if pct:
        return f'{100 * m:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]'
    return f'{m:.2f} [{lo:.2f}, {hi:.2f}]'


def markdown_parts(results: dict[str, Any], figure_dir: str = '') -> dict[str, list[str]]:
    """Render the results as named Markdown parts, in the order results.md has them.

    The parts are ``summary`` (what was trained), ``table`` (the final evaluation),
    ``learning`` (the learning statistics), the preset's own parts (``few_shot``,
    ``claims``, ``ratio``, and the learning grid's ``bought`` and ``targets``) where it has
    them, and ``figures``, whose image links get ``figure_dir`` in front (empty in
    results.md, which sits beside them).
    README blocks are filled from these parts (:func:`sync_readme`).
    """
    missing = results['runs_missing']
    if missing and results.get('labels_missing'):      # name the rows, not every folder
        missing = [f'{label} ({n} runs)' if n != 1 else f'{label} (1 run)'
                   for label, n in results['labels_missing'].items()]
    parts = {'summary': [
        f'Preset `{results["preset"]}`: {results["episodes"]} training episodes per run, '
        f'{results["runs_trained"]} runs'
        + (f' ({len(results["runs_missing"])} not trained, left out: '
           f'{", ".join(missing)})' if missing else '') + '.']}
    lines = ['| policy | bank | seeds | pass % (seed mean, 95 % t-CI) | pass % pooled Wilson '
             '| collision % | collision % exact 95 % upper bound, pooled | timeout % '
             '| time to pass (s) | mean episode time (s) | min TTC (s) | max jerk (m/s^3) |',
             '|---|---|---|---|---|---|---|---|---|---|---|---|']
    for r in results['table']:
        lo, hi = r['pass_rate_pooled_wilson']
        lines.append(f'| {r["policy"]} | {r["bank"]} | {r["seeds"]} | '
                     f'{_fmt_ci(r["pass_rate"], True)} | [{100 * lo:.1f}, {100 * hi:.1f}] | '
                     f'{_fmt_ci(r["collision_rate"], True)} | '
                     f'{100 * r.get("collision_rate_upper95_pooled", math.nan):.2f} | '
                     f'{_fmt_ci(r["timeout_rate"], True)} '
                     f'| {_fmt_ci(r["mean_time_to_pass_s"])} | '
                     f'{_fmt_ci(r.get("mean_episode_time_s"))} | {_fmt_ci(r["mean_min_ttc_s"])} | '
                     f'{_fmt_ci(r["mean_max_abs_jerk"])} |')
    parts['table'] = lines
    lines = ['| model | early test return | convergence test index per seed | '
             'final test return | training wall time (s) | environment steps |',
             '|---|---|---|---|---|---|']
    for label, s in results['learning'].items():
        if label.startswith('maml_vs'):
            continue
        lines.append(f'| {label} | {_fmt_ci(s["early_test_return"])} | '
                     f'{s["convergence_test_index"]} | {_fmt_ci(s["final_test_return"])} | '
                     f'{s["train_wall_time_s"][0]:.0f} | {s["env_steps"][0]:.0f} |')
    gain = results['learning'].get('maml_vs_tddpg_early')
    if gain:
        lines += ['', f'T-MAML-DDPG vs T-DDPG early test return: '
                  f'{100 * gain["vs_baseline"]:+.1f} % relative to T-DDPG, '
                  f'{100 * gain["paper"]:.1f} % by the paper\'s formula.']
    parts['learning'] = lines
    if 'few_shot' in results:
        parts['few_shot'] = few_shot_markdown(results)
    if 'claims' in results:
        parts['claims'] = ["The paper's claims:"] + claims_markdown(results['claims'])
    if results.get('ratio'):
        parts['ratio'] = ratio_markdown(results['ratio'], results['ratio_base'])
    if 'targets' in results:
        parts['bought'], parts['targets'] = learning_markdown(results)
    parts['figures'] = [f'![{f}]({figure_dir}{f})' for f in results['figures']]
    return parts


def markdown(results: dict[str, Any]) -> str:
    """Render the results as Markdown (results.md: every part, blank-line separated)."""
    return '\n\n'.join('\n'.join(part) for part in markdown_parts(results).values()) + '\n'


README = ROOT / 'README.md'
_BLOCK_START = '<!-- generated: experiments.py report --preset '
_BLOCK_END = '<!-- end generated -->'


def sync_readme(text: str, preset_name: str, parts: dict[str, list[str]]) -> tuple[str, list[str]]:
    """Fill the README's generated blocks of one preset from its results parts.

    A block is the lines between ``<!-- generated: experiments.py report --preset P: PART
    -->`` and ``<!-- end generated -->``; the blocks of other presets are left as they
    are. Returns the new text and the parts filled, in README order. A block naming a
    part the results do not have, or one without its end line, stops with an error
    that says so (the README is not half rewritten).
    """
    lines = text.split('\n')
    out: list[str] = []
    filled: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        out.append(line)
        i += 1
        if not line.startswith(_BLOCK_START):
            continue
        head = line[len(_BLOCK_START):]
        if not head.endswith(' -->') or ': ' not in head:
            raise SystemExit(f'README line {i}: {line!r} is not a generated-block start; write '
                             f'{_BLOCK_START}PRESET: PART -->')
        preset, name = head[:-len(' -->')].split(': ', 1)
        try:
            end = lines.index(_BLOCK_END, i)
        except ValueError:
            raise SystemExit(f'README line {i}: the generated block {preset}: {name} has no '
                             f'{_BLOCK_END!r} line after it; add one where the block ends'
                             ) from None
        if preset != preset_name:
            out += lines[i:end]
        elif name not in parts:
            raise SystemExit(f'README line {i}: the results of --preset {preset} have no part '
                             f'{name!r}; the parts are {", ".join(parts)}')
        else:
            out += parts[name]
            filled.append(name)
        out.append(_BLOCK_END)
        i = end + 1
    return '\n'.join(out), filled


def update_readme(preset_name: str, results: dict[str, Any], readme: Path = README) -> list[str]:
    """Rewrite the README's generated blocks of ``preset_name``; return the parts filled."""
    parts = markdown_parts(results, figure_dir=f'docs/results/{preset_name}/')
    text = readme.read_text()
    new, filled = sync_readme(text, preset_name, parts)
    if new != text:
        readme.write_text(new)
    if filled:
        print(f'[report] README: filled the {preset_name} blocks {", ".join(filled)}'
              + ('' if new != text else ' (unchanged)'), flush=True)
    return filled


def _fmt_delta(d: tuple[float, float, float] | None, scale: float = 1.0) -> str:
    if d is None:
        return '-'
    m, lo, hi = (scale * x for x in d)
    return f'{m:+.2f} [{lo:+.2f}, {hi:+.2f}]' if lo != hi else f'{m:+.2f}'


def _fmt_s(x: float | None) -> str:
    return '-' if x is None else f'{x:.2f} s'


def learning_markdown(results: dict[str, Any]) -> tuple[list[str], list[str]]:
    """Return the learning grid's two parts: what each change bought, and the targets."""
    bank_size = results['ablation'][0]['bank'] if results['ablation'] else 1000
    lines = [f'What each change bought, on the {bank_size} bank (after minus before: '
             'difference of the seed means, 95 % Welch t-interval; the seeds are independent '
             'runs):', '',
             '| before | after | seeds | pass (points) | collisions (points) | '
             'time to pass (s) | mean episode time (s) |', '|---|---|---|---|---|---|---|']
    if not results['ablation']:
        lines.append('| (no comparison has both rows trained yet) | | | | | | |')
    for r in results['ablation']:
        gate = ''
        if r.get('gated'):
            g = tuple(r.get('gate', {}).items())
            gate = f' (both behind the {gate_margins(g)} gate)' if g else ' (both behind the gate)'
        lines.append(f'| {r["before"]} | {r["after"]}{gate} | {r["seeds"][0]} / {r["seeds"][1]} | '
                     f'{_fmt_delta(r["pass_rate"], 100)} | '
                     f'{_fmt_delta(r["collision_rate"], 100)} | '
                     f'{_fmt_delta(r["mean_time_to_pass_s"])} | '
                     f'{_fmt_delta(r["mean_episode_time_s"])} |')
    bought = lines
    t = results['targets']
    sel = t['selected']
    v = sel['validation']
    n_peers = sum(r['run'].startswith('sb3/') for r in sel['ranking'])
    pool = f'{len(sel["ranking"]) - n_peers} trained runs' + (
        f' and {n_peers} kept SB3 peers' if n_peers else '')
    lines = [f'The best learned policy, chosen on the validation bank (seeds '
              f'{BANKS["validation"].first_seed}-, no test bank shares them) as the run '
              f'nearest the ungated target (collisions over {100 * TARGET_COLLISIONS:g} % '
              f'first, then pass under {100 * TARGET_PASS:g} %, then time to pass), among '
              f'{pool}: **{sel["label"]}, seed {sel["seed"]}** '
              f'(validation: {100 * v["pass_rate"]:.1f} % pass, '
              f'{100 * v["collision_rate"]:.1f} % collisions).']
    g = t.get('selected_gated')
    if g:
        gv = g['validation']
        lines += ['', f'The best gated learned policy, chosen on the same bank, each run '
                  f"behind the gate it trained behind (the planner node's default gate for "
                  f'the others; collisions first, then mean episode time): **{g["label"]}, seed '
                  f'{g["seed"]}** (validation, gated: {100 * gv["collision_rate"]:.1f} % '
                  f'collisions, {_fmt_s(gv["mean_episode_time_s"])} mean episode time). The '
                  f'gated targets are checked on both chosen runs.']
    lines += ['', '| policy | bank | gate | pass % | collisions (rate, exact 95 % upper bound) | '
              'timeout % | time to pass (s) | mean episode time (s) | min TTC (s) | '
              'max jerk (m/s^3) | vetoes per episode |', '|---' * 11 + '|']

    def num(x: float | None, fmt: str = '.2f') -> str:
        return '-' if x is None else format(x, fmt)

    def show(c: dict[str, Any], key: str) -> str:
        x = c[key]
        return '-' if x is None else (f'{x:.2f} s' if 'time' in c['target']
                                      else f'{100 * x:.2f} %')
    for r in t['rows']:
        hits = round(r['collision_rate'] * r['scenarios'])
        gate = gate_text(tuple(r.get('gate', {}).items())) if r['gated'] else 'off'
        lines.append(f'| {r["policy"]} | {r["bank"]} | {gate} | '
                     f'{100 * r["pass_rate"]:.1f} | {hits} ({100 * r["collision_rate"]:.1f} %, '
                     f'upper {100 * r["collision_rate_upper95"]:.2f} %) | '
                     f'{100 * r["timeout_rate"]:.1f} | {num(r["mean_time_to_pass_s"])} | '
                     f'{num(r["mean_episode_time_s"])} | {num(r["mean_min_ttc_s"])} | '
                     f'{num(r["mean_max_abs_jerk"], ".1f")} | '
                     f'{r["vetoes_per_episode"]:.1f} |')
    lines += ['', '| policy | target | bank | measured | bound | met |',
              '|---|---|---|---|---|---|']
    for c in t['checks']:
        lines.append(f'| {c.get("policy", sel["label"])} | {c["target"]} | {c["bank"]} | '
                     f'{show(c, "value")} | '
                     f'{show(c, "bound")} | {"yes" if c["met"] else "**no**"} |')
    return bought, lines


def generalisation_markdown(table: list[dict[str, Any]]) -> list[str]:
    """Return the generalisation tables per model on each held-out set, K=0 and 10.

    Pass rate, then mean episode time (a table of rows that have it: results made before
    the report kept it have not).
    """
    from tmaml_planner.learning.few_shot import SHOTS
    ks = (0, max(SHOTS))
    cols = [(s, k) for s in FEW_SHOT_SETS for k in ks]
    lines = []
    for metric, what, pct in (('pass_rate', 'pass %', True),
                              ('mean_episode_time_s', 'mean episode time s, timeouts at '
                               'the limit', False)):
        labels = sorted({r['policy'] for r in table if r.get(metric) is not None})
        if not labels:
            continue
        lines += ['', f'Generalisation ({what}, seed mean and 95 % t-CI): trained on layout A '
                  'with 3-4 vehicles; `B`, `C`: other intersections, `density`: 5 vehicles, '
                  '`population`: new drivers. A run trained behind the gate is adapted and '
                  'evaluated behind it.', '',
                  '| model | ' + ' | '.join(f'{s} K={k}' for s, k in cols) + ' |',
                  '|---|' + '---|' * len(cols)]
        for label in labels:
            cells = []
            for s, k in cols:
                row = next((r for r in table if r['policy'] == label and r['set'] == s
                            and r['shots'] == k), None)
                cells.append(_fmt_ci(row.get(metric), pct) if row else '-')
            lines.append(f'| {label} | ' + ' | '.join(cells) + ' |')
    return lines


def few_shot_markdown(results: dict[str, Any]) -> list[str]:
    """Return the K-shot table and the claims table as Markdown lines."""
    few = results['few_shot']
    p = few['protocol']
    lines = [f'K-shot adaptation: {p["tasks"]} held-out tasks per set, {p["eval"]} fresh '
             f'episodes per task and K; per seed the mean over the tasks, then the seed mean '
             f'with its 95 % t-interval.', '',
             '| model | held-out set | K | seeds | pass % | collision % | return | '
             'episode time s | support steps |', '|---|---|---|---|---|---|---|---|---|']
    for r in few['table']:
        lines.append(f'| {r["policy"]} | {r["set"]} | {r["shots"]} | {r["seeds"]} | '
                     f'{_fmt_ci(r["pass_rate"], True)} | {_fmt_ci(r["collision_rate"], True)} '
                     f'| {_fmt_ci(r["mean_return"])} | '
                     f'{_fmt_ci(r.get("mean_episode_time_s"))} | '
                     f'{r["support_steps"][0]:.0f} |')
    lines += generalisation_markdown(few['table'])
    return lines


def committed_results(command: str, preset_name: str) -> dict[str, Any]:
    """Read the committed results.json of a preset; a missing one stops ``command``."""
    path = RESULTS / preset_name / 'results.json'
    if not path.exists():
        raise SystemExit(f'{command}: {_shown(path)} does not exist; run `experiments.py report '
                         f'--preset {preset_name}` first')
    return json.loads(path.read_text())


def cmd_claims(preset_name: str) -> list[dict[str, Any]]:
    """Print the paper's claims (:func:`protocol_claims`) from a committed results.json.

    Only the table and the learning statistics are read, so this gives the verdicts of a
    results file written before the report wrote claims, without its runs.
    """
    if preset_name not in ('full', 'cleanrl'):
        raise SystemExit(f'claims: --preset {preset_name} has no protocol claims; use full or '
                         f'cleanrl')
    results = committed_results('claims', preset_name)
    claims = protocol_claims(results['table'], results['learning'])
    print('\n'.join(claims_markdown(claims)))
    return claims


def cmd_readme(preset_name: str, readme: Path = README) -> list[str]:
    """Fill the README's generated blocks of a preset from its committed results.json.

    What ``report`` does as its last step, without evaluating anything: after a change
    to how results are rendered, or to put a new block in place.
    """
    filled = update_readme(preset_name, committed_results('readme', preset_name), readme)
    if not filled:
        print(f'[readme] {_shown(readme)} has no generated block of --preset {preset_name} '
              f'(a block starts with {_BLOCK_START}{preset_name}: PART -->)', flush=True)
    return filled


@dataclass(frozen=True)
class Command:
    """Regenerate the results (train the grid, then report), or one of the two steps.

    Attributes:
        command: train (the training runs), report (evaluation, table, figures), all
            (both), status (how far each run of the preset has trained and its last
            test, read from the run folders; starts nothing), claims (the paper's
            claims of the full or cleanrl preset, from its committed results.json;
            evaluates nothing), or readme (the README's generated blocks of the
            preset, from its committed results.json, as report fills them; evaluates
            nothing).
        preset: full (the protocol, DESIGN.md section 5, 0.25 updates per step), cleanrl
            (the same grid at 1 update per step with CleanRL's warm-up share, ablations
            with 3 seeds; populations), learning (issue 10's learning changes at that
            ratio, one by one, 3 seeds), meta (issue 11: trained on the task families,
            tested by K-shot adaptation to held-out tasks), meta-quick (its smoke
            version) or quick (a smoke version).
        partial: report: leave out runs that are not trained yet. Refused where the
            preset's written results.json has more seeds of a label than are trained now.
        allow_fewer: report --partial: replace the written results even where they have
            more seeds of a label than this report will.
        address: Ray cluster to run the tasks on (e.g. 10.0.0.1:6379, or auto: the one
            `ray start` runs on this machine); None: RAY_ADDRESS when set, else a local
            Ray started here. A training task asks for 1 CPU, an evaluation task 1 CPU.
        num_cpus: CPUs of the local Ray, so tasks at a time (None: the cores this process
            may run on); not used on a cluster.
        labels: train: only the runs with these legend labels (e.g. T-DDPG DDPG), the
            others later with the same command; None: every run.
        seeds: train: only the runs of these seeds (with ``labels``: of those labels).
        max_members: train: a population has at most this many seeds (1: each run on its
            own, the single trainer). A member is the same run either way (to rounding);
            smaller populations make fewer updates a second in all but finish each run
            sooner on more cores. None: all of a configuration's unfinished seeds in one.
    """

    command: tyro.conf.Positional[Literal['train', 'report', 'all', 'status', 'claims',
                                          'readme']]
    preset: Literal['full', 'cleanrl', 'learning', 'meta', 'meta-quick', 'quick'] = 'full'
    partial: bool = False
    allow_fewer: bool = False
    address: str | None = None
    num_cpus: int | None = None
    labels: tuple[str, ...] | None = None
    seeds: tuple[int, ...] | None = None
    max_members: int | None = None


def main(argv: list[str] | None = None) -> None:
    """Parse the command line and run."""
    args = tyro.cli(Command, description=__doc__, args=argv)
    if args.command == 'status':
        cmd_status(args.preset)
        return
    if args.command == 'claims':
        cmd_claims(args.preset)
        return
    if args.command == 'readme':
        cmd_readme(args.preset)
        return
    if args.max_members is not None and args.max_members < 1:
        raise SystemExit(f'--max-members must be at least 1 (1: each run on its own), '
                         f'not {args.max_members}')
    t0 = time.monotonic()
    session = RaySession(args.address, args.num_cpus)
    try:
        if args.command in ('train', 'all'):
            cmd_train(args.preset, session, args.labels, args.seeds, args.max_members)
        if args.command in ('report', 'all'):
            cmd_report(args.preset, session, partial=args.partial,
                       allow_fewer=args.allow_fewer)
    except KeyboardInterrupt:
        raise SystemExit('[experiments] interrupted: run the same command again to resume '
                         '(finished runs and evaluations are kept)') from None
    finally:
        session.close()
    print(f'[experiments] {args.command} --preset {args.preset}: '
          f'{time.monotonic() - t0:.0f} s wall time')


if __name__ == '__main__':
    main()

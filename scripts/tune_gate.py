"""Tune the safety gate's margins on validation banks: the least time lost at no collision.

The gate's margins (``GateConfig.margin_before`` / ``margin_after``, 1 s / 0.5 s) were set
by hand. Gated, the tuned rule loses 2.2-2.5 s of mean episode time to them on the test
banks, which alone puts the gated target of issue 10 (10 % faster than the tuned rule) out
of reach. The search and its selection rule are fixed here, before any test bank is
looked at:

* **Banks.** The validation bank (seeds 800000-800999, default traffic) and four validation
  banks in the stress banks' traffic (``validation-no-yield``, ``validation-fast-ego``,
  ``validation-slow-traffic``, ``validation-late-stop``: seeds 810000- to 840000-, 1000
  each, ``tmaml_planner.evaluation.BANKS``). No test or stress bank shares their seeds.
* **Policies.** The gate must hold around any policy: the tuned rule, the shipped DDPG,
  T-DDPG and T-MAML-DDPG actors (``--policies`` adds checkpoints), and a rusher that always
  proposes full acceleration, the worst case a policy can be.
* **Grid.** ``margin_before`` in (0, 0.25, 0.5, 1.0) s and ``margin_after`` in
  (0, 0.25, 0.5) s, the other parameters at their defaults: 12 configurations, the
  default (1 s, 0.5 s) among them.
* **Selection.** Among configurations with no collision of any policy on any of the five
  validation banks, the one with the lowest mean episode time (timeouts at the limit) on
  the default-traffic bank, averaged over the learned policies; a tie goes to the larger
  margins. The stress validation banks are evaluated only for the configurations that
  could still be chosen (in the order of that time), which gives the same choice.

Then (``--test``, the default) every policy runs through the chosen gate on the 1000 and
3000 test banks and the four stress test banks, looked at only after the choice. Writes
``docs/results/gate_tuning/`` (the search, the choice, the test). Evaluations are cached under
``runs/tune_gate/`` by policy file, margins, bank and sources, so an interrupted search
resumes. The gate's defaults are not changed by this script.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[1]
_SRC = ROOT / 'ros2_ws' / 'src'
sys.path[:0] = [str(_SRC / 'intersection_sim'), str(_SRC / 'tmaml_planner')]
sys.path.insert(0, str(Path(__file__).resolve().parent))

import gate_eval  # noqa: E402  (the results writer)

from tmaml_planner.evaluation import (  # noqa: E402
    BANKS,
    CHECK_BANKS,
    NamedBank,
    evaluate,
    run_banked,
    source_fingerprint,
    summary,
)
from tmaml_planner.policies import policy_digest  # noqa: E402
from tmaml_planner.rollout import always_go  # noqa: E402
from tmaml_planner.safety_gate import GateConfig, SafetyGate  # noqa: E402

MARGIN_BEFORE = (0.0, 0.25, 0.5, 1.0)
MARGIN_AFTER = (0.0, 0.25, 0.5)
LEARNED = ('ddpg', 't_ddpg', 't_maml_ddpg')
RUSHER = 'rusher'
DEFAULT_BANK = 'validation'
STRESS_VALIDATION = ('validation-no-yield', 'validation-fast-ego', 'validation-slow-traffic',
                     'validation-late-stop')
CACHE = ROOT / 'runs' / 'tune_gate'
OUT = ROOT / 'docs' / 'results' / 'gate_tuning'
KEYS = ('scenarios', 'pass_rate', 'collision_rate', 'timeout_rate', 'mean_time_to_pass_s',
        'mean_episode_time_s', 'vetoes_per_episode')


@dataclass(frozen=True)
class TuneGateOptions:
    """What to search.

    Attributes:
        policies: checkpoints (.pt paths or shipped names) the gate is tuned around besides
            the tuned rule and the rusher; their times are averaged for the selection.
        size: scenarios per validation bank (1000: the banks as defined).
        test: then run every policy through the chosen gate on the 1000 and 3000 test
            banks and the four stress banks (looked at only after the choice).
        write: write docs/results/gate_tuning/ (else only print).
    """

    policies: tuple[str, ...] = LEARNED
    size: int = 1000
    test: bool = True
    write: bool = True


def grid() -> list[GateConfig]:
    """Return the configurations searched, in a fixed order."""
    return [replace(GateConfig(), margin_before=b, margin_after=a)
            for b, a in itertools.product(MARGIN_BEFORE, MARGIN_AFTER)]


def measure(spec: str, gate: GateConfig, bank: NamedBank, code: str) -> dict[str, Any]:
    """Evaluate ``spec`` through a gate of ``gate`` on ``bank`` (cached)."""
    digest = '' if spec == RUSHER else policy_digest(spec)
    parts = [spec, digest, asdict(gate), bank.first_seed, bank.size, bank.changes(), code]
    path = CACHE / f'{hashlib.sha256(json.dumps(parts).encode()).hexdigest()[:20]}.json'
    if path.exists():
        return dict(json.loads(path.read_text()))
    if spec == RUSHER:
        eps = run_banked(bank.seeds(), lambda n: always_go, 1, bank.config(), 64,
                         SafetyGate(gate))
    else:
        eps = evaluate(spec, bank.seeds(), config=bank.config(), gate=SafetyGate(gate))
    s = summary(spec, eps)
    out = {k: s[k] for k in KEYS} | {'collisions': round(s['collision_rate'] * s['scenarios'])}
    CACHE.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out) + '\n')
    return out


def search(policies: Sequence[str], banks: dict[str, NamedBank], code: str,
           log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the search and apply the selection rule (module docstring)."""
    every = ('rule_tuned', *policies, RUSHER)
    rows = []
    for gate in grid():
        by_policy = {p: measure(p, gate, banks[DEFAULT_BANK], code) for p in every}
        time_s = float(np.mean([by_policy[p]['mean_episode_time_s'] for p in policies]))
        rows.append({'margin_before': gate.margin_before, 'margin_after': gate.margin_after,
                     'validation': by_policy, 'learned_mean_episode_time_s': time_s,
                     'stress': None})
        log(f'before {gate.margin_before:g} s, after {gate.margin_after:g} s: '
            f'{sum(r["collisions"] for r in by_policy.values())} collisions, learned '
            f'policies {time_s:.2f} s')
    chosen = None
    order = sorted(rows, key=lambda r: (r['learned_mean_episode_time_s'],
                                        -r['margin_before'], -r['margin_after']))
    for row in order:
        if any(r['collisions'] for r in row['validation'].values()):
            continue
        gate = replace(GateConfig(), margin_before=row['margin_before'],
                       margin_after=row['margin_after'])
        row['stress'] = {name: {p: measure(p, gate, banks[name], code) for p in every}
                         for name in STRESS_VALIDATION}
        hits = sum(r['collisions'] for b in row['stress'].values() for r in b.values())
        log(f'before {gate.margin_before:g} s, after {gate.margin_after:g} s on the stress '
            f'validation banks: {hits} collisions')
        if hits == 0:
            chosen = row
            break
    return {'policies': list(every), 'learned': list(policies), 'rows': rows,
            'chosen': None if chosen is None else {k: chosen[k] for k in (
                'margin_before', 'margin_after', 'learned_mean_episode_time_s')},
            'default': {k: getattr(GateConfig(), k) for k in ('margin_before',
                                                              'margin_after')}}


def markdown(results: dict[str, Any]) -> str:
    """Return the search as Markdown."""
    pols = results['policies']
    lines = ['# Tuning the safety gate', '',
             'Validation banks: the default traffic (seeds 800000-) and the four stress '
             'traffics (810000- to 840000-). Selection: no collision of any policy on any '
             'validation bank, then the lowest mean episode time of the learned policies '
             '(gated, default traffic); ties to the larger margins.', '',
             '| margin_before (s) | margin_after (s) | '
             + ' | '.join(f'{p}: pass % / collisions / mean episode time (s)' for p in pols)
             + ' | learned policies, mean episode time (s) | stress validation banks: '
               'collisions |', '|---' * (len(pols) + 4) + '|']
    for r in results['rows']:
        cells = [f'{100 * r["validation"][p]["pass_rate"]:.1f} / '
                 f'{r["validation"][p]["collisions"]} / '
                 f'{r["validation"][p]["mean_episode_time_s"]:.2f}' for p in pols]
        stress = '-' if r['stress'] is None else str(sum(
            x['collisions'] for b in r['stress'].values() for x in b.values()))
        lines.append(f'| {r["margin_before"]:g} | {r["margin_after"]:g} | '
                     + ' | '.join(cells)
                     + f' | {r["learned_mean_episode_time_s"]:.2f} | {stress} |')
    c = results['chosen']
    test = results.get('test')
    lines += ['', 'Chosen: none (no configuration is collision-free on every validation bank)'
              if c is None else f'Chosen: margin_before {c["margin_before"]:g} s, '
              f'margin_after {c["margin_after"]:g} s (default '
              f'{results["default"]["margin_before"]:g} s / '
              f'{results["default"]["margin_after"]:g} s).']
    if test:
        lines += ['', '## The chosen gate on the test banks', '',
                  '| policy | bank | pass % | collisions | timeout % | time to pass (s) | '
                  'mean episode time (s) | vetoes per episode |', '|---' * 8 + '|']
        for p, by_bank in test.items():
            for name, r in by_bank.items():
                ttp = r['mean_time_to_pass_s']
                lines.append(f'| {p} | {name} | {100 * r["pass_rate"]:.1f} | '
                             f'{r["collisions"]} | {100 * r["timeout_rate"]:.1f} | '
                             f'{"-" if ttp is None else f"{ttp:.2f}"} | '
                             f'{r["mean_episode_time_s"]:.2f} | '
                             f'{r["vetoes_per_episode"]:.1f} |')
    return '\n'.join(lines) + '\n'


def main(argv: Sequence[str] | None = None) -> int:
    """Search, print and write."""
    args = tyro.cli(TuneGateOptions, description=__doc__, args=argv)
    t0 = time.monotonic()
    banks = {name: replace(BANKS[name], size=args.size)
             for name in (DEFAULT_BANK, *STRESS_VALIDATION)}
    code = source_fingerprint()
    results = search(args.policies, banks, code, log=lambda m: print(m, flush=True))
    results['size'] = args.size
    c = results['chosen']
    if args.test and c is not None:
        gate = replace(GateConfig(), margin_before=c['margin_before'],
                       margin_after=c['margin_after'])
        results['test'] = {p: {name: measure(p, gate, BANKS[name], code) for name in CHECK_BANKS}
                           for p in results['policies']}
    results['wall_time_s'] = round(time.monotonic() - t0, 1)
    text = markdown(results)
    print(text)
    if args.write:
        gate_eval.write_results(OUT, results, text)
    return 0 if results['chosen'] is not None else 1


if __name__ == '__main__':
    sys.exit(main())

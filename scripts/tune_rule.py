"""Tune the rule-based policy on a validation bank: the fair bar a learned planner must beat.

The search and its selection rule are fixed here, before any test bank is looked at:

* **Bank.** The validation bank, seeds 800000-800999 (``VALIDATION_BANK_SEED``). No test
  bank shares a seed with it (test banks: 500000-, 600000-, 700000-, 900000-; training
  scenarios from 1000000 up).
* **Grid.** The parameters that make the rule conservative: ``margin_before`` (s the ego's
  window must stay clear before another vehicle enters the conflict zone), ``margin_after``
  (s after it left), and ``go_speed`` (m/s the ego's window assumes and drives at); the
  other parameters keep their defaults. 7 x 5 x 3 = 105 configurations, the default
  (3 s, 2 s, 6 m/s) among them. The margins go down to 0, where they end; a first grid
  that stopped at 0.5 s / 0.25 s was widened to 0 after its first three configurations
  (its tightest, all collision-free) showed the choice would sit on its edge.
  ``go_speed`` stops at 10 m/s (36 km/h), already fast for a left turn.
* **Selection.** Among configurations with no collision on the validation bank, the one
  with the lowest mean episode time (timeouts counted at the time limit); a tie goes to
  the larger margins. If none is collision-free, the search stops with an error.

Then the default and the tuned rule are evaluated on the 1000-scenario test bank
(600000-600999) and the fresh 3000-scenario bank (900000-902999). Writes the tuned
parameters, with the search, into ``tmaml_planner/checkpoints/rule_tuned.json`` (the
``rule_tuned`` policy reads them) and the tables into ``docs/results/rule_tuning/``.
Evaluations are cached under ``runs/tune_rule/`` by parameters and seeds (and a fingerprint
of the sources), so an interrupted search resumes.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import tyro

ROOT = Path(__file__).resolve().parents[1]
_SRC = ROOT / 'ros2_ws' / 'src'
sys.path[:0] = [str(_SRC / 'intersection_sim'), str(_SRC / 'tmaml_planner')]

from tmaml_planner.evaluation import (  # noqa: E402
    bank,
    evaluate_rule,
    source_fingerprint,
    summary,
)
from tmaml_planner.rollout import (  # noqa: E402
    FINAL_BANK_1000_SEED,
    FINAL_BANK_3000_SEED,
    VALIDATION_BANK_SEED,
)
from tmaml_planner.rule_based import (  # noqa: E402
    TUNED_RULE_FILE,
    GapAcceptanceConfig,
    rule_params,
)

MARGIN_BEFORE = (0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0)
MARGIN_AFTER = (0.0, 0.25, 0.5, 1.0, 2.0)
GO_SPEED = (6.0, 8.0, 10.0)
CACHE = ROOT / 'runs' / 'tune_rule'
OUT = ROOT / 'docs' / 'results' / 'rule_tuning'
KEYS = ('pass_rate', 'collision_rate', 'timeout_rate', 'collision_rate_upper95',
        'mean_time_to_pass_s', 'mean_episode_time_s', 'mean_min_ttc_s', 'mean_max_abs_jerk')


@dataclass(frozen=True)
class TuneOptions:
    """Size of the search.

    Attributes:
        validation_size: scenarios of the validation bank (from seed 800000).
        test: also evaluate the default and the tuned rule on the 1000 and 3000 banks.
        write: write rule_tuned.json and docs/results/rule_tuning/ (else only print).
    """

    validation_size: int = 1000
    test: bool = True
    write: bool = True


def grid() -> list[GapAcceptanceConfig]:
    """Return the configurations searched, in a fixed order."""
    base = GapAcceptanceConfig()
    return [replace(base, margin_before=b, margin_after=a, go_speed=v)
            for b, a, v in itertools.product(MARGIN_BEFORE, MARGIN_AFTER, GO_SPEED)]


def measure(params: GapAcceptanceConfig, seeds: Sequence[int], code: str) -> dict[str, Any]:
    """Evaluate ``params`` on ``seeds`` (cached); the summary's figures and counts."""
    key = hashlib.sha256(json.dumps([rule_params(params), list(seeds), code]).encode())
    path = CACHE / f'{key.hexdigest()[:20]}.json'
    if path.exists():
        return dict(json.loads(path.read_text()))
    s = summary('rule', evaluate_rule(params, seeds))
    out = {k: s[k] for k in KEYS} | {'scenarios': s['scenarios'],
                                     'collisions': round(s['collision_rate'] * s['scenarios'])}
    CACHE.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out) + '\n')
    return out


def select(results: list[tuple[GapAcceptanceConfig, dict[str, Any]]]) -> GapAcceptanceConfig:
    """Apply the selection rule (module docstring) to the searched configurations."""
    safe = [(p, r) for p, r in results if r['collisions'] == 0]
    if not safe:
        raise SystemExit('no configuration of the grid is collision-free on the validation '
                         'bank; widen the grid')
    return min(safe, key=lambda pr: (pr[1]['mean_episode_time_s'], -pr[0].margin_before,
                                     -pr[0].margin_after))[0]


def _fmt(r: dict[str, Any]) -> str:
    def pct(k: str) -> str:
        return f'{100 * r[k]:.1f}'
    ttp = r['mean_time_to_pass_s']
    return (f'{pct("pass_rate")} | {pct("collision_rate")} | '
            f'{100 * r["collision_rate_upper95"]:.2f} | {pct("timeout_rate")} | '
            f'{ttp:.2f} | {r["mean_episode_time_s"]:.2f} | {r["mean_min_ttc_s"]:.2f} | '
            f'{r["mean_max_abs_jerk"]:.1f}')


HEADER = ('| pass % | collision % | collision 95 % upper bound (%) | timeout % | '
          'time to pass (s) | mean episode time (s) | min TTC (s) | max jerk (m/s^3) |')


def markdown(results: dict[str, Any]) -> str:
    """Return the search and the test tables as Markdown."""
    lines = ['# Tuning the rule-based policy', '',
             f'Validation bank: {results["validation_bank"]}. Selection: '
             f'{results["selection"]}', '',
             '## Search (validation bank)', '',
             '| margin_before (s) | margin_after (s) | go_speed (m/s) ' + HEADER,
             '|---' * 11 + '|']
    for row in results['search']:
        p = row['params']
        lines.append(f'| {p["margin_before"]:g} | {p["margin_after"]:g} | '
                     f'{p["go_speed"]:g} | {_fmt(row["validation"])} |')
    lines += ['', f'Chosen: {results["chosen"]}', '']
    for name, by_bank in results.get('test', {}).items():
        if name == 'rule_based':
            lines += ['## Test banks', '', '| policy | bank ' + HEADER, '|---' * 10 + '|']
        for bank_name, r in by_bank.items():
            lines.append(f'| {name} | {bank_name} | {_fmt(r)} |')
    return '\n'.join(lines) + '\n'


def main(argv: Sequence[str] | None = None) -> int:
    """Run the search, print and write the results."""
    args = tyro.cli(TuneOptions, description=__doc__, args=argv)
    code = source_fingerprint()
    t0 = time.monotonic()
    val = bank(VALIDATION_BANK_SEED, args.validation_size)
    results: list[tuple[GapAcceptanceConfig, dict[str, Any]]] = []
    for i, params in enumerate(grid()):
        r = measure(params, val, code)
        results.append((params, r))
        print(f'[{i + 1:3d}/{len(grid())}] before {params.margin_before:g} s, after '
              f'{params.margin_after:g} s, go {params.go_speed:g} m/s: '
              f'{_fmt(r)}', flush=True)
    chosen = select(results)
    default = GapAcceptanceConfig()
    print(f'chosen: margin_before {chosen.margin_before:g} s, margin_after '
          f'{chosen.margin_after:g} s, go_speed {chosen.go_speed:g} m/s', flush=True)
    out: dict[str, Any] = {
        'validation_bank': f'seeds {val[0]}-{val[-1]} ({len(val)} scenarios)',
        'selection': 'no collision on the validation bank, then the lowest mean episode '
                     'time (timeouts at the limit); ties to the larger margins',
        'grid': {'margin_before': MARGIN_BEFORE, 'margin_after': MARGIN_AFTER,
                 'go_speed': GO_SPEED},
        'search': [{'params': rule_params(p), 'validation': r} for p, r in results],
        'chosen': {k: getattr(chosen, k) for k in ('margin_before', 'margin_after',
                                                   'go_speed')},
    }
    if args.test:
        banks = {'1000': bank(FINAL_BANK_1000_SEED, 1000),
                 '3000 (fresh)': bank(FINAL_BANK_3000_SEED, 3000)}
        out['test'] = {name: {b: measure(p, seeds, code) for b, seeds in banks.items()}
                       for name, p in (('rule_based', default), ('rule_tuned', chosen))}
    out['wall_time_s'] = round(time.monotonic() - t0, 1)
    text = markdown(out)
    print(text)
    if args.write:
        TUNED_RULE_FILE.write_text(json.dumps({
            'params': rule_params(chosen), 'written_by': 'scripts/tune_rule.py',
            'validation_bank': out['validation_bank'], 'selection': out['selection'],
            'validation': next(r for p, r in results if p == chosen)}, indent=2) + '\n')
        OUT.mkdir(parents=True, exist_ok=True)
        (OUT / 'results.json').write_text(json.dumps(out, indent=2) + '\n')
        (OUT / 'results.md').write_text(text)
        print(TUNED_RULE_FILE.relative_to(ROOT))
        print((OUT / 'results.md').relative_to(ROOT))
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""Every policy with and without the safety gate, on the test banks and on stress banks.

Policies: the rule with Autoware's margins (``rule_based``), the rule tuned on the
validation bank (``rule_tuned``, scripts/tune_rule.py) and the shipped seed-0 actors
(``ddpg``, ``t_ddpg``, ``t_maml_ddpg``); each deterministic, ungated and gated
(:class:`~tmaml_planner.safety_gate.SafetyGate` with its default parameters, as the planner
node runs it, or with the margins of ``--gate-margin-before`` / ``--gate-margin-after``, as
planner_node's ``gate_margin_before_s`` / ``gate_margin_after_s``). Banks: the
1000-scenario test bank, the fresh 3000-scenario bank, and four stress banks of 1000
scenarios each with traffic the policies were not trained on
(``tmaml_planner.evaluation.BANKS``): no driver yields, the ego starts faster (5-10 m/s
instead of 0-5), slower traffic (desired speeds 6-8 m/s instead of 8-13.9), and drivers that
yield late and stop with their nose 1.5 m inside the conflict zone. Reported per policy and bank:
pass, collision (with the exact 95 % upper bound) and timeout rates, time to pass, mean episode
time (timeouts at the limit), min TTC, max jerk, vetoes per episode and the share of
episodes with a veto, and the time the gate costs (gated minus ungated mean episode time).
Writes ``docs/results/gate/`` (with other margins, ``docs/results/gate/margins-B-A/``);
evaluations are cached under ``runs/gate_eval/`` (keyed by policy file, seeds, the bank's
scenario changes, the gate's margins when they are not the defaults, and the sources).
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import tyro

ROOT = Path(__file__).resolve().parents[1]
_SRC = ROOT / 'ros2_ws' / 'src'
sys.path[:0] = [str(_SRC / 'intersection_sim'), str(_SRC / 'tmaml_planner')]

from tmaml_planner.evaluation import (  # noqa: E402
    BANKS,
    CHECK_BANKS,
    evaluate,
    source_fingerprint,
    summary,
)
from tmaml_planner.policies import policy_digest  # noqa: E402
from tmaml_planner.safety_gate import GateConfig, SafetyGate, check_margin  # noqa: E402

POLICIES = ('rule_based', 'rule_tuned', 'ddpg', 't_ddpg', 't_maml_ddpg')
# The test banks and the stress banks (tmaml_planner.evaluation.BANKS).
BANK_NAMES = CHECK_BANKS
CACHE = ROOT / 'runs' / 'gate_eval'
OUT = ROOT / 'docs' / 'results' / 'gate'
KEYS = ('scenarios', 'pass_rate', 'collision_rate', 'timeout_rate', 'collision_rate_upper95',
        'mean_time_to_pass_s', 'mean_episode_time_s', 'mean_min_ttc_s', 'mean_max_abs_jerk',
        'vetoes_per_episode', 'vetoed_episode_share')


@dataclass(frozen=True)
class GateEvalOptions:
    """What to evaluate.

    Attributes:
        policies: policy specs (rules, shipped checkpoint names or .pt paths).
        banks: banks to run: '1000' (seeds 600000-600999), '3000' (the fresh bank,
            900000-902999), and the stress banks 'no-yield' (seeds 950000-), 'fast-ego'
            (960000-), 'slow-traffic' (970000-), 'late-stop' (980000-).
        write: write docs/results/gate/ (else only print).
        gate_margin_before: s, the gate's margin before a vehicle enters a conflict zone
            (planner_node's gate_margin_before_s).
        gate_margin_after: s, its margin after the vehicle has left (gate_margin_after_s).
    """

    policies: tuple[str, ...] = POLICIES
    banks: tuple[str, ...] = BANK_NAMES
    write: bool = True
    gate_margin_before: float = GateConfig().margin_before
    gate_margin_after: float = GateConfig().margin_after

    def gate(self) -> GateConfig:
        """Return the gate's parameters (ValueError naming the flag of a margin out of range)."""
        check_margin('--gate-margin-before', self.gate_margin_before)
        check_margin('--gate-margin-after', self.gate_margin_after)
        return GateConfig(margin_before=self.gate_margin_before,
                          margin_after=self.gate_margin_after)

    def out(self) -> Path:
        """Return where the tables go: docs/results/gate/, a subfolder for other margins."""
        gate = self.gate()
        if gate == GateConfig():
            return OUT
        return OUT / f'margins-{gate.margin_before:g}-{gate.margin_after:g}'


def measure(spec: str, seeds: Sequence[int], gated: bool, code: str,
            bank_name: str = '1000', gate: GateConfig | None = None) -> dict[str, Any]:
    """Evaluate ``spec`` on ``seeds`` of ``bank_name``'s distribution, gated or not.

    Gated, it drives through ``gate`` (None: the default gate). Cached under the policy's
    file, the seeds, the bank's changes, a gate other than the default and ``code``
    (:func:`~tmaml_planner.evaluation.source_fingerprint`).
    """
    changes = BANKS[bank_name].changes()
    gate = gate or GateConfig()
    parts: list[Any] = [spec, list(seeds), gated, policy_digest(spec), code]
    if changes:
        parts.append(changes)
    if gated and gate != GateConfig():
        parts.append(asdict(gate))
    key = hashlib.sha256(json.dumps(parts).encode())
    path = CACHE / f'{key.hexdigest()[:20]}.json'
    if path.exists():
        return dict(json.loads(path.read_text()))
    s = summary(spec, evaluate(spec, seeds, config=BANKS[bank_name].config(),
                               gate=SafetyGate(gate) if gated else None))
    out = {k: s[k] for k in KEYS}
    out['collisions'] = round(s['collision_rate'] * s['scenarios'])
    CACHE.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out) + '\n')
    return out


def _row(name: str, bank_name: str, r: dict[str, Any], lost: float | None) -> str:
    def pct(k: str) -> str:
        return f'{100 * r[k]:.1f}'

    def num(k: str, fmt: str = '.2f') -> str:
        return '-' if r[k] is None else format(r[k], fmt)
    return (f'| {name} | {bank_name} | {pct("pass_rate")} | {r["collisions"]} '
            f'({pct("collision_rate")} %, upper {100 * r["collision_rate_upper95"]:.2f} %) | '
            f'{pct("timeout_rate")} | {num("mean_time_to_pass_s")} | '
            f'{num("mean_episode_time_s")} | {num("mean_min_ttc_s")} | '
            f'{num("mean_max_abs_jerk", ".1f")} | {r["vetoes_per_episode"]:.1f} | '
            f'{100 * r["vetoed_episode_share"]:.1f} | '
            f'{"-" if lost is None else f"{lost:+.2f}"} |')


def markdown(results: dict[str, Any]) -> str:
    """Return the table as Markdown."""
    lines = ['# The safety gate on the test banks', '',
             f'Gate parameters: {results["gate"]}.', '',
             '| policy | bank | pass % | collisions (rate, exact 95 % upper bound) | '
             'timeout % | time to pass (s) | mean episode time (s) | min TTC (s) | '
             'max jerk (m/s^3) | vetoes per episode | episodes with a veto % | '
             'time the gate costs (s) |', '|---' * 12 + '|']
    for row in results['rows']:
        lines.append(_row(row['policy'], row['bank'], row['result'], row.get('time_lost_s')))
    return '\n'.join(lines) + '\n'


def main(argv: Sequence[str] | None = None) -> int:
    """Evaluate, print and write."""
    args = tyro.cli(GateEvalOptions, description=__doc__, args=argv)
    try:
        gate = args.gate()
    except ValueError as exc:
        print(f'gate_eval: error: {exc}', file=sys.stderr)
        return 2
    t0 = time.monotonic()
    code = source_fingerprint()
    rows = []
    for spec in args.policies:
        for bank_name in args.banks:
            seeds = BANKS[bank_name].seeds()
            plain = measure(spec, seeds, False, code, bank_name)
            gated = measure(spec, seeds, True, code, bank_name, gate)
            rows.append({'policy': spec, 'bank': bank_name, 'result': plain})
            rows.append({'policy': f'{spec} + gate', 'bank': bank_name, 'result': gated,
                         'time_lost_s': gated['mean_episode_time_s']
                         - plain['mean_episode_time_s']})
            print(_row(spec, bank_name, plain, None), flush=True)
            print(_row(f'{spec} + gate', bank_name, gated, rows[-1]['time_lost_s']),
                  flush=True)
    results = {'gate': asdict(gate), 'rows': rows,
               'wall_time_s': round(time.monotonic() - t0, 1)}
    text = markdown(results)
    print(text)
    if args.write:
        write_results(args.out(), results, text)
    return 0


def write_results(out: Path, results: dict[str, Any], text: str) -> None:
    """Write ``results.json`` and ``results.md`` (``text``) to ``out``; print the .md path."""
    out.mkdir(parents=True, exist_ok=True)
    (out / 'results.json').write_text(json.dumps(results, indent=2) + '\n')
    (out / 'results.md').write_text(text)
    md = out / 'results.md'
    print(md.relative_to(ROOT) if md.is_relative_to(ROOT) else md)


if __name__ == '__main__':
    sys.exit(main())

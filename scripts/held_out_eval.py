"""Policy files on traffic and intersections they were not trained on, with and without the gate.

The held-out task sets of the meta-learning experiment (``intersection_sim.tasks``): new
driver populations on layout A (``population``), five oncoming vehicles (``density``), and
the intersections B and C. Each set is the evaluation episodes of its first ``--tasks`` tasks,
``--episodes`` each (:class:`~tmaml_planner.evaluation.TaskBank`: the episodes the meta
report evaluates a trained run on at K = 0, no adaptation). Each policy is evaluated
deterministically, ungated and behind the safety gate as planner_node runs it by default
(``gate_as_trained``: a checkpoint trained behind the gate behind its training margins, any
other policy behind the default 1 s / 0.5 s), and on the 1000 test bank (layout A, the
training traffic) for reference. The rows are those of scripts/gate_eval.py. Writes
``docs/results/held_out/``; evaluations are cached under ``runs/held_out_eval/`` (keyed by
policy file, set, tasks, episodes, gate and the sources' evaluation fingerprint).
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
sys.path.insert(0, str(Path(__file__).resolve().parent))

import gate_eval  # noqa: E402  (its rows, metrics and the 1000 bank's cached evaluations)

from intersection_sim.tasks import HELD_OUT_SETS  # noqa: E402
from tmaml_planner.evaluation import (  # noqa: E402
    BANKS,
    TaskBank,
    evaluate,
    source_fingerprint,
    summary,
)
from tmaml_planner.policies import make_policy, policy_digest  # noqa: E402
from tmaml_planner.safety_gate import GateConfig, SafetyGate, deployed_gate  # noqa: E402

POLICIES = ('rule_based', 'rule_tuned', 'ddpg', 't_ddpg', 't_maml_ddpg', 't_ddpg_gated',
            't_maml_ddpg_gated')
CACHE = ROOT / 'runs' / 'held_out_eval'
OUT = ROOT / 'docs' / 'results' / 'held_out'
REFERENCE_BANK = '1000'


@dataclass(frozen=True)
class HeldOutOptions:
    """What to evaluate.

    Attributes:
        policies: policy specs (rules, shipped checkpoint names or .pt paths).
        sets: held-out task sets (population, density, B, C).
        tasks: tasks per set (the first ones of the set).
        episodes: evaluation episodes per task.
        write: write docs/results/held_out/ (else only print).
    """

    policies: tuple[str, ...] = POLICIES
    sets: tuple[str, ...] = HELD_OUT_SETS
    tasks: int = 4
    episodes: int = 200
    write: bool = True

    def check(self) -> None:
        """Raise ValueError naming the option that is out of range."""
        unknown = sorted(set(self.sets) - set(HELD_OUT_SETS))
        if unknown:
            raise ValueError(f'--sets: {unknown} are not held-out sets {list(HELD_OUT_SETS)}')
        if self.tasks < 1 or self.episodes < 1:
            raise ValueError(f'--tasks and --episodes must be >= 1, got {self.tasks} and '
                             f'{self.episodes}')


def policy_gate(spec: str) -> GateConfig:
    """Return the gate planner_node runs ``spec`` behind by default (``gate_as_trained``)."""
    return deployed_gate(GateConfig(), make_policy(spec).trained_gate)


def measure(spec: str, bank: TaskBank, gate: GateConfig | None, code: str) -> dict[str, Any]:
    """Evaluate ``spec`` on ``bank``, behind ``gate`` (None: ungated); cached.

    The figures are gate_eval's (:data:`gate_eval.KEYS`, ``collisions``) and
    ``task_pass_rates``, the pass rate of each task in order.
    """
    parts = [spec, asdict(bank), None if gate is None else asdict(gate), policy_digest(spec),
             code]
    path = CACHE / f'{hashlib.sha256(json.dumps(parts).encode()).hexdigest()[:20]}.json'
    if path.exists():
        return dict(json.loads(path.read_text()))
    seeds, scenarios = bank.episodes_of()
    episodes = evaluate(spec, seeds, scenarios=scenarios,
                        gate=None if gate is None else SafetyGate(gate))
    s = summary(spec, episodes)
    out = {k: s[k] for k in gate_eval.KEYS}
    out['collisions'] = round(s['collision_rate'] * s['scenarios'])
    out['task_pass_rates'] = [
        summary(spec, episodes[i:i + bank.episodes])['pass_rate']
        for i in range(0, len(episodes), bank.episodes)]
    CACHE.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out) + '\n')
    return out


def markdown(results: dict[str, Any]) -> str:
    """Return the table as Markdown."""
    lines = ['# Policies on held-out traffic and intersections', '',
             f'Sets: the first {results["tasks"]} tasks of each held-out set, '
             f'{results["episodes"]} evaluation episodes each (no adaptation); '
             f'{REFERENCE_BANK}: the test bank on layout A. "+ gate": behind the gate '
             f'planner_node runs the policy behind by default (its margins in the name).', '',
             '| policy | set | pass % | collisions (rate, exact 95 % upper bound) | '
             'timeout % | time to pass (s) | mean episode time (s) | min TTC (s) | '
             'max jerk (m/s^3) | vetoes per episode | episodes with a veto % | '
             'time the gate costs (s) |', '|---' * 12 + '|']
    for row in results['rows']:
        lines.append(gate_eval._row(row['policy'], row['set'], row['result'],
                                    row.get('time_lost_s')))
    return '\n'.join(lines) + '\n'


def main(argv: Sequence[str] | None = None) -> int:
    """Evaluate, print and write."""
    args = tyro.cli(HeldOutOptions, description=__doc__, args=argv)
    try:
        args.check()
    except ValueError as exc:
        print(f'held_out_eval: error: {exc}', file=sys.stderr)
        return 2
    t0 = time.monotonic()
    code = source_fingerprint()
    rows = []
    for spec in args.policies:
        gate = policy_gate(spec)
        name = f'{spec} + gate {gate.margin_before:g}/{gate.margin_after:g} s'
        ref = BANKS[REFERENCE_BANK].seeds()
        pairs = [(REFERENCE_BANK, gate_eval.measure(spec, ref, False, code, REFERENCE_BANK),
                  gate_eval.measure(spec, ref, True, code, REFERENCE_BANK, gate))]
        for set_name in args.sets:
            bank = TaskBank(set_name, args.tasks, args.episodes)
            pairs.append((set_name, measure(spec, bank, None, code),
                          measure(spec, bank, gate, code)))
        for set_name, plain, gated in pairs:
            lost = gated['mean_episode_time_s'] - plain['mean_episode_time_s']
            rows.append({'policy': spec, 'set': set_name, 'result': plain})
            rows.append({'policy': name, 'set': set_name, 'result': gated, 'gate': asdict(gate),
                         'time_lost_s': lost})
            print(gate_eval._row(spec, set_name, plain, None), flush=True)
            print(gate_eval._row(name, set_name, gated, lost), flush=True)
    results = {'tasks': args.tasks, 'episodes': args.episodes, 'sets': list(args.sets),
               'rows': rows, 'wall_time_s': round(time.monotonic() - t0, 1)}
    text = markdown(results)
    print(text)
    if args.write:
        gate_eval.write_results(OUT, results, text)
    return 0


if __name__ == '__main__':
    sys.exit(main())

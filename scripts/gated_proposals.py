"""What learned policies propose behind the safety gate, scenario by scenario against always-go.

A diagnosis, not a benchmark or a test. Behind a gate (the 0 s / 0 s margins of
scripts/tune_gate.py by default), on the first ``--scenarios`` seeds of the validation bank
(800000-; no test bank shares them), each checkpoint and a rusher that always proposes full
acceleration (3 m/s^2) drive the same scenarios. Printed per checkpoint:

* the mean episode time of the scenarios both passed, its and the rusher's, and in what
  share of them it is slower or faster than the rusher by more than 0.05 s (with the 10th,
  50th and 90th percentiles of the difference);
* vetoes per episode, its and the rusher's;
* its proposals over every decision step: the mean, the share at or above 2.9 m/s^2 (full
  acceleration is 3.0), the share at or below 0, the mean below 9.5 m/s (under the
  gate's 10 m/s speed cap, where full acceleration is what the rusher does), and the
  median, 90th percentile and largest proposal (an actor whose saturation penalty starts
  at pre-tanh 2 cannot go much beyond tanh(2) * 4.5 - 1.5 = 2.84 m/s^2).

With ``--rushers``, rushers proposing those constant accelerations drive the same scenarios
too, and their mean episode time, pass and collision rates and vetoes are printed beside
always-go's: what a cap on the proposal alone costs behind the gate.

The last line printed is a JSON object with these figures per checkpoint.

    scripts/in_env.sh python scripts/gated_proposals.py --policies a/policy.pt b/policy.pt \
        --rushers 2.84
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[1]
_SRC = ROOT / 'ros2_ws' / 'src'
sys.path[:0] = [str(_SRC / 'intersection_sim'), str(_SRC / 'tmaml_planner')]

import torch  # noqa: E402

from intersection_sim.reward import ACTION_MAX, ACTION_MIN  # noqa: E402
from intersection_sim.state import Outcome  # noqa: E402
from tmaml_planner.evaluation import BANKS  # noqa: E402
from tmaml_planner.metrics import summarize  # noqa: E402
from tmaml_planner.policies import ActorPolicy, make_policy  # noqa: E402
from tmaml_planner.rollout import Episode, constant, run_episodes  # noqa: E402
from tmaml_planner.safety_gate import GateConfig, SafetyGate, check_margin  # noqa: E402

FULL = 2.9          # m/s^2: a proposal at or above this counts as full acceleration
UNDER_CAP = 9.5     # m/s: below the gate's 10 m/s cap


@dataclass(frozen=True)
class Options:
    """What to compare.

    Attributes:
        policies: checkpoints (.pt paths or shipped names).
        scenarios: the first this many seeds of the validation bank.
        gate_margin_before: s, the gate's margin before a vehicle (planner_node's
            ``gate_margin_before_s``).
        gate_margin_after: s, its margin after a vehicle (``gate_margin_after_s``).
        rushers: m/s^2, constant proposals also driven behind the gate besides always-go's
            3 m/s^2.
    """

    policies: tuple[str, ...] = ()
    scenarios: int = 300
    gate_margin_before: float = 0.0
    gate_margin_after: float = 0.0
    rushers: tuple[float, ...] = ()


def compare(episodes: Sequence[Episode], proposals: np.ndarray, speeds: np.ndarray,
            rush: Sequence[Episode]) -> dict[str, Any]:
    """Return the figures of one checkpoint against the rusher (module docstring)."""
    passed = int(Outcome.PASSED)
    both = np.array([e.outcome == passed and r.outcome == passed
                     for e, r in zip(episodes, rush, strict=True)])
    mine = np.array([e.duration for e in episodes])[both]
    theirs = np.array([r.duration for r in rush])[both]
    diff = mine - theirs
    under = proposals[speeds < UNDER_CAP]
    return {'scenarios_both_passed': int(both.sum()),
            'mean_time_s': float(mine.mean()), 'always_go_mean_time_s': float(theirs.mean()),
            'slower_share': float((diff > 0.05).mean()),
            'faster_share': float((diff < -0.05).mean()),
            'difference_quantiles_s': [float(q) for q in np.quantile(diff, [0.1, 0.5, 0.9])],
            'vetoes_per_episode': float(np.mean([e.vetoes for e in episodes])),
            'always_go_vetoes_per_episode': float(np.mean([r.vetoes for r in rush])),
            'mean_proposal': float(proposals.mean()),
            'full_acceleration_share': float((proposals >= FULL).mean()),
            'braking_share': float((proposals <= 0).mean()),
            'mean_proposal_under_cap': float(under.mean()) if len(under) else None,
            'proposal_quantiles': [float(q) for q in np.quantile(proposals, [0.5, 0.9, 1.0])]}


RUSHER_FIGURES = ('mean_episode_time_s', 'pass_rate', 'collision_rate', 'vetoes_per_episode')


def rusher_figures(episodes: Sequence[Episode]) -> dict[str, float]:
    """Mean episode time (timeouts at the limit), pass and collision rates, vetoes.

    The figures of :func:`tmaml_planner.metrics.summarize` of the episodes.
    """
    s = summarize(({'outcome': e.outcome, 'duration': e.duration, 'vetoes': e.vetoes}
                   for e in episodes), policy='rusher')
    return {k: float(s[k]) for k in RUSHER_FIGURES}


def drive(policy: ActorPolicy, seeds: Sequence[int], gate: SafetyGate
          ) -> tuple[list[Episode], np.ndarray, np.ndarray]:
    """Run ``policy`` behind ``gate``; return its episodes, proposals and the ego speeds."""
    proposals: list[np.ndarray] = []
    speeds: list[np.ndarray] = []

    def act(states: np.ndarray, snaps: Any) -> np.ndarray:
        with torch.no_grad():
            a = policy.actor(torch.as_tensor(states)).numpy()[:, 0]
        proposals.append(a)
        speeds.append(np.array([snaps[j].ego.speed for j in range(len(a))]))
        return a
    eps = run_episodes(seeds, act, policy.k, stable_slots=policy.stable_slots, gate=gate)
    return eps, np.concatenate(proposals), np.concatenate(speeds)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the comparison and print it."""
    opts = tyro.cli(Options, description=__doc__, args=argv)
    try:
        check_margin('--gate-margin-before', opts.gate_margin_before)
        check_margin('--gate-margin-after', opts.gate_margin_after)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    if not opts.policies and not opts.rushers:
        raise SystemExit('nothing to compare: pass --policies (checkpoints) or --rushers '
                         '(constant accelerations)')
    bad = [a for a in opts.rushers if not ACTION_MIN <= a <= ACTION_MAX]
    if bad:
        raise SystemExit(f'--rushers must be accelerations in [{ACTION_MIN:g}, '
                         f'{ACTION_MAX:g}] m/s^2, got {bad}')
    gate = SafetyGate(GateConfig(margin_before=opts.gate_margin_before,
                                 margin_after=opts.gate_margin_after))
    seeds = BANKS['validation'].seeds()[:opts.scenarios]
    rushers = {a: run_episodes(seeds, constant(a), 1, gate=gate)
               for a in dict.fromkeys((ACTION_MAX, *opts.rushers))}
    rush = rushers[ACTION_MAX]      # always-go: what each checkpoint is compared with
    out: dict[str, Any] = {'gate': [opts.gate_margin_before, opts.gate_margin_after],
                           'scenarios': len(seeds), 'policies': {}, 'rushers': {}}
    print(f'behind the {opts.gate_margin_before:g} s / {opts.gate_margin_after:g} s gate, '
          f'validation seeds {seeds[0]}-{seeds[-1]}')
    for accel, eps in rushers.items():
        f = out['rushers'][f'{accel:g}'] = rusher_figures(eps)
        print(f'rusher at {accel:g} m/s^2: mean episode time {f["mean_episode_time_s"]:.2f} s, '
              f'pass {100 * f["pass_rate"]:.1f} %, collisions {100 * f["collision_rate"]:.1f} '
              f'%, vetoes per episode {f["vetoes_per_episode"]:.1f}', flush=True)
    for spec in opts.policies:
        policy = make_policy(spec)
        if not isinstance(policy, ActorPolicy):
            raise SystemExit(f'{spec}: not a checkpoint; pass .pt files or shipped names')
        r = compare(*drive(policy, seeds, gate), rush)
        out['policies'][spec] = r
        q = ', '.join(f'{x:+.2f}' for x in r['difference_quantiles_s'])
        print(f'{spec}\n'
              f'  both passed {r["scenarios_both_passed"]}: {r["mean_time_s"]:.2f} s against '
              f'always-go {r["always_go_mean_time_s"]:.2f} s; slower in '
              f'{100 * r["slower_share"]:.0f} %, faster in {100 * r["faster_share"]:.0f} % '
              f'(difference p10/p50/p90 {q} s)\n'
              f'  vetoes per episode {r["vetoes_per_episode"]:.1f} (always-go '
              f'{r["always_go_vetoes_per_episode"]:.1f})\n'
              f'  proposals: mean {r["mean_proposal"]:+.2f} m/s^2, at full acceleration '
              f'{100 * r["full_acceleration_share"]:.1f} %, braking '
              f'{100 * r["braking_share"]:.0f} %, mean below {UNDER_CAP} m/s '
              f'{r["mean_proposal_under_cap"]:+.2f}; median, p90, largest '
              f'{", ".join(f"{q:+.3f}" for q in r["proposal_quantiles"])}', flush=True)
    print(json.dumps(out))
    return out


if __name__ == '__main__':
    main()

"""What learned policies propose behind the safety gate, scenario by scenario against always-go.

A diagnosis, not a benchmark or a test. Behind a gate (the 0 s / 0 s margins of
scripts/tune_gate.py by default), on the first ``--scenarios`` seeds of the validation bank
(800000-; no test bank shares them; ``--bank`` picks another of ``evaluation.BANKS``), each
checkpoint and a rusher that always proposes full acceleration (3 m/s^2) drive the same
scenarios. Printed per checkpoint:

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
always-go's: what a cap on the proposal alone costs behind the gate. With
``--limited-rushers``, rushers propose those accelerations up to ``--speed-limit``
(10 m/s, the product reward's limit and the gate's speed cap) and hold it there.

For every policy and rusher: its mean episode return under the product reward (unscaled;
the reward the gate-trained rows of the learning grid train on, at a scale) and the share
of its decision steps above the speed limit. Always-go has no speed limit where no conflict
is pending, and the product reward charges for it.

The last line printed is a JSON object with these figures per checkpoint.

    scripts/in_env.sh python scripts/gated_proposals.py --policies a/policy.pt b/policy.pt \
        --rushers 2.84
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[1]
_SRC = ROOT / 'ros2_ws' / 'src'
sys.path[:0] = [str(_SRC / 'intersection_sim'), str(_SRC / 'tmaml_planner')]

from intersection_sim.engine import SimConfig  # noqa: E402
from intersection_sim.reward import ACTION_MAX, ACTION_MIN, PRODUCT_REWARD  # noqa: E402
from intersection_sim.state import Outcome  # noqa: E402
from tmaml_planner.evaluation import BANKS, actor_policy  # noqa: E402
from tmaml_planner.metrics import summarize  # noqa: E402
from tmaml_planner.policies import ActorPolicy, make_policy  # noqa: E402
from tmaml_planner.rollout import (  # noqa: E402
    BatchPolicy,
    Episode,
    constant,
    ego_speeds,
    run_episodes,
)
from tmaml_planner.safety_gate import GateConfig, SafetyGate, check_margin  # noqa: E402

FULL = 2.9          # m/s^2: a proposal at or above this counts as full acceleration
UNDER_CAP = 9.5     # m/s: below the gate's 10 m/s cap


@dataclass(frozen=True)
class Options:
    """What to compare.

    Attributes:
        policies: checkpoints (.pt paths or shipped names).
        scenarios: the first this many seeds of the bank (at most the bank's size).
        bank: a bank of ``evaluation.BANKS`` (its seeds and traffic).
        gate_margin_before: s, the gate's margin before a vehicle (planner_node's
            ``gate_margin_before_s``).
        gate_margin_after: s, its margin after a vehicle (``gate_margin_after_s``).
        rushers: m/s^2, constant proposals also driven behind the gate besides always-go's
            3 m/s^2.
        limited_rushers: m/s^2, constant proposals held up to ``speed_limit``.
        speed_limit: m/s, the limit of ``limited_rushers`` and of the over-limit share.
    """

    policies: tuple[str, ...] = ()
    scenarios: int = 300
    bank: str = 'validation'
    gate_margin_before: float = 0.0
    gate_margin_after: float = 0.0
    rushers: tuple[float, ...] = ()
    limited_rushers: tuple[float, ...] = ()
    speed_limit: float = PRODUCT_REWARD.speed_limit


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


def reward_figures(episodes: Sequence[Episode], speeds: np.ndarray,
                   speed_limit: float) -> dict[str, float]:
    """Return the mean episode return and the share of decision steps above ``speed_limit``.

    The return is the one the episodes were driven under (:func:`drive`: the product
    reward); a step counts as above the limit from 0.05 m/s over it.
    """
    return {'product_return': float(np.mean([e.episode_return for e in episodes])),
            'over_limit_share': float((speeds > speed_limit + 0.05).mean())}


def drive(policy: BatchPolicy, k: int, seeds: Sequence[int], gate: SafetyGate,
          config: SimConfig, stable_slots: bool = False
          ) -> tuple[list[Episode], np.ndarray, np.ndarray]:
    """Run ``policy`` behind ``gate``; return its episodes, proposals and the ego speeds."""
    proposals: list[np.ndarray] = []
    speeds: list[np.ndarray] = []

    def act(states: np.ndarray, snaps: Any) -> np.ndarray:
        a = np.asarray(policy(states, snaps), dtype=np.float64)
        proposals.append(a)
        speeds.append(ego_speeds(snaps, len(a)))
        return a
    eps = run_episodes(seeds, act, k, config=config, stable_slots=stable_slots, gate=gate)
    return eps, np.concatenate(proposals), np.concatenate(speeds)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the comparison and print it."""
    opts = tyro.cli(Options, description=__doc__, args=argv)
    try:
        check_margin('--gate-margin-before', opts.gate_margin_before)
        check_margin('--gate-margin-after', opts.gate_margin_after)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    if not opts.policies and not opts.rushers and not opts.limited_rushers:
        raise SystemExit('nothing to compare: pass --policies (checkpoints), --rushers or '
                         '--limited-rushers (constant accelerations)')
    bad = [a for a in (*opts.rushers, *opts.limited_rushers)
           if not ACTION_MIN <= a <= ACTION_MAX]
    if bad:
        raise SystemExit(f'--rushers and --limited-rushers must be accelerations in '
                         f'[{ACTION_MIN:g}, {ACTION_MAX:g}] m/s^2, got {bad}')
    if opts.bank not in BANKS:
        raise SystemExit(f'--bank {opts.bank!r} is not a bank; one of {", ".join(BANKS)}')
    if not opts.speed_limit > 0:
        raise SystemExit(f'--speed-limit must be a speed above 0 m/s, got {opts.speed_limit}')
    gate = SafetyGate(GateConfig(margin_before=opts.gate_margin_before,
                                 margin_after=opts.gate_margin_after))
    bank = BANKS[opts.bank]
    seeds = bank.seeds()[:opts.scenarios]
    config = replace(bank.config(), reward=PRODUCT_REWARD)
    # Keyed '3' (m/s^2) and, held up to the limit, '3 up to 10 m/s'.
    runs = {f'{a:g}': drive(constant(a), 1, seeds, gate, config)
            for a in dict.fromkeys((ACTION_MAX, *opts.rushers))}
    runs |= {f'{a:g} up to {opts.speed_limit:g} m/s':
             drive(constant(a, up_to=opts.speed_limit), 1, seeds, gate, config)
             for a in dict.fromkeys(opts.limited_rushers)}
    rush = runs[f'{ACTION_MAX:g}'][0]      # always-go: what each checkpoint is compared with
    out: dict[str, Any] = {'gate': [opts.gate_margin_before, opts.gate_margin_after],
                           'bank': opts.bank, 'scenarios': len(seeds), 'policies': {},
                           'rushers': {}}
    print(f'behind the {opts.gate_margin_before:g} s / {opts.gate_margin_after:g} s gate, '
          f'{opts.bank} bank seeds {seeds[0]}-{seeds[-1]}; returns under the product reward, '
          f'over the limit: share of steps above {opts.speed_limit:g} m/s')
    for name, (eps, _, speeds) in runs.items():
        f = out['rushers'][name] = (rusher_figures(eps)
                                    | reward_figures(eps, speeds, opts.speed_limit))
        accel, _, limit = name.partition(' ')
        print(f'rusher at {accel} m/s^2{" " * bool(limit)}{limit}: mean episode time '
              f'{f["mean_episode_time_s"]:.3f} s, '
              f'pass {100 * f["pass_rate"]:.1f} %, collisions {100 * f["collision_rate"]:.1f} '
              f'%, vetoes per episode {f["vetoes_per_episode"]:.1f}, return '
              f'{f["product_return"]:.2f}, over the limit {100 * f["over_limit_share"]:.1f} %',
              flush=True)
    for spec in opts.policies:
        policy = make_policy(spec)
        if not isinstance(policy, ActorPolicy):
            raise SystemExit(f'{spec}: not a checkpoint; pass .pt files or shipped names')
        eps, proposals, speeds = drive(actor_policy(policy.actor), policy.k, seeds, gate, config,
                                       policy.stable_slots)
        r = (compare(eps, proposals, speeds, rush) | rusher_figures(eps)
             | reward_figures(eps, speeds, opts.speed_limit))
        out['policies'][spec] = r
        q = ', '.join(f'{x:+.2f}' for x in r['difference_quantiles_s'])
        print(f'{spec}\n'
              f'  mean episode time {r["mean_episode_time_s"]:.3f} s, pass '
              f'{100 * r["pass_rate"]:.1f} %, collisions {100 * r["collision_rate"]:.1f} %, '
              f'return {r["product_return"]:.2f}, over the limit '
              f'{100 * r["over_limit_share"]:.1f} %\n'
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

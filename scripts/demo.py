"""`make demo`: the simulator and planner nodes in closed loop over DDS, lockstep.

Prints a metrics table, writes the same figures as JSON and prints that file's path last.
The simulator records the run into a bag (rosbag2, MCAP) next to it; the JSON names it
(key ``bag``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from tmaml_planner.cli.launcher import LaunchError, run_closed_loop
from tmaml_planner.metrics import format_table, summarize
from tmaml_planner.policies import DEFAULT_POLICY

ROOT = Path(__file__).resolve().parents[1]


def _shown(path: Path) -> Path:
    """``path`` relative to the working directory when it lies below it."""
    try:
        return path.resolve().relative_to(Path.cwd().resolve())
    except ValueError:
        return path


def main() -> int:
    """Run the demo; return the exit code."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--policy', default=DEFAULT_POLICY,
                    help="'rule_based', a shipped checkpoint name or a .pt path")
    ap.add_argument('--episodes', type=int, default=30, help='scenarios in the bank')
    ap.add_argument('--seed', type=int, default=10_000, help='seed of the first scenario')
    ap.add_argument('--layouts', default='A', help='comma-separated layouts, e.g. A,B,C')
    ap.add_argument('--out', type=Path, default=None, help='output folder')
    args = ap.parse_args()
    out = args.out or ROOT / 'runs' / f'demo-{time.strftime("%Y%m%d-%H%M%S")}'
    bag = out / 'bag'
    t0 = time.monotonic()
    print(f'demo: {args.episodes} scenarios (seeds {args.seed}..'
          f'{args.seed + args.episodes - 1}), layouts {args.layouts}, policy {args.policy}, '
          f'sim_node + planner_node over DDS in lockstep', flush=True)
    try:
        results = run_closed_loop(out, policy=args.policy, episodes=args.episodes,
                                  seed=args.seed, layouts=args.layouts,
                                  extra_sim_params={'bag_path': str(bag)})
    except LaunchError as exc:
        print(f'demo failed: {exc}', file=sys.stderr)
        return 1
    if len(results) != args.episodes:
        print(f'demo failed: {len(results)} of {args.episodes} episodes finished; see {out}',
              file=sys.stderr)
        return 1
    policies = sorted({r['policy'] for r in results if r['policy']})
    summary = summarize(results, policy=','.join(policies) or args.policy)
    summary['wall_time_s'] = round(time.monotonic() - t0, 2)
    summary['seeds'] = [args.seed, args.seed + args.episodes - 1]
    summary['layouts'] = args.layouts
    summary['bag'] = str(_shown(bag))
    print(format_table([summary]))
    print(f'wall time {summary["wall_time_s"]:.1f} s; logs in {_shown(out)}')
    path = out / 'summary.json'
    path.write_text(json.dumps(summary, indent=2) + '\n')
    print(_shown(path))
    return 0


if __name__ == '__main__':
    sys.exit(main())

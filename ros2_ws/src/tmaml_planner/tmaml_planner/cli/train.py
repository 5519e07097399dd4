"""Command line of the online trainer: ``ros2 run tmaml_planner train ...``.

Config comes from defaults, then an optional YAML file (keys of TrainConfig, with
``ddpg:`` and ``maml:`` sub-dicts), then flags. Interrupt it and run the same command
again: it resumes from the last checkpoint in the output folder.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

import yaml

from tmaml_planner.learning.sim_training import ALGORITHMS, TrainConfig, Trainer, config_from_dict


def build_config(args: argparse.Namespace) -> TrainConfig:
    """Defaults, then the YAML file, then the flags."""
    d: dict[str, Any] = {}
    if args.config:
        loaded = yaml.safe_load(Path(args.config).read_text()) or {}
        if not isinstance(loaded, dict):
            raise ValueError(f'{args.config}: expected a mapping of TrainConfig keys')
        d.update(loaded)
    for key in ('algorithm', 'episodes', 'seed', 'k'):
        v = getattr(args, key)
        if v is not None:
            d[key] = v
    for item in args.set or []:
        if '=' not in item:
            raise ValueError(f'--set expects key=value, got {item!r}')
        key, text = item.split('=', 1)
        value = yaml.safe_load(text)
        if '.' in key:
            outer, inner = key.split('.', 1)
            d.setdefault(outer, {})[inner] = value
        else:
            d[key] = value
    return config_from_dict(d)


def main(argv: list[str] | None = None) -> int:
    """Train one model; return the exit code."""
    ap = argparse.ArgumentParser(prog='train', description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--algorithm', choices=ALGORITHMS)
    ap.add_argument('--config', help='YAML file of TrainConfig keys')
    ap.add_argument('--episodes', type=int, help='training episodes (default 2000)')
    ap.add_argument('--seed', type=int, help='run seed (default 0)')
    ap.add_argument('--k', type=int, help='frames per state (default 1 for ddpg, else 4)')
    ap.add_argument('--set', action='append', metavar='KEY=VALUE',
                    help='override any config key, e.g. --set ddpg.hidden=[128,128] '
                         '--set maml.first_order=true')
    ap.add_argument('--out', type=Path, help='output folder (default runs/train/<alg>-s<seed>)')
    ap.add_argument('--policy-out', type=Path, help='also write the final actor here')
    ap.add_argument('--no-progress', action='store_true', help='no progress bar')
    ap.add_argument('--no-tensorboard', action='store_true', help='no TensorBoard events')
    args = ap.parse_args(argv)
    try:
        cfg = build_config(args)
    except (ValueError, OSError, yaml.YAMLError) as exc:
        print(f'train: bad configuration: {exc}', file=sys.stderr)
        return 2
    out = args.out or Path('runs') / 'train' / f'{cfg.algorithm}-k{cfg.frames}-s{cfg.seed}'
    trainer = Trainer(cfg, out, tensorboard=not args.no_tensorboard)
    if trainer.resumed:
        print(f'train: resuming {out} at episode {trainer.state.episodes}', flush=True)
    (out / 'config.json').write_text(json.dumps(asdict(cfg), indent=2) + '\n')
    state = trainer.train(progress=not args.no_progress)
    policy = trainer.save_policy(out / 'policy.pt')
    if args.policy_out:
        trainer.save_policy(args.policy_out)
    print(f'train: {state.episodes} episodes, {state.env_steps} steps, '
          f'{state.wall_time:.0f} s; policy {policy}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

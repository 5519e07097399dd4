"""Copy trained policies into the package and record their pass rate on a small bank.

    python scripts/ship_checkpoints.py --preset quick

Writes ``ros2_ws/src/tmaml_planner/tmaml_planner/checkpoints/<name>.pt`` and
``manifest.json`` in the source tree (``make setup`` installs them); the test
``tests/test_shipped_checkpoints.py`` re-evaluates each one on the same bank and fails if
its pass rate dropped.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import tyro
from experiments import ROOT, make_preset, run_dir

from tmaml_planner.checkpoint import file_sha256
from tmaml_planner.evaluation import bank, evaluate, summary
from tmaml_planner.rollout import FINAL_BANK_100_SEED

SMALL_BANK = (FINAL_BANK_100_SEED, 20)
SOURCE_DIR = ROOT / 'ros2_ws/src/tmaml_planner/tmaml_planner/checkpoints'
NAMES = {'DDPG': 'ddpg', 'T-DDPG': 't_ddpg', 'T-MAML-DDPG': 't_maml_ddpg'}


@dataclass(frozen=True)
class ShipOptions:
    """Which runs to ship.

    Attributes:
        preset: the experiment preset the runs were trained in (scripts/experiments.py).
        seed: which training seed to ship.
    """

    preset: Literal['full', 'quick'] = 'full'
    seed: int = 0


def main(argv: Sequence[str] | None = None) -> None:
    """Ship the seed-0 policy of each main model of a preset."""
    args = tyro.cli(ShipOptions, description=__doc__, args=argv)
    preset = make_preset(args.preset)
    SOURCE_DIR.mkdir(parents=True, exist_ok=True)
    manifest = {}
    for run in preset.runs:
        if run.group != 'main' or run.seed != args.seed:
            continue
        name = NAMES[run.label]
        src = run_dir(args.preset, run) / 'policy.pt'
        dst = SOURCE_DIR / f'{name}.pt'
        shutil.copyfile(src, dst)
        s = summary(name, evaluate(str(dst), bank(*SMALL_BANK)))
        manifest[name] = {'file': dst.name, 'sha256': file_sha256(dst), 'label': run.label,
                          'preset': args.preset,
                          'training_episodes': preset.episodes, 'training_seed': run.seed,
                          'bank_first_seed': SMALL_BANK[0], 'bank_size': SMALL_BANK[1],
                          'pass_rate': s['pass_rate'], 'collision_rate': s['collision_rate']}
        print(f'{name}: pass {s["pass_rate"]:.2f}, collision {s["collision_rate"]:.2f}')
    path = SOURCE_DIR / 'manifest.json'
    path.write_text(json.dumps(manifest, indent=2) + '\n')
    print(path)


if __name__ == '__main__':
    main()

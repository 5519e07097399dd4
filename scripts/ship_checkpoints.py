"""Copy trained policies into the package and record their pass rate on a small bank.

    python scripts/ship_checkpoints.py --preset quick
    python scripts/ship_checkpoints.py --preset learning --name t_ddpg_gated

Writes ``ros2_ws/src/tmaml_planner/tmaml_planner/checkpoints/<name>.pt`` and its entry in
``manifest.json`` in the source tree (``make setup`` installs them; other entries are
kept); the test ``tests/test_shipped_checkpoints.py`` re-evaluates each one on the same
bank and fails if its pass rate dropped. ``full`` and ``quick`` ship each main model's
policy of one seed under the model's name (the paper's reproduction). ``learning`` ships
one run of issue 10's grid: the gated validation choice of the committed learning report
(``docs/results/learning/results.json``, among the rows with ``label`` when given), from
the archive in git, under a new ``name`` (also written into its metadata, the name the
planner reports); its entry records the gate it was trained behind and its figures on the
small bank behind that gate too.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro
from experiments import RESULTS, ROOT, Run, archive_dir, make_preset, run_dir

from tmaml_planner.checkpoint import file_sha256, load_checkpoint, save_checkpoint
from tmaml_planner.evaluation import bank, evaluate, summary
from tmaml_planner.policies import RULE_POLICIES, make_policy
from tmaml_planner.rollout import FINAL_BANK_100_SEED
from tmaml_planner.safety_gate import SafetyGate

SMALL_BANK = (FINAL_BANK_100_SEED, 20)
SOURCE_DIR = ROOT / 'ros2_ws/src/tmaml_planner/tmaml_planner/checkpoints'
NAMES = {'DDPG': 'ddpg', 'T-DDPG': 't_ddpg', 'T-MAML-DDPG': 't_maml_ddpg'}


@dataclass(frozen=True)
class ShipOptions:
    """Which runs to ship.

    Attributes:
        preset: the experiment preset the runs were trained in (scripts/experiments.py).
        seed: full / quick: which training seed to ship.
        name: learning: the shipped checkpoint's name (a new one: the models' own names
            are the paper's reproduction).
        label: learning: choose among the rows with this legend label only (None: every
            row of the report's gated ranking).
    """

    preset: Literal['full', 'quick', 'learning'] = 'full'
    seed: int = 0
    name: str | None = None
    label: str | None = None


def small_bank_figures(spec: str, prefix: str = '', gate: SafetyGate | None = None
                       ) -> dict[str, float]:
    """Pass and collision rates of ``spec`` on :data:`SMALL_BANK` (behind ``gate``)."""
    s = summary(spec, evaluate(spec, bank(*SMALL_BANK), gate=gate))
    return {f'{prefix}pass_rate': s['pass_rate'], f'{prefix}collision_rate': s['collision_rate']}


def ship_models(preset_name: str, seed: int) -> dict[str, dict]:
    """Ship each main model's policy of ``seed`` under the model's name."""
    preset = make_preset(preset_name)
    entries = {}
    for run in preset.runs:
        if run.group != 'main' or run.seed != seed:
            continue
        name = NAMES[run.label]
        dst = SOURCE_DIR / f'{name}.pt'
        shutil.copyfile(run_dir(preset_name, run) / 'policy.pt', dst)
        entries[name] = {'file': dst.name, 'sha256': file_sha256(dst), 'label': run.label,
                         'preset': preset_name, 'training_episodes': preset.episodes,
                         'training_seed': run.seed, 'bank_first_seed': SMALL_BANK[0],
                         'bank_size': SMALL_BANK[1], **small_bank_figures(str(dst))}
    return entries


def gated_choice(report: Path, label: str | None, runs: dict[str, Run]) -> str:
    """Return the run the learning report ranks first behind the gate (of ``label``'s rows).

    ``runs``: the learning preset's runs by name.
    """
    if not report.exists():
        raise SystemExit(f'no learning report at {report}: run experiments.py report '
                         f'--preset learning first')
    ranking = json.loads(report.read_text())['targets']['selected_gated']['ranking']
    if label is None and ranking[0]['run'] not in runs:
        raise SystemExit(f'the report ranks first {ranking[0]["run"]}, which the learning '
                         f'preset no longer has: run experiments.py report --preset learning')
    for row in ranking:     # best first
        run = runs.get(row['run'])
        if run is not None and label in (None, run.label):
            return row['run']
    labels = sorted({runs[r['run']].label for r in ranking if r['run'] in runs})
    raise SystemExit(f'no run of {label!r} in the gated ranking of the report; its rows: {labels}')


def ship_learning_run(name: str, label: str | None,
                      report: Path = RESULTS / 'learning' / 'results.json') -> dict[str, dict]:
    """Ship the learning report's gated choice (among ``label``'s rows) as ``name``."""
    if not re.fullmatch(r'[a-z][a-z0-9_]*', name):
        raise SystemExit(f'--name {name!r}: give a new lower-case name (letters, digits, _)')
    if name in NAMES.values() or name in RULE_POLICIES:
        raise SystemExit(f'--name {name!r}: give a new name; {sorted(NAMES.values())} belong '
                         f'to the paper reproduction, {sorted(RULE_POLICIES)} are the rules')
    runs = {r.name: r for r in make_preset('learning').runs}
    run = runs[gated_choice(report, label, runs)]
    src = archive_dir('learning', run) / 'policy.pt'
    if not src.exists():
        src = run_dir('learning', run) / 'policy.pt'
    dst = SOURCE_DIR / f'{name}.pt'
    # The run's policy under its shipped name, which the planner then reports (commands'
    # and episodes' ``policy``, the demo's table); the weights and the rest as trained.
    data = load_checkpoint(src)
    save_checkpoint(dst, {**data.pop('metadata'), 'name': name}, data)
    gate_cfg = make_policy(str(dst)).trained_gate
    gate = None if gate_cfg is None else {'margin_before': gate_cfg.margin_before,
                                          'margin_after': gate_cfg.margin_after}
    entry = {'file': dst.name, 'sha256': file_sha256(dst), 'label': run.label,
             'preset': 'learning', 'run': run.name,
             'training_episodes': dict(run.overrides).get('episodes'),
             'training_seed': run.seed, 'trained_gate': gate,
             'bank_first_seed': SMALL_BANK[0], 'bank_size': SMALL_BANK[1],
             **small_bank_figures(str(dst))}
    if gate_cfg is not None:
        entry.update(small_bank_figures(str(dst), 'gated_', SafetyGate(gate_cfg)))
    return {name: entry}


def main(argv: Sequence[str] | None = None) -> None:
    """Ship the chosen policies and update their manifest entries."""
    args = tyro.cli(ShipOptions, description=__doc__, args=argv)
    SOURCE_DIR.mkdir(parents=True, exist_ok=True)
    if args.preset == 'learning':
        if args.name is None:
            raise SystemExit('--preset learning needs --name (what to ship the checkpoint as)')
        entries = ship_learning_run(args.name, args.label)
    else:
        entries = ship_models(args.preset, args.seed)
    path = SOURCE_DIR / 'manifest.json'
    manifest = json.loads(path.read_text()) if path.exists() else {}
    manifest.update(entries)
    path.write_text(json.dumps(manifest, indent=2) + '\n')
    for name, e in entries.items():
        gated = (f'; behind its gate pass {e["gated_pass_rate"]:.2f}, collision '
                 f'{e["gated_collision_rate"]:.2f}' if 'gated_pass_rate' in e else '')
        print(f'{name}: pass {e["pass_rate"]:.2f}, collision {e["collision_rate"]:.2f}{gated}')
    print(path)


if __name__ == '__main__':
    main()

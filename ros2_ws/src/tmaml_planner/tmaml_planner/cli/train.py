"""Command line of the online trainer: ``ros2 run tmaml_planner train ...``.

Config comes from TrainConfig's defaults, then an optional YAML file (``--config``, keys of
TrainConfig with ``ddpg:`` and ``maml:`` sub-dicts), then the flags, one per field
(``--episodes 40 --maml.first-order --ddpg.hidden 64 64``). ``--help`` lists them all with
their defaults (the file's values when ``--config`` is given). Interrupt it and run the same
command again: it resumes from the last checkpoint in the output folder.

``--seeds 0 1 2 3 4`` trains those seeds of the configuration together, as one vectorised
population in one process (``--device cuda`` when a GPU is present); each seed is the same
run as alone and writes its own folder: ``<out>/s<seed>``, or
``runs/train/<algorithm>-k<frames>-s<seed>`` without ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated

import torch
import tyro
import yaml

from tmaml_planner.checkpoint import NonFiniteWeightsError
from tmaml_planner.learning.bag_training import load_train_config
from tmaml_planner.learning.population import PopulationTrainer
from tmaml_planner.learning.sim_training import TrainConfig, Trainer

PROG = 'train'


@dataclass(frozen=True)
class TrainCommand:
    """Train one model (DDPG, T-DDPG or T-MAML-DDPG) in the simulator.

    Attributes:
        train: the training run (TrainConfig); its flags carry no prefix.
        config: YAML file of TrainConfig keys, the base that the other flags override.
        out: output folder (None: runs/train/<algorithm>-k<frames>-s<seed>).
        policy_out: also write the final actor here (None: only <out>/policy.pt).
        progress: show a progress bar.
        tensorboard: write TensorBoard events into <out>/tb.
        seeds: train these seeds together as one population (in place of the run
            seed); None: the single run.
        device: torch device of a population ('cpu' or 'cuda').
        outs: with --seeds, one output folder per seed, in their order (in place of
            <out>/s<seed>).
    """

    train: Annotated[TrainConfig, tyro.conf.arg(name='')] = field(default_factory=TrainConfig)
    config: Path | None = None
    out: Path | None = None
    policy_out: Path | None = None
    progress: bool = True
    tensorboard: bool = True
    seeds: tuple[int, ...] | None = None
    device: str = 'cpu'
    outs: tuple[Path, ...] | None = None


def parse_args(argv: Sequence[str] | None = None) -> TrainCommand:
    """Defaults, then the ``--config`` YAML file, then the flags.

    Raises:
        ValueError: unknown keys or bad values in the file or the flags.
        OSError: an unreadable file.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument('--config', type=Path, default=None)
    path = pre.parse_known_args(argv)[0].config
    base = TrainCommand(train=load_train_config(path), config=path)
    return tyro.cli(TrainCommand, prog=PROG, description=__doc__, args=argv, default=base)


def main(argv: Sequence[str] | None = None) -> int:
    """Train one model; return the exit code.

    0 (also after ``--help``), 2 on a bad configuration, 1 when the networks turned NaN or
    inf (nothing NaN is written; the last good state and policy stay).
    """
    try:
        cmd = parse_args(argv)
    except SystemExit as exc:         # --help, or a flag tyro refused (it printed why)
        return int(exc.code or 0)
    except (ValueError, OSError, yaml.YAMLError) as exc:
        print(f'{PROG}: bad configuration: {exc}', file=sys.stderr)
        return 2
    cfg = cmd.train
    if cmd.seeds:
        return _population(cmd, list(cmd.seeds))
    if cmd.outs:
        print(f'{PROG}: --outs goes with --seeds; one run takes --out', file=sys.stderr)
        return 2
    out = cmd.out or Path('runs') / 'train' / f'{cfg.algorithm}-k{cfg.frames}-s{cfg.seed}'
    trainer = Trainer(cfg, out, tensorboard=cmd.tensorboard)
    if trainer.resumed:
        print(f'{PROG}: resuming {out} at episode {trainer.state.episodes}', flush=True)
    (out / 'config.json').write_text(json.dumps(asdict(cfg), indent=2) + '\n')
    try:
        state = trainer.train(progress=cmd.progress)
        policy = trainer.save_policy(out / 'policy.pt')
        if cmd.policy_out:
            trainer.save_policy(cmd.policy_out)
    except NonFiniteWeightsError as exc:     # the run diverged; the last good files stay
        print(f'{PROG}: training diverged: {exc}', file=sys.stderr)
        return 1
    print(f'{PROG}: {state.episodes} episodes, {state.env_steps} steps, '
          f'{state.wall_time:.0f} s; policy {policy}')
    return 0


def _population(cmd: TrainCommand, seeds: list[int]) -> int:
    """Train ``seeds`` as one population; each member writes its own folder."""
    cfg = cmd.train
    if cmd.outs is not None and len(cmd.outs) != len(seeds):
        print(f'{PROG}: --outs names {len(cmd.outs)} folders for {len(seeds)} seeds; give one '
              f'per seed', file=sys.stderr)
        return 2
    outs = list(cmd.outs) if cmd.outs else [
        cmd.out / f's{s}' if cmd.out else
        Path('runs') / 'train' / f'{cfg.algorithm}-k{cfg.frames}-s{s}' for s in seeds]
    if cmd.policy_out:
        print(f'{PROG}: --policy-out names one file; a population writes <folder>/policy.pt '
              f'per seed', file=sys.stderr)
        return 2
    if cmd.device.startswith('cuda') and not torch.cuda.is_available():
        print(f'{PROG}: --device {cmd.device}: no CUDA device here', file=sys.stderr)
        return 2
    try:
        pop = PopulationTrainer(cfg, seeds, outs, device=cmd.device,
                                tensorboard=cmd.tensorboard)
    except ValueError as exc:
        print(f'{PROG}: bad configuration: {exc}', file=sys.stderr)
        return 2
    if pop.resumed:
        print(f'{PROG}: resuming {len(outs)} seeds at episode {pop.episodes}', flush=True)
    for m in pop.members:
        (m.out / 'config.json').write_text(json.dumps(asdict(m.cfg), indent=2) + '\n')
    try:
        states = pop.train(progress=cmd.progress)
        policies = [pop.save_policy(i, m.out / 'policy.pt') for i, m in enumerate(pop.members)]
    except NonFiniteWeightsError as exc:
        print(f'{PROG}: training diverged: {exc}', file=sys.stderr)
        return 1
    for s, st, policy in zip(seeds, states, policies, strict=True):
        print(f'{PROG}: seed {s}: {st.episodes} episodes, {st.env_steps} steps, '
              f'{st.wall_time:.0f} s; policy {policy}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

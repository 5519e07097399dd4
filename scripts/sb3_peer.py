"""Stable-Baselines3's TD3 and DDPG on our simulator: the check of our implementations.

An independent implementation trained on the same states, scenarios and budget as our
models (issue 10, item 4). ``train`` runs SB3 on :mod:`tmaml_planner.gym_env`'s environment
(``tmaml/UnprotectedLeftTurn-v0`` with the k-frame state of T-DDPG, k = 4; DDPG's k = 1
with ``--k 1``), on our training scenarios (``training_seed(seed, i)`` for episode ``i``) and
for the same number of episodes, with the settings of our ``cleanrl`` preset where SB3 has
them: 128-128 networks, batch 128, Adam at 3e-4, gamma 0.99, tau 0.005, one gradient step per
environment step after 10,000 random steps, Gaussian exploration of 0.9 m/s^2 std
(SB3 adds its noise in the [-1, 1] scaled space: 0.2 of the 4.5 m/s^2 half range). TD3 keeps
SB3's own defaults for its delay and target smoothing (2, 0.2, 0.5), as our ``ddpg.td3``.

SB3's actor is ``tanh(mlp(s))`` rescaled to [-6, 3]: the network of our ``Actor``, so the
trained actor is exported as a planner checkpoint (``policy.pt``). planner_node, ``bag_eval``
and ``experiments.py`` run it as they run ours; ``eval`` scores it on the test banks.

    scripts/in_env.sh python scripts/sb3_peer.py train --algo td3 --seed 0
    scripts/in_env.sh python scripts/sb3_peer.py eval runs/sb3/td3-k4-s0/policy.pt

A killed ``train`` resumes from its last checkpoint with the same command (``Train``).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
_SRC = ROOT / 'ros2_ws' / 'src'
sys.path[:0] = [str(_SRC / 'intersection_sim'), str(_SRC / 'tmaml_planner')]

from tmaml_planner.checkpoint import make_metadata, save_checkpoint  # noqa: E402
from tmaml_planner.evaluation import bank, evaluate, summary  # noqa: E402
from tmaml_planner.gym_env import make_env  # noqa: E402
from tmaml_planner.policies import ActorPolicy  # noqa: E402
from tmaml_planner.rollout import (  # noqa: E402
    FINAL_BANK_1000_SEED,
    FINAL_BANK_3000_SEED,
    training_seed,
)

RUNS = ROOT / 'runs' / 'sb3'
RESULTS = ROOT / 'docs' / 'results' / 'sb3'
NOISE_SCALED = 0.2          # SB3's action space is [-1, 1]: 0.2 x 4.5 m/s^2 = 0.9 m/s^2


@dataclass(frozen=True)
class Train:
    """Train SB3's TD3 or DDPG on the simulator and export its actor.

    Attributes:
        algo: td3 or ddpg (SB3's).
        seed: run seed (SB3's networks and noise; our training scenarios of that seed).
        episodes: training budget in episodes (ours: 2000).
        k: frames per state (4, T-DDPG's; 1, DDPG's).
        learning_starts: random steps before learning (our cleanrl preset's 10,000).
        hidden: hidden layer sizes of actor and critics.
        out: output folder (default runs/sb3/<algo>-k<k>-s<seed>).
        torch_threads: torch threads.
        checkpoint_every: write a resume checkpoint every this many episodes (0: none). The
            same command on the same folder resumes from the last one, and the resumed run
            is the run that was not interrupted (the model with its optimisers, the replay
            buffer, every random generator SB3 draws from, and the episode counter).
    """

    algo: Literal['td3', 'ddpg'] = 'td3'
    seed: int = 0
    episodes: int = 2000
    k: int = 4
    learning_starts: int = 10_000
    hidden: tuple[int, ...] = (128, 128)
    out: Path | None = None
    torch_threads: int = 1
    checkpoint_every: int = 100


@dataclass(frozen=True)
class Eval:
    """Score an exported policy on the 1000- and the 3000-scenario test banks.

    Attributes:
        policy: a policy.pt written by ``train``.
        banks: bank sizes to run (1000: seeds 600000-, 3000: seeds 900000-).
        record: also write docs/results/sb3/<run folder>.json (the README's figures) and
            keep the policy in git as docs/results/sb3/<run folder>/policy.pt, where the
            ``cleanrl`` and ``learning`` reports find it (their SB3 rows).
    """

    policy: tyro.conf.Positional[Path]
    banks: tuple[int, ...] = (1000, 3000)
    record: bool = True


def export_actor(model: object, path: Path, algo: str, k: int, hidden: tuple[int, ...],
                 **extra: object) -> Path:
    """Write an SB3 TD3/DDPG actor as a planner checkpoint (our ``Actor``'s layout).

    SB3's ``actor.mu`` is ``Linear, ReLU, ..., Linear, Tanh``; ours is the same ``Linear``
    layers (``net.0``, ``net.2``, ...) with the tanh and the rescaling in ``forward``.
    """
    mu = model.actor.mu  # type: ignore[attr-defined]
    linears = [m for m in mu if isinstance(m, torch.nn.Linear)]
    if len(linears) != len(hidden) + 1:
        raise ValueError(f'the SB3 actor has {len(linears)} linear layers, expected '
                         f'{len(hidden) + 1} for hidden {hidden}')
    state = {}
    for i, lin in enumerate(linears):
        state[f'net.{2 * i}.weight'] = lin.weight.detach().cpu().clone()
        state[f'net.{2 * i}.bias'] = lin.bias.detach().cpu().clone()
    meta = make_metadata('t_ddpg' if k > 1 else 'ddpg', k, hidden, 'relu',
                         name=f'sb3_{algo}', peer='stable-baselines3', **extra)
    return save_checkpoint(path, meta, {'actor': state})


RESUME = 'resume.json'           # names the last complete checkpoint folder, written last


def _run_key(args: Train) -> dict[str, object]:
    """Return what makes two invocations the same run (a checkpoint resumes only its own)."""
    return {'algo': args.algo, 'seed': args.seed, 'episodes': args.episodes, 'k': args.k,
            'learning_starts': args.learning_starts, 'hidden': list(args.hidden)}


def _rng_state(model: object) -> dict[str, object]:
    """Return the state of every generator SB3's training draws from."""
    import random
    return {'python': random.getstate(), 'numpy': np.random.get_state(),
            'torch': torch.get_rng_state(),
            'action_space': model.action_space.np_random.bit_generator.state}  # type: ignore[attr-defined]


def _set_rng_state(model: object, state: dict[str, object]) -> None:
    import random
    random.setstate(state['python'])  # type: ignore[arg-type]
    np.random.set_state(state['numpy'])  # type: ignore[arg-type]
    torch.set_rng_state(state['torch'])  # type: ignore[arg-type]
    model.action_space.np_random.bit_generator.state = state['action_space']  # type: ignore[attr-defined]


def _make_checkpointer(out: Path, key: dict[str, object], every: int, done_before: int,
                       wall_before: float, t0: float) -> object:
    """Return the SB3 callback that writes a resume checkpoint every ``every`` episodes.

    A checkpoint is taken when the next step's collection starts after an episode ended
    (``on_rollout_start``): the last transition is stored, its gradient step taken, and no
    random number of the next step drawn yet. Each goes to its own folder; ``resume.json``
    is replaced (atomically) only once the folder is complete, then the older one removed.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class Checkpointer(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.episodes = done_before
            self.pending = False

        def _on_step(self) -> bool:
            ended = int(np.sum(self.locals['dones']))
            if ended:
                self.episodes += ended
                self.pending = every > 0 and self.episodes % every == 0
            return True

        def _on_rollout_start(self) -> None:
            if self.pending:
                self.pending = False
                save_checkpoint_folder(out, self.model, key, self.episodes,
                                       wall_before + time.monotonic() - t0)

    return Checkpointer()


def save_checkpoint_folder(out: Path, model: object, key: dict[str, object], episodes: int,
                           wall: float) -> Path:
    """Write the model, replay buffer and generators after ``episodes`` episodes."""
    folder = out / f'checkpoint-{episodes}'
    tmp = out / f'.checkpoint-{episodes}.tmp'
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model.save(tmp / 'model.zip')  # type: ignore[attr-defined]
    model.save_replay_buffer(tmp / 'replay.pkl')  # type: ignore[attr-defined]
    # SB3's save leaves out the next state; it is kept to check the resumed environment.
    torch.save({'rng': _rng_state(model), 'last_obs': model._last_obs},  # type: ignore[attr-defined]
               tmp / 'state.pt')
    shutil.rmtree(folder, ignore_errors=True)
    os.replace(tmp, folder)
    old = _resume_info(out)
    _write_resume(out, {'run': key, 'episodes': episodes, 'folder': folder.name,
                        'wall_time_s': round(wall, 3)})
    if old and old['folder'] != folder.name:
        shutil.rmtree(out / str(old['folder']), ignore_errors=True)
    return folder


def _write_resume(out: Path, info: dict[str, object]) -> None:
    """Replace ``resume.json`` atomically."""
    tmp = out / f'.{RESUME}.tmp'
    tmp.write_text(json.dumps(info, indent=2) + '\n')
    os.replace(tmp, out / RESUME)


def _resume_info(out: Path) -> dict[str, object] | None:
    path = out / RESUME
    if not path.exists():
        return None
    try:
        info = json.loads(path.read_text())
        if not info.get('finished') and not (out / info['folder'] / 'model.zip').exists():
            raise KeyError('folder')
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise SystemExit(f'{path}: not a resume checkpoint this script wrote ({exc!r}); '
                         f'delete {out} to train the run from the start') from None
    return info


def train(args: Train) -> Path:
    """Train, save SB3's model (``model.zip``) and the planner checkpoint (``policy.pt``).

    Resumes from the folder's last checkpoint when there is one (see ``checkpoint_every``).
    A checkpoint of another run (algorithm, seed, budget, k, warm-up or networks) is
    refused with what differs.
    """
    from stable_baselines3 import DDPG, TD3
    from stable_baselines3.common.callbacks import CallbackList, StopTrainingOnMaxEpisodes
    from stable_baselines3.common.noise import NormalActionNoise
    torch.set_num_threads(args.torch_threads)
    out = args.out or RUNS / f'{args.algo}-k{args.k}-s{args.seed}'
    out.mkdir(parents=True, exist_ok=True)
    key = _run_key(args)
    for stale in out.glob('.checkpoint-*.tmp'):      # a write the last process did not finish
        shutil.rmtree(stale)
    info = _resume_info(out)
    if info is not None and info['run'] != key:
        diff = {k: (info['run'].get(k), v) for k, v in key.items()  # type: ignore[union-attr]
                if info['run'].get(k) != v}  # type: ignore[union-attr]
        raise SystemExit(f'{out} holds a checkpoint of another run (checkpoint, asked: '
                         f'{diff}); pass the same options, or another --out, or delete '
                         f'{out / RESUME} to train from the start')
    if info is not None and info.get('finished') and (out / 'policy.pt').exists():
        print(f'sb3 {args.algo} seed {args.seed}: already trained ({out / "policy.pt"}); '
              f'delete {out} to train it again')
        return out / 'policy.pt'
    done = int(info['episodes']) if info else 0  # type: ignore[call-overload]
    env = make_env(args.k, scenario_seeds=lambda i: training_seed(args.seed, i))
    cls = TD3 if args.algo == 'td3' else DDPG
    if info is None:
        model = cls('MlpPolicy', env, learning_rate=3e-4, buffer_size=300_000,
                    learning_starts=args.learning_starts, batch_size=128, tau=0.005,
                    gamma=0.99, train_freq=1, gradient_steps=1,
                    action_noise=NormalActionNoise(np.zeros(1), NOISE_SCALED * np.ones(1)),
                    policy_kwargs={'net_arch': list(args.hidden)}, seed=args.seed,
                    verbose=0, device='cpu')
        wall_before = 0.0
    else:
        folder = out / str(info['folder'])
        model = cls.load(folder / 'model.zip', env=env, device='cpu')
        model.load_replay_buffer(folder / 'replay.pkl')
        state = torch.load(folder / 'state.pt', weights_only=False)
        # The next episode's first state, as the run that was not interrupted has it: the
        # environment starts that episode again (its counter set back to it).
        env.unwrapped.episodes = done
        model._last_obs = model.env.reset()
        if not np.array_equal(state['last_obs'], model._last_obs):
            raise SystemExit(f'{folder}: the environment does not start episode {done} as '
                             f'the checkpointed run did (another simulator version?); delete '
                             f'{out / RESUME} to train from the start')
        _set_rng_state(model, state['rng'])
        wall_before = float(info['wall_time_s'])  # type: ignore[arg-type]
        print(f'sb3 {args.algo} seed {args.seed}: resuming after episode {done} '
              f'({model.num_timesteps} steps) from {folder}', flush=True)
    t0 = time.monotonic()
    if done < args.episodes:
        stop = StopTrainingOnMaxEpisodes(args.episodes - done)
        saver = _make_checkpointer(out, key, args.checkpoint_every, done, wall_before, t0)
        model.learn(total_timesteps=(args.episodes - done) * 300,   # 300 steps at most
                    callback=CallbackList([saver, stop]), reset_num_timesteps=info is None)
    wall = wall_before + time.monotonic() - t0
    model.save(out / 'model.zip')
    path = export_actor(model, out / 'policy.pt', args.algo, args.k, args.hidden,
                        seed=args.seed, episodes=args.episodes,
                        env_steps=int(model.num_timesteps), wall_time_s=round(wall, 1))
    if args.checkpoint_every > 0 or info is not None:
        _write_resume(out, {'run': key, 'episodes': args.episodes, 'finished': True,
                            'folder': None, 'wall_time_s': round(wall, 3)})
        for old in out.glob('checkpoint-*'):
            shutil.rmtree(old)
    print(f'sb3 {args.algo} seed {args.seed}: {args.episodes} episodes, '
          f'{model.num_timesteps} steps, {wall:.0f} s; policy {path}')
    return path


def score(args: Eval) -> dict[str, object]:
    """Evaluate on the banks; print and write ``eval.json`` beside the policy.

    With ``record``, the same into ``docs/results/sb3/<run folder>.json``, with the run's
    metadata (seed, episodes, steps, training wall time), and the policy into
    ``docs/results/sb3/<run folder>/policy.pt`` (written under a temporary name, then
    renamed): ``runs/`` does not outlive the machine, the archive does.
    """
    firsts = {1000: FINAL_BANK_1000_SEED, 3000: FINAL_BANK_3000_SEED}
    results = {}
    for n in args.banks:
        if n not in firsts:
            raise SystemExit(f'--banks: {n} is not a test bank; use 1000 and/or 3000')
        results[str(n)] = summary(str(args.policy),
                                  evaluate(str(args.policy), bank(firsts[n], n)))
    path = args.policy.parent / 'eval.json'
    path.write_text(json.dumps(results, indent=2) + '\n')
    print(json.dumps(results, indent=2))
    if args.record:
        meta = ActorPolicy(args.policy).metadata
        keep = ('name', 'peer', 'seed', 'episodes', 'env_steps', 'wall_time_s', 'k')
        out = RESULTS / f'{args.policy.parent.name}.json'
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({'run': {k: meta.get(k) for k in keep}, 'banks': results},
                                  indent=2) + '\n')
        print(out, keep_policy(args.policy), sep='\n')
    return results


def keep_policy(policy: Path, results: Path | None = None) -> Path:
    """Copy a run's policy.pt to ``<results>/<run folder>/policy.pt`` (atomically).

    ``results`` is ``docs/results/sb3`` by default, where the reports at CleanRL's ratio
    find it (their SB3 rows); ``runs/`` does not outlive the machine, the archive in git
    does.
    """
    kept = (results or RESULTS) / policy.parent.name / 'policy.pt'
    kept.parent.mkdir(parents=True, exist_ok=True)
    tmp = kept.with_name('.policy.pt.tmp')
    shutil.copyfile(policy, tmp)
    os.replace(tmp, kept)
    return kept


def main(argv: list[str] | None = None) -> None:
    """Parse the command line and run."""
    cmd = tyro.extras.subcommand_cli_from_dict({'train': Train, 'eval': Eval},
                                               description=__doc__, args=argv)
    if isinstance(cmd, Train):
        train(cmd)
    else:
        score(cmd)


if __name__ == '__main__':
    main()

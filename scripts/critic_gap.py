"""Does a trained critic see what full acceleration buys? Its Q against a rusher's action.

A diagnosis, not a benchmark or a test. For a run's ``networks.pt`` (archived with every
finished run in ``docs/results/<preset>/runs/<run>/``) or its ``train_state.pt`` (in
``runs/``; either holds the actor and the critics, planner checkpoints no critic), the
actor drives the first ``--scenarios`` seeds of the validation bank (800000-; no test bank
shares them) behind the gate it trained behind (the planner node's default gate for a run
trained without one). In every state it met, three actions are put to its first critic:

* the actor's own, ``pi(s)``;
* the held rusher's, ``min(3, (limit - v) / dt)``: full acceleration up to the speed limit
  (10 m/s by default), which behind the 0 s / 0 s gate is faster than every gate-trained
  run and scores better under their reward (``scripts/gated_proposals.py
  --limited-rushers 3``);
* the critic's own best of 91 actions from -6 to 3 m/s^2 (0.1 apart).

Printed per run: the share of states where the rusher's action is more than 0.5 m/s^2
above the actor's; of those, the share where the critic values the actor's action more,
and the median size of the critic's difference between the two; the share of states
where the critic's best action is more than 0.5 m/s^2 above the actor's (the actor short
of its own critic's maximum); and the same shares between 5 and 9.5 m/s. Q differences are
also given in seconds of the run's reward when it has a time cost (the product
rewards: ``time_cost / dt`` per second, times ``reward_scale``).

The last line printed is a JSON object with these figures per run.

    scripts/in_env.sh python scripts/critic_gap.py \
        --states docs/results/learning/runs/<run>/networks.pt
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

from intersection_sim.reward import ACTION_MAX, ACTION_MIN, REWARDS, EpisodeLimits  # noqa: E402
from tmaml_planner.checkpoint import CheckpointError  # noqa: E402
from tmaml_planner.evaluation import BANKS, actor_policy  # noqa: E402
from tmaml_planner.learning.agents import DDPG  # noqa: E402
from tmaml_planner.learning.few_shot import load_networks  # noqa: E402
from tmaml_planner.learning.sim_training import TrainConfig  # noqa: E402
from tmaml_planner.rollout import accel_up_to, ego_speeds, run_episodes  # noqa: E402
from tmaml_planner.safety_gate import GateConfig, SafetyGate  # noqa: E402

GRID = np.round(np.linspace(ACTION_MIN, ACTION_MAX, 91), 6)   # m/s^2, 0.1 apart
SHORT = 0.5                 # m/s^2: an action this much below another falls short of it
MID = (5.0, 9.5)            # m/s: the speeds where gate-trained actors taper off


@dataclass(frozen=True)
class Options:
    """What to look at.

    Attributes:
        states: runs' ``networks.pt`` or ``train_state.pt`` files.
        scenarios: the first this many seeds of the validation bank.
        speed_limit: m/s, the held rusher's speed.
    """

    states: tuple[str, ...] = ()
    scenarios: int = 100
    speed_limit: float = 10.0


def held_rusher(speeds: np.ndarray, limit: float, dt: float = EpisodeLimits().dt
                ) -> np.ndarray:
    """Return the held rusher's action at these speeds (``rollout.constant(3, up_to=limit)``)."""
    return accel_up_to(ACTION_MAX, speeds, limit, dt)


def seconds_per_q(cfg: TrainConfig) -> float | None:
    """Return the seconds of the run's reward per unit of Q (None: no time cost)."""
    per_second = REWARDS[cfg.reward].time_cost / EpisodeLimits().dt * cfg.reward_scale
    return 1.0 / per_second if per_second > 0 else None


def gap_figures(pi: np.ndarray, rush: np.ndarray, q_pi: np.ndarray, q_rush: np.ndarray,
                best: np.ndarray, speeds: np.ndarray, seconds: float | None
                ) -> dict[str, Any]:
    """Return the figures of the module docstring from per-state arrays."""
    short = rush - pi > SHORT
    above = best - pi > SHORT
    mid = (speeds >= MID[0]) & (speeds < MID[1])
    gap = np.abs(q_pi - q_rush)[short]
    median_gap = float(np.median(gap)) if len(gap) else None

    def share(mask: np.ndarray, of: np.ndarray | None = None) -> float | None:
        sel = mask if of is None else mask[of]
        return float(sel.mean()) if len(sel) else None
    return {'states': len(pi),
            'rusher_above_share': share(short),
            'critic_prefers_actor_share': share(q_pi > q_rush, short),
            'median_q_gap': median_gap,
            'median_q_gap_s': (None if median_gap is None or seconds is None
                               else median_gap * seconds),
            'critic_best_above_share': share(above),
            'mid_speed_rusher_above_share': share(short, mid),
            'mid_speed_critic_prefers_actor_share': share(q_pi > q_rush, short & mid),
            'mid_speed_critic_best_above_share': share(above, mid)}


def critic_values(agent: DDPG, states: torch.Tensor, actions: np.ndarray) -> np.ndarray:
    """Return the first critic's Q of each state and its action."""
    a = torch.as_tensor(actions, dtype=torch.float32)[:, None]
    with torch.no_grad():
        return agent.critic(states, a)[:, 0].numpy()


def critic_best(agent: DDPG, states: torch.Tensor) -> np.ndarray:
    """Return the action of :data:`GRID` that the first critic values most, per state."""
    q = np.stack([critic_values(agent, states, np.full(len(states), a)) for a in GRID], 1)
    return GRID[q.argmax(1)]


def drive(agent: DDPG, cfg: TrainConfig, seeds: Sequence[int]
          ) -> tuple[np.ndarray, np.ndarray]:
    """Run the actor behind its gate; return the states it met and the ego speeds there."""
    gate = SafetyGate(cfg.gate if cfg.train_gate else GateConfig())
    states: list[np.ndarray] = []
    speeds: list[np.ndarray] = []

    actor = actor_policy(agent.actor)

    def act(s: np.ndarray, snaps: Any) -> np.ndarray:
        states.append(s.copy())
        speeds.append(ego_speeds(snaps, len(s)))
        return actor(s, snaps)
    run_episodes(seeds, act, cfg.frames, stable_slots=cfg.stable_slots, gate=gate)
    return np.concatenate(states), np.concatenate(speeds)


def _pc(x: float | None) -> str:
    return '-' if x is None else f'{100 * x:.1f} %'


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the diagnosis and print it."""
    opts = tyro.cli(Options, description=__doc__, args=argv)
    if not opts.states:
        raise SystemExit("nothing to look at: pass --states (runs' networks.pt or "
                         "train_state.pt files)")
    if not opts.speed_limit > 0:
        raise SystemExit(f'--speed-limit must be a speed above 0 m/s, got {opts.speed_limit}')
    seeds = BANKS['validation'].seeds()[:opts.scenarios]
    out: dict[str, Any] = {'scenarios': len(seeds), 'speed_limit': opts.speed_limit,
                           'runs': {}}
    for path in opts.states:
        try:
            agent, cfg = load_networks(path)
        except (ValueError, OSError, CheckpointError) as e:
            raise SystemExit(str(e) if str(path) in str(e) else f'{path}: {e}') from None
        states, speeds = drive(agent, cfg, seeds)
        s = torch.as_tensor(states)
        with torch.no_grad():
            pi = agent.actor(s)[:, 0].numpy().astype(np.float64)
        rush = held_rusher(speeds, opts.speed_limit)
        f = out['runs'][path] = gap_figures(
            pi, rush, critic_values(agent, s, pi), critic_values(agent, s, rush),
            critic_best(agent, s), speeds, seconds_per_q(cfg))

        gap = '-' if f['median_q_gap'] is None else f"{f['median_q_gap']:.2e}"
        if f['median_q_gap_s'] is not None:
            gap += f" ({f['median_q_gap_s']:.4f} s)"
        print(f"{path}\n  {f['states']} states; the rusher's action more than {SHORT} m/s^2 "
              f"above the actor's in {_pc(f['rusher_above_share'])} (5-9.5 m/s: "
              f"{_pc(f['mid_speed_rusher_above_share'])}); there the critic prefers the "
              f"actor's in {_pc(f['critic_prefers_actor_share'])} (5-9.5 m/s: "
              f"{_pc(f['mid_speed_critic_prefers_actor_share'])}), median |Q difference| {gap}"
              f"\n  the critic's best action more than {SHORT} m/s^2 above the actor's in "
              f"{_pc(f['critic_best_above_share'])} (5-9.5 m/s: "
              f"{_pc(f['mid_speed_critic_best_above_share'])})", flush=True)
    print(json.dumps(out))
    return out


if __name__ == '__main__':
    main()

"""What a collision risk can buy under each reward, discounted as the critic sees it.

The critic of every model learns discounted returns (``DDPGConfig.gamma``, 0.99 per 0.1 s
step: a 10 s horizon). For a decision "go now through a gap" against "wait", this script
prints the discounted value each reward gives to the time saved and to a collision, and the
collision probability at which going stops paying (the break-even risk):

* going now passes after ``--pass-s`` seconds; waiting passes ``--wait-s`` seconds later,
  or (the most a risk can ever buy) never goes. The trainers treat the 30 s limit as a
  truncation and bootstrap through it, and the state has no clock, so to the critic never
  going is standing forever; the timeout penalty is left out;
* a collision, if it happens, happens ``--collision-s`` seconds after the decision;
* the ego standing still is ``v = 0``; driving is at the paper's desired speed (so its
  speed term is 0) and under the product's speed limit; the comfort term is left out.

These are closed forms of geometric sums, checked against the summed series in
``tests/test_reward.py``.

    scripts/in_env.sh python scripts/reward_stakes.py            # the table, as Markdown
    scripts/in_env.sh python scripts/reward_stakes.py --product-collision -1000 -3000
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace

import tyro

from intersection_sim.reward import REWARDS, EpisodeLimits, RewardConfig
from tmaml_planner.learning.agents import DDPGConfig


def discounted_sum(per_step: float, start: int, steps: int, gamma: float) -> float:
    """Return ``sum(per_step * gamma**i for i in range(start, start + steps))``."""
    if steps <= 0:
        return 0.0
    if gamma == 1.0:
        return per_step * steps
    return per_step * gamma ** start * (1.0 - gamma ** steps) / (1.0 - gamma)


def stakes(reward: RewardConfig, gamma: float, pass_s: float, wait_s: float,
           collision_s: float, limits: EpisodeLimits | None = None) -> dict[str, float]:
    """Return the discounted stakes of going now against waiting under ``reward``.

    Keys: ``go`` (the return of going now and passing after ``pass_s``), ``wait`` (waiting
    ``wait_s`` standing, then the same drive), ``never`` (standing forever: the critic's
    value of never going, as it bootstraps through the time limit), ``collision`` (a
    collision ``collision_s`` after the decision, the time cost paid until then), the gains
    ``gain_wait = go - wait`` and ``gain_never = go - never``, and the break-even risks
    ``breakeven_wait`` and ``breakeven_never``: the collision probability ``p`` at which
    ``(1 - p) go + p collision`` equals the alternative. A terminal reward comes with the
    last step's reward: after ``n`` steps it is discounted by ``gamma ** (n - 1)``.
    """
    if not 0.0 < gamma < 1.0:
        raise ValueError(f'gamma must be in (0, 1) (the critic bootstraps forever), got {gamma}')
    lim = limits or EpisodeLimits()
    n_pass, n_wait = round(pass_s / lim.dt), round(wait_s / lim.dt)
    n_hit = round(collision_s / lim.dt)
    standing = -reward.time_cost - reward.w_speed          # per step at v = 0
    driving = -reward.time_cost                            # at the desired speed, under the limit
    go = discounted_sum(driving, 0, n_pass, gamma) + reward.passed * gamma ** (n_pass - 1)
    wait = (discounted_sum(standing, 0, n_wait, gamma)
            + discounted_sum(driving, n_wait, n_pass, gamma)
            + reward.passed * gamma ** (n_wait + n_pass - 1))
    never = standing / (1.0 - gamma)
    collision = (discounted_sum(driving, 0, n_hit, gamma)
                 + reward.collision * gamma ** (n_hit - 1))

    def breakeven(other: float) -> float:
        return (go - other) / (go - collision)
    return {'go': go, 'wait': wait, 'never': never, 'collision': collision,
            'gain_wait': go - wait, 'gain_never': go - never,
            'breakeven_wait': breakeven(wait), 'breakeven_never': breakeven(never)}


@dataclass
class Options:
    """Options of the stakes table.

    Attributes:
        gamma: discount per decision step (default: the models' DDPGConfig.gamma).
        pass_s: s from the decision to passing when going now.
        wait_s: s the ego waits for the next gap instead.
        collision_s: s from the decision to the collision, when going collides.
        product_collision: also the product's reward with each of these collision costs
            (e.g. -1000 -3000), to size one.
        json: print the figures as one JSON object instead of the table.
    """

    gamma: float = DDPGConfig().gamma
    pass_s: float = 8.0
    wait_s: float = 3.0
    collision_s: float = 3.0
    product_collision: tuple[float, ...] = ()
    json: bool = False


def main(argv: Sequence[str] | None = None) -> int:
    """Print the stakes of each reward."""
    o = tyro.cli(Options, args=argv, description=__doc__)
    rewards = dict(REWARDS)
    rewards.update({f'product, collision {c:g}': replace(REWARDS['product'], collision=c)
                    for c in o.product_collision})
    rows = {name: stakes(r, o.gamma, o.pass_s, o.wait_s, o.collision_s)
            for name, r in rewards.items()}
    if o.json:
        print(json.dumps({'options': vars(o), 'rewards': rows}, indent=2))
        return 0
    print(f'gamma {o.gamma:g} per {EpisodeLimits().dt:g} s step; going now passes in '
          f'{o.pass_s:g} s, a collision comes {o.collision_s:g} s after the decision.\n')
    print(f'| reward | collision (discounted) | gain of going over waiting {o.wait_s:g} s '
          '| break-even risk | gain of going over never going | break-even risk |')
    print('|---|---|---|---|---|---|')
    for name, s in rows.items():
        print(f'| {name} | {s["collision"]:.0f} | {s["gain_wait"]:.2f} | '
              f'{100 * s["breakeven_wait"]:.3f} % | {s["gain_never"]:.2f} | '
              f'{100 * s["breakeven_never"]:.3f} % |')
    return 0


if __name__ == '__main__':
    sys.exit(main())

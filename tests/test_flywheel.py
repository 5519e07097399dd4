"""The data flywheel: record bags of an exploring policy, learn from the bags only, do better.

The exploring policy (an Ornstein-Uhlenbeck random acceleration, ``exploration_bags``)
fails about half of its episodes. A T-DDPG policy learned by :class:`BagTrainer` from its
bags, with no simulator access, is evaluated deterministically on a held-out bank of seeds
that were not recorded, against the exploring policy on the same bank.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs')

from exploration_bags import OUExplorer, evaluate_explorer, record_exploration_bag  # noqa: E402

from intersection_sim.state import Outcome  # noqa: E402
from tmaml_planner.evaluation import bank, evaluate  # noqa: E402
from tmaml_planner.learning.bag_training import BagTrainer  # noqa: E402
from tmaml_planner.learning.sim_training import TrainConfig  # noqa: E402
from tmaml_planner.policies import make_policy  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(240)]

RECORD_SEEDS = bank(800_000, 300)     # the recorded scenarios (two bags)
HELD_OUT = bank(910_000, 100)         # the evaluation bank, never recorded
UPDATES = 5000


def pass_rate(episodes) -> float:
    """Return the fraction of passed episodes."""
    return float(np.mean([e.outcome == Outcome.PASSED for e in episodes]))


def test_t_ddpg_from_exploration_bags_beats_the_explorer(tmp_path: Path) -> None:
    explorer = OUExplorer()
    t0 = time.monotonic()
    half = len(RECORD_SEEDS) // 2
    recorded = (record_exploration_bag(tmp_path / 'bag_a', RECORD_SEEDS[:half], explorer, 1)
                + record_exploration_bag(tmp_path / 'bag_b', RECORD_SEEDS[half:], explorer, 2))
    t_record = time.monotonic() - t0
    recorded_rate = np.mean([r['outcome'] == Outcome.PASSED for r in recorded])

    t0 = time.monotonic()
    trainer = BagTrainer(TrainConfig(algorithm='t_ddpg', seed=0))
    reports = trainer.add_bags([tmp_path / 'bag_a', tmp_path / 'bag_b'])
    assert all(r.ok for r in reports), reports
    assert trainer.episodes == len(RECORD_SEEDS)
    assert trainer.transitions == sum(r['steps'] for r in recorded)
    t_load = time.monotonic() - t0
    t0 = time.monotonic()
    trainer.train(UPDATES)
    t_train = time.monotonic() - t0
    policy = trainer.save_policy(tmp_path / 'policy.pt')
    assert make_policy(str(policy)).name == f't_ddpg_bags_u{UPDATES}'

    t0 = time.monotonic()
    learned = pass_rate(evaluate(str(policy), HELD_OUT))
    exploring = pass_rate(evaluate_explorer(HELD_OUT, explorer, noise_seed=3))
    t_eval = time.monotonic() - t0
    numbers = (f'learned T-DDPG {learned:.2f} vs exploring policy {exploring:.2f} on '
               f'{len(HELD_OUT)} held-out scenarios (recorded: {len(recorded)} episodes, '
               f'pass rate {recorded_rate:.2f}, {trainer.transitions} transitions; '
               f'{UPDATES} updates; record {t_record:.1f} s, load {t_load:.1f} s, '
               f'train {t_train:.1f} s, evaluate {t_eval:.1f} s)')
    print(numbers)
    assert exploring <= 0.7, f'the explorer should fail often: {numbers}'
    assert learned >= exploring + 0.2, numbers

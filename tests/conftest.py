"""Test set-up: the pure core is imported from the source tree, no build needed."""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
for pkg in ('intersection_sim', 'tmaml_planner'):
    src = str(ROOT / 'ros2_ws' / 'src' / pkg)
    if src not in sys.path:
        sys.path.insert(0, src)


@pytest.fixture
def bed(tmp_path: Path):
    """Yield a private ROS domain with the test's node processes; tear it down afterwards."""
    from ros_helpers import RosTestbed  # needs rclpy: imported by the ROS tests only
    testbed = RosTestbed(tmp_path)
    try:
        yield testbed
    finally:
        testbed.close()


# A tiny gate-trained T-MAML-DDPG run with OU exploration, as the adaptation studies
# (scripts/gated_adaptation.py, scripts/pg_adaptation.py) read them: trained once per session.
TINY_GATED_RUN = {
    'episodes': 4, 'warmup_steps': 200, 'eval_every': 4, 'test_bank_size': 2,
    'parallel_episodes': 2, 'replay_size': 5_000, 'updates_per_step': 0.05,
    'algorithm': 't_maml_ddpg', 'ddpg': {'hidden': [16, 16], 'batch_size': 16,
                                         'exploration_correlation_s': 1.0},
    'maml': {'task_states': 8}, 'train_gate': True}


@pytest.fixture(scope='session')
def gated_networks(tmp_path_factory) -> str:
    """Train :data:`TINY_GATED_RUN` and return its exported ``networks.pt``."""
    from tmaml_planner.learning.few_shot import export_networks
    from tmaml_planner.learning.sim_training import Trainer, config_from_dict
    d = tmp_path_factory.mktemp('gated_run')
    Trainer(config_from_dict(TINY_GATED_RUN), d, tensorboard=False).train(progress=False)
    return str(export_networks(d / 'train_state.pt', d / 'networks.pt'))

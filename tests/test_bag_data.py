"""Episodes and transitions from a sim_node bag equal the simulator's own record of them."""


import numpy as np
import pytest

pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs')

from ros_helpers import record_rule_based_bag, truncate_bag  # noqa: E402

from intersection_sim.bags import BagWarning  # noqa: E402
from tmaml_planner.learning.agents import DDPGConfig  # noqa: E402
from tmaml_planner.learning.bag_training import BagTrainer  # noqa: E402
from tmaml_planner.learning.sim_training import TrainConfig  # noqa: E402
from tmaml_planner.recorded.episodes import load_episodes, transitions_of  # noqa: E402
from tmaml_planner.recorded.transitions import (  # noqa: E402
    RecordingError,
    episode_return,
    episode_transitions,  # noqa: E402
)

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]
SEED = 30_000


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    """Record 3 lockstep episodes of the rule-based planner; return (bag, results)."""
    return record_rule_based_bag(tmp_path_factory.mktemp('bag_data'), 3, SEED, 60.0)


def test_rebuilt_returns_and_outcomes_equal_the_simulators(recorded):
    bag, results = recorded
    data = load_episodes([bag])
    assert not data.skipped and not data.truncated
    assert [e.episode_id for e in data.episodes] == [0, 1, 2]
    for ep, r in zip(data.episodes, results, strict=True):
        tr = episode_transitions(ep, 4)
        assert len(tr) == r['steps']
        assert tr.outcome == r['outcome']
        assert tr.fallback_steps == r['fallback_steps'] == 0
        assert episode_return(tr) == pytest.approx(r['episode_return'], abs=1e-3)
    all_tr = transitions_of(data, 4)
    assert len(all_tr) == sum(r['steps'] for r in results)
    assert np.isfinite(all_tr.states).all()


def test_a_truncated_bag_gives_its_complete_episodes_with_a_warning(recorded, tmp_path):
    bag, results = recorded
    cut = truncate_bag(bag, 0.7, tmp_path / 'cut')
    data = load_episodes([cut])
    assert data.truncated == [str(cut)]
    # The warning is data on the result: which bag, what was recovered and what was lost.
    assert len(data.warnings) == 1 and isinstance(data.warnings[0], BagWarning)
    assert data.warnings[0].path == cut
    assert str(data.warnings[0]).startswith(f'{cut}: truncated bag')
    assert 'recovered' in str(data.warnings[0]) and 'the rest was lost' in str(data.warnings[0])
    assert not load_episodes([bag]).warnings
    full = load_episodes([bag])
    # A prefix of the episodes, each identical to the full bag's; the cut one left out.
    n = len(data.episodes)
    assert n < 3
    for a, b in zip(data.episodes, full.episodes[:n], strict=False):
        assert a.states == b.states and a.commands == b.commands
    # The episode the cut fell into is left out with its reason, unless the cut fell on
    # an episode boundary (sim_node ends a chunk at every episode end).
    assert all('no end in the bag' in s or 'mid-episode' in s for s in data.skipped)


def test_a_bag_cut_before_any_complete_episode_says_so(recorded, tmp_path):
    bag, _ = recorded
    cut = truncate_bag(bag, 0.2, tmp_path / 'part')
    data = load_episodes([cut])
    assert [w.path for w in data.warnings] == [cut]
    with pytest.raises(RecordingError, match='no complete episode'):
        transitions_of(data, 4)


def test_bag_trainer_reports_the_warnings_of_a_truncated_bag(recorded, tmp_path):
    """BagTrainer keeps what a truncated bag lost in its report (trainer_node logs it)."""
    bag, _ = recorded
    cut = truncate_bag(bag, 0.7, tmp_path / 'cut')
    trainer = BagTrainer(TrainConfig(algorithm='t_ddpg', seed=0,
                                     ddpg=DDPGConfig(hidden=(32, 32), batch_size=32)))
    report = trainer.add_bag(cut)
    assert report.ok and report.episodes >= 1
    assert len(report.warnings) == 1 and report.warnings[0].startswith(f'{cut}: truncated bag')
    assert report.as_dict()['warnings'] == report.warnings
    assert not trainer.add_bag(bag).warnings

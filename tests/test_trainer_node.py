"""trainer_node as a real process: sim_node bags in, planner checkpoints out (DESIGN.md 6).

A lockstep sim_node records a bag (``bag_path``) while the test's probe drives it with the
exploring policy; trainer_node learns from that bag (bad bags next to it are logged and
skipped), and planner_node drives the simulator with the checkpoint it wrote. A second
test feeds a watched folder and restarts the trainer to resume.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

yaml = pytest.importorskip('yaml')
rclpy = pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs')

from exploration_bags import (  # noqa: E402
    OUExplorer,
    empty_bag,
    foreign_bag,
    record_exploration_bag,
)
from ros_helpers import RosTestbed, stale_build_note  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from tmaml_msgs.msg import AccelCommand, EpisodeEvent, TrafficState  # noqa: E402
from tmaml_planner.checkpoint import load_checkpoint  # noqa: E402
from tmaml_planner.cli.launcher import run_closed_loop  # noqa: E402
from tmaml_planner.policies import make_policy  # noqa: E402
from tmaml_planner.recorded.episodes import load_episodes  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]

SEED = 40_000


def record_with_sim_node(bed: RosTestbed, bag: Path, episodes: int) -> list[dict]:
    """Run a lockstep sim_node recording into ``bag``, driven by the probe's OU explorer."""
    probe = bed.make_probe()
    pub = probe.publisher('accel_cmd', AccelCommand)
    step = OUExplorer().process(1, seed=7)
    answered: dict[tuple[int, int], float] = {}

    def drive(msg: TrafficState) -> None:
        key = (msg.episode_id, msg.step)
        if key not in answered:
            answered[key] = float(step([0])[0])
        cmd = AccelCommand(step=msg.step, episode_id=msg.episode_id, acceleration=answered[key],
                           source=AccelCommand.SOURCE_POLICY, policy='ou_explorer')
        cmd.header = msg.header
        pub.publish(cmd)

    probe.subscribe('traffic_state', TrafficState, drive)
    events = probe.subscribe('episode_event', EpisodeEvent)
    sim = bed.start('intersection_sim', 'sim_node',
                    {'mode': 'lockstep', 'seed': SEED, 'num_episodes': episodes,
                     'lockstep_resend_s': 0.2, 'bag_path': str(bag)}, 'sim_node')
    probe.spin_until(lambda: sim.poll() is not None, 60.0, 'the recording sim_node to finish')
    assert sim.returncode == 0, bed.logs()
    probe.spin_for(0.2)
    return [{'episode_id': r.msg.episode_id, 'outcome': r.msg.outcome, 'steps': r.msg.steps}
            for r in events if r.msg.outcome != EpisodeEvent.OUTCOME_STARTED]


def progress_of(box: list) -> list[dict]:
    """Decode the trainer's JSON progress messages."""
    return [json.loads(r.msg.data) for r in box]


def test_trainer_node_learns_from_a_sim_node_bag_and_skips_bad_bags(bed: RosTestbed) -> None:
    bag = bed.tmp / 'sim_bag'
    ended = record_with_sim_node(bed, bag, episodes=3)
    assert len(ended) == 3, bed.logs()
    data = load_episodes([bag])
    assert len(data.episodes) == 3 and not data.skipped, data.summary()
    assert sum(len(e.commands) for e in data.episodes) == sum(r['steps'] for r in ended)

    empty = empty_bag(bed.tmp / 'empty_bag')
    chatter = foreign_bag(bed.tmp / 'chatter_bag')
    out = bed.tmp / 'out' / 'policy.pt'
    probe = bed.probe
    assert probe is not None
    progress = probe.subscribe('/trainer_node/progress', String)
    trainer = bed.start('tmaml_planner', 'trainer_node',
                        {'bags': f'[{empty}, {bag}, {chatter}]', 'updates_per_bag': 150,
                         'updates_per_callback': 50, 'output': str(out)}, 'trainer_node')
    probe.spin_until(lambda: trainer.poll() is not None, 90.0, 'trainer_node to finish')
    log = bed.log_path('trainer_node').read_text()
    assert trainer.returncode == 0, bed.logs(40)
    assert 'Traceback' not in log
    assert f'skipped bag {empty}: empty bag' in log
    assert f'skipped bag {chatter}: none of our topics' in log
    assert '/chatter (std_msgs/msg/String, 2 messages)' in log

    meta = load_checkpoint(out)['metadata']
    assert meta['bags'] == [str(bag)] and meta['episodes'] == 3
    assert meta['updates'] == 150 and meta['algorithm'] == 't_ddpg' and meta['k'] == 4
    assert (out.parent / 'policy.state.pt').is_file()
    # The node can finish before the probe's discovery completes (an idle machine trains
    # 150 updates in well under a second), so its progress is checked in its log here; the
    # watched-folder test below, where the node lives on, checks the topic.
    assert 'updates (round 1' in log
    assert f'checkpoint {out} (t_ddpg_bags_u150: 1 bags, 3 episodes, 150 updates)' in log
    probe.spin_for(0.3)
    kinds = [e['event'] for e in progress_of(progress)]
    assert not kinds or kinds[-1] == 'done', kinds      # whatever arrived ends with 'done'

    # The planner drives the simulator with the new checkpoint.
    results = run_closed_loop(bed.tmp / 'closed_loop', policy=str(out), episodes=1,
                              seed=SEED + 100, timeout=60.0, env=bed.env)
    assert len(results) == 1, stale_build_note()
    assert results[0]['policy'] == 't_ddpg_bags_u150'
    assert results[0]['fallback_steps'] == 0 and results[0]['rejected_commands'] == 0


def test_watched_folder_rounds_then_resume(bed: RosTestbed) -> None:
    explorer = OUExplorer()
    source = bed.tmp / 'recorded'
    source.mkdir()
    for name, seeds in (('a', [1, 2]), ('b', [3, 4]), ('c', [5])):
        record_exploration_bag(source / name, seeds, explorer, noise_seed=seeds[0])
    watch = bed.tmp / 'watch'
    watch.mkdir()
    out = bed.tmp / 'policy.pt'
    probe = bed.make_probe()
    progress = probe.subscribe('/trainer_node/progress', String)
    params = {'watch_dir': str(watch), 'watch_period_s': 0.2, 'updates_per_bag': 60,
              'total_updates': 120, 'updates_per_callback': 30, 'output': str(out)}
    trainer = bed.start('tmaml_planner', 'trainer_node', params, 'trainer_a')

    def events(kind: str) -> list[dict]:
        return [e for e in progress_of(progress) if e['event'] == kind]

    probe.wait_matched(sub_topic='/trainer_node/progress', timeout=30.0)
    shutil.copytree(source / 'a', watch / 'a')
    (watch / 'not_yet').mkdir()        # no metadata.yaml: still being recorded, ignored
    probe.spin_until(lambda: len(events('checkpoint')) >= 1, 60.0, 'the first checkpoint')
    assert make_policy(str(out)).name == 't_ddpg_bags_u60'
    (watch / 'broken').mkdir()
    (watch / 'broken' / 'metadata.yaml').write_text('rosbag2_bagfile_information: [\n')
    shutil.copytree(source / 'b', watch / 'b')
    probe.spin_until(lambda: trainer.poll() is not None, 60.0, 'trainer_node to finish')
    assert trainer.returncode == 0, bed.logs(40)
    assert [e['name'] for e in events('checkpoint')] == ['t_ddpg_bags_u60', 't_ddpg_bags_u120']
    skipped = events('bag_skipped')
    assert [e['path'] for e in skipped] == [str(watch / 'broken')]
    assert 'unreadable rosbag2 metadata' in skipped[0]['error']
    assert events('budget_spent') and events('done')[0]['exit_code'] == 0
    log = bed.log_path('trainer_a').read_text()
    assert 'Traceback' not in log and 'not_yet' not in log

    # A restart with the same output resumes from the state (both bags read again) and
    # trains on the new bag only.
    trainer = bed.start('tmaml_planner', 'trainer_node',
                        {'bags': f'[{watch / "a"}, {source / "c"}]', 'updates_per_bag': 60,
                         'output': str(out)}, 'trainer_b')
    probe.spin_until(lambda: trainer.poll() is not None, 60.0, 'the resumed trainer to finish')
    assert trainer.returncode == 0, bed.logs(40)
    log = bed.log_path('trainer_b').read_text()
    assert f'started from {bed.tmp / "policy.state.pt"} (2 bags, 120 updates)' in log
    assert f'bag {watch / "a"} was trained on already' in log
    meta = load_checkpoint(out)['metadata']
    assert meta['bags'] == [str(watch / 'a'), str(watch / 'b'), str(source / 'c')]
    assert meta['updates'] == 180 and meta['episodes'] == 5


def test_only_bad_bags_exit_2_with_a_clear_error(bed: RosTestbed) -> None:
    empty = empty_bag(bed.tmp / 'empty_bag')
    out = bed.tmp / 'policy.pt'
    trainer = bed.start('tmaml_planner', 'trainer_node',
                        {'bags': f'[{empty}, {bed.tmp / "missing"}]', 'output': str(out)},
                        'trainer_node')
    trainer.wait(60.0)
    log = bed.log_path('trainer_node').read_text()
    assert trainer.returncode == 2, log
    assert 'Traceback' not in log
    assert 'empty bag' in log and 'no such bag' in log
    assert 'no usable bag: nothing was trained' in log
    assert not out.exists()


def test_checkpoint_of_another_k_is_refused_at_start(bed: RosTestbed) -> None:
    from tmaml_planner.policies import CHECKPOINT_DIR

    trainer = bed.start('tmaml_planner', 'trainer_node',
                        {'init_checkpoint': str(CHECKPOINT_DIR / 'ddpg.pt'),
                         'output': str(bed.tmp / 'policy.pt')}, 'trainer_node')
    trainer.wait(60.0)
    log = bed.log_path('trainer_node').read_text()
    assert trainer.returncode == 2, log
    assert 'Traceback' not in log
    assert 'does not match the bags' in log and "'k': 1" in log and "'k': 4" in log


def test_adapt_from_a_meta_trained_state_writes_the_adapted_policy(bed: RosTestbed) -> None:
    """adapt_from: K bags of a new intersection in, the adapted planner checkpoint out."""
    from test_bag_adaptation import TINY, _record

    from tmaml_planner.learning.sim_training import Trainer, config_from_dict
    tr = Trainer(config_from_dict(TINY), bed.tmp / 'meta', tensorboard=False)
    tr.train(progress=False)
    tr.save_policy(bed.tmp / 'meta' / 'policy.pt')
    state = bed.tmp / 'meta' / 'train_state.pt'
    _record(state, bed.tmp / 'bag_c1', [0, 1])
    _record(state, bed.tmp / 'bag_c2', [2])
    out = bed.tmp / 'adapted.pt'
    trainer = bed.start('tmaml_planner', 'trainer_node',
                        {'adapt_from': str(state), 'output': str(out),
                         'bags': f'[{bed.tmp / "bag_c1"}, {bed.tmp / "bag_c2"}]'},
                        'trainer_node')
    trainer.wait(60.0)
    log = bed.log_path('trainer_node').read_text()
    assert trainer.returncode == 0, log
    assert 'adapting' in log and 't_maml_ddpg_adapted_k3' in log
    meta = load_checkpoint(out)['metadata']
    assert meta['support_episodes'] == 3 and meta['name'] == 't_maml_ddpg_adapted_k3'
    make_policy(str(out))            # the planner loads it
    # A planner checkpoint has no critic: refused at start, with the reason.
    bad = bed.start('tmaml_planner', 'trainer_node',
                    {'adapt_from': str(bed.tmp / 'meta' / 'policy.pt'),
                     'output': str(bed.tmp / 'x.pt')}, 'trainer_bad')
    bad.wait(60.0)
    log = bed.log_path('trainer_bad').read_text()
    assert bad.returncode == 2 and 'Traceback' not in log, log
    assert 'planner checkpoints do not hold' in log

"""`ros2 run tmaml_planner bag_eval` on real sim_node bags: closed loop, open loop, bad input."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
import torch

pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs')

from ros_helpers import record_rule_based_bag, truncate_bag  # noqa: E402
from rosbags.rosbag2 import Writer  # noqa: E402
from rosbags.rosbag2.enums import StoragePlugin  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from intersection_sim.bags import BagWriter, bag_info  # noqa: E402
from intersection_sim.state import outcome_name  # noqa: E402
from tmaml_planner.checkpoint import make_metadata, save_checkpoint  # noqa: E402
from tmaml_planner.cli.launcher import isolated_env, ros2_executable  # noqa: E402
from tmaml_planner.features import FRAME_SIZE  # noqa: E402
from tmaml_planner.learning.networks import Actor  # noqa: E402
from tmaml_planner.policies import make_policy  # noqa: E402
from tmaml_planner.recorded.replay import closed_loop, load_replay  # noqa: E402
from tmaml_planner.safety_gate import SafetyGate  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(180)]
SEED = 31_000
EPISODES = 3


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    """Record EPISODES lockstep episodes of the rule-based planner; return (bag, results)."""
    return record_rule_based_bag(tmp_path_factory.mktemp('bag_eval'), EPISODES, SEED, 90.0)


def bag_eval(*args: str | Path, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Run the installed console script as a user would, on a private ROS domain."""
    return subprocess.run([ros2_executable(), 'run', 'tmaml_planner', 'bag_eval',
                           *map(str, args)], env=isolated_env(), capture_output=True,
                          text=True, timeout=timeout)


def test_closed_loop_replay_reproduces_the_simulators_results(recorded) -> None:
    bag, results = recorded
    data = load_replay([bag])
    assert [e.seed for e in data.logged] == [SEED + i for i in range(EPISODES)]
    # The recording's planner_node ran the safety gate (its default): so does the replay.
    replayed = closed_loop(data, make_policy('rule_based'), gate=SafetyGate())
    for r, sim, ep in zip(replayed, results, data.episodes, strict=True):
        assert (r.outcome, r.steps, r.seed) == (sim['outcome'], sim['steps'], sim['seed'])
        assert r.episode_return == pytest.approx(sim['episode_return'], abs=1e-9)
        assert r.min_ttc == pytest.approx(float(sim['min_ttc']))
        assert r.ego_s == [s.ego.path_s for s in ep.states]
        assert not r.traffic_reacted         # no vehicle reacts to the rule-based ego


def test_cli_closed_loop_with_a_shipped_checkpoint(recorded, tmp_path) -> None:
    bag, results = recorded
    out, plot = tmp_path / 'cl.json', tmp_path / 'cl.png'
    res = bag_eval('closed-loop', bag, '--policy', 'rule_based', '--policy', 't_maml_ddpg',
                   '--policy', 't_maml_ddpg_gated', '--json', out, '--plot', plot)
    assert res.returncode == 0, res.stdout + res.stderr
    lines = res.stdout.strip().splitlines()
    assert Path(lines[-1]) == out and plot.stat().st_size > 1000
    report = json.loads(out.read_text())
    log, rule, tmaml, _ = report['rows']
    assert [r['policy'] for r in report['rows']] == ['log (rule_based)', 'rule_based',
                                                     't_maml_ddpg', 't_maml_ddpg_gated']
    # Each policy drove behind its own gate: the checkpoint trained behind the 0 s / 0 s
    # gate behind that one (gate_as_trained), the others behind the default margins.
    default = {'margin_before_s': 1.0, 'margin_after_s': 0.5}
    assert report['gates'] == {'rule_based': default, 't_maml_ddpg': default,
                               't_maml_ddpg_gated': {'margin_before_s': 0.0,
                                                     'margin_after_s': 0.0}}
    for row in (log, rule):
        assert row['scenarios'] == EPISODES
        assert row['pass_rate'] == sum(r['outcome'] == 1 for r in results) / EPISODES
    assert rule['same_outcome_as_log'] == EPISODES and rule['log_ended_rate'] == 0.0
    total = sum(tmaml[k] for k in ('pass_rate', 'collision_rate', 'timeout_rate',
                                   'log_ended_rate'))
    assert tmaml['scenarios'] == EPISODES and total == pytest.approx(1.0)
    assert len(report['episodes']['t_maml_ddpg']) == EPISODES
    table = next(line for line in lines if line.startswith('t_maml_ddpg'))
    assert f'{100 * tmaml["log_ended_rate"]:5.1f}%' in table
    assert not res.stderr.strip()


def test_cli_open_loop_through_the_planner_node(recorded, tmp_path) -> None:
    """The rule-based planner answers its own recording exactly; DDPG does not.

    As fast as the planner answers, so that it sees every state (at the recorded rate of a
    lockstep bag a planner slowed by other load may drop states, and its timers then differ).
    """
    bag, results = recorded
    out = tmp_path / 'ol.json'
    res = bag_eval('open-loop', bag, '--policy', 'rule_based', '--policy', 'ddpg',
                   '--pace', 'answer', '--json', out, '--plot', tmp_path / 'ol.png',
                   '--log-dir', tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    rule, ddpg = json.loads(out.read_text())['rows']
    states = sum(r['steps'] for r in results)
    for row in (rule, ddpg):
        assert row['states'] == row['answered'] == row['compared'] == states
        assert row['fallbacks'] == 0 and row['unanswered'] == 0
        assert 0.0 < row['latency_ms_p50'] <= row['latency_ms_p99']
    assert rule['max_abs_error'] == 0.0 and rule['identical_commands'] == states
    assert ddpg['mean_abs_error'] > 0.1 and ddpg['rmse'] >= ddpg['mean_abs_error']
    assert (tmp_path / 'ol.png').stat().st_size > 1000
    assert (tmp_path / 'planner-0' / 'planner_node.log').exists()
    assert any(line.startswith('rule_based') and '0.0000' in line
               for line in res.stdout.splitlines())


def test_open_loop_at_the_recorded_rate(recorded, tmp_path) -> None:
    bag, results = recorded
    out = tmp_path / 'ol.json'
    res = bag_eval('open-loop', bag, '--policy', 'rule_based', '--json', out)
    assert res.returncode == 0, res.stdout + res.stderr
    (row,) = json.loads(out.read_text())['rows']
    assert row['states'] == sum(r['steps'] for r in results)
    assert row['answered'] + row['unanswered'] == row['states']
    # How many states a planner answers in time at the recorded rate depends on the
    # machine's load (216 of 612 once, in a check beside three training runs), so it is
    # not asserted here: the pace is measured by benchmarks, this checks the accounting.
    assert row['answered'] > 0 and row['fallbacks'] == 0
    assert 0 <= row['late_at_recorded_rate'] <= row['answered']


def test_bag_info_on_the_sim_node_bag(recorded) -> None:
    """bag_info's episodes are the simulator's: id, seed, outcome and steps of each."""
    bag, results = recorded
    info = bag_info(bag)
    assert info.status == 'complete' and info.warnings == []
    assert {t.name for t in info.topics} >= {'/traffic_state', '/accel_cmd', '/episode_event'}
    assert [(e.seed, e.outcome, e.steps) for e in info.episodes] == [
        (r['seed'], outcome_name(r['outcome']), r['steps']) for r in results]
    assert sum(info.outcome_counts().values()) == EPISODES
    res = subprocess.run([ros2_executable(), 'run', 'tmaml_planner', 'bag_info', str(bag)],
                         env=isolated_env(), capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stderr == '', res.stderr
    assert f'Episodes:       {EPISODES} (' in res.stdout


# -- bad input -------------------------------------------------------------------------------
def assert_bad_input(res: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert res.returncode == 2, res.stdout + res.stderr
    assert 'Traceback' not in res.stderr
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith('bag_eval: error: '), res.stderr
    for n in needles:
        assert n in err[0], (n, err[0])


@pytest.mark.parametrize('command', ['closed-loop', 'open-loop'])
def test_empty_and_foreign_bags(tmp_path, command) -> None:
    with BagWriter(tmp_path / 'empty'):
        pass
    assert_bad_input(bag_eval(command, tmp_path / 'empty'), 'empty bag', 'bag_path:=')
    store = get_typestore(Stores.ROS2_JAZZY)
    string = store.types['std_msgs/msg/String']
    with Writer(tmp_path / 'chatter', version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection('/chatter', 'std_msgs/msg/String', typestore=store)
        w.write(conn, 1, store.serialize_cdr(string(data='hi'), 'std_msgs/msg/String'))
    assert_bad_input(bag_eval(command, tmp_path / 'chatter'), 'none of our topics',
                     '/chatter (std_msgs/msg/String, 1 messages)', 'Record with sim_node')
    assert_bad_input(bag_eval(command, tmp_path / 'missing'), 'no such bag')


def test_truncated_bag_evaluates_the_complete_episodes_with_a_warning(recorded,
                                                                       tmp_path) -> None:
    bag, _ = recorded
    cut = truncate_bag(bag, 0.7, tmp_path / 'cut')
    out = tmp_path / 'cut.json'
    res = bag_eval('closed-loop', cut, '--policy', 'rule_based', '--json', out)
    assert res.returncode == 0, res.stdout + res.stderr
    assert 'Traceback' not in res.stderr
    assert 'bag_eval: warning:' in res.stderr and 'truncated bag' in res.stderr
    assert 'recovered' in res.stderr
    report = json.loads(out.read_text())
    n = report['rows'][1]['scenarios']
    assert 0 < n < EPISODES and report['truncated'] == [str(cut)]
    assert len(report['warnings']) == 1
    assert report['warnings'][0].startswith(f'{cut}: truncated bag')
    assert report['warnings'][0] in res.stderr
    assert f'evaluating the {n} complete episode(s)' in res.stderr
    assert report['rows'][1]['same_outcome_as_log'] == n
    part = truncate_bag(bag, 0.1, tmp_path / 'part')
    res = bag_eval('closed-loop', part, '--policy', 'rule_based')
    assert res.returncode == 2 and 'Traceback' not in res.stderr
    assert 'no complete episode' in res.stderr and 'record whole episodes' in res.stderr


@pytest.fixture
def bad_checkpoints(tmp_path) -> dict[str, Path]:
    """Write a checkpoint of another frame layout, and one whose k does not fit its weights."""
    torch.manual_seed(0)
    actor = Actor(4 * FRAME_SIZE, (16, 16), 'relu')
    layout = make_metadata('ddpg', 4, (16, 16), 'relu')
    layout['frame_layout_version'] = 99
    wrong_k = make_metadata('ddpg', 2, (16, 16), 'relu')
    return {'layout': save_checkpoint(tmp_path / 'layout.pt', layout,
                                      {'actor': actor.state_dict()}),
            'k': save_checkpoint(tmp_path / 'k.pt', wrong_k, {'actor': actor.state_dict()})}


@pytest.mark.parametrize('command', ['closed-loop', 'open-loop'])
def test_mismatched_checkpoints(recorded, bad_checkpoints, command) -> None:
    bag, _ = recorded
    assert_bad_input(bag_eval(command, bag, '--policy', str(bad_checkpoints['layout']),
                              timeout=60.0),
                     'does not match this planner', "'frame_layout_version': 99", 'Retrain')
    assert_bad_input(bag_eval(command, bag, '--policy', str(bad_checkpoints['k']),
                              timeout=60.0),
                     'actor weights do not fit its metadata', 'k=2', '(k=4)', 'retrain')
    assert_bad_input(bag_eval(command, bag, '--policy', 'no_such_model', timeout=60.0),
                     'no checkpoint', 'shipped')


def test_closed_loop_drives_through_the_gate_margins_it_is_given(tmp_path, capsys) -> None:
    """``--gate-margin-before/-after``: planner_node's margins; bad values refused first."""
    from tmaml_planner.cli.bag_eval import parse_args, run
    from tmaml_planner.safety_gate import GateConfig
    args = parse_args(['closed-loop', str(tmp_path / 'x'), '--gate-margin-before', '0',
                       '--gate-margin-after', '0.25'])
    assert args.gate().config == GateConfig(margin_before=0.0, margin_after=0.25)
    assert parse_args(['closed-loop', str(tmp_path / 'x')]).gate().config == GateConfig()
    assert parse_args(['closed-loop', str(tmp_path / 'x'), '--no-safety-gate']).gate() is None
    # A checkpoint trained behind the 0 s / 0 s gate drives behind it, unless
    # --no-gate-as-trained says every policy takes the margins given.
    gated, ungated = make_policy('t_maml_ddpg_gated'), make_policy('t_maml_ddpg')
    assert args.gate(gated).config == GateConfig(margin_before=0.0, margin_after=0.0)
    assert args.gate(ungated).config == args.gate().config
    given = parse_args(['closed-loop', str(tmp_path / 'x'), '--gate-margin-before', '0',
                        '--gate-margin-after', '0.25', '--no-gate-as-trained'])
    assert given.gate(gated).config == GateConfig(margin_before=0.0, margin_after=0.25)
    # Checked before any bag is read: the missing bag is not what is reported.
    assert run(['closed-loop', str(tmp_path / 'missing'), '--gate-margin-after', '-1']) == 2
    err = capsys.readouterr().err
    assert '--gate-margin-after must be in [0, 10] s' in err and 'no such bag' not in err

"""``bag_info``: a bag's topics, counts, times, status and episodes (pip-only ``ros2 bag info``).

Bags are recorded in-process by the project's BagWriter (``exploration_bags``, what sim_node
writes in lockstep); the installed console script is run once as a user would.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs')

from exploration_bags import (  # noqa: E402
    EXPLORER,
    OUExplorer,
    empty_bag,
    foreign_bag,
    record_exploration_bag,
)

from intersection_sim.bags import BagError, bag_info, read_bag  # noqa: E402
from intersection_sim.state import outcome_name  # noqa: E402
from tmaml_planner.cli import bag_info as cli  # noqa: E402
from tmaml_planner.cli.launcher import isolated_env, ros2_executable  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]
SEEDS = [1, 2, 3]


@pytest.fixture(scope='module')
def recorded(tmp_path_factory) -> tuple[Path, list[dict]]:
    """Record three episodes (two time out, one passes); return the bag and the results."""
    bag = tmp_path_factory.mktemp('info') / 'bag'
    return bag, record_exploration_bag(bag, SEEDS, OUExplorer(), noise_seed=0)


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as done:
        cli.main(argv)
    out = capsys.readouterr()
    return int(done.value.code or 0), out.out, out.err


def test_bag_info_counts_every_topic_and_pairs_the_episode_events(recorded) -> None:
    bag, results = recorded
    info = bag_info(bag)
    contents = read_bag(bag)
    assert info.complete and info.status == 'complete' and info.warnings == []
    assert [(t.name, t.type, t.count) for t in info.topics] == sorted(
        (contents.topics[k], f'tmaml_msgs/msg/{cls}', len(contents[k]))
        for k, cls in [('traffic_state', 'TrafficState'), ('accel_cmd', 'AccelCommand'),
                       ('episode_event', 'EpisodeEvent')])
    times = [m.log_time_ns for _, m in contents.ordered()]
    assert info.messages == len(times)
    assert (info.start_ns, info.end_ns) == (times[0], times[-1])
    assert info.duration_s == pytest.approx((times[-1] - times[0]) / 1e9)
    assert [(e.episode_id, e.seed, e.outcome, e.steps, e.policy) for e in info.episodes] == [
        (i, r['seed'], outcome_name(r['outcome']), r['steps'], EXPLORER)
        for i, r in enumerate(results)]
    assert all(e.duration_s == pytest.approx(e.steps * 0.1) for e in info.episodes)
    assert all(e.start_ns is not None and e.end_ns > e.start_ns for e in info.episodes)
    names = [outcome_name(r['outcome']) for r in results]
    assert info.outcome_counts() == {k: names.count(k) for k in ('passed', 'collision',
                                                                   'timeout')}
    assert info.files == [(f.name, f.stat().st_size) for f in bag.glob('*.mcap')]


def test_the_text_and_the_json(recorded, capsys) -> None:
    bag, results = recorded
    info = bag_info(bag)
    code, out, err = run_cli([str(bag)], capsys)
    assert code == 0 and err == ''
    lines = out.splitlines()
    assert lines[0] == f'Bag:            {bag}'
    assert 'Status:         complete' in lines
    assert f'Messages:       {info.messages}' in lines
    assert f'Duration:       {info.duration_s:.3f} s' in lines
    assert any(line.startswith('Start:          2023-11-14 22:13:20') for line in lines)
    for t in info.topics:
        assert any(line.split() == [t.name, t.type, str(t.count), 'messages'] for line in lines)
    counts = ', '.join(f'{k} {n}' for k, n in info.outcome_counts().items())
    assert f'Episodes:       3 ({counts})' in lines
    for i, r in enumerate(results):
        row = next(line.split() for line in lines if line.split()[:1] == [str(i)])
        assert row[:4] == [str(i), outcome_name(r['outcome']), str(r['steps']),
                           f'{r["steps"] * 0.1:.1f}']
    code, out, err = run_cli([str(bag), '--json'], capsys)
    assert code == 0 and err == ''
    assert json.loads(out) == json.loads(json.dumps(info.as_dict()))
    assert json.loads(out)['outcome_counts'] == info.outcome_counts()


def test_a_truncated_bag_is_described_as_recovered(recorded, tmp_path, capsys) -> None:
    bag, results = recorded
    data = next(bag.glob('*.mcap')).read_bytes()
    cut = tmp_path / 'cut'
    cut.mkdir()
    (cut / 'cut_0.mcap').write_bytes(data[:int(0.5 * len(data))])
    code, out, err = run_cli([str(cut)], capsys)
    assert code == 0 and err == '' and 'Traceback' not in out
    assert 'Status:         recovered (1 warnings below)' in out
    assert out.splitlines()[-2] == 'Warnings:'
    assert out.splitlines()[-1].startswith(f'  {cut}: truncated bag')
    info = bag_info(cut)
    assert info.episodes[-1].outcome == 'unfinished' and info.episodes[-1].end_ns is None
    assert 'unfinished 1' in out and len(info.episodes) < len(results) + 1
    # --json: the warning goes to stderr too, stdout stays one JSON object.
    code, out, err = run_cli([str(cut), '--json'], capsys)
    assert code == 0 and json.loads(out)['status'] == 'recovered'
    assert err.startswith(f'bag_info: warning: {cut}: truncated bag')


def test_an_empty_and_a_foreign_bag_are_described(tmp_path, capsys) -> None:
    info = bag_info(empty_bag(tmp_path / 'empty'))
    assert info.messages == 0 and [t.count for t in info.topics] == [0, 0, 0]
    assert info.episodes == [] and info.start_ns is None and info.duration_s == 0.0
    code, out, _ = run_cli([str(tmp_path / 'empty')], capsys)
    assert code == 0 and 'Messages:       0' in out and 'Episodes:       0' in out
    info = bag_info(foreign_bag(tmp_path / 'chatter'))
    assert [(t.name, t.type, t.count) for t in info.topics] == [
        ('/chatter', 'std_msgs/msg/String', 2)]
    assert info.episode_note == 'no episode_event topic in the bag'


def _file(name: str, data: bytes):
    def make(p: Path) -> Path:
        (p / name).write_bytes(data)
        return p / name
    return make


@pytest.mark.parametrize(('make', 'needle'), [
    (lambda p: p / 'missing', 'no such bag'),
    (_file('x.txt', b'hi'), 'not a bag'),
    (_file('zero.mcap', bytes(4096)), 'not an MCAP file'),
    (_file('e.mcap', b''), 'empty bag'),
])
def test_a_bag_that_cannot_be_read_is_one_line_and_exit_2(make, needle, tmp_path,
                                                          capsys) -> None:
    path = make(tmp_path)
    with pytest.raises(BagError):
        bag_info(path)
    code, out, err = run_cli([str(path)], capsys)
    assert code == 2 and out == ''
    [line] = err.splitlines()
    assert line.startswith('bag_info: error: ') and needle in line, line


def test_the_installed_console_script(recorded) -> None:
    bag, _ = recorded
    res = subprocess.run([ros2_executable(), 'run', 'tmaml_planner', 'bag_info', str(bag),
                          '--json'], env=isolated_env(), capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)['messages'] == bag_info(bag).messages

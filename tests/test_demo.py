"""`make demo`'s script: a table, then the path of a JSON file with the same figures, last."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs')

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]


@pytest.mark.parametrize('policy', ['rule_based', 't_maml_ddpg_gated'])
def test_demo_prints_the_table_and_the_json_path_last(tmp_path, policy):
    domain = 60 + (policy == 'rule_based')
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    res = subprocess.run([sys.executable, str(ROOT / 'scripts' / 'demo.py'), '--episodes', '3',
                          '--policy', policy, '--out', str(tmp_path / 'demo'),
                          '--domain-id', str(domain)],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=100)
    assert res.returncode == 0, res.stdout + res.stderr
    lines = res.stdout.strip().splitlines()
    path = tmp_path / lines[-1]
    assert path == tmp_path / 'demo' / 'summary.json'
    data = json.loads(path.read_text())
    for key in ('policy', 'scenarios', 'pass_rate', 'collision_rate', 'timeout_rate',
                'mean_time_to_pass_s'):
        assert key in data, key
    assert data['policy'] == policy and data['scenarios'] == 3
    # The ROS domain it ran on is printed (first line and the one before the path) and kept.
    assert data['ros_domain_id'] == domain
    assert lines[0].endswith(f'ROS domain {domain}') and f'ROS domain {domain};' in lines[-2]
    # The demo leaves its bag behind, named in the JSON, with every episode in it.
    from intersection_sim.bags import read_bag
    from intersection_sim.state import Outcome
    bag = read_bag(tmp_path / data['bag'])
    ends = [e for e in bag.events() if e.outcome != Outcome.STARTED]
    assert len(ends) == 3 and bag.complete
    assert data['pass_rate'] + data['collision_rate'] + data['timeout_rate'] == pytest.approx(1)
    table = next(line for line in lines if line.startswith(policy))
    assert f'{100 * data["pass_rate"]:.1f}%' in table
    # The gate's vetoes: counted by the simulator per episode, in the bag, the JSON and the
    # table's last column.
    head = next(line for line in lines if line.startswith('policy'))
    assert head.split()[-1] == 'vetoes/ep' and data['safety_gate'] is True
    assert data['vetoes_per_episode'] == pytest.approx(sum(e.vetoes for e in ends) / 3)
    assert table.split()[-1] == f'{data["vetoes_per_episode"]:.2f}'
    # Each behind its own gate (gate_as_trained): the default policy, trained behind the
    # 0 s / 0 s gate, behind that one; the rule behind the default margins.
    want = (0.0, 0.0) if policy == 't_maml_ddpg_gated' else (1.0, 0.5)
    assert (data['gate_margin_before_s'], data['gate_margin_after_s']) == want
    assert data['gate_as_trained'] is True
    assert f'with the safety gate (margins {want[0]:g} s / {want[1]:g} s)' in lines[0]


def test_demo_prints_the_random_domain_it_picked(tmp_path):
    """Without --domain-id the demo picks a private domain and says which.

    The gate's margins given to the demo reach planner_node (its log) and the JSON.
    """
    res = subprocess.run([sys.executable, str(ROOT / 'scripts' / 'demo.py'), '--episodes', '1',
                          '--policy', 'rule_based', '--no-bag', '--out', str(tmp_path / 'd'),
                          '--gate-margin-before', '0', '--gate-margin-after', '0.25'],
                         cwd=tmp_path, capture_output=True, text=True, timeout=100)
    assert res.returncode == 0, res.stdout + res.stderr
    lines = res.stdout.strip().splitlines()
    data = json.loads((tmp_path / lines[-1]).read_text())
    assert 1 <= data['ros_domain_id'] <= 100 and data['bag'] is None
    assert lines[0].endswith(f'ROS domain {data["ros_domain_id"]}')
    assert 'with the safety gate (margins 0 s / 0.25 s)' in lines[0]
    assert (data['gate_margin_before_s'], data['gate_margin_after_s']) == (0, 0.25)
    log = (tmp_path / 'd' / 'planner_node.log').read_text()
    assert 'safety gate on (margins 0 s / 0.25 s, gate_margin_*_s)' in log

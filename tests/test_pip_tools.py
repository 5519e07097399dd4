"""The pip-only tools that stand in for ros2cli: planner_policy, topic_rate and trigger.

They run as a user runs them (``ros2 run tmaml_planner ...``, the real CLI or the project's
stand-in) against node processes on the test's own ROS domain.
"""

from __future__ import annotations

import re
import subprocess

import pytest

pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs')

from ros_helpers import RosTestbed  # noqa: E402

from tmaml_planner.cli.launcher import ros2_executable  # noqa: E402
from tmaml_planner.metrics import RateMeter  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(90)]


def tool(bed: RosTestbed, *args: str, timeout: float = 40.0) -> subprocess.CompletedProcess:
    return subprocess.run([ros2_executable(), 'run', 'tmaml_planner', *args], env=bed.env,
                          capture_output=True, text=True, timeout=timeout)


def test_rate_meter_over_a_window() -> None:
    meter = RateMeter(window=4)
    assert meter.stats() is None
    meter.add(10.0)
    assert meter.stats() is None                  # one message: no interval yet
    for t in (10.1, 10.2, 10.3, 10.5, 10.7):
        meter.add(t)
    s = meter.stats()                             # the last 4 intervals: .1 .1 .2 .2
    assert s is not None and s.window == 4 and meter.count == 6
    assert s.rate_hz == pytest.approx(1 / 0.15)
    assert (s.min_s, s.max_s, s.std_s) == pytest.approx((0.1, 0.2, 0.05))
    assert str(s).startswith('6.67 Hz (min 0.100 s, max 0.200 s')
    with pytest.raises(ValueError, match='window'):
        RateMeter(window=0)


def test_planner_policy_gets_sets_and_reloads(bed: RosTestbed) -> None:
    """As `ros2 param get/set` and `ros2 service call .../reload` would, under a namespace."""
    bed.start('tmaml_planner', 'planner_node', {'policy': 'rule_based'}, 'planner_node',
              namespace='car1')
    node = ['--node', 'car1/planner_node']
    got = tool(bed, 'planner_policy', 'get', *node)
    assert (got.returncode, got.stdout.strip()) == (0, 'rule_based'), got.stderr + bed.logs()
    done = tool(bed, 'planner_policy', 'set', 't_ddpg', *node)
    assert done.returncode == 0 and "now runs policy 't_ddpg'" in done.stdout, done.stderr
    assert tool(bed, 'planner_policy', 'get', *node).stdout.strip() == 't_ddpg'
    assert "switched from policy 'rule_based' to 't_ddpg'" in \
        bed.log_path('planner_node').read_text()
    refused = tool(bed, 'planner_policy', 'set', 'no_such_policy', *node)
    assert refused.returncode == 1
    assert "refused policy 'no_such_policy' and keeps its policy" in refused.stderr
    assert 'Traceback' not in refused.stderr
    assert tool(bed, 'planner_policy', 'get', *node).stdout.strip() == 't_ddpg'
    reload = tool(bed, 'planner_policy', 'reload', *node)
    assert reload.returncode == 0 and "policy 't_ddpg' unchanged" in reload.stdout
    nobody = tool(bed, 'planner_policy', 'get', '--node', '/car9/planner_node',
                  '--wait-s', '1')
    assert nobody.returncode == 2 and 'Traceback' not in nobody.stderr
    assert nobody.stderr.strip().splitlines() == [
        'planner_policy: no service /car9/planner_node/get_parameters after 1 s: is the '
        'planner (--node) running, on this ROS_DOMAIN_ID, under this name?']


def test_topic_rate_measures_a_realtime_simulator(bed: RosTestbed) -> None:
    bed.start('intersection_sim', 'sim_node',
              {'mode': 'realtime', 'rate_hz': 20.0, 'time_scale': 2.0, 'planner_wait_s': 0.0,
               'seed': 1}, 'sim_node')
    out = tool(bed, 'topic_rate', 'traffic_state', '--duration', '3', '--period', '1')
    assert out.returncode == 0, out.stderr + bed.logs()
    lines = out.stdout.splitlines()
    assert lines[0] == 'topic_rate: /traffic_state (tmaml_msgs/msg/TrafficState)'
    rates = [float(m.group(1)) for m in re.finditer(r'^/traffic_state: ([\d.]+) Hz', out.stdout,
                                                      re.MULTILINE)]
    assert rates, out.stdout
    # A sanity band, not a timing check: the timer ticks at 20 Hz; a loaded machine is slower.
    assert 5.0 < rates[-1] < 30.0, out.stdout
    assert re.search(r'^/traffic_state: \d+ messages in 3\.\d s', lines[-1]), out.stdout
    gone = tool(bed, 'topic_rate', '/nothing_here', '--wait-s', '1')
    assert gone.returncode == 2 and 'Traceback' not in gone.stderr
    assert gone.stderr.startswith('topic_rate: no publisher of /nothing_here after 1 s')


def test_trigger_resets_the_simulator(bed: RosTestbed) -> None:
    """As `ros2 service call /sim_node/reset std_srvs/srv/Trigger` would."""
    bed.start('intersection_sim', 'sim_node', {'mode': 'lockstep', 'seed': 5}, 'sim_node')
    out = tool(bed, 'trigger', '/sim_node/reset')
    assert out.returncode == 0, out.stderr + bed.logs()
    assert out.stdout.strip() == 'trigger: /sim_node/reset: episode 0 restarted (seed 5)'
    gone = tool(bed, 'trigger', '/sim_node/nothing', '--wait-s', '1')
    assert gone.returncode == 2 and 'Traceback' not in gone.stderr
    assert gone.stderr.startswith('trigger: no service /sim_node/nothing after 1 s')

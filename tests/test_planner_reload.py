"""The planner changes policy without a restart and without a gap in its commands.

Pure part: :func:`load_policy` / :func:`reload_policy` and :meth:`PlannerCore.set_policy`.
ROS part: a real-time sim_node (20 Hz, recording a bag) served by planner_node while the
test sets the ``policy`` parameter and, after overwriting that checkpoint file, calls
``~/reload``; the simulator's own record (the bag) shows a policy command for every step
around both swaps and the new names from the swap on.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from intersection_sim.env import IntersectionEnv
from intersection_sim.state import SOURCE_POLICY
from tmaml_planner.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from tmaml_planner.planner_core import PlannerCore
from tmaml_planner.policies import CHECKPOINT_DIR, load_policy, make_policy, reload_policy


def renamed(src: str, name: str, dst: Path) -> Path:
    """Write the shipped checkpoint ``src`` under another policy name (atomically)."""
    data = load_checkpoint(CHECKPOINT_DIR / f'{src}.pt')
    meta = dict(data.pop('metadata'), name=name)
    return save_checkpoint(dst, meta, data)


# -- pure --------------------------------------------------------------------------------------
def test_reload_only_when_the_file_changed(tmp_path: Path) -> None:
    path = renamed('t_ddpg', 'first', tmp_path / 'live.pt')
    loaded = load_policy(str(path))
    assert loaded.policy.name == 'first' and loaded.path == path and loaded.digest
    assert reload_policy(loaded) is None
    renamed('t_ddpg', 'first', path)          # rewritten with the same content
    assert reload_policy(loaded) is None
    renamed('t_maml_ddpg', 'second', path)
    new = reload_policy(loaded)
    assert new is not None and new.policy.name == 'second' and new.digest != loaded.digest
    path.write_bytes(b'not a checkpoint')
    with pytest.raises(CheckpointError, match='is not a weights-only file'):
        reload_policy(new)
    path.unlink()
    with pytest.raises(CheckpointError, match='no checkpoint'):
        reload_policy(new)
    assert reload_policy(load_policy('rule_based')) is None


def _states(seed: int, n: int) -> list:
    env = IntersectionEnv()
    snap, _ = env.reset(seed=seed, options={'episode_id': 0})
    out = [snap]
    for _ in range(n - 1):
        snap, *_ = env.step(1.0)
        out.append(snap)
    return out


def test_a_swap_with_the_same_k_keeps_the_frame_history() -> None:
    states = _states(seed=3, n=12)
    swapped = PlannerCore(make_policy('t_ddpg'))
    for s in states[:6]:
        swapped.on_state(s)
    swapped.set_policy(make_policy('t_maml_ddpg'))
    after = [swapped.on_state(s) for s in states[6:]]
    reference = PlannerCore(make_policy('t_maml_ddpg'))
    expected = [reference.on_state(s) for s in states][6:]
    assert after == expected
    assert all(c is not None and c.source == SOURCE_POLICY for c in after)
    assert swapped.stats.resets == 1 and swapped.stats.fallbacks == 0
    # Another k: a fresh buffer, still a policy command for the next state.
    swapped.set_policy(make_policy('ddpg'))
    cmd = swapped.on_state(_states(seed=3, n=13)[-1])
    assert cmd is not None and cmd.source == SOURCE_POLICY and cmd.policy == 'ddpg'
    assert swapped.buffer.k == 1


# -- ROS ---------------------------------------------------------------------------------------
@pytest.mark.ros
@pytest.mark.timeout(90)
def test_policy_parameter_and_reload_swap_without_a_gap(tmp_path: Path) -> None:
    pytest.importorskip('rclpy')
    pytest.importorskip('tmaml_msgs')
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from ros_helpers import RosTestbed
    from std_srvs.srv import Trigger

    from intersection_sim.bags import read_bag
    from tmaml_msgs.msg import AccelCommand

    first = renamed('t_ddpg', 'swap_a', tmp_path / 'a.pt')
    live = renamed('t_maml_ddpg', 'swap_b', tmp_path / 'live.pt')
    bag = tmp_path / 'bag'
    bed = RosTestbed(tmp_path)
    try:
        probe = bed.make_probe()
        cmds = probe.subscribe('accel_cmd', AccelCommand)
        bed.start('tmaml_planner', 'planner_node', {'policy': str(first)}, 'planner_node')
        probe.wait_matched(sub_topic='accel_cmd', timeout=30.0)
        params = AsyncParameterClient(probe.node, 'planner_node')
        reload = probe.node.create_client(Trigger, '/planner_node/reload')
        probe.spin_until(lambda: params.services_are_ready() and reload.service_is_ready(),
                         30.0, 'the planner services')
        bed.start('intersection_sim', 'sim_node',
                  {'mode': 'realtime', 'rate_hz': 20.0, 'seed': 14, 'num_episodes': 3,
                   'bag_path': str(bag)}, 'sim_node')

        def named(name: str) -> int:
            return sum(r.msg.policy == name for r in cmds)

        def call(future, what: str):
            probe.spin_until(future.done, 10.0, what)
            return future.result()

        probe.spin_until(lambda: named('swap_a') >= 25, 30.0, 'commands of swap_a')
        result = call(params.set_parameters([Parameter('policy', value=str(live))]),
                      'the policy parameter to be set')
        assert result.results[0].successful, result.results[0].reason
        probe.spin_until(lambda: named('swap_b') >= 25, 15.0, 'commands of swap_b')
        unchanged = call(reload.call_async(Trigger.Request()), 'an unchanged reload')
        assert unchanged.success and 'unchanged' in unchanged.message
        renamed('t_ddpg', 'swap_c', live)   # a trainer writing a new checkpoint
        done = call(reload.call_async(Trigger.Request()), 'the reload')
        assert done.success, done.message
        assert "'swap_b' -> 'swap_c'" in done.message
        probe.spin_until(lambda: named('swap_c') >= 25, 15.0, 'commands of swap_c')
        live.write_bytes(b'broken')
        failed = call(reload.call_async(Trigger.Request()), 'a failing reload')
        assert not failed.success and "kept policy 'swap_c'" in failed.message
        probe.spin_until(lambda: named('swap_c') >= 35, 15.0, 'more commands of swap_c')
    finally:
        bed.close()       # the simulator closes its bag on SIGINT

    contents = read_bag(bag)
    state_time = {(m.msg.episode_id, m.msg.step): m.log_time_ns
                  for m in reversed(contents['traffic_state'])}      # first copy of each
    answers: dict[tuple[int, int], tuple[int, int, str, str]] = {}
    for m in contents['accel_cmd']:
        key = (m.msg.episode_id, m.msg.step)
        answers.setdefault(key, (m.log_time_ns, m.msg.source, m.msg.policy, m.msg.reason))
    keys = sorted(state_time)
    used = [k for k in keys if k in answers]
    first_a = next(i for i, k in enumerate(keys) if answers.get(k, (0, 0, ''))[2] == 'swap_a')
    last_c = max(i for i, k in enumerate(keys) if answers.get(k, (0, 0, ''))[2] == 'swap_c')
    window = keys[first_a:last_c + 1]
    assert used, 'no command in the bag'
    names = []
    late = []
    for key in window:
        nxt = (key[0], key[1] + 1)
        assert key in answers, f'no command for {key} in the bag'
        t, source, name, reason = answers[key]
        # A policy answer (the safety gate's vetoes are policy answers with a reason).
        assert source == SOURCE_POLICY and (not reason or reason.startswith('gate: ')), \
            (key, source, reason)
        if nxt in state_time and t > state_time[nxt]:
            late.append(key)
        names.append(name)
    # The names change once each, in order: no command of an old policy after a swap.
    runs = [n for i, n in enumerate(names) if i == 0 or names[i - 1] != n]
    assert runs == ['swap_a', 'swap_b', 'swap_c'], runs
    swaps = [i for i in range(1, len(names)) if names[i] != names[i - 1]]
    near = [key for key in late if any(abs(window.index(key) - s) <= 3 for s in swaps)]
    assert not near, f'commands late around a swap: {near} (all late: {late})'

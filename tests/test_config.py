"""The shipped parameter files list every declared parameter with its default, and load.

``config/sim.yaml``, ``config/planner.yaml`` and ``config/trainer.yaml`` mirror the parameters
that ``sim_node``, ``planner_node`` and ``trainer_node`` declare; these tests construct each
node in-process and compare, so the files cannot drift from the code, then load the files
through ``--ros-args --params-file`` in-process (and sim_node's and planner_node's with the
real node processes in closed loop).
"""

from __future__ import annotations

import importlib
import random
import re
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

yaml = pytest.importorskip('yaml')
rclpy = pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs.msg', reason='needs the built colcon workspace')

from rclpy.node import Node  # noqa: E402

from tmaml_planner.cli.launcher import (  # noqa: E402
    isolated_env,
    read_results,
    ros2_executable,
    stop_node,
)

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / 'ros2_ws' / 'src'
# node name -> (parameter file, module, node class)
NODES = {
    'sim_node': (SRC / 'intersection_sim' / 'config' / 'sim.yaml',
                 'intersection_sim.nodes.sim_node', 'SimNode'),
    'planner_node': (SRC / 'tmaml_planner' / 'config' / 'planner.yaml',
                     'tmaml_planner.nodes.planner_node', 'PlannerNode'),
    'trainer_node': (SRC / 'tmaml_planner' / 'config' / 'trainer.yaml',
                     'tmaml_planner.nodes.trainer_node', 'TrainerNode'),
}
# Non-default values for every kind of parameter, to see that a file is really read.
CHANGED = {
    'sim_node': {'seed': 7, 'max_vehicles': 4, 'layouts': 'A,B', 'rate_hz': 20.0,
                 'exit_on_finish': False},
    'planner_node': {'max_state_age_s': 0.25, 'torch_threads': 2, 'gate_margin_before_s': 0.0,
                     'gate_as_trained': False},
    'trainer_node': {'seed': 3, 'updates_per_bag': 500, 'bc_alpha': 2.5,
                     'algorithm': 'ddpg', 'exit_when_done': False},
}


def _typed(params: dict[str, Any]) -> dict[str, tuple[str, Any]]:
    """``{name: (type name, value)}``, so that 1 and 1.0 or 1 and True count as different."""
    return {k: (type(v).__name__, v) for k, v in params.items()}


ANY = '/**'   # the key that applies a file to a node of any name and namespace


def _read_yaml(node_name: str, path: Path) -> dict[str, Any]:
    data = yaml.safe_load(path.read_text())
    assert list(data) == [ANY], f'{path}: top-level key must be {ANY!r} (any node name)'
    assert list(data[ANY]) == ['ros__parameters'], f'{path}: expected ros__parameters'
    return dict(data[ANY]['ros__parameters'])


def _node_parameters(node_name: str, ros_args: list[str]) -> dict[str, Any]:
    """Construct the node in-process and return its own parameters (not rclpy's built-ins)."""
    _, module, cls_name = NODES[node_name]
    node_cls = getattr(importlib.import_module(module), cls_name)
    rclpy.init(args=['test_config', *ros_args], domain_id=random.randint(1, 100))
    try:
        probe = Node('test_config_probe')
        builtin = set(probe.list_parameters([], 0).names)
        probe.destroy_node()
        node = node_cls()
        try:
            names = [n for n in node.list_parameters([], 0).names if n not in builtin]
            return {p.name: p.value for p in node.get_parameters(names)}
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown()


@pytest.mark.parametrize('node_name', sorted(NODES))
def test_yaml_lists_every_declared_parameter_with_its_default(node_name: str) -> None:
    path = NODES[node_name][0]
    declared = _node_parameters(node_name, [])
    in_file = _read_yaml(node_name, path)
    assert sorted(in_file) == sorted(declared), (
        f'{path.name} keys differ from the parameters {node_name} declares: '
        f'only in file {sorted(set(in_file) - set(declared))}, '
        f'only declared {sorted(set(declared) - set(in_file))}')
    assert _typed(in_file) == _typed(declared)


@pytest.mark.parametrize('node_name', sorted(NODES))
def test_params_file_loads_in_process(node_name: str, tmp_path: Path) -> None:
    path = NODES[node_name][0]
    loaded = _node_parameters(node_name, ['--ros-args', '--params-file', str(path)])
    assert _typed(loaded) == _typed(_read_yaml(node_name, path))
    # A changed copy: the values come from the file, not from the defaults.
    data = yaml.safe_load(path.read_text())
    data[ANY]['ros__parameters'].update(CHANGED[node_name])
    changed = tmp_path / path.name
    changed.write_text(yaml.safe_dump(data))
    loaded = _node_parameters(node_name, ['--ros-args', '--params-file', str(changed)])
    assert _typed(loaded) == _typed(data[ANY]['ros__parameters'])
    # Under a namespace and another node name, the same file applies (it did not with
    # '<node_name>:' keys: a params file was silently ignored under -r __ns:=/car1).
    loaded = _node_parameters(node_name, ['--ros-args', '-r', '__ns:=/car1', '-r',
                                          f'__node:={node_name}_2', '--params-file',
                                          str(changed)])
    assert _typed(loaded) == _typed(data[ANY]['ros__parameters'])


def test_params_files_run_two_namespaced_pairs(tmp_path: Path) -> None:
    """Two sim/planner pairs under /car1 and /car2 on one domain, each from its params files.

    Each pair's files differ (seed, policy), so the results show that every file applied
    under its namespace, and that the pairs did not hear each other.
    """
    env = isolated_env()
    ros2 = ros2_executable()
    pairs = {'car1': {'seed': 7, 'policy': 'rule_based'},
             'car2': {'seed': 8, 'policy': 't_maml_ddpg'}}
    procs: list[subprocess.Popen[bytes]] = []
    sims: dict[str, subprocess.Popen[bytes]] = {}
    logs: list[Any] = []
    try:
        for ns, values in pairs.items():
            files = {}
            for node, key in (('sim_node', 'seed'), ('planner_node', 'policy')):
                data = yaml.safe_load(NODES[node][0].read_text())
                data[ANY]['ros__parameters'][key] = values[key]
                if node == 'sim_node':
                    data[ANY]['ros__parameters'].update(
                        num_episodes=1, results_path=str(tmp_path / f'{ns}.jsonl'))
                files[node] = tmp_path / f'{ns}_{node}.yaml'
                files[node].write_text(yaml.safe_dump(data))
            for node, package in (('planner_node', 'tmaml_planner'),
                                  ('sim_node', 'intersection_sim')):
                log = (tmp_path / f'{ns}_{node}.log').open('wb')
                logs.append(log)
                proc = subprocess.Popen(
                    [ros2, 'run', package, node, '--ros-args', '-r', f'__ns:=/{ns}',
                     '--params-file', str(files[node])],
                    env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
                procs.append(proc)
                if node == 'sim_node':
                    sims[ns] = proc
        deadline = time.monotonic() + 120.0
        while any(s.poll() is None for s in sims.values()) and time.monotonic() < deadline:
            time.sleep(0.1)
        for ns, sim in sims.items():
            log = (tmp_path / f'{ns}_sim_node.log').read_text()
            assert sim.returncode == 0, f'{ns} sim_node did not finish cleanly:\n{log}'
            assert f'[{ns}.sim_node]' in log
    finally:
        for proc in reversed(procs):
            stop_node(proc)
        for log in logs:
            log.close()
    for ns, values in pairs.items():
        episodes = read_results(tmp_path / f'{ns}.jsonl')
        assert len(episodes) == 1
        assert episodes[0]['seed'] == values['seed']          # its own sim file
        assert episodes[0]['policy'] == values['policy']      # its own planner file


def test_params_files_run_the_closed_loop(tmp_path: Path) -> None:
    """Both node processes started with the shipped files finish one lockstep episode."""
    env = isolated_env()
    results = tmp_path / 'episodes.jsonl'
    ros2 = ros2_executable()
    sim_yaml, planner_yaml = NODES['sim_node'][0], NODES['planner_node'][0]
    procs: list[subprocess.Popen[bytes]] = []
    with (tmp_path / 'planner_node.log').open('wb') as plog, \
            (tmp_path / 'sim_node.log').open('wb') as slog:
        try:
            procs.append(subprocess.Popen(
                [ros2, 'run', 'tmaml_planner', 'planner_node', '--ros-args',
                 '--params-file', str(planner_yaml)],
                env=env, stdout=plog, stderr=subprocess.STDOUT, start_new_session=True))
            procs.append(subprocess.Popen(
                [ros2, 'run', 'intersection_sim', 'sim_node', '--ros-args',
                 '--params-file', str(sim_yaml), '-p', 'num_episodes:=1',
                 '-p', f'results_path:={results}'],
                env=env, stdout=slog, stderr=subprocess.STDOUT, start_new_session=True))
            sim = procs[1]
            deadline = time.monotonic() + 90.0
            while sim.poll() is None and time.monotonic() < deadline:
                assert procs[0].poll() is None, (tmp_path / 'planner_node.log').read_text()
                time.sleep(0.1)
            log = (tmp_path / 'sim_node.log').read_text()
            assert sim.returncode == 0, f'sim_node did not finish cleanly:\n{log}'
        finally:
            for proc in reversed(procs):
                stop_node(proc)
    episodes = read_results(results)
    assert len(episodes) == 1
    assert episodes[0]['seed'] == 0          # the file's seed
    assert episodes[0]['policy'] == 't_maml_ddpg_gated'   # the file's (default) policy


FLOAT_PARAMS = {'sim_node': ('rate_hz', 'lockstep_resend_s'),
                'planner_node': ('max_state_age_s', 'max_state_lead_s', 'gate_margin_before_s',
                                 'gate_margin_after_s'),
                'trainer_node': ('watch_period_s', 'bc_alpha')}


@pytest.mark.parametrize('node_name', sorted(FLOAT_PARAMS))
def test_float_parameters_take_integer_values(node_name: str) -> None:
    """``-p rate_hz:=20`` (an integer) is a number like 20.0, not a type error."""
    args = ['--ros-args']
    for name in FLOAT_PARAMS[node_name]:
        args += ['-p', f'{name}:=2']
    loaded = _node_parameters(node_name, args)
    for name in FLOAT_PARAMS[node_name]:
        assert loaded[name] == 2


@pytest.mark.parametrize(('node_name', 'name', 'value', 'needle'), [
    ('sim_node', 'rate_hz', '1000', 'outside the allowed range 0.1 to 100'),
    ('sim_node', 'lockstep_resend_s', 'soon', "'soon' is not a number"),
    ('planner_node', 'max_state_age_s', '-1.0', 'outside the allowed range 0.01 to 60'),
    ('planner_node', 'gate_margin_after_s', '-0.5', 'outside the allowed range 0 to 10'),
    ('trainer_node', 'bc_alpha', 'true', 'True is not a number'),
])
def test_an_unusable_number_names_the_parameter_and_the_range(node_name, name, value, needle):
    with pytest.raises(ValueError, match=rf'^parameter {name}: .*{re.escape(needle)}'):
        _node_parameters(node_name, ['--ros-args', '-p', f'{name}:={value}'])


def test_planner_checks_numbers_set_at_run_time() -> None:
    """``ros2 param set`` of an age: an int is taken, a word or an out-of-range value refused."""
    from rclpy.parameter import Parameter

    from tmaml_planner.nodes.planner_node import PlannerNode
    rclpy.init(args=['test_config', '--ros-args', '-p', 'policy:=rule_based'],
               domain_id=random.randint(1, 100))
    try:
        node = PlannerNode()
        try:
            ok, word, far = node.set_parameters([
                Parameter('max_state_age_s', value=2), Parameter('max_state_lead_s', value='x'),
                Parameter('max_state_age_s', value=600.0)])
            assert ok.successful and node.core.max_state_age == 2.0
            assert not word.successful and "'x' is not a number" in word.reason
            assert not far.successful and 'outside the allowed range' in far.reason
            assert node.core.max_state_lead == 0.5 and node.core.max_state_age == 2.0
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown()


def test_planner_gate_margins_reach_the_gate_and_are_checked() -> None:
    """The gate's margins as parameters: at start, at run time, kept across on / off."""
    from rclpy.parameter import Parameter

    from tmaml_planner.nodes.planner_node import PlannerNode
    from tmaml_planner.safety_gate import GateConfig
    rclpy.init(args=['test_config', '--ros-args', '-p', 'policy:=rule_based',
                     '-p', 'gate_margin_before_s:=0'], domain_id=random.randint(1, 100))
    try:
        node = PlannerNode()
        try:
            gate = node.core.gate
            assert gate is not None
            assert (gate.config.margin_before, gate.config.margin_after) == (
                0.0, GateConfig().margin_after)
            ok, bad = node.set_parameters([Parameter('gate_margin_after_s', value=0.25),
                                           Parameter('gate_margin_before_s', value=11.0)])
            assert ok.successful and not bad.successful
            assert 'gate_margin_before_s' in bad.reason and 'allowed range 0 to 10' in bad.reason
            assert node.core.gate.config == GateConfig(margin_before=0.0, margin_after=0.25)
            # A set with a bad value changes nothing, not even its good values.
            res = node.set_parameters_atomically([Parameter('gate_margin_before_s', value=2.0),
                                                  Parameter('max_state_age_s', value='x')])
            assert not res.successful and "'x' is not a number" in res.reason
            assert node.core.gate.config == GateConfig(margin_before=0.0, margin_after=0.25)
            assert node.get_parameter('gate_margin_before_s').value == 0
            # Off, then on again: the margins set are kept, and a margin set while the gate
            # is off applies when it is switched back on.
            assert node.set_parameters([Parameter('safety_gate', value=False)])[0].successful
            assert node.core.gate is None
            assert node.set_parameters([Parameter('gate_margin_after_s', value=1)])[0].successful
            assert node.core.gate is None
            assert node.set_parameters([Parameter('safety_gate', value=True)])[0].successful
            assert node.core.gate.config == GateConfig(margin_before=0.0, margin_after=1.0)
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown()


def test_planner_flags_a_gate_trained_policy_deployed_without_its_gate(tmp_path,
                                                                      monkeypatch) -> None:
    """A warning in the log at start and after each change of the gate, the policy or its file.

    With ``gate_as_trained`` false: every policy runs behind the margin parameters.
    """
    from rclpy.impl.rcutils_logger import RcutilsLogger
    from rclpy.parameter import Parameter
    from std_srvs.srv import Trigger

    from tmaml_planner.checkpoint import make_metadata, save_checkpoint
    from tmaml_planner.features import FRAME_SIZE
    from tmaml_planner.learning.networks import Actor
    from tmaml_planner.nodes.planner_node import PlannerNode

    def write(margin: float) -> None:
        meta = make_metadata('t_ddpg', k=4, hidden=(8,), activation='tanh', name='gated')
        meta['train_config'] = {'train_gate': True, 'gate': {'margin_before': margin,
                                                             'margin_after': 0.0}}
        save_checkpoint(path, meta, {'actor': Actor(4 * FRAME_SIZE, (8,), 'tanh').state_dict()})
    path = tmp_path / 'gated.pt'
    write(0.0)
    warnings: list[str] = []
    real = RcutilsLogger.warning
    monkeypatch.setattr(RcutilsLogger, 'warning',
                        lambda self, msg, **kw: (warnings.append(msg), real(self, msg, **kw))[1])
    rclpy.init(args=['test_config', '--ros-args', '-p', f'policy:={path}',
                     '-p', 'gate_as_trained:=false'], domain_id=random.randint(1, 100))
    try:
        node = PlannerNode()
        try:
            # Started behind the default gate.
            assert len(warnings) == 1 and 'behind margins 1 s / 0.5 s' in warnings[0]
            assert warnings[0].endswith('set gate_margin_before_s:=0 gate_margin_after_s:=0')
            assert node.set_parameters_atomically([Parameter('gate_margin_before_s', value=0.0),
                                                   Parameter('gate_margin_after_s', value=0.0)]
                                                  ).successful
            assert node.core.deployment_warning() is None and len(warnings) == 1
            assert node.set_parameters([Parameter('safety_gate', value=False)])[0].successful
            assert len(warnings) == 2 and 'runs here without it' in warnings[1]
            # To the rule (trained ungated: nothing to say) and back to the gated actor.
            assert node.set_parameters([Parameter('policy', value='rule_based')])[0].successful
            assert len(warnings) == 2
            assert node.set_parameters([Parameter('policy', value=str(path))])[0].successful
            assert len(warnings) == 3 and 'runs here without it' in warnings[2]
            assert node.set_parameters([Parameter('safety_gate', value=True)])[0].successful
            assert len(warnings) == 3
            # The trainer rewrites the file, trained behind other margins: ~/reload says so.
            write(0.25)
            response = node._on_reload(Trigger.Request(), Trigger.Response())
            assert response.success and 'reloaded' in response.message
            assert len(warnings) == 4 and 'with margins 0.25 s / 0 s' in warnings[3]
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown()


def test_planner_runs_each_policy_behind_the_gate_it_was_trained_behind(tmp_path,
                                                                       monkeypatch) -> None:
    """``gate_as_trained`` (the default): the margins follow the policy, at start and on change.

    A gate-trained checkpoint runs behind its training margins, whatever the margin
    parameters say; a policy trained without the gate runs behind the parameters; a switch,
    a reload, or ``gate_as_trained`` itself changes the gate with nothing to warn about
    until the margins differ from the training ones.
    """
    from rclpy.impl.rcutils_logger import RcutilsLogger
    from rclpy.parameter import Parameter
    from std_srvs.srv import Trigger

    from tmaml_planner.checkpoint import make_metadata, save_checkpoint
    from tmaml_planner.features import FRAME_SIZE
    from tmaml_planner.learning.networks import Actor
    from tmaml_planner.nodes.planner_node import PlannerNode

    def write(margin: float) -> None:
        meta = make_metadata('t_ddpg', k=4, hidden=(8,), activation='tanh', name='gated')
        meta['train_config'] = {'train_gate': True, 'gate': {'margin_before': margin,
                                                             'margin_after': 0.0}}
        save_checkpoint(path, meta, {'actor': Actor(4 * FRAME_SIZE, (8,), 'tanh').state_dict()})

    def margins(node: PlannerNode) -> tuple[float, float] | None:
        gate = node.core.gate
        return None if gate is None else (gate.config.margin_before, gate.config.margin_after)

    def set_ok(node: PlannerNode, name: str, value: object) -> None:
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert result.successful, result.reason

    path = tmp_path / 'gated.pt'
    write(0.25)
    warnings: list[str] = []
    infos: list[str] = []
    real, real_info = RcutilsLogger.warning, RcutilsLogger.info
    monkeypatch.setattr(RcutilsLogger, 'warning',
                        lambda self, msg, **kw: (warnings.append(msg), real(self, msg, **kw))[1])
    monkeypatch.setattr(RcutilsLogger, 'info',
                        lambda self, msg, **kw: (infos.append(msg),
                                                 real_info(self, msg, **kw))[1])
    rclpy.init(args=['test_config', '--ros-args', '-p', f'policy:={path}',
                     '-p', 'gate_margin_before_s:=2'], domain_id=random.randint(1, 100))
    try:
        node = PlannerNode()
        try:
            assert node.get_parameter('gate_as_trained').value is True
            assert margins(node) == (0.25, 0.0) and warnings == []
            # Trained without the gate: the margin parameters, as given at start.
            set_ok(node, 'policy', 'rule_based')
            assert margins(node) == (2.0, 0.5)
            set_ok(node, 'gate_margin_after_s', 1.5)
            assert margins(node) == (2.0, 1.5)
            # Back to the gated actor, then its file rewritten with other margins.
            set_ok(node, 'policy', str(path))
            assert margins(node) == (0.25, 0.0)
            # A margin set now is kept for the other policies; the log says it changes nothing.
            set_ok(node, 'gate_margin_after_s', 1.25)
            assert margins(node) == (0.25, 0.0)
            assert infos[-1] == ('gate_margin_*_s set to 2 s / 1.25 s; the safety gate stays '
                                 'on (margins 0.25 s / 0 s, as trained) (gate_as_trained)')
            set_ok(node, 'gate_margin_after_s', 1.5)
            write(0.75)
            response = node._on_reload(Trigger.Request(), Trigger.Response())
            assert response.success and 'reloaded' in response.message
            assert margins(node) == (0.75, 0.0) and warnings == []
            # Off and on again: still as trained.
            set_ok(node, 'safety_gate', False)
            assert margins(node) is None and len(warnings) == 1
            set_ok(node, 'safety_gate', True)
            assert margins(node) == (0.75, 0.0) and len(warnings) == 1
            # gate_as_trained false: the parameters for every policy, and the warning.
            set_ok(node, 'gate_as_trained', False)
            assert margins(node) == (2.0, 1.5)
            assert len(warnings) == 2 and 'behind margins 2 s / 1.5 s' in warnings[1]
            bad = node.set_parameters([Parameter('gate_as_trained', value='yes')])[0]
            assert not bad.successful and 'BOOL' in bad.reason   # rclpy's type check
            assert margins(node) == (2.0, 1.5)
            set_ok(node, 'gate_as_trained', True)
            assert margins(node) == (0.75, 0.0) and len(warnings) == 2
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown()


def test_planner_default_is_the_gated_t_maml_ddpg_behind_its_training_gate() -> None:
    """No parameters: the shipped gate-trained T-MAML-DDPG, behind the 0 s / 0 s gate."""
    from tmaml_planner.nodes.planner_node import PlannerNode
    rclpy.init(args=['test_config'], domain_id=random.randint(1, 100))
    try:
        node = PlannerNode()
        try:
            assert node.get_parameter('policy').value == 't_maml_ddpg_gated'
            gate = node.core.gate
            assert gate is not None
            assert (gate.config.margin_before, gate.config.margin_after) == (0.0, 0.0)
            assert node.core.deployment_warning() is None
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown()

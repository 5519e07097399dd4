"""Every entry point's ``--help`` lists each option with its default; the launcher's options.

The options come from config dataclasses through tyro, so the expected flags and defaults
are read from the dataclasses themselves: a field added without reaching the command line
(or a default the help misstates) fails here.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Callable, Sequence
from dataclasses import MISSING, fields, is_dataclass, replace
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
from script_loader import load_script

from tmaml_planner.cli import bag_eval, bag_info, launcher, train

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / 'ros2_ws' / 'src'
# One column of options: at 200 columns tyro sets groups side by side and a default's text
# can be split by the neighbouring column's lines (seen once train had --seeds). Wrapped
# lines are fine: the check below collapses whitespace.
COLUMNS = '100'


def _script(name: str) -> ModuleType:
    """Import ``scripts/<name>.py`` as a module."""
    return load_script(name)


def _default_text(value: Any) -> str:
    """How tyro prints a default."""
    if isinstance(value, tuple):
        return ' '.join(map(str, value))
    if value == '':
        return "''"
    return str(value)


def expected_options(cls: type, prefix: str = '', flat: Sequence[str] = ()) -> dict[str, str]:
    """``{flag: default text}`` of every field of ``cls``, nested dataclasses as ``--a.b``.

    Fields named in ``flat`` are nested dataclasses whose flags carry no prefix.
    """
    out: dict[str, str] = {}
    for f in fields(cls):
        if f.default is not MISSING:
            default = f.default
        elif f.default_factory is not MISSING:
            default = f.default_factory()
        else:
            continue                         # a positional argument: checked on its own
        if is_dataclass(default):
            inner = '' if f.name in flat else f'{prefix}{f.name}.'
            out.update(expected_options(type(default), inner))
        else:
            out[f'--{prefix}{f.name.replace("_", "-")}'] = _default_text(default)
    return out


def _normalise(text: str) -> str:
    """Return the options part of a help text, rules and boxes removed, whitespace collapsed.

    tyro draws boxes on a terminal and plain rules otherwise (as under capsys).
    """
    first = re.search(r'^[\s│╭─]*(positional arguments|options)\b', text, re.MULTILINE)
    assert first, f'no options section in:\n{text}'
    options = re.sub(r'[│╭╮╰╯─•]|-{3,}', ' ', text[first.start():])
    return ' '.join(options.split())


def assert_lists_options(help_text: str, options: dict[str, str]) -> None:
    """Each flag appears in ``help_text``, the first default after it being its default."""
    text = _normalise(help_text)
    for flag, default in options.items():
        m = re.search(rf'(?<![\w.-]){re.escape(flag)}(?=[ ,])', text)
        assert m, f'{flag} missing from the help:\n{help_text}'
        hint = re.search(r'\((default: .*?|repeatable|required)\)', text[m.end():])
        assert hint, f'no default after {flag}'
        want = '(repeatable)' if default == '' else f'(default: {default})'
        assert hint.group(0) == want, (flag, hint.group(0), want)


def _help_of(entry: Callable[[list[str]], Any], argv: list[str],
             capsys: pytest.CaptureFixture[str]) -> str:
    """Run ``entry(argv)`` (``--help`` among them); check it exits 0 and return the text."""
    try:
        code = entry(argv)
    except SystemExit as exc:
        code = exc.code
    assert code in (0, None)
    return capsys.readouterr().out


@pytest.fixture(autouse=True)
def _wide(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv('COLUMNS', COLUMNS)


def test_train_help_lists_every_config_field(capsys) -> None:
    text = _help_of(train.main, ['--help'], capsys)
    options = expected_options(train.TrainCommand, flat=['train'])
    assert {'--episodes', '--maml.first-order', '--ddpg.hidden', '--progress'} <= set(options)
    assert_lists_options(text, options)
    assert '--no-progress' in text and '--no-tensorboard' in text


def test_train_help_shows_the_config_file_values_as_defaults(tmp_path, capsys) -> None:
    cfg = tmp_path / 'cfg.yaml'
    cfg.write_text('episodes: 7\nddpg: {hidden: [32, 16]}\n')
    text = _help_of(train.main, ['--config', str(cfg), '--help'], capsys)
    assert_lists_options(text, {'--episodes': '7', '--ddpg.hidden': '32 16', '--seed': '0'})


def test_launcher_help(capsys) -> None:
    text = _help_of(launcher.main, ['--help'], capsys)
    options = expected_options(launcher.LaunchOptions)
    assert {'--mode', '--namespace', '--domain-id', '--policy', '--episodes', '--seed',
            '--layouts', '--out'} <= set(options)
    assert_lists_options(text, options)
    assert '{lockstep,realtime}' in text


@pytest.mark.parametrize('command', [bag_eval.ClosedLoopCommand, bag_eval.OpenLoopCommand])
def test_bag_eval_help(command, capsys) -> None:
    text = _help_of(bag_eval.parse_args, [command.name, '--help'], capsys)
    assert_lists_options(text, expected_options(command))
    assert re.search(r'BAG .*\(required\)', _normalise(text))
    top = _help_of(bag_eval.parse_args, ['--help'], capsys)
    assert 'closed-loop' in top and 'open-loop' in top


def test_bag_info_help(capsys) -> None:
    text = _help_of(bag_info.parse_args, ['--help'], capsys)
    assert_lists_options(text, expected_options(bag_info.BagInfoCommand))
    assert re.search(r'BAG .*\(required\)', _normalise(text))
    assert '--json' in text and 'ros2 bag info' in text


def test_demo_help_keeps_its_options(capsys) -> None:
    demo = _script('demo')
    text = _help_of(demo.main, ['--help'], capsys)
    options = expected_options(launcher.LaunchOptions)
    assert {'--policy', '--episodes', '--seed', '--layouts'} <= set(options)
    assert_lists_options(text, options)


def test_experiments_help(capsys) -> None:
    experiments = _script('experiments')
    text = _help_of(experiments.main, ['--help'], capsys)
    assert_lists_options(text, expected_options(experiments.Command))
    assert '{train,report,all,status,claims,readme}' in text


@pytest.mark.parametrize('name', ['bench', 'bench_batched', 'bench_bags', 'bench_train'])
def test_bench_help(name, capsys) -> None:
    if name == 'bench_bags':
        pytest.importorskip('rclpy')
        pytest.importorskip('tmaml_msgs.msg', reason='needs the built colcon workspace')
    script = _script(name)
    text = _help_of(script.main, ['--help'], capsys)
    assert_lists_options(text, expected_options(script.BenchOptions))


@pytest.mark.parametrize(('name', 'options'), [('ship_checkpoints', 'ShipOptions'),
                                               ('tune_rule', 'TuneOptions'),
                                               ('gate_eval', 'GateEvalOptions'),
                                               ('tune_gate', 'TuneGateOptions'),
                                               ('held_out_eval', 'HeldOutOptions'),
                                               ('maml_inner_step', 'DiagnoseOptions')])
def test_other_script_help(name, options, capsys, monkeypatch) -> None:
    monkeypatch.syspath_prepend(str(ROOT / 'scripts'))      # ship_checkpoints imports experiments
    script = _script(name)
    text = _help_of(script.main, ['--help'], capsys)
    assert_lists_options(text, expected_options(getattr(script, options)))


def test_experiment_runs_reach_train_as_their_overrides() -> None:
    """Each run of the grid hands its overrides to ``train`` as flags it parses."""
    experiments = _script('experiments')
    runs = [r for name in ('full', 'cleanrl', 'learning')
            for r in experiments.make_preset(name).runs]
    assert any(isinstance(v, bool) and not v for r in runs for _, v in r.overrides)
    assert any(k == 'flush_denormal' and v is True for r in runs for k, v in r.overrides)
    for run in runs:
        cmd = train.parse_args(['--algorithm', run.algorithm, '--seed', str(run.seed),
                                *run.train_flags()])
        assert (cmd.train.algorithm, cmd.train.seed) == (run.algorithm, run.seed)
        for key, value in run.overrides:
            got: Any = cmd.train
            for part in key.split('.'):
                got = getattr(got, part)
            assert got == value, (run.name, key)


def test_experiment_presets_and_labels() -> None:
    """The cleanrl preset: 1 update per step, ablations on 3 seeds, populations."""
    experiments = _script('experiments')
    full, cleanrl = experiments.make_preset('full'), experiments.make_preset('cleanrl')
    assert not full.population and cleanrl.population
    assert [r.name for r in full.runs if r.label == 'T-DDPG'][0] == 't_ddpg-episodes2000-s0'
    for run in cleanrl.runs:
        assert dict(run.overrides)['updates_per_step'] == 1.0
    ablation_seeds = {r.seed for r in cleanrl.runs if r.group != 'main'}
    assert ablation_seeds == {0, 1, 2}
    tasks = experiments.plan_tasks(cleanrl.runs, cleanrl.population)
    assert len(tasks) == 8 and [len(t) for t in tasks[:3]] == [5, 5, 5]
    # --max-members splits a configuration's seeds in seed order, and drops no run.
    split = experiments.plan_tasks(cleanrl.runs, cleanrl.population, max_members=2)
    assert [len(t) for t in split[:3]] == [2, 2, 1]
    assert [r.seed for t in split[:3] for r in t] == [0, 1, 2, 3, 4]
    assert sorted(r.name for t in split for r in t) == sorted(r.name for r in cleanrl.runs)
    alone = experiments.plan_tasks(cleanrl.runs, cleanrl.population, max_members=1)
    assert [len(t) for t in alone] == [1] * len(cleanrl.runs)
    with pytest.raises(ValueError, match='at least 1'):
        experiments.plan_tasks(cleanrl.runs, cleanrl.population, max_members=0)
    with pytest.raises(SystemExit, match='--max-members must be at least 1'):
        experiments.main(['train', '--preset', 'quick', '--max-members', '0'])
    with pytest.raises(SystemExit, match='unknown labels'):
        experiments.cmd_train('quick', experiments.RaySession(), ['No such label'])


def test_learning_preset_stacks_one_change_per_row() -> None:
    """Issue 10's grid: each stacked row is the row before plus its change; 3 seeds."""
    experiments = _script('experiments')
    learning = experiments.make_preset('learning')
    assert {r.seed for r in learning.runs} == {0, 1, 2, 3, 4}
    # Every row has seeds 0-2; the rows of LEARNING_MORE_SEEDS have their extra seeds too.
    seeds = {}
    for r in learning.runs:
        seeds.setdefault(r.label, set()).add(r.seed)
    more = dict(experiments.LEARNING_MORE_SEEDS)
    assert more and all(seeds[label] == {0, 1, 2, *more.get(label, ())} for label in seeds)
    by_label = {r.label: dict(r.overrides) for r in learning.runs if r.seed == 0}
    base = by_label['T-DDPG']
    assert base['updates_per_step'] == 1.0 and base['warmup_steps'] == 10_000
    previous = base
    for label, change in experiments.LEARNING_STEPS:
        row = by_label[label]
        assert row == {**previous, **dict(change)}, label
        previous = row
    assert previous['ddpg.td3'] and previous['reward'] == 'product'
    assert previous['reward_scale'] == 0.01 and previous['ddpg.exploration_correlation_s'] > 0
    assert previous['stable_slots'] is True and previous['yield_share'] == (0.0, 1.0)
    assert previous['warmup_policy'] == 'rule_tuned'
    for label, change in experiments.LEARNING_ALONE:
        assert by_label[label] == {**base, **dict(change)}
    for label in ('T-MAML-DDPG all changes', 'DDPG all changes'):
        assert by_label[label] == previous
    for label, start, change, _ in experiments.LEARNING_BRANCHES:
        assert by_label[label] == {**by_label[start], **dict(change)}
    assert by_label[experiments.LEARNING_BRANCHES[0][0]]['train_gate'] is True
    # A branch that changes a key the stack already sets replaces it in place: one flag.
    cost = experiments.LEARNING_BRANCHES[1][0]
    assert by_label[cost]['reward'] == 'product_discounted'
    (run,) = [r for r in learning.runs if r.label == cost and r.seed == 0]
    assert run.train_flags().count('--reward') == 1
    assert [k for k, _ in run.overrides] == [k for k, _ in
                                             next(r for r in learning.runs if r.seed == 0 and
                                                  r.label == experiments.LEARNING_STEPS[-1][0]
                                                  ).overrides]
    assert experiments.with_changes((('a', 1), ('b', 2)), (('c', 3), ('a', 4))) == (
        ('a', 4), ('b', 2), ('c', 3))
    # Always-go's demonstrations replace the rule's in the 0 s / 0 s gate branch.
    go = by_label[experiments.LEARNING_BRANCHES[3][0]]
    assert go['warmup_policy'] == 'always_go' and go['gate.margin_before'] == 0.0
    assert list(go) == list(by_label[experiments.LEARNING_BRANCHES[2][0]])
    # The actor-cap branch widens the saturation margin behind that gate; the reward x0.1
    # branch of it replaces the stack's x0.01 in place.
    cap = by_label[experiments.LEARNING_BRANCHES[4][0]]
    assert cap['ddpg.saturation_margin'] == 3.0 and cap['gate.margin_after'] == 0.0
    scaled = by_label[experiments.LEARNING_BRANCHES[5][0]]
    assert scaled['reward_scale'] == 0.1 and scaled['ddpg.saturation_margin'] == 3.0
    assert list(scaled) == list(cap)
    assert experiments.branch_gate(experiments.LEARNING_BRANCHES[5][0]) == (
        ('margin_before', 0.0), ('margin_after', 0.0))
    # The penalty-free branch of the cap branch: the penalty off, the rest the cap branch's.
    free = by_label[experiments.LEARNING_BRANCHES[6][0]]
    assert free == {**cap, 'ddpg.saturation_penalty': 0.0}
    # Decisions held 0.3 s: the discount per decision keeps the 10 s horizon of 0.99 a step.
    held = by_label[experiments.LEARNING_BRANCHES[7][0]]
    assert held == {**cap, 'action_repeat': 3, 'ddpg.gamma': 0.970299}
    assert held['ddpg.gamma'] == pytest.approx(0.99 ** 3)
    # An extra seed of a row is that row's run on another seed, in the same population.
    (cap3,) = [r for r in learning.runs if r.label == experiments.LEARNING_BRANCHES[4][0]
               and r.seed == 3]
    assert dict(cap3.overrides) == cap and cap3.name.endswith('-s3')
    tasks = experiments.plan_tasks(learning.runs, learning.population)
    assert len(tasks) == 24
    assert sorted(len(t) for t in tasks) == [3] * 22 + [5, 5]
    assert len({r.name for r in learning.runs}) == len(learning.runs)
    # Folder names fit the file system; a name only as long as the limit is kept whole.
    assert all(len(r.name) <= experiments.NAME_LIMIT == 255 for r in learning.runs)
    whole = [r for r in learning.runs if r.label == experiments.LEARNING_BRANCHES[0][0]][0]
    assert whole.name.endswith('-warmup_policyrule_tuned-train_gatetrue-s0')
    (long,) = [r for r in learning.runs if r.seed == 1 and r.label ==
               experiments.LEARNING_BRANCHES[2][0]]
    assert len(long.name) > 240 and long.name.startswith('t_ddpg-episodes2000-')
    assert '--' not in long.name
    assert long.name.endswith('-train_gatetrue-gate_margin_before0_0-gate_margin_after0_0-s1')
    assert long.name.endswith('-s1') and long.name[:-3] == replace(long, seed=0).name[:-3]
    assert replace(long, overrides=long.overrides[:-1] + (('gate.margin_after', 0.25),)
                   ).name != long.name


PYTHON_M_HELP = [
    ['tmaml_planner.cli.train', '--help'],
    ['tmaml_planner.cli.launcher', '--help'],
    ['tmaml_planner.cli.bag_eval', 'closed-loop', '--help'],
    ['tmaml_planner.cli.bag_info', '--help'],
]


def test_every_cli_console_script_is_in_the_help_checks() -> None:
    """Each ``tmaml_planner.cli`` entry point of setup.py has its ``python -m`` check."""
    setup = (SRC / 'tmaml_planner' / 'setup.py').read_text()
    scripts = dict(re.findall(r"'(\w+) = (tmaml_planner\.cli\.\w+):main'", setup))
    assert {'train', 'launch_stack', 'bag_eval', 'bag_info'} <= set(scripts)
    assert set(scripts.values()) == {argv[0] for argv in PYTHON_M_HELP}


@pytest.mark.parametrize('argv', PYTHON_M_HELP)
def test_python_m_help_of_the_source_tree(argv) -> None:
    env = dict(os.environ, COLUMNS=COLUMNS, PYTHONPATH=os.pathsep.join(
        [str(SRC / 'intersection_sim'), str(SRC / 'tmaml_planner')]))
    res = subprocess.run([sys.executable, '-m', *argv], env=env, capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.startswith('usage: ')


@pytest.mark.parametrize(('argv', 'needle'), [
    (['--namespace', '1robot'], 'not a ROS namespace'),
    (['--namespace', 'a b'], 'not a ROS namespace'),
    (['--domain-id', '300'], '--domain-id must be in 0-232'),
    (['--episodes', '0'], '--episodes must be >= 1'),
    (['--layouts', 'A,Z'], "unknown ['Z']; known layouts ['A', 'B', 'C']"),
    (['--layouts', ','], 'unknown []'),
    (['--gate-margin-before', '-0.5'], '--gate-margin-before must be in [0, 10] s, got -0.5'),
    (['--gate-margin-after', 'nan'], '--gate-margin-after must be in [0, 10] s, got nan'),
])
def test_launcher_refuses_bad_options_before_starting_anything(argv, needle, tmp_path,
                                                                capsys) -> None:
    assert launcher.main([*argv, '--out', str(tmp_path / 'run')]) == 2
    err = capsys.readouterr().err
    assert err.startswith('launch_stack: error: ') and needle in err
    assert not (tmp_path / 'run').exists()


def test_launcher_runs_a_policy_behind_the_gate_it_was_trained_behind(tmp_path) -> None:
    from tmaml_planner.checkpoint import make_metadata, save_checkpoint
    from tmaml_planner.features import FRAME_SIZE
    from tmaml_planner.learning.networks import Actor
    path = tmp_path / 'gated.pt'
    meta = make_metadata('t_ddpg', k=4, hidden=(8,), activation='tanh', name='gated',
                         train_config={'train_gate': True, 'gate': {'margin_before': 0.25,
                                                                    'margin_after': 0.75}})
    save_checkpoint(path, meta, {'actor': Actor(4 * FRAME_SIZE, (8,), 'tanh').state_dict()})

    def margins(**kw):
        gate, warning = launcher.planner_gate(launcher.LaunchOptions(**kw))
        return (None if gate is None else (gate.margin_before, gate.margin_after)), warning

    # By default a gate-trained policy runs behind its training margins, not the options'.
    assert margins(policy=str(path), gate_margin_before=2.0) == ((0.25, 0.75), None)
    # A policy trained without the gate runs behind the options' margins.
    assert margins(policy='t_ddpg', gate_margin_before=2.0, gate_margin_after=1.5) == (
        (2.0, 1.5), None)
    # --no-gate-as-trained: the options' margins for every policy, and planner_node's warning.
    got, warning = margins(policy=str(path), gate_as_trained=False)
    assert got == (1.0, 0.5)
    assert warning is not None and 'runs here behind margins 1 s / 0.5 s' in warning
    assert 'gate_margin_before_s:=0.25 gate_margin_after_s:=0.75' in warning
    got, warning = margins(policy=str(path), safety_gate=False)
    assert got is None and warning is not None and 'runs here without it' in warning
    assert margins(policy='t_ddpg', safety_gate=False) == (None, None)
    # A checkpoint that cannot be loaded: the options' margins; planner_node will refuse it.
    assert margins(policy=str(tmp_path / 'missing.pt')) == ((1.0, 0.5), None)


@pytest.mark.parametrize(('text', 'ns'), [('', ''), ('/', ''), ('robot1', '/robot1'),
                                          ('/fleet/robot_2/', '/fleet/robot_2')])
def test_ros_namespace(text, ns) -> None:
    assert launcher.ros_namespace(text) == ns


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_launcher_runs_both_nodes_under_the_namespace(bed) -> None:
    """Topics connect under /robot1 on the domain asked for; nothing on the bare names.

    10 episodes (a few seconds) so that the probe, which can only discover the nodes once
    they are up, hears some of the run on a loaded machine too.
    """
    pytest.importorskip('tmaml_msgs.msg', reason='needs the built colcon workspace')
    from tmaml_msgs.msg import AccelCommand, TrafficState
    probe = bed.make_probe()
    states = probe.subscribe('/robot1/traffic_state', TrafficState)
    commands = probe.subscribe('/robot1/accel_cmd', AccelCommand)
    bare = probe.subscribe('/traffic_state', TrafficState)
    bare_cmd = probe.subscribe('/accel_cmd', AccelCommand)
    log = bed.tmp / 'launcher.out'
    with log.open('w') as out:
        proc = subprocess.Popen(
            [launcher.ros2_executable(), 'run', 'tmaml_planner', 'launch_stack',
             '--policy', 'rule_based', '--episodes', '10', '--namespace', 'robot1',
             '--domain-id', str(bed.domain_id), '--no-bag', '--out', 'run'],
            cwd=bed.tmp, env=bed.env, stdout=out, stderr=subprocess.STDOUT)
        try:
            probe.spin_until(lambda: proc.poll() is not None, 100, 'the launcher to finish')
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    lines = log.read_text().strip().splitlines()
    assert proc.returncode == 0, '\n'.join(lines)
    assert 'in namespace /robot1' in lines[0] and f'ROS domain {bed.domain_id}' in lines[0]
    summary = json.loads((bed.tmp / lines[-1]).read_text())
    assert summary['scenarios'] == 10 and summary['ros_domain_id'] == bed.domain_id
    assert summary['bag'] is None
    assert states and commands, 'nothing heard under /robot1'
    assert not bare and not bare_cmd
    assert '[robot1.sim_node]' in (bed.tmp / 'run' / 'sim_node.log').read_text()
    assert '[robot1.planner_node]' in (bed.tmp / 'run' / 'planner_node.log').read_text()


NODE_CONFIGS = {
    ('intersection_sim', 'sim_node'): SRC / 'intersection_sim' / 'config' / 'sim.yaml',
    ('tmaml_planner', 'planner_node'): SRC / 'tmaml_planner' / 'config' / 'planner.yaml',
    ('tmaml_planner', 'trainer_node'): SRC / 'tmaml_planner' / 'config' / 'trainer.yaml',
}


@pytest.mark.ros
@pytest.mark.parametrize(('package', 'node'), list(NODE_CONFIGS))
def test_node_help_lists_every_parameter_with_its_default(package, node) -> None:
    """``ros2 run <pkg> <node> --help`` prints the parameters and exits 0 without starting.

    The parameter file is kept equal to the node's declarations by test_config, so every
    declared parameter and its default appear.
    """
    yaml = pytest.importorskip('yaml')
    params = yaml.safe_load(NODE_CONFIGS[package, node].read_text())['/**']['ros__parameters']
    res = subprocess.run([launcher.ros2_executable(), 'run', package, node, '--help'],
                         env=launcher.isolated_env(), capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.startswith(f'usage: ros2 run {package} {node} [--ros-args')
    lines = res.stdout.splitlines()
    for name, default in params.items():
        line = next((x for x in lines if x.strip().startswith(f'{name}:')), None)
        assert line is not None, f'{name} missing from {node} --help'
        shown = yaml.safe_load(line.split('#')[0])[name]
        assert shown == default and type(shown) is type(default), (name, line)
    assert 'Traceback' not in res.stderr


@pytest.mark.ros
@pytest.mark.parametrize(('package', 'node', 'param', 'needle'), [
    ('intersection_sim', 'sim_node', 'layouts:=A,Z', "parameter layouts: unknown ['Z']"),
    ('intersection_sim', 'sim_node', 'max_vehicles:=9', 'max_vehicles out of range'),
    ('intersection_sim', 'sim_node', 'seed:=abc', 'seed'),
    ('intersection_sim', 'sim_node', 'rate_hz:=0', 'parameter rate_hz: 0 is outside'),
    ('tmaml_planner', 'planner_node', 'max_state_age_s:=fast', 'parameter max_state_age_s'),
])
def test_a_bad_parameter_value_stops_the_node_in_one_line(package, node, param,
                                                           needle) -> None:
    """One line naming the parameter and what is allowed, exit 2, no traceback."""
    res = subprocess.run([launcher.ros2_executable(), 'run', package, node, '--ros-args',
                          '-p', param], env=launcher.isolated_env(), capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 2, res.stdout + res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith(f'{node}: cannot start: ') and needle in last, res.stderr
    assert 'Traceback' not in res.stderr


def test_pip_only_tool_help(capsys) -> None:
    """planner_policy's subcommands and topic_rate list their options with defaults."""
    pytest.importorskip('rclpy')
    pytest.importorskip('tmaml_msgs.msg', reason='needs the built colcon workspace')
    from tmaml_planner.nodes import planner_policy, topic_rate, trigger

    for name, command in (('get', planner_policy.GetCommand),
                          ('set', planner_policy.SetCommand),
                          ('reload', planner_policy.ReloadCommand)):
        text = _help_of(planner_policy.main, [name, '--help'], capsys)
        assert_lists_options(text, expected_options(command))
    assert re.search(r'POLICY .*\(required\)', _normalise(
        _help_of(planner_policy.main, ['set', '--help'], capsys)))
    top = _help_of(planner_policy.main, ['--help'], capsys)
    assert all(name in top for name in ('get', 'set', 'reload', 'ros2 param set'))
    text = _help_of(topic_rate.main, ['--help'], capsys)
    assert_lists_options(text, expected_options(topic_rate.RateOptions))
    assert 'ros2 topic hz' in text
    text = _help_of(trigger.main, ['--help'], capsys)
    assert_lists_options(text, expected_options(trigger.TriggerOptions))
    assert 'ros2 service call' in text


def test_experiment_table_has_the_fair_bar_columns() -> None:
    """Tab. 1 rows: pooled exact collision bound and mean episode time, rendered."""
    from intersection_sim.state import Outcome
    from tmaml_planner.metrics import binomial_upper_bound, summarize
    experiments = _script('experiments')
    rows = [{'outcome': Outcome.PASSED, 'duration': 10.0},
            {'outcome': Outcome.COLLISION, 'duration': 4.0},
            {'outcome': Outcome.TIMEOUT, 'duration': 30.0},
            {'outcome': Outcome.PASSED, 'duration': 12.0}]
    summaries = [summarize(rows, 'p'), summarize(rows[:2] + rows[3:] + rows[3:], 'p')]
    evals = {'Rule-based (tuned)': {4: summaries}}
    table = experiments.build_table(evals, experiments.make_preset('quick'))
    row, = table
    assert row['collision_rate_upper95_pooled'] == pytest.approx(binomial_upper_bound(2, 8))
    assert row['mean_episode_time_s'][0] == pytest.approx((14.0 + 9.5) / 2)
    text = experiments.markdown({'preset': 'quick', 'episodes': 200, 'runs_trained': 0,
                                 'runs_missing': [], 'table': table, 'learning': {},
                                 'figures': []})
    line = next(x for x in text.splitlines() if x.startswith('| Rule-based (tuned)'))
    assert f'{100 * binomial_upper_bound(2, 8):.2f}' in line and '11.75' in line
    assert 'mean episode time' in text

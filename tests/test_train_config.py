"""The documented training config file equals TrainConfig's defaults and loads."""

from dataclasses import asdict
from pathlib import Path

import pytest
import yaml

from tmaml_planner.cli.train import main, parse_args
from tmaml_planner.learning.sim_training import TrainConfig, config_from_dict

FILE = Path(__file__).resolve().parents[1] / 'ros2_ws/src/tmaml_planner/config/train.yaml'


def _lists(d):
    return {k: _lists(v) if isinstance(v, dict) else list(v) if isinstance(v, tuple) else v
            for k, v in d.items()}


def test_train_yaml_lists_every_key_with_its_default():
    loaded = yaml.safe_load(FILE.read_text())
    assert loaded == _lists(asdict(TrainConfig()))
    assert config_from_dict(loaded) == TrainConfig()


def test_flags_override_the_file():
    cmd = parse_args(['--config', str(FILE), '--algorithm', 't_maml_ddpg', '--episodes', '40',
                      '--seed', '3', '--maml.first-order', '--ddpg.hidden', '64', '64'])
    cfg = cmd.train
    assert (cfg.algorithm, cfg.episodes, cfg.seed, cfg.frames) == ('t_maml_ddpg', 40, 3, 4)
    assert cfg.maml.first_order and cfg.ddpg.hidden == (64, 64)
    assert cfg.maml.inner_lr == TrainConfig().maml.inner_lr


def test_a_file_that_is_not_a_mapping_is_refused(tmp_path, capsys):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('- 1\n- 2\n')
    assert main(['--config', str(bad)]) == 2
    assert 'expected a mapping' in capsys.readouterr().err


@pytest.mark.parametrize('text', ['episodes: -1\n', 'ddpg: {hiden: [1]}\n'])
def test_bad_values_are_reported(tmp_path, capsys, text):
    bad = tmp_path / 'bad.yaml'
    bad.write_text(text)
    assert main(['--config', str(bad)]) == 2
    assert 'bad configuration' in capsys.readouterr().err


def test_the_file_is_the_base_and_unset_flags_keep_its_values(tmp_path):
    custom = tmp_path / 'custom.yaml'
    custom.write_text('episodes: 7\nmaml: {inner_lr: 0.01}\nddpg: {hidden: [32, 32]}\n')
    cmd = parse_args(['--seed', '5', '--config', str(custom), '--no-progress'])
    assert cmd.config == custom and not cmd.progress and cmd.tensorboard
    cfg = cmd.train
    assert (cfg.episodes, cfg.seed, cfg.maml.inner_lr, cfg.ddpg.hidden) == (7, 5, 0.01, (32, 32))
    assert cfg.maml.first_order is False and cfg.algorithm == TrainConfig().algorithm


def test_bad_flag_values_are_reported(capsys):
    assert main(['--algorithm', 'sac']) == 2
    err = capsys.readouterr().err
    assert 'bad configuration' in err and 't_maml_ddpg' in err


def test_the_training_gate_takes_its_parameters_and_refuses_them_alone(tmp_path, capsys):
    """``gate``: the margins of the gate a run trains behind, by flag or file."""
    from tmaml_planner.learning.sim_training import training_gate
    from tmaml_planner.safety_gate import GateConfig
    cfg = parse_args(['--train-gate', '--gate.margin-before', '0', '--gate.margin-after',
                      '0']).train
    assert (cfg.gate.margin_before, cfg.gate.margin_after) == (0.0, 0.0)
    assert cfg.gate.speed_cap == GateConfig().speed_cap
    gate = training_gate(cfg)
    assert gate is not None and gate.config == cfg.gate
    assert training_gate(TrainConfig()) is None
    assert training_gate(TrainConfig(train_gate=True)).config == GateConfig()
    custom = tmp_path / 'gate.yaml'
    custom.write_text('train_gate: true\ngate: {margin_before: 0.25}\n')
    assert parse_args(['--config', str(custom)]).train.gate.margin_before == 0.25
    # Gate settings without the gate would silently do nothing.
    assert main(['--gate.margin-before', '0']) == 2
    err = capsys.readouterr().err
    assert 'bad configuration' in err and 'set train_gate too' in err
    custom.write_text('gate: {margin_after: 2.0, no_such_key: 1}\ntrain_gate: true\n')
    assert main(['--config', str(custom)]) == 2
    assert 'unknown gate config keys' in capsys.readouterr().err
    # Only the margins, which planner_node deploys, and only usable values of them.
    assert main(['--train-gate', '--gate.speed-cap', '12']) == 2
    assert "only the gate's margins" in capsys.readouterr().err
    for bad in ('-1', 'nan', '11'):
        assert main(['--train-gate', '--gate.margin-after', bad]) == 2
        assert 'gate.margin_after must be in [0, 10] s' in capsys.readouterr().err

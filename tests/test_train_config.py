"""The documented training config file equals TrainConfig's defaults and loads."""

from dataclasses import asdict
from pathlib import Path

import pytest
import yaml

from tmaml_planner.cli.train import build_config, main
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
    import argparse
    args = argparse.Namespace(config=str(FILE), algorithm='t_maml_ddpg', episodes=40,
                              seed=3, k=None, set=['maml.first_order=true',
                                                   'ddpg.hidden=[64, 64]'])
    cfg = build_config(args)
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

"""Tests for tools/ros2, the minimal `ros2 run` of the pip-only environment."""

import os
import pathlib
import subprocess
import sys

import pytest

pytest.importorskip('ament_index_python')

SHIM = pathlib.Path(__file__).resolve().parents[1] / 'tools' / 'ros2'


def make_prefix(root: pathlib.Path, package: str, executables: dict[str, str]) -> pathlib.Path:
    """Lay out a fake ament prefix holding one package and its executables."""
    prefix = root / 'prefix'
    marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / package
    marker.parent.mkdir(parents=True)
    marker.write_text('')
    lib = prefix / 'lib' / package
    lib.mkdir(parents=True)
    for name, body in executables.items():
        exe = lib / name
        exe.write_text(body)
        exe.chmod(0o755)
    return prefix


def run_shim(args: list[str], prefix: pathlib.Path | None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    if prefix is None:
        env.pop('AMENT_PREFIX_PATH', None)
    else:
        env['AMENT_PREFIX_PATH'] = str(prefix)
    return subprocess.run(
        [sys.executable, str(SHIM), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


ECHO = '#!/bin/sh\nfor a in "$@"; do echo "arg:$a"; done\nexit 3\n'


def test_unknown_package(tmp_path: pathlib.Path) -> None:
    prefix = make_prefix(tmp_path, 'fake_pkg', {'talker': ECHO})
    result = run_shim(['run', 'no_such_pkg', 'talker'], prefix)
    assert result.returncode == 1
    assert "Package 'no_such_pkg' not found" in result.stderr


def test_unknown_package_without_prefix_path(tmp_path: pathlib.Path) -> None:
    result = run_shim(['run', 'no_such_pkg', 'talker'], None)
    assert result.returncode == 1
    assert "Package 'no_such_pkg' not found" in result.stderr


def test_unknown_executable_lists_choices(tmp_path: pathlib.Path) -> None:
    prefix = make_prefix(tmp_path, 'fake_pkg', {'talker': ECHO, 'listener': ECHO})
    (prefix / 'lib' / 'fake_pkg' / 'data.txt').write_text('not executable')
    result = run_shim(['run', 'fake_pkg', 'nope'], prefix)
    assert result.returncode == 1
    assert "No executable 'nope' found in package 'fake_pkg'" in result.stderr
    assert 'talker' in result.stderr
    assert 'listener' in result.stderr
    assert 'data.txt' not in result.stderr


def test_forwards_arguments_and_exit_code(tmp_path: pathlib.Path) -> None:
    prefix = make_prefix(tmp_path, 'fake_pkg', {'talker': ECHO})
    args = ['hello world', '--ros-args', '-p', 'mode:=realtime', '-r', '__node:=x']
    result = run_shim(['run', 'fake_pkg', 'talker', *args], prefix)
    assert result.returncode == 3
    assert result.stdout.splitlines() == [f'arg:{a}' for a in args]


@pytest.mark.parametrize(
    'args',
    [[], ['topic', 'list'], ['bag', 'info', 'x'], ['run'], ['run', 'fake_pkg']],
)
def test_usage_for_anything_else(tmp_path: pathlib.Path, args: list[str]) -> None:
    prefix = make_prefix(tmp_path, 'fake_pkg', {'talker': ECHO})
    result = run_shim(args, prefix)
    assert result.returncode == 2
    assert 'usage: ros2 run' in result.stderr
    assert 'minimal stand-in' in result.stderr


@pytest.mark.parametrize(('verb', 'tool'), [('param', 'planner_policy'), ('service', 'trigger'),
                                            ('topic', 'topic_rate'), ('bag', 'bag_info')])
def test_missing_verbs_name_the_project_tool(tmp_path: pathlib.Path, verb: str,
                                             tool: str) -> None:
    result = run_shim([verb, 'anything'], make_prefix(tmp_path, 'fake_pkg', {}))
    assert result.returncode == 2
    assert f'use instead: ros2 run tmaml_planner {tool}' in result.stderr

"""Launch the simulator and planner nodes as separate processes (no rclpy here).

This is the documented launcher for the pip-only environment, where ``ros2 launch`` does
not exist; on a real install the launch files in ``launch/`` do the same. Each run gets
its own ROS domain id so concurrent runs on one machine do not hear each other.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any


class LaunchError(RuntimeError):
    """A node process could not be started or did not finish."""


def ros2_executable() -> str:
    """Path of the ``ros2`` command (the real CLI or the project's stand-in)."""
    exe = shutil.which('ros2')
    if exe is None:
        raise LaunchError('no ros2 command on PATH: run `source scripts/env.sh` (or '
                          '`make setup` first) so the workspace and ros2 are available')
    return exe


def isolated_env(domain_id: int | None = None) -> dict[str, str]:
    """Copy the environment, with a private ROS domain on the loopback interface."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id if domain_id is not None
                               else random.SystemRandom().randint(1, 100))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env['PYTHONUNBUFFERED'] = '1'
    return env


def _param(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return json.dumps(value) if value == '' else value
    return str(value)


def node_command(package: str, executable: str, params: Mapping[str, Any]) -> list[str]:
    """``ros2 run package executable --ros-args -p k:=v ...``."""
    cmd = [ros2_executable(), 'run', package, executable, '--ros-args']
    for k, v in params.items():
        cmd += ['-p', f'{k}:={_param(v)}']
    return cmd


def start_node(package: str, executable: str, params: Mapping[str, Any],
               env: Mapping[str, str], log_path: Path) -> subprocess.Popen[bytes]:
    """Start a node process, its stdout and stderr going to ``log_path``."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log = log_path.open('wb')
    try:
        return subprocess.Popen(node_command(package, executable, params), env=dict(env),
                                stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
    finally:
        log.close()


def stop_node(proc: subprocess.Popen[bytes], timeout: float = 5.0) -> int:
    """Interrupt a node (SIGINT, then SIGKILL after ``timeout``); return its exit code."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return int(proc.returncode)


def read_results(path: Path) -> list[dict[str, Any]]:
    """Episode results the simulator appended to ``path`` (one JSON object a line)."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def run_closed_loop(out_dir: Path, *, policy: str, episodes: int, seed: int,
                    layouts: str = 'A', mode: str = 'lockstep', timeout: float = 600.0,
                    extra_sim_params: Mapping[str, Any] | None = None,
                    extra_planner_params: Mapping[str, Any] | None = None,
                    env: Mapping[str, str] | None = None) -> list[dict[str, Any]]:
    """Run ``episodes`` episodes (seeds ``seed .. seed + episodes - 1``) over DDS.

    Returns:
        the simulator's per-episode results, in episode order.

    Raises:
        LaunchError: a node exited early or the run exceeded ``timeout`` seconds.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    results_path = out_dir / 'episodes.jsonl'
    results_path.unlink(missing_ok=True)
    env = dict(env) if env is not None else isolated_env()
    planner = start_node('tmaml_planner', 'planner_node',
                         {'policy': policy, **(extra_planner_params or {})}, env,
                         out_dir / 'planner_node.log')
    sim = start_node('intersection_sim', 'sim_node',
                     {'mode': mode, 'seed': seed, 'num_episodes': episodes,
                      'layouts': layouts, 'results_path': str(results_path),
                      **(extra_sim_params or {})}, env, out_dir / 'sim_node.log')
    deadline = time.monotonic() + timeout
    try:
        while sim.poll() is None:
            if planner.poll() is not None:
                raise LaunchError(f'planner_node exited with code {planner.returncode}; '
                                  f'see {out_dir / "planner_node.log"}')
            if time.monotonic() > deadline:
                raise LaunchError(f'closed loop did not finish within {timeout:.0f} s; '
                                  f'see the logs in {out_dir}')
            time.sleep(0.1)
        if sim.returncode != 0:
            raise LaunchError(f'sim_node exited with code {sim.returncode}; '
                              f'see {out_dir / "sim_node.log"}')
    finally:
        stop_node(sim)
        stop_node(planner)
    return read_results(results_path)

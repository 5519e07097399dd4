"""Launch the simulator and planner nodes as separate processes (no rclpy here).

    ros2 run tmaml_planner launch_stack --policy rule_based --episodes 10 --mode realtime
    python -m tmaml_planner.cli.launcher --namespace robot1 --domain-id 42

This is the documented launcher for the pip-only environment, where ``ros2 launch`` does
not exist; on a real install the launch files in ``launch/`` do the same. Each run gets
its own ROS domain id (a random one unless ``--domain-id`` is given) so concurrent runs on
one machine do not hear each other. It prints a metrics table, writes the same figures to
``<out>/summary.json`` and prints that file's path last; the simulator records the run
into a bag in ``<out>/bag``.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import tyro

from intersection_sim.layout import parse_layouts
from tmaml_planner.checkpoint import CheckpointError
from tmaml_planner.metrics import format_table, summarize
from tmaml_planner.policies import DEFAULT_POLICY, load_policy
from tmaml_planner.rollout import DEMO_BANK_SEED
from tmaml_planner.safety_gate import (
    GateConfig,
    check_margin,
    deployed_gate,
    deployment_warning,
)

PROG = 'launch_stack'
# ROS 2 accepts domain ids 0-232; 0-101 are the ones safe on every Linux host.
MAX_DOMAIN_ID = 232
_NAMESPACE = re.compile(r'^(/[A-Za-z_][A-Za-z0-9_]*)+$')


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


def ros_namespace(text: str) -> str:
    """``text`` as an absolute ROS namespace (``robot1`` -> ``/robot1``; ``''`` stays ``''``).

    Raises:
        ValueError: not a valid namespace.
    """
    if text in ('', '/'):
        return ''
    ns = '/' + text.strip('/') if not text.startswith('/') else text.rstrip('/')
    if not _NAMESPACE.match(ns):
        raise ValueError(f'namespace {text!r} is not a ROS namespace: use names of letters, '
                         f'digits and _ (not starting with a digit) separated by /, '
                         f'e.g. robot1 or /fleet/robot1')
    return ns


def node_command(package: str, executable: str, params: Mapping[str, Any],
                 namespace: str = '') -> list[str]:
    """``ros2 run package executable --ros-args [-r __ns:=/NS] -p k:=v ...``."""
    cmd = [ros2_executable(), 'run', package, executable, '--ros-args']
    if namespace:
        cmd += ['-r', f'__ns:={ros_namespace(namespace)}']
    for k, v in params.items():
        cmd += ['-p', f'{k}:={_param(v)}']
    return cmd


def start_node(package: str, executable: str, params: Mapping[str, Any],
               env: Mapping[str, str], log_path: Path,
               namespace: str = '') -> subprocess.Popen[bytes]:
    """Start a node process (in ``namespace``), its stdout and stderr going to ``log_path``."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log = log_path.open('wb')
    try:
        return subprocess.Popen(node_command(package, executable, params, namespace),
                                env=dict(env),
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
                    layouts: str = 'A', mode: str = 'lockstep', namespace: str = '',
                    timeout: float = 600.0,
                    extra_sim_params: Mapping[str, Any] | None = None,
                    extra_planner_params: Mapping[str, Any] | None = None,
                    env: Mapping[str, str] | None = None) -> list[dict[str, Any]]:
    """Run ``episodes`` episodes (seeds ``seed .. seed + episodes - 1``) over DDS.

    Both nodes run in ``namespace`` (``-r __ns:=/NS``; their topics are under it), in the
    ROS domain of ``env`` (default: :func:`isolated_env`, a random private one).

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
                         out_dir / 'planner_node.log', namespace)
    sim = start_node('intersection_sim', 'sim_node',
                     {'mode': mode, 'seed': seed, 'num_episodes': episodes,
                      'layouts': layouts, 'results_path': str(results_path),
                      **(extra_sim_params or {})}, env, out_dir / 'sim_node.log', namespace)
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


@dataclass(frozen=True)
class LaunchOptions:
    """Run sim_node and planner_node in closed loop as two processes over DDS.

    Attributes:
        policy: 'rule_based', a shipped checkpoint name or a .pt path.
        episodes: scenarios in the bank (seeds seed .. seed + episodes - 1).
        seed: seed of the first scenario.
        layouts: comma-separated layouts, e.g. A,B,C.
        mode: lockstep (the simulator waits for each command) or realtime (it steps at its
            rate whether or not a command came).
        namespace: ROS namespace of both nodes, their topics under it ('' for none).
        domain_id: ROS domain id of both nodes (None: a random one in 1-100).
        out: output folder (None: runs/<program>-<time>, below the working directory for
            launch_stack, in the repository for make demo).
        bag: record the run into <out>/bag.
        timeout_s: give up when the run takes longer than this.
        safety_gate: the planner's safety gate (planner_node's safety_gate parameter).
        gate_margin_before: s, the gate's margin before a vehicle enters a conflict zone
            (planner_node's gate_margin_before_s).
        gate_margin_after: s, its margin after the vehicle has left (gate_margin_after_s).
        gate_as_trained: a policy trained behind the gate runs behind the margins it was
            trained with, the two margins above holding for the others (planner_node's
            gate_as_trained); --no-gate-as-trained: every policy behind the margins above.
    """

    policy: str = DEFAULT_POLICY
    episodes: int = 100
    seed: int = DEMO_BANK_SEED
    layouts: str = 'A'
    mode: Literal['lockstep', 'realtime'] = 'lockstep'
    namespace: str = ''
    domain_id: int | None = None
    out: Path | None = None
    bag: bool = True
    timeout_s: float = 600.0
    safety_gate: bool = True
    gate_margin_before: float = GateConfig().margin_before
    gate_margin_after: float = GateConfig().margin_after
    gate_as_trained: bool = True


def _shown(path: Path) -> Path:
    """``path`` relative to the working directory when it lies below it."""
    try:
        return path.resolve().relative_to(Path.cwd().resolve())
    except ValueError:
        return path


def planner_gate(opts: LaunchOptions) -> tuple[GateConfig | None, str | None]:
    """Return the gate planner_node runs ``opts.policy`` behind (None: none), and its warning.

    The gate is :func:`~tmaml_planner.safety_gate.deployed_gate` of the options and the
    policy's training gate; the warning is planner_node's for a policy run without the gate
    it was trained behind (None when it runs as trained). A checkpoint that cannot be loaded
    gets the options' margins and no warning here: planner_node refuses it and the run fails
    with its log named.
    """
    configured = GateConfig(margin_before=opts.gate_margin_before,
                            margin_after=opts.gate_margin_after)
    try:
        policy = load_policy(opts.policy).policy
    except CheckpointError:
        return (configured if opts.safety_gate else None), None
    gate = (deployed_gate(configured, policy.trained_gate, opts.gate_as_trained)
            if opts.safety_gate else None)
    return gate, deployment_warning(policy.name, policy.trained_gate, gate)


def launch(opts: LaunchOptions, prog: str = PROG, runs_dir: Path = Path('runs')) -> int:
    """Run the closed loop of ``opts``, print the table and the JSON path last; exit code.

    The figures go to ``<out>/summary.json`` (keys of :func:`~tmaml_planner.metrics.summarize`
    and ``wall_time_s``, ``seeds``, ``layouts``, ``bag``, ``ros_domain_id``). Returns 0, 1
    when the run failed, 2 for bad options (each with one line naming the problem).
    """
    try:
        namespace = ros_namespace(opts.namespace)
        if opts.episodes < 1:
            raise ValueError(f'--episodes must be >= 1, got {opts.episodes}')
        try:
            parse_layouts(opts.layouts)
        except ValueError as exc:
            raise ValueError(f'--layouts {opts.layouts!r}: {exc}') from None
        if opts.domain_id is not None and not 0 <= opts.domain_id <= MAX_DOMAIN_ID:
            raise ValueError(f'--domain-id must be in 0-{MAX_DOMAIN_ID} (0-101 on any Linux '
                             f'host), got {opts.domain_id}')
        check_margin('--gate-margin-before', opts.gate_margin_before)
        check_margin('--gate-margin-after', opts.gate_margin_after)
    except ValueError as exc:
        print(f'{prog}: error: {exc}', file=sys.stderr)
        return 2
    gate_cfg, warning = planner_gate(opts)
    if warning:
        print(f'{prog}: warning: {warning}', file=sys.stderr, flush=True)
    out = opts.out or runs_dir / f'{prog}-{time.strftime("%Y%m%d-%H%M%S")}'
    bag = out / 'bag'
    env = isolated_env(opts.domain_id)
    domain = int(env['ROS_DOMAIN_ID'])
    t0 = time.monotonic()
    where = f' in namespace {namespace}' if namespace else ''
    gate = (f' with the safety gate (margins {gate_cfg.margin_before:g} s / '
            f'{gate_cfg.margin_after:g} s)' if gate_cfg is not None else
            ' without the safety gate')
    print(f'{prog}: {opts.episodes} scenarios (seeds {opts.seed}..'
          f'{opts.seed + opts.episodes - 1}), layouts {opts.layouts}, policy {opts.policy}'
          f'{gate}, '
          f'sim_node + planner_node over DDS in {opts.mode}{where}, ROS domain {domain}',
          flush=True)
    try:
        results = run_closed_loop(out, policy=opts.policy, episodes=opts.episodes,
                                  seed=opts.seed, layouts=opts.layouts, mode=opts.mode,
                                  namespace=namespace, timeout=opts.timeout_s, env=env,
                                  extra_sim_params={'bag_path': str(bag)} if opts.bag else None,
                                  extra_planner_params={
                                      'safety_gate': opts.safety_gate,
                                      'gate_margin_before_s': float(opts.gate_margin_before),
                                      'gate_margin_after_s': float(opts.gate_margin_after),
                                      'gate_as_trained': opts.gate_as_trained})
    except LaunchError as exc:
        print(f'{prog} failed: {exc}', file=sys.stderr)
        return 1
    if len(results) != opts.episodes:
        print(f'{prog} failed: {len(results)} of {opts.episodes} episodes finished; see {out}',
              file=sys.stderr)
        return 1
    policies = sorted({r['policy'] for r in results if r['policy']})
    summary = summarize(results, policy=','.join(policies) or opts.policy)
    summary['wall_time_s'] = round(time.monotonic() - t0, 2)
    summary['seeds'] = [opts.seed, opts.seed + opts.episodes - 1]
    summary['layouts'] = opts.layouts
    summary['bag'] = str(_shown(bag)) if opts.bag else None
    summary['ros_domain_id'] = domain
    summary['safety_gate'] = opts.safety_gate
    # The margins the planner ran behind (the policy's training gate under gate_as_trained).
    ran = gate_cfg or GateConfig(margin_before=opts.gate_margin_before,
                                 margin_after=opts.gate_margin_after)
    summary['gate_margin_before_s'] = ran.margin_before
    summary['gate_margin_after_s'] = ran.margin_after
    summary['gate_as_trained'] = opts.gate_as_trained
    print(format_table([summary]))
    print(f'wall time {summary["wall_time_s"]:.1f} s; ROS domain {domain}; '
          f'logs in {_shown(out)}')
    path = out / 'summary.json'
    path.write_text(json.dumps(summary, indent=2) + '\n')
    print(_shown(path))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run tmaml_planner launch_stack`` (``python -m`` too)."""
    return launch(tyro.cli(LaunchOptions, prog=PROG, description=__doc__, args=argv))


if __name__ == '__main__':
    sys.exit(main())

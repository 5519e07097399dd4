"""`make bench`: simulator throughput, planner per-frame compute, DDS round trip vs echo.

A benchmark, not a test: it prints figures and the settings they were taken with (torch
threads, cores). All three parts run in one process, one after another:

(a) steps per second of one IntersectionEnv (fixed seeds) under a constant action and under
    the rule-based policy (its decision time included), resets included;
(b) PlannerCore.on_state per frame (features + frame buffer + policy) for the rule-based
    policy, a randomly initialised 256-256 actor with k=4 loaded from a checkpoint (CleanRL's
    size) and the shipped default checkpoint (T-MAML-DDPG, 128-128, k=4);
(c) round trip over DDS from an in-process rclpy node: publish a TrafficState (from
    IntersectionEnv snapshots), wait for the AccelCommand of that step, against the bare
    echo node and planner_node, each in its own process on its own private ROS domain.
"""

from __future__ import annotations

import json
import math
import os
import platform
import random
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tyro

from intersection_sim.engine import SimConfig
from intersection_sim.env import IntersectionEnv
from intersection_sim.state import TrafficSnapshot
from tmaml_planner.checkpoint import make_metadata, save_checkpoint
from tmaml_planner.features import FRAME_SIZE
from tmaml_planner.learning.networks import Actor
from tmaml_planner.planner_core import PlannerCore
from tmaml_planner.policies import (
    DEFAULT_POLICY,
    ActorPolicy,
    Policy,
    RuleBasedPolicy,
    resolve_checkpoint,
)
from tmaml_planner.rule_based import GapAcceptancePolicy

SEED = 1000            # seed of the first episode; episode i uses SEED + i
CONSTANT_ACCEL = 0.5   # m/s^2, the constant-action policy
ACTOR_HIDDEN = (256, 256)
ACTOR_K = 4


def percentiles(samples: list[float], scale: float) -> dict[str, float]:
    """p50, p99, mean and max of ``samples`` times ``scale``, and the sample count."""
    a = np.asarray(samples, dtype=np.float64) * scale
    return {'n': int(a.size), 'p50': float(np.percentile(a, 50)),
            'p99': float(np.percentile(a, 99)), 'mean': float(a.mean()), 'max': float(a.max())}


# -- (a) simulator ---------------------------------------------------------------------------
def bench_sims(steps: int, policies: list[tuple[str, Callable[[TrafficSnapshot], float],
                                               Callable[[], None]]]) -> dict[str, Any]:
    """Run ``steps`` steps of one env per policy, interleaved step by step.

    Each policy (name, act, reset) drives its own env through episodes seeded SEED,
    SEED + 1, ...; only its own steps, resets and decisions count towards its time.
    Returns steps per second by policy name.
    """
    envs = [IntersectionEnv(SimConfig()) for _ in policies]
    snaps = [env.reset(seed=SEED)[0] for env in envs]
    episodes = [1] * len(envs)
    wall = [0.0] * len(envs)
    clock = time.perf_counter
    for _, _, reset in policies:
        reset()
    for _ in range(steps):
        for j, (env, (_, act, reset)) in enumerate(zip(envs, policies, strict=True)):
            t0 = clock()
            snap, _, term, trunc, _ = env.step(act(snaps[j]))
            if term or trunc:
                snap, _ = env.reset(seed=SEED + episodes[j])
                reset()
                episodes[j] += 1
            wall[j] += clock() - t0
            snaps[j] = snap
    return {name: {'steps': steps, 'episodes': episodes[j], 'wall_s': wall[j],
                   'steps_per_s': steps / wall[j]}
            for j, (name, _, _) in enumerate(policies)}


def collect_snapshots(n: int) -> list[TrafficSnapshot]:
    """``n`` consecutive snapshots of rule-based episodes (seeds SEED, SEED + 1, ...)."""
    env = IntersectionEnv(SimConfig())
    policy = GapAcceptancePolicy()
    out: list[TrafficSnapshot] = []
    episode = 0
    while len(out) < n:
        snap, _ = env.reset(seed=SEED + episode, options={'episode_id': episode})
        policy.reset()
        out.append(snap)
        while not env.done and len(out) < n:
            snap, *_ = env.step(policy.act(snap))
            out.append(snap)
        episode += 1
    return out


# -- (b) planner core ------------------------------------------------------------------------
def random_actor_checkpoint(folder: Path) -> Path:
    """Save a randomly initialised actor of the default size as a planner checkpoint."""
    torch.manual_seed(0)
    actor = Actor(ACTOR_K * FRAME_SIZE, ACTOR_HIDDEN, 'relu')
    meta = make_metadata('ddpg', ACTOR_K, ACTOR_HIDDEN, 'relu', name='random_actor_256x256')
    return save_checkpoint(folder / 'random_actor.pt', meta, {'actor': actor.state_dict()})


def bench_cores(policies: list[Policy], snaps: list[TrafficSnapshot],
                warmup: int) -> list[dict[str, Any]]:
    """Time PlannerCore.on_state per frame, the policies interleaved frame by frame."""
    cores = [PlannerCore(p) for p in policies]
    times: list[list[float]] = [[] for _ in cores]
    clock = time.perf_counter_ns
    for i, snap in enumerate(snaps):
        for j, core in enumerate(cores):
            t0 = clock()
            cmd = core.on_state(snap, 0.0)
            t1 = clock()
            if cmd is None or cmd.source != 0:
                raise RuntimeError(f'planner core gave {cmd} for step {snap.step}')
            if i >= warmup:
                times[j].append(t1 - t0)
    return [{'policy': p.name, 'k': p.k,
             'hidden': list(p.metadata['hidden']) if isinstance(p, ActorPolicy) else None,
             **percentiles(t, 1e-3)}
            for p, t in zip(policies, times, strict=True)]


# -- (c) DDS round trip ----------------------------------------------------------------------
class RoundTripError(RuntimeError):
    """A target node did not start, or did not answer."""


class _Client:
    """One rclpy context on its own domain: publishes states to one target, hears commands."""

    def __init__(self, label: str, domain_id: int, index: int) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from tmaml_msgs.msg import AccelCommand, TrafficState
        from tmaml_planner.nodes.planner_node import RELIABLE

        self.label = label
        self.context = rclpy.Context()
        rclpy.init(args=['bench'], context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(f'bench_client_{index}', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.got: dict[tuple[int, int], tuple[int, int]] = {}   # key -> (ns, source)
        self.pub = self.node.create_publisher(TrafficState, 'traffic_state', RELIABLE)
        self.node.create_subscription(AccelCommand, 'accel_cmd', self._on_cmd, RELIABLE)
        self.times: list[float] = []
        self.fallbacks = 0
        self.lost = 0
        self.startup_s = math.nan

    def _on_cmd(self, msg: Any) -> None:
        self.got.setdefault((msg.episode_id, msg.step), (time.perf_counter_ns(), msg.source))

    def connected(self) -> bool:
        return (self.pub.get_subscription_count() >= 1
                and self.node.count_publishers('accel_cmd') >= 1)

    def round_trip(self, msg: Any, key: tuple[int, int], record: bool) -> None:
        """Publish ``msg`` and spin until the command for ``key`` is back (2 s at most)."""
        from tmaml_msgs.msg import AccelCommand

        msg.header.stamp = self.node.get_clock().now().to_msg()
        t0 = time.perf_counter_ns()
        self.pub.publish(msg)
        deadline = time.monotonic() + 2.0
        while key not in self.got and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.1)
        if key not in self.got:
            self.lost += 1
            if self.lost > 10:
                raise RoundTripError(f'{self.label}: more than 10 states unanswered')
            return
        t1, source = self.got.pop(key)
        self.fallbacks += source != AccelCommand.SOURCE_POLICY
        if record:
            self.times.append(t1 - t0)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def bench_round_trips(targets: list[tuple[str, str, dict[str, Any]]],
                      snaps: list[TrafficSnapshot], warmup: int,
                      log_dir: Path) -> list[dict[str, Any]]:
    """Round trips to every target, interleaved state by state so that drift hits all alike.

    Each target (label, executable of tmaml_planner, parameters) runs in its own process on
    its own private ROS domain, all started at once; the order rotates from state to state.
    """
    from intersection_sim.conversions import snapshot_to_msg
    from tmaml_msgs.msg import TrafficState, VehicleState
    from tmaml_planner.cli.launcher import isolated_env, start_node, stop_node

    domains = random.SystemRandom().sample(range(1, 101), len(targets))
    procs = []
    clients: list[_Client] = []
    codes: list[int] = []
    try:
        for (label, exe, params), dom in zip(targets, domains, strict=True):
            log = log_dir / f'{exe}-{len(procs)}.log'
            procs.append((label, start_node('tmaml_planner', exe, params,
                                            isolated_env(dom), log), log))
            clients.append(_Client(label, dom, len(clients)))
        t_start = time.monotonic()
        pending = list(range(len(clients)))
        while pending:
            for j in list(pending):
                label, proc, log = procs[j]
                if proc.poll() is not None:
                    raise RoundTripError(f'{label} exited with code {proc.returncode}:\n'
                                         f'{log.read_text()[-2000:]}')
                clients[j].executor.spin_once(timeout_sec=0.02)
                if clients[j].connected():
                    clients[j].startup_s = time.monotonic() - t_start
                    pending.remove(j)
            if time.monotonic() - t_start > 90.0:
                raise RoundTripError(f'not discovered within 90 s: '
                                     f'{[procs[j][0] for j in pending]}')
        msgs = [snapshot_to_msg(s, TrafficState, VehicleState) for s in snaps]
        n = len(clients)
        for i, (snap, msg) in enumerate(zip(snaps, msgs, strict=True)):
            for r in range(n):
                clients[(i + r) % n].round_trip(msg, (snap.episode_id, snap.step),
                                                record=i >= warmup)
    finally:
        for c in clients:
            c.close()
        codes = [stop_node(proc) for _, proc, _ in procs]
    return [{'target': c.label, 'startup_s': c.startup_s, 'lost': c.lost,
             'fallbacks': c.fallbacks, 'exit_code': code, **percentiles(c.times, 1e-6)}
            for c, code in zip(clients, codes, strict=True)]


# -- report ----------------------------------------------------------------------------------
def settings(args: BenchOptions) -> dict[str, Any]:
    """Collect what the figures were measured with."""
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = os.cpu_count() or 0
    return {'machine': platform.machine(), 'cpu_count': os.cpu_count(),
            'usable_cores': affinity, 'python': platform.python_version(),
            'numpy': np.__version__, 'torch': torch.__version__,
            'torch_threads': torch.get_num_threads(),
            'planner_node_torch_threads': args.torch_threads,
            'rmw': os.environ.get('RMW_IMPLEMENTATION', 'default (rmw_fastrtps_cpp)'),
            'sim_steps': args.sim_steps, 'frames': args.frames,
            'round_trips': args.round_trips, 'seed': SEED,
            'load_average_at_start': list(os.getloadavg())}


@dataclass(frozen=True)
class BenchOptions:
    """Sizes of the three parts.

    Attributes:
        sim_steps: simulator steps per policy.
        frames: planner-core frames per policy.
        round_trips: DDS round trips per target.
        torch_threads: torch intra-op threads, here and in planner_node.
        skip_dds: leave out part (c).
        json: also write the figures here.
    """

    sim_steps: int = 5000
    frames: int = 3000
    round_trips: int = 1000
    torch_threads: int = 1
    skip_dds: bool = False
    json: Path | None = None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; return the exit code."""
    args = tyro.cli(BenchOptions, description=__doc__, args=argv)
    torch.set_num_threads(args.torch_threads)
    t_all = time.monotonic()
    report: dict[str, Any] = {'settings': settings(args)}
    s = report['settings']
    print(f'bench: {s["machine"]}, {s["usable_cores"]} usable cores ({s["cpu_count"]} '
          f'online), python {s["python"]}, torch {s["torch"]} with {s["torch_threads"]} '
          f'intra-op thread(s) (planner_node: torch_threads={args.torch_threads}), '
          f'numpy {s["numpy"]}, rmw {s["rmw"]}', flush=True)
    print('load average (1, 5, 15 min) at start: '
          + ', '.join(f'{x:.2f}' for x in s['load_average_at_start'])
          + '  (other busy processes share the cores and slow every figure)')

    # (a)
    rule = GapAcceptancePolicy()
    report['sim'] = bench_sims(args.sim_steps, [
        (f'constant a={CONSTANT_ACCEL} m/s^2', lambda _snap: CONSTANT_ACCEL, lambda: None),
        ('rule_based', rule.act, rule.reset)])
    print(f'\n(a) simulator, one IntersectionEnv per policy, default SimConfig, seeds '
          f'{SEED}.., {args.sim_steps} steps each (resets and decisions included),\n'
          f'    the policies interleaved step by step')
    for name, r in report['sim'].items():
        print(f'    {name:<22} {r["steps_per_s"]:>9,.0f} steps/s   '
              f'({r["episodes"]} episodes, {r["wall_s"]:.2f} s)')

    # (b)
    warm_frames = 200
    snaps = collect_snapshots(args.frames + warm_frames)
    with tempfile.TemporaryDirectory(prefix='tmaml-bench-') as tmp:
        ckpt = random_actor_checkpoint(Path(tmp))
        actor = ActorPolicy(ckpt, threads=args.torch_threads)
        shipped = ActorPolicy(resolve_checkpoint(DEFAULT_POLICY), threads=args.torch_threads)
        cores = bench_cores([RuleBasedPolicy(), actor, shipped], snaps, warm_frames)
        report['planner_core'] = cores
        print(f'\n(b) PlannerCore.on_state per frame (features + frame buffer + policy), '
              f'{args.frames} frames after {warm_frames} warm-up, microseconds')
        for r in cores:
            hidden = r.get('hidden')
            label = r['policy'] + (f' (k={r["k"]}, {"-".join(map(str, hidden))} MLP)'
                                   if hidden else '')
            print(f'    {label:<40} p50 {r["p50"]:>8.1f}  p99 {r["p99"]:>8.1f}  '
                  f'mean {r["mean"]:>8.1f}')

        # (c)
        if not args.skip_dds:
            warm_rt = 100
            rt_snaps = collect_snapshots(args.round_trips + warm_rt)
            targets = [('echo_node', 'echo_node', {}),
                       ('planner_node rule_based', 'planner_node', {'policy': 'rule_based'}),
                       ('planner_node actor 256-256 k=4', 'planner_node',
                        {'policy': str(ckpt), 'torch_threads': args.torch_threads}),
                       (f'planner_node default ({DEFAULT_POLICY})', 'planner_node',
                        {'torch_threads': args.torch_threads})]
            print(f'\n(c) round trip over DDS (TrafficState out, AccelCommand of that step '
                  f'back), {args.round_trips} states after {warm_rt} warm-up, milliseconds;\n'
                  f'    each target its own process and private ROS domain, all running, '
                  f'states sent to them in turn', flush=True)
            try:
                rts = bench_round_trips(targets, rt_snaps, warm_rt, Path(tmp))
            except RoundTripError as exc:
                print(f'    FAILED: {exc}', file=sys.stderr)
                return 1
            for r in rts:
                print(f'    {r["target"]:<36} p50 {r["p50"]:>6.3f}  p99 {r["p99"]:>6.3f}  '
                      f'mean {r["mean"]:>6.3f}  max {r["max"]:>6.2f}   (fallbacks '
                      f'{r["fallbacks"]}, lost {r["lost"]}, up in {r["startup_s"]:.1f} s)')
            echo = rts[0]
            ratios = {r['target']: {q: r[q] / echo[q] for q in ('p50', 'p99')}
                      for r in rts[1:]}
            report['round_trip'] = rts
            report['round_trip_ratio_vs_echo'] = ratios
            print('    ratio to echo_node:')
            for label, q in ratios.items():
                print(f'      {label:<34} p50 x{q["p50"]:.2f}  p99 x{q["p99"]:.2f}')

    report['wall_s'] = time.monotonic() - t_all
    report['load_average_at_end'] = list(os.getloadavg())
    print(f'\nbench finished in {report["wall_s"]:.0f} s; load average at end '
          + ', '.join(f'{x:.2f}' for x in report['load_average_at_end']))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + '\n')
        print(args.json)
    return 0


if __name__ == '__main__':
    sys.exit(main())

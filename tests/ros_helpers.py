"""Helpers of the ROS integration tests: node processes, an in-process probe node, references.

Each test gets its own ROS domain (``cli.launcher.isolated_env``) so tests, and runs by other
people on the same machine, do not hear each other. Waiting is always bounded: ``spin_until``
spins the probe node until a condition holds and fails with the node logs otherwise.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from intersection_sim.conversions import snapshot_from_msg, snapshot_to_msg
from intersection_sim.engine import SimConfig
from intersection_sim.env import IntersectionEnv
from intersection_sim.scenario import ScenarioConfig
from intersection_sim.state import SOURCE_POLICY
from tmaml_msgs.msg import TrafficState, VehicleState
from tmaml_planner.cli.launcher import isolated_env, run_closed_loop, start_node, stop_node
from tmaml_planner.planner_core import PlannerCore
from tmaml_planner.policies import RuleBasedPolicy
from tmaml_planner.safety_gate import SafetyGate

# Deep enough that the probe never drops a message of a test (they publish a few hundred).
PROBE_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                       history=HistoryPolicy.KEEP_LAST)
_used_domains: set[int] = set()


def fresh_domain_id() -> int:
    """Pick a random ROS domain id not yet used in this test session."""
    rng = random.SystemRandom()
    while True:
        d = rng.randint(1, 100)
        if d not in _used_domains:
            _used_domains.add(d)
            return d


@dataclass
class Received:
    """A message the probe received, with the monotonic time it arrived."""

    msg: Any
    t: float


class Probe:
    """An in-process rclpy node in its own context and domain, spun by the test."""

    def __init__(self, domain_id: int, name: str = 'test_probe') -> None:
        """Initialise a private context on ``domain_id`` and create the node."""
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.inbox: dict[str, list[Received]] = {}
        self.subs: dict[str, Any] = {}
        self.describe: Callable[[], str] = lambda: ''

    def subscribe(self, topic: str, msg_type: Any,
                  callback: Callable[[Any], None] | None = None,
                  qos: QoSProfile | None = None) -> list[Received]:
        """Collect the messages on ``topic``; ``callback`` is called after each is stored."""
        box: list[Received] = []
        self.inbox[topic] = box

        def on_msg(msg: Any) -> None:
            box.append(Received(msg, time.monotonic()))
            if callback is not None:
                callback(msg)

        self.subs[topic] = self.node.create_subscription(msg_type, topic, on_msg,
                                                         qos or PROBE_QOS)
        return box

    def publisher(self, topic: str, msg_type: Any) -> Any:
        """Create a reliable publisher."""
        return self.node.create_publisher(msg_type, topic, PROBE_QOS)

    def spin_until(self, cond: Callable[[], bool], timeout: float, what: str) -> None:
        """Spin until ``cond()`` holds; fail naming ``what`` after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > deadline:
                raise AssertionError(f'timed out after {timeout:.1f} s waiting for {what}'
                                     f'{self.describe()}')
            self.executor.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds: float) -> None:
        """Spin for ``seconds`` (a bounded observation window, not a synchronisation)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def wait_matched(self, pub: Any = None, sub_topic: str | None = None,
                     timeout: float = 15.0) -> None:
        """Wait until ``pub`` has a subscriber and the ``sub_topic`` subscription a publisher."""
        if pub is not None:
            self.spin_until(lambda: pub.get_subscription_count() > 0, timeout,
                            f'a subscriber of {pub.topic_name}')
        if sub_topic is not None:
            sub = self.subs[sub_topic]
            self.spin_until(lambda: sub.get_publisher_count() > 0, timeout,
                            f'a publisher of {sub_topic}')

    def wait_no_publisher(self, topic: str, timeout: float = 15.0) -> None:
        """Wait until the ``topic`` subscription has lost its publishers."""
        sub = self.subs[topic]
        self.spin_until(lambda: sub.get_publisher_count() == 0, timeout,
                        f'the publishers of {topic} to go')

    def close(self) -> None:
        """Destroy the node and shut the context down."""
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@dataclass
class RosTestbed:
    """One test's ROS domain, its node processes and its probe; tears everything down."""

    tmp: Path
    domain_id: int = field(default_factory=fresh_domain_id)
    procs: list[tuple[str, subprocess.Popen[bytes]]] = field(default_factory=list)
    probe: Probe | None = None

    def __post_init__(self) -> None:
        """Build the child environment on this test's domain."""
        self.env = isolated_env(self.domain_id)
        os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE',
                              self.env['ROS_AUTOMATIC_DISCOVERY_RANGE'])

    def make_probe(self) -> Probe:
        """Create the in-process probe node on this test's domain."""
        self.probe = Probe(self.domain_id)
        self.probe.describe = self.logs
        return self.probe

    def start(self, package: str, executable: str, params: Mapping[str, Any],
              name: str, namespace: str = '') -> subprocess.Popen[bytes]:
        """Start a node process (in ``namespace``); its output goes to ``<tmp>/<name>.log``."""
        proc = start_node(package, executable, params, self.env, self.log_path(name),
                          namespace=namespace)
        self.procs.append((name, proc))
        return proc

    def log_path(self, name: str) -> Path:
        """Where the output of the process ``name`` goes."""
        return self.tmp / f'{name}.log'

    def kill(self, proc: subprocess.Popen[bytes]) -> None:
        """SIGKILL the node's process group (no clean shutdown, like a crash)."""
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(5.0)

    def logs(self, tail: int = 15) -> str:
        """Return the last lines of every node log, for failure messages."""
        parts = []
        for name, proc in self.procs:
            path = self.log_path(name)
            lines = path.read_text(errors='replace').splitlines() if path.exists() else []
            parts.append(f'\n--- {name} (exit code {proc.poll()}), last {tail} lines ---\n'
                         + '\n'.join(lines[-tail:]))
        return ''.join(parts)

    def close(self) -> None:
        """Stop the probe and every process still running."""
        if self.probe is not None:
            self.probe.close()
        for _, proc in self.procs:
            stop_node(proc, timeout=3.0)


def sim_config(layouts: tuple[str, ...] = ('A',), min_vehicles: int = 3,
               max_vehicles: int = 5) -> SimConfig:
    """Return the configuration sim_node builds from its (default) parameters."""
    return SimConfig(scenario=ScenarioConfig(layouts=layouts, min_vehicles=min_vehicles,
                                             max_vehicles=max_vehicles))


def roundtrip(snap: Any) -> Any:
    """Send a snapshot through a TrafficState message, as sim_node and planner_node do."""
    return snapshot_from_msg(snapshot_to_msg(snap, TrafficState, VehicleState))


def reference_episodes(seed: int, episodes: int) -> list[dict[str, Any]]:
    """Outcome, steps and return of the rule-based policy in-process, as the nodes run it.

    One :class:`PlannerCore` for all episodes (as in one planner process), with the safety
    gate on (planner_node's default), fed the simulator's snapshots through the message
    conversion; episode ``i`` uses ``seed + i``.
    """
    env = IntersectionEnv(sim_config())
    core = PlannerCore(RuleBasedPolicy(), gate=SafetyGate())
    out = []
    for i in range(episodes):
        snap, _ = env.reset(seed=seed + i, options={'episode_id': i})
        while True:
            cmd = core.on_state(roundtrip(snap), 0.0)
            assert cmd is not None and cmd.source == SOURCE_POLICY, cmd
            snap, _, term, trunc, info = env.step(cmd.acceleration)
            if term or trunc:
                break
        m = info['metrics']
        out.append({'episode_id': i, 'seed': seed + i, 'outcome': int(info['outcome']),
                    'steps': int(m['steps']), 'episode_return': float(m['return'])})
    return out


def first_state(seed: int) -> Any:
    """Return the step-0 snapshot of the episode with ``seed`` (episode id 0)."""
    env = IntersectionEnv(sim_config())
    snap, _ = env.reset(seed=seed, options={'episode_id': 0})
    return snap


def stale_build_note() -> str:
    """Name the source files the built workspace (what the node processes run) lacks."""
    root = Path(__file__).resolve().parents[1] / 'ros2_ws'
    stale = []
    for pkg in ('intersection_sim', 'tmaml_planner'):
        built = list((root / 'install' / pkg / 'lib').glob(f'python3*/site-packages/{pkg}'))
        for src in sorted((root / 'src' / pkg / pkg).glob('*.py')):
            copy = built[0] / src.name if built else None
            if copy is None or not copy.exists() or copy.read_bytes() != src.read_bytes():
                stale.append(f'{pkg}/{src.name}')
    if not stale:
        return ''
    return (f'\nnote: the built workspace differs from the source in {stale}: the nodes run '
            f'the built copy; rebuild with scripts/setup.sh')


def record_rule_based_bag(tmp: Path, episodes: int, seed: int,
                          timeout: float) -> tuple[Path, list[dict[str, Any]]]:
    """Record ``episodes`` lockstep episodes of the rule-based planner into ``tmp/bag``.

    Returns:
        the bag directory and the simulator's results (one dict per episode).
    """
    bed = RosTestbed(tmp)
    try:
        bag = tmp / 'bag'
        results = run_closed_loop(tmp / 'run', policy='rule_based', episodes=episodes,
                                  seed=seed, timeout=timeout, env=bed.env,
                                  extra_sim_params={'bag_path': str(bag)})
    finally:
        bed.close()
    assert len(results) == episodes, stale_build_note()
    return bag, results


def truncate_bag(bag: Path, fraction: float, dst: Path) -> Path:
    """Copy the first ``fraction`` of ``bag``'s MCAP file into a new directory ``dst``.

    What a recorder killed mid-write leaves: no summary, no metadata.yaml.
    """
    dst.mkdir()
    mcap = next(bag.glob('*.mcap'))
    data = mcap.read_bytes()
    (dst / mcap.name).write_bytes(data[:int(len(data) * fraction)])
    return dst

"""Bags of the simulator driven by an exploring policy, recorded in-process (no node processes).

The exploring policy is an Ornstein-Uhlenbeck random acceleration (one process per
episode, ``a <- a + theta (mean - a) + sigma N(0, 1)``, clipped to the action range):
with the defaults it dawdles, so it often times out or gets hit (about half its episodes
fail). The recording is what ``sim_node`` with ``bag_path`` writes in lockstep: per
episode a start event, then the state of every step, each followed by the command that
answered it, the terminal state and the end event, on the default topic names.
Episodes run side by side in one BatchedIntersectionEnv (the simulator core, per slot equal
to IntersectionEnv) and are written one after the other.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from builtin_interfaces.msg import Time
from rclpy.serialization import serialize_message

from intersection_sim.bags import DEFAULT_CHUNK_SIZE, BagWriter
from intersection_sim.conversions import snapshot_to_msg
from intersection_sim.engine import BatchedIntersectionEnv
from intersection_sim.reward import ACTION_MAX, ACTION_MIN
from intersection_sim.scenario import ScenarioConfig
from intersection_sim.state import TrafficSnapshot
from tmaml_msgs.msg import AccelCommand, EpisodeEvent, TrafficState, VehicleState
from tmaml_planner.rollout import BatchPolicy, Episode, run_episodes

EXPLORER = 'ou_explorer'
T0 = 1_700_000_000_000_000_000     # ns, log time of the first message
DT_NS = 100_000_000                # ns between two states (10 Hz)
ANSWER_NS = 2_000_000              # ns from a state to its command


@dataclass(frozen=True)
class OUExplorer:
    """Ornstein-Uhlenbeck acceleration, m/s^2 (one independent process per episode)."""

    sigma: float = 1.0     # m/s^2 per step
    theta: float = 0.15    # 1/step, pull towards the mean
    mean: float = -0.3     # m/s^2

    def process(self, num: int, seed: int) -> Callable[[Sequence[int]], np.ndarray]:
        """Return ``step(indices)``: the next accelerations of those of ``num`` episodes."""
        rng = np.random.default_rng(seed)
        x = np.zeros(num)

        def step(indices: Sequence[int]) -> np.ndarray:
            idx = np.asarray(indices, dtype=int)
            x[idx] += self.theta * (self.mean - x[idx]) + self.sigma * rng.normal(size=len(idx))
            return np.clip(x[idx], ACTION_MIN, ACTION_MAX)

        return step

    def batch_policy(self, num: int, seed: int) -> BatchPolicy:
        """Return the process as a :func:`run_episodes` policy."""
        step = self.process(num, seed)
        return lambda states, snaps: step(snaps.episode_indices)


def evaluate_explorer(seeds: Sequence[int], explorer: OUExplorer, noise_seed: int,
                      k: int = 1) -> list[Episode]:
    """Run the exploring policy on ``seeds`` (what a bank evaluation of it gives)."""
    return run_episodes(list(seeds), explorer.batch_policy(len(seeds), noise_seed), k)


def _stamp(ns: int) -> Time:
    return Time(sec=ns // 10**9, nanosec=ns % 10**9)


def _event(snap: TrafficSnapshot, seed: int, outcome: int, steps: int, ret: float,
           ns: int, policy: str = EXPLORER) -> EpisodeEvent:
    e = EpisodeEvent(episode_id=snap.episode_id, seed=seed, outcome=outcome,
                     layout=snap.layout, num_vehicles=len(snap.others), policy=policy,
                     steps=steps, duration=steps * 0.1, episode_return=ret, min_ttc=1e9)
    e.header.stamp = _stamp(ns)
    e.header.frame_id = 'map'
    return e


def record_exploration_bag(path: Path, seeds: Sequence[int], explorer: OUExplorer,
                           noise_seed: int, chunk_size: int = DEFAULT_CHUNK_SIZE) -> list[dict]:
    """Record one episode per seed (episode ids 0..n-1) into a new bag at ``path``.

    ``chunk_size`` is the BagWriter's (smaller: more chunks in a small bag).

    Returns:
        per episode: seed, outcome, steps and return as the simulator counted them.
    """
    step = explorer.process(len(seeds), noise_seed)
    return record_bag(path, seeds, lambda running, snaps: step(running), EXPLORER,
                      chunk_size=chunk_size)


# act(running episode indices, their current snapshots) -> their accelerations
StepPolicy = Callable[[list[int], list[TrafficSnapshot]], np.ndarray]


def record_bag(path: Path, seeds: Sequence[int], act: StepPolicy, policy: str,
               scenarios: Sequence[ScenarioConfig] | None = None,
               chunk_size: int = DEFAULT_CHUNK_SIZE) -> list[dict]:
    """Record one episode per seed driven by ``act`` (``scenarios``: their generators).

    Returns:
        per episode: seed, outcome, steps and return as the simulator counted them.
    """
    n = len(seeds)
    env = BatchedIntersectionEnv(n)
    for i, s in enumerate(seeds):
        env.reset(i, seed=int(s), episode_id=i,
                  scenario=None if scenarios is None else scenarios[i])
    snaps: list[list[TrafficSnapshot]] = [[env.snapshot(i)] for i in range(n)]
    actions: list[list[float]] = [[] for _ in range(n)]
    running = list(range(n))
    while running:
        acts = np.asarray(act(running, [snaps[i][-1] for i in running]), dtype=np.float64)
        full = np.zeros(n)
        full[running] = acts
        res = env.step(full)
        still = []
        for j, i in enumerate(running):
            actions[i].append(float(acts[j]))
            snaps[i].append(env.snapshot(i))
            if not (res.terminated[i] or res.truncated[i]):
                still.append(i)
        running = still
    results = []
    ns = T0
    with BagWriter(path, chunk_size=chunk_size) as bag:
        for i in range(n):
            m = env.episode_metrics(i)
            first = snaps[i][0]
            bag.write('episode_event', serialize_message(
                _event(first, int(seeds[i]), EpisodeEvent.OUTCOME_STARTED, 0, 0.0, ns,
                       policy)), ns)
            for t, snap in enumerate(snaps[i]):
                ns += DT_NS
                bag.write('traffic_state', serialize_message(snapshot_to_msg(
                    snap, TrafficState, VehicleState, stamp=_stamp(ns))), ns)
                if t < len(actions[i]):
                    cmd = AccelCommand(step=snap.step, episode_id=i,
                                       acceleration=actions[i][t],
                                       source=AccelCommand.SOURCE_POLICY, policy=policy)
                    cmd.header.stamp = _stamp(ns)
                    cmd.header.frame_id = 'map'
                    bag.write('accel_cmd', serialize_message(cmd), ns + ANSWER_NS)
            ns += DT_NS
            bag.write('episode_event', serialize_message(
                _event(snaps[i][-1], int(seeds[i]), int(m['outcome']), int(m['steps']),
                       float(m['return']), ns, policy)), ns)
            results.append({'seed': int(seeds[i]), 'outcome': int(m['outcome']),
                            'steps': int(m['steps']), 'episode_return': float(m['return']),
                            'actions': actions[i]})
    return results


# -- bags the trainer must refuse ------------------------------------------------------------
def empty_bag(path: Path) -> Path:
    """Write a bag with our topics and no message (a recorder stopped before anything came)."""
    with BagWriter(path):
        pass
    return path


def foreign_bag(path: Path) -> Path:
    """Write a valid rosbag2 MCAP bag of std_msgs/String on /chatter only."""
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import StoragePlugin
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    string = store.types['std_msgs/msg/String']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection('/chatter', 'std_msgs/msg/String', typestore=store)
        for i, text in enumerate(['hello', 'world']):
            w.write(conn, T0 + i, store.serialize_cdr(string(data=text), 'std_msgs/msg/String'))
    return path


def unfinished_bag(path: Path, seed: int = 5, steps: int = 20) -> Path:
    """Write the first ``steps`` states and commands of an episode that never ends in the bag."""
    env = BatchedIntersectionEnv(1)
    env.reset(0, seed=seed, episode_id=0)
    ns = T0
    with BagWriter(path) as bag:
        for _ in range(steps):
            snap = env.snapshot(0)
            ns += DT_NS
            bag.write('traffic_state', serialize_message(snapshot_to_msg(
                snap, TrafficState, VehicleState, stamp=_stamp(ns))), ns)
            cmd = AccelCommand(step=snap.step, episode_id=0, acceleration=0.5,
                               source=AccelCommand.SOURCE_POLICY, policy=EXPLORER)
            bag.write('accel_cmd', serialize_message(cmd), ns + ANSWER_NS)
            env.step(np.array([0.5]))
    return path

"""Bag ingestion: transitions per second from a bag into a ReplayBuffer, against a bare read.

A benchmark, not a test. It first records its own bag in-process, as sim_node records one
(BagWriter, the messages serialised by rclpy, default chunk size): rule-based episodes on
seeds SEED, SEED + 1, ..., every state (the terminal one included), the command answering
it and the episode events. Then, in one process, rounds of two measurements alternate:

* bare: rosbags' Reader over the bag, every message deserialised (rosbags' CDR decoder,
  the types registered from the definitions stored in the bag, as AnyReader does);
* ingest: ``read_bag`` (the same rosbags read and decode, plus validation) ->
  ``episodes_from_contents`` (what ``load_episodes`` does after reading) -> ``transitions_of``
  (k-frame states, rewards, outcomes) -> ``ReplayBuffer.add``.

The figure is transitions per second of wall time (median over the rounds), the bare read
expressed in the same unit (the transitions its messages carry), and their ratio.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tyro
from builtin_interfaces.msg import Time
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from intersection_sim.bags import BagWriter, read_bag
from intersection_sim.conversions import snapshot_to_msg
from intersection_sim.engine import SimConfig
from intersection_sim.env import IntersectionEnv
from intersection_sim.state import Outcome
from tmaml_msgs.msg import AccelCommand, EpisodeEvent, TrafficState, VehicleState
from tmaml_planner.features import FRAME_SIZE
from tmaml_planner.learning.agents import ReplayBuffer
from tmaml_planner.recorded.episodes import episodes_from_contents, transitions_of
from tmaml_planner.rule_based import GapAcceptancePolicy

SEED = 2000
T0 = 1_700_000_000_000_000_000    # ns, log time of the first message
DT_NS = 100_000_000               # 10 Hz decision rate
CMD_DELAY_NS = 2_000_000          # the command 2 ms after its state


def _stamp(t: int) -> Time:
    return Time(sec=t // 10**9, nanosec=t % 10**9)


def record_bag(path: Path, episodes: int) -> dict[str, int]:
    """Record ``episodes`` rule-based episodes into a new bag at ``path``; return counts."""
    env = IntersectionEnv(SimConfig())
    policy = GapAcceptancePolicy()
    t = T0
    steps = 0
    info: dict[str, Any] = {}
    with BagWriter(path) as bag:
        for i in range(episodes):
            snap, _ = env.reset(seed=SEED + i, options={'episode_id': i})
            policy.reset()
            bag.write('episode_event', serialize_message(EpisodeEvent(
                episode_id=i, seed=SEED + i, outcome=Outcome.STARTED, layout=snap.layout,
                num_vehicles=len(snap.others), policy='rule_based')), t)
            while True:
                t += DT_NS
                msg = snapshot_to_msg(snap, TrafficState, VehicleState, stamp=_stamp(t))
                bag.write('traffic_state', serialize_message(msg), t)
                if env.done:
                    break
                accel = policy.act(snap)
                cmd = AccelCommand(step=snap.step, episode_id=i, acceleration=accel,
                                   source=AccelCommand.SOURCE_POLICY, policy='rule_based')
                cmd.header = msg.header
                bag.write('accel_cmd', serialize_message(cmd), t + CMD_DELAY_NS)
                snap, _, _, _, info = env.step(accel)
                steps += 1
            m = env.metrics
            bag.write('episode_event', serialize_message(EpisodeEvent(
                episode_id=i, seed=SEED + i, outcome=int(info['outcome']), layout=snap.layout,
                num_vehicles=len(snap.others), policy='rule_based', steps=env.step_count,
                duration=env.step_count * 0.1, episode_return=m['return'])), t + 1)
            bag.flush()
        counts = dict(bag.counts)
    return {'episodes': episodes, 'transitions': steps, **counts}


def bare_read(path: Path, store: Any) -> tuple[float, int]:
    """Read and deserialise every message with rosbags alone; return (seconds, messages)."""
    t0 = time.perf_counter()
    n = 0
    with Reader(path) as reader:
        for conn, _, raw in reader.messages():
            store.deserialize_cdr(raw, conn.msgtype)
            n += 1
    return time.perf_counter() - t0, n


def bag_typestore(path: Path) -> Any:
    """Build a Jazzy type store with the types registered from the bag's stored definitions."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    with Reader(path) as reader:
        for conn in reader.connections:
            types.update(get_types_from_msg(conn.msgdef.data, conn.msgtype))
    store.register(types)
    return store


def ingest(path: Path, k: int) -> dict[str, float]:
    """Bag -> ReplayBuffer, timed by stage (seconds) with the transition count."""
    clock = time.perf_counter
    t0 = clock()
    contents = read_bag(path)
    t1 = clock()
    data = episodes_from_contents(contents)
    t2 = clock()
    tr = transitions_of(data, k)
    t3 = clock()
    buf = ReplayBuffer(k * FRAME_SIZE, capacity=max(len(tr), 1), seed=0)
    buf.add(tr.states, tr.actions, tr.rewards, tr.next_states, tr.terminals)
    t4 = clock()
    if buf.size != len(tr):
        raise RuntimeError(f'replay buffer holds {buf.size} of {len(tr)} transitions')
    return {'read_bag_s': t1 - t0, 'episodes_s': t2 - t1, 'transitions_s': t3 - t2,
            'buffer_add_s': t4 - t3, 'total_s': t4 - t0, 'transitions': float(len(tr))}


@dataclass(frozen=True)
class BenchOptions:
    """Size of the benchmark.

    Attributes:
        episodes: episodes recorded.
        rounds: alternating rounds.
        k: frames per state.
        json: also write the figures here.
    """

    episodes: int = 40
    rounds: int = 5
    k: int = 4
    json: Path | None = None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; return the exit code."""
    args = tyro.cli(BenchOptions, description=__doc__, args=argv)
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 0
    settings = {'machine': platform.machine(), 'usable_cores': cores,
                'python': platform.python_version(), 'episodes': args.episodes,
                'rounds': args.rounds, 'k': args.k, 'seed': SEED,
                'load_average_at_start': list(os.getloadavg())}
    print(f'bench_bags: {settings["machine"]}, {cores} usable cores, python '
          f'{settings["python"]}; load average at start '
          + ', '.join(f'{x:.2f}' for x in settings['load_average_at_start'])
          + '  (other busy processes slow every figure)', flush=True)
    with tempfile.TemporaryDirectory(prefix='tmaml-bench-bags-') as tmp:
        bag = Path(tmp) / 'bench_bag'
        t0 = time.perf_counter()
        counts = record_bag(bag, args.episodes)
        record_s = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in bag.iterdir())
        print(f'recorded {counts["episodes"]} rule-based episodes in {record_s:.1f} s: '
              f'{counts["transitions"]} transitions, {counts["traffic_state"]} states, '
              f'{counts["accel_cmd"]} commands, {counts["episode_event"]} events, '
              f'{size / 1e6:.2f} MB', flush=True)
        store = bag_typestore(bag)
        bare, runs = [], []
        messages = 0
        for _ in range(args.rounds):
            s, messages = bare_read(bag, store)
            bare.append(s)
            runs.append(ingest(bag, args.k))
    n = counts['transitions']
    med = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
    bare_s = statistics.median(bare)
    report = {
        'settings': settings, 'bag': {**counts, 'bytes': size, 'record_s': record_s},
        'bare_read': {'median_s': bare_s, 'messages': messages,
                      'messages_per_s': messages / bare_s,
                      'transitions_per_s': n / bare_s, 'rounds_s': bare},
        'ingest': {**{f'median_{k}': v for k, v in med.items() if k != 'transitions'},
                   'transitions_per_s': n / med['total_s'], 'rounds': runs},
        'ratio_ingest_to_bare': bare_s / med['total_s'],
    }
    print(f'\nmedian of {args.rounds} alternating rounds, {n} transitions (k={args.k}):')
    print(f'  bare rosbags read + deserialise  {bare_s * 1e3:8.1f} ms  '
          f'{messages / bare_s:>9,.0f} msg/s  = {n / bare_s:>9,.0f} transitions/s')
    print(f'  bag -> ReplayBuffer              {med["total_s"] * 1e3:8.1f} ms  '
          f'{"":>15}  = {n / med["total_s"]:>9,.0f} transitions/s')
    for key, label in (('read_bag_s', 'read_bag'), ('episodes_s', 'episodes_from_contents'),
                       ('transitions_s', 'transitions_of'), ('buffer_add_s', 'ReplayBuffer.add')):
        share = 100 * med[key] / med['total_s']
        print(f'    {label:<30} {med[key] * 1e3:8.1f} ms  ({share:4.1f} %)')
    print(f'  ratio (ingest rate / bare read rate): x{report["ratio_ingest_to_bare"]:.2f}')
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + '\n')
        print(args.json)
    return 0


if __name__ == '__main__':
    sys.exit(main())

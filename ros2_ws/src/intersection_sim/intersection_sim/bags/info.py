"""What a bag holds, as ``ros2 bag info`` prints it, plus the recorded episodes.

:func:`bag_info` reads a bag (a directory or an .mcap file) as :func:`read_bag` does, the same
checks and salvage included, but keeps every topic, ours or not: each topic's type and message
count, the first and last log time, whether the bag was read whole, with the warnings, and
the episodes that ``episode_event`` recorded (start and end events paired by episode id).
The ``bag_info`` console script of tmaml_planner prints it (the pip-only set-up has no
``ros2 bag``).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from intersection_sim.bags.errors import BagError
from intersection_sim.bags.messages import TOPIC_TYPES, message_definitions
from intersection_sim.bags.reader import _check_definition, read_raw
from intersection_sim.bags.recovery import RawBag
from intersection_sim.state import Outcome, outcome_name

UNFINISHED = 'unfinished'     # the outcome of an episode whose end event is not in the bag


@dataclass(frozen=True)
class TopicInfo:
    """One topic of the bag: name, type and how many messages were read."""

    name: str
    type: str
    count: int


@dataclass(frozen=True)
class EpisodeInfo:
    """One recorded episode, from its ``episode_event`` messages.

    Attributes:
        episode_id: the simulator's episode counter.
        outcome: ``passed``, ``collision``, ``timeout`` (``unknown (<code>)`` for a code that
            is not one), or ``unfinished`` when the bag has its start and no end.
        seed, layout, policy, num_vehicles: as the events say.
        steps: decision steps (0 when unfinished).
        duration_s: simulated time of the episode, s (0 when unfinished).
        start_ns, end_ns: log times of its start and end events (None when not in the bag).
    """

    episode_id: int
    outcome: str
    seed: int
    layout: str
    policy: str
    num_vehicles: int
    steps: int
    duration_s: float
    start_ns: int | None
    end_ns: int | None


@dataclass(frozen=True)
class BagInfo:
    """What :func:`bag_info` found (see the module docstring); :meth:`as_dict` for JSON."""

    path: str
    files: list[tuple[str, int]]          # storage file name, bytes
    complete: bool
    warnings: list[str]
    topics: list[TopicInfo]
    messages: int
    start_ns: int | None
    end_ns: int | None
    episodes: list[EpisodeInfo] = field(default_factory=list)
    episode_note: str = ''                # why episodes could not be read ('' when they were)

    @property
    def duration_s(self) -> float:
        """Seconds from the first to the last message's log time (0 when empty)."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    @property
    def status(self) -> str:
        """``complete``, or ``recovered`` when it was read only in part (a truncation, a drop)."""
        return 'complete' if self.complete else 'recovered'

    def outcome_counts(self) -> dict[str, int]:
        """Episodes per outcome, in the order passed, collision, timeout, others."""
        order = [o.label for o in (Outcome.PASSED, Outcome.COLLISION, Outcome.TIMEOUT)]
        counts: dict[str, int] = {}
        for name in order + sorted({e.outcome for e in self.episodes} - set(order)):
            n = sum(e.outcome == name for e in self.episodes)
            if n or name in order:
                counts[name] = n
        return counts

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly form (times in ns and as UTC text)."""
        return {
            'path': self.path, 'status': self.status, 'complete': self.complete,
            'warnings': list(self.warnings),
            'files': [{'name': n, 'bytes': b} for n, b in self.files],
            'messages': self.messages, 'duration_s': self.duration_s,
            'start_ns': self.start_ns, 'end_ns': self.end_ns,
            'start': _utc(self.start_ns), 'end': _utc(self.end_ns),
            'topics': [asdict(t) for t in self.topics],
            'episodes': [asdict(e) for e in self.episodes],
            'outcome_counts': self.outcome_counts(),
            'episode_note': self.episode_note,
        }


def _utc(ns: int | None) -> str | None:
    if ns is None:
        return None
    stamp = datetime.fromtimestamp(ns // 10**9, tz=timezone.utc)
    return f'{stamp:%Y-%m-%d %H:%M:%S}.{ns % 10**9:09d} UTC'


def bag_info(path: str | os.PathLike[str]) -> BagInfo:
    """Describe a bag: topics, counts, times, status and warnings, episodes.

    Raises:
        BagError: as :func:`read_bag` for a path that is not a bag or a bag of which nothing
            can be read; a bag without our topics is described (it has no episodes).
    """
    bag, files, raw, warnings = read_raw(path)
    if not raw.messages and not raw.conns:
        why = '; '.join(raw.dropped + raw.problems)
        raise BagError(f'{bag}: nothing could be read{f": {why}" if why else ""}')
    counts: dict[int, int] = dict.fromkeys(raw.conns, 0)
    for cid, _, _ in raw.messages:
        counts[cid] += 1
    by_topic: dict[tuple[str, str], int] = {}
    for cid, c in raw.conns.items():
        key = (c.topic, c.msgtype)
        by_topic[key] = by_topic.get(key, 0) + counts[cid]
    times = [t for _, t, _ in raw.messages]
    episodes, note = _episodes(bag, raw)
    return BagInfo(path=str(bag), files=[(f.name, f.stat().st_size) for f in files],
                   complete=raw.complete,
                   warnings=[str(w) for w in warnings],
                   topics=[TopicInfo(n, t, k) for (n, t), k in sorted(by_topic.items())],
                   messages=len(raw.messages), start_ns=min(times, default=None),
                   end_ns=max(times, default=None), episodes=episodes, episode_note=note)


def _episodes(bag: Path, raw: RawBag) -> tuple[list[EpisodeInfo], str]:
    """Pair the recorded episode events: start and end per episode id, in log-time order."""
    defs = message_definitions()
    typename = TOPIC_TYPES['episode_event']
    cids = [cid for cid, c in raw.conns.items() if c.msgtype == typename]
    if not cids:
        return [], 'no episode_event topic in the bag'
    stores: dict[int, Any] = {}          # an earlier release of EpisodeEvent: its own store
    try:
        for cid in cids:
            earlier = _check_definition(bag, raw.conns[cid], defs)
            stores[cid] = defs.store if earlier is None else earlier[0]
    except BagError as exc:
        return [], str(exc)
    events = sorted((t, cid, data) for cid, t, data in raw.messages if cid in cids)
    out: list[EpisodeInfo] = []
    started: dict[int, tuple[int, Any]] = {}
    seen: set[tuple[int, int, int, int]] = set()
    bad = 0
    for t, cid, data in events:
        try:
            m: Any = stores[cid].deserialize_cdr(data, typename)
            key = (int(m.episode_id), int(m.outcome), int(m.seed), int(m.steps))
        except Exception:       # an event that does not decode: counted, not fatal
            bad += 1
            continue
        if key in seen:         # a durable (transient local) event delivered again
            continue
        seen.add(key)
        if m.outcome == Outcome.STARTED:
            started[int(m.episode_id)] = (t, m)
            continue
        first = started.pop(int(m.episode_id), None)
        duration = float(m.duration)
        out.append(EpisodeInfo(
            episode_id=int(m.episode_id), outcome=outcome_name(int(m.outcome)),
            seed=int(m.seed), layout=str(m.layout), policy=str(m.policy),
            num_vehicles=int(m.num_vehicles), steps=int(m.steps),
            duration_s=duration if math.isfinite(duration) else 0.0,
            start_ns=first[0] if first else None, end_ns=t))
    for eid, (t, m) in started.items():
        out.append(EpisodeInfo(
            episode_id=eid, outcome=UNFINISHED, seed=int(m.seed), layout=str(m.layout),
            policy=str(m.policy), num_vehicles=int(m.num_vehicles), steps=0, duration_s=0.0,
            start_ns=t, end_ns=None))
    out.sort(key=lambda e: (e.start_ns if e.start_ns is not None else e.end_ns or 0,
                            e.episode_id))
    return out, (f'{bad} episode events do not decode' if bad else '')


def format_bag_info(info: BagInfo) -> str:
    """Format the text ``bag_info`` prints (``ros2 bag info``'s layout, episodes added)."""
    lines = [f'Bag:            {info.path}']
    lines += [f'Files:          {", ".join(f"{n} ({b:,} bytes)" for n, b in info.files)}']
    warned = f' ({len(info.warnings)} warnings below)' if info.warnings else ''
    lines += [f'Status:         {info.status}{warned}',
              f'Messages:       {info.messages}',
              f'Duration:       {info.duration_s:.3f} s']
    if info.start_ns is not None:
        lines += [f'Start:          {_utc(info.start_ns)} ({info.start_ns} ns)',
                  f'End:            {_utc(info.end_ns)} ({info.end_ns} ns)']
    lines += [f'Topics:         {len(info.topics)}']
    width = max((len(t.name) for t in info.topics), default=0)
    twidth = max((len(t.type) for t in info.topics), default=0)
    lines += [f'  {t.name:<{width}}  {t.type or "(no schema)":<{twidth}}  {t.count:>8} messages'
              for t in info.topics]
    counts = ', '.join(f'{k} {n}' for k, n in info.outcome_counts().items())
    lines += [f'Episodes:       {len(info.episodes)}' + (f' ({counts})' if info.episodes else '')
              + (f'; {info.episode_note}' if info.episode_note else '')]
    if info.episodes:
        lines += ['  episode  outcome       steps  time (s)        seed  layout  policy']
        for e in info.episodes:
            done = e.outcome != UNFINISHED
            steps = f'{e.steps:>5}' if done else f'{"-":>5}'
            time = f'{e.duration_s:>8.1f}' if done else f'{"-":>8}'
            lines.append(f'  {e.episode_id:>7}  {e.outcome:<12}  {steps}  {time}  '
                         f'{e.seed:>10}  {e.layout:<6}  {e.policy}')
    if info.warnings:
        lines += ['Warnings:'] + [f'  {w}' for w in info.warnings]
    return '\n'.join(lines)

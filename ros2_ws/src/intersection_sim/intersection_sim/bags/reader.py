"""Reading our topics from a rosbag2 MCAP bag (a directory or a single .mcap file).

Intact bags are read with rosbags; truncated ones through :mod:`intersection_sim.bags.recovery`.
What was read only in part comes back as data, :attr:`BagContents.warnings`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from rosbags.rosbag2 import Reader
from rosbags.typesys import get_types_from_msg

from intersection_sim.bags.errors import BagError, BagWarning
from intersection_sim.bags.messages import (
    TOPIC_TYPES,
    MessageDefinitions,
    dependencies,
    message_definitions,
)
from intersection_sim.bags.recovery import RawBag, RawConnection, mcap_complete, recover_files
from intersection_sim.conversions import result_from_msg, snapshot_from_msg
from intersection_sim.state import EpisodeResult, TrafficSnapshot


@dataclass(frozen=True)
class BagMessage:
    """One recorded message: the topic as stored, the log time, the decoded message, its CDR."""

    topic: str
    log_time_ns: int
    msg: Any
    raw: bytes


@dataclass
class BagContents:
    """What :func:`read_bag` found: messages per topic name of :data:`TOPIC_TYPES`."""

    path: Path
    messages: dict[str, list[BagMessage]]
    topics: dict[str, str]           # our topic name -> topic name in the bag
    complete: bool                   # False when recovered from a truncated bag
    other_topics: dict[str, str] = field(default_factory=dict)   # not ours: name -> type
    warnings: list[BagWarning] = field(default_factory=list)     # what was read only in part

    def __getitem__(self, topic: str) -> list[BagMessage]:
        """Return the messages of ``topic`` (``traffic_state``, ``accel_cmd``, ...)."""
        return self.messages[topic.lstrip('/')]

    def ordered(self) -> list[tuple[str, BagMessage]]:
        """Every message with its topic name, in log-time order (ties keep topic order)."""
        every = [(name, m) for name, msgs in self.messages.items() for m in msgs]
        return sorted(every, key=lambda x: x[1].log_time_ns)

    def snapshots(self) -> list[TrafficSnapshot]:
        """Convert the recorded traffic states to validated :class:`TrafficSnapshot` objects."""
        return [state_to_snapshot(m.msg) for m in self.messages['traffic_state']]

    def events(self) -> list[EpisodeResult]:
        """Return the recorded episode events as episode results."""
        return [result_from_msg(m.msg) for m in self.messages['episode_event']]


def state_to_snapshot(msg: Any) -> TrafficSnapshot:
    """Convert a decoded TrafficState (rosbags or rclpy) with conversions' validation.

    Raises:
        intersection_sim.conversions.InvalidMessageError: a value the planner would refuse.
    """
    return snapshot_from_msg(msg)


def _read_with_rosbags(path: Path) -> RawBag:
    """Read an intact bag directory or MCAP file with rosbags' Reader."""
    raw = RawBag(conns={}, messages=[])
    try:
        with Reader(path) as reader:
            for c in reader.connections:
                raw.conns[c.id] = RawConnection(c.topic, c.msgtype, c.msgdef.data or '',
                                                c.digest or '')
            for c, t, data in reader.messages():
                raw.messages.append((c.id, t, bytes(data)))
    except BagError:
        raise
    except Exception as exc:
        raise BagError(f'{path}: rosbags cannot read the bag ({type(exc).__name__}: {exc}); if '
                       f'its metadata.yaml is damaged, delete it and read the .mcap file '
                       f'again (the file alone is enough)') from exc
    return raw


def _locate(bag: Path) -> tuple[Path, list[Path], dict[str, Any] | None]:
    """Return (bag directory or file, its MCAP files, metadata.yaml contents or None)."""
    if not bag.exists():
        raise BagError(f'{bag}: no such bag; pass a bag directory (with metadata.yaml and '
                       f'*.mcap files, as BagWriter or `ros2 bag record -s mcap` write it) '
                       f'or an .mcap file')
    if bag.is_file():
        if bag.name == 'metadata.yaml':
            bag = bag.parent
        elif bag.suffix == '.mcap':
            return bag, [bag], None
        else:
            raise BagError(f'{bag}: not a bag (expected a bag directory or an .mcap file)')
    meta_path = bag / 'metadata.yaml'
    if not meta_path.exists():
        files = sorted(bag.glob('*.mcap'))
        if not files:
            found = sorted(p.name for p in bag.iterdir())[:10]
            raise BagError(f'{bag}: no metadata.yaml and no .mcap file: not a rosbag2 MCAP '
                           f'bag (it holds {found or "nothing"})')
        return bag, files, None
    try:
        meta = yaml.safe_load(meta_path.read_text())['rosbag2_bagfile_information']
        storage = meta['storage_identifier']
        names = list(meta['relative_file_paths'])
    except Exception as exc:
        raise BagError(f'{meta_path}: unreadable rosbag2 metadata ({exc}); delete it to read '
                       f'the .mcap files alone') from exc
    if storage != 'mcap':
        raise BagError(f'{bag}: storage {storage!r}, but only MCAP bags are read; convert it '
                       f'(`ros2 bag convert` or rosbags-convert) to mcap storage')
    files = [bag / Path(n).name for n in names]
    missing = [f.name for f in files if not f.exists()]
    if missing:
        raise BagError(f'{bag}: metadata.yaml names storage files that are missing: '
                       f'{missing}; restore them, or delete metadata.yaml to read the .mcap '
                       f'files that are there')
    return bag, files, meta


def _check_definition(bag: Path, conn: RawConnection, defs: MessageDefinitions) -> None:
    """Raise BagError when the bag's definition of one of our types differs from ours."""
    if conn.msgdef.strip():
        try:
            theirs = get_types_from_msg(conn.msgdef, conn.msgtype)
        except Exception as exc:
            raise BagError(f'{bag}: the stored definition of {conn.msgtype} on {conn.topic} '
                           f'does not parse ({exc}); the bag is damaged or not from this '
                           f'project') from exc
        ours = get_types_from_msg(defs.schema(conn.msgtype), conn.msgtype)
        for typename in [conn.msgtype, *dependencies(defs.store, conn.msgtype)]:
            mine, stored = ours[typename], theirs.get(typename)
            if stored is None or list(stored[1]) != list(mine[1]) \
                    or list(stored[0]) != list(mine[0]):
                raise BagError(
                    f'{bag}: topic {conn.topic} was recorded with a different definition of '
                    f'{typename} than the installed one ({_describe_diff(mine, stored)}); '
                    f'read it with the tmaml_msgs version that recorded it, or convert it')
    elif conn.digest and conn.digest != defs.rihs01(conn.msgtype):
        raise BagError(f'{bag}: topic {conn.topic}: type hash of {conn.msgtype} is '
                       f'{conn.digest}, the installed definition hashes to '
                       f'{defs.rihs01(conn.msgtype)}: a different message definition; read it '
                       f'with the tmaml_msgs version that recorded it')


def _describe_diff(mine: Any, stored: Any) -> str:
    if stored is None:
        return 'the bag does not define it'
    a = {f[0]: f[1] for f in mine[1]}
    b = {f[0]: f[1] for f in stored[1]}
    parts = []
    if only := [k for k in b if k not in a]:
        parts.append(f'fields only in the bag: {only}')
    if only := [k for k in a if k not in b]:
        parts.append(f'fields only installed: {only}')
    if changed := [k for k in a if k in b and a[k] != b[k]]:
        parts.append(f'fields of another type: {changed}')
    if not parts and list(a) != list(b):
        parts.append('fields in another order')
    if not parts:
        parts.append('constants differ')
    return '; '.join(parts)


def read_bag(path: str | os.PathLike[str]) -> BagContents:
    """Read our topics from a bag, each topic's messages in log-time order.

    Accepts a bag directory (metadata.yaml and .mcap files) or a single .mcap file. A bag whose
    MCAP file has no summary (the recorder was killed) is read up to its last complete chunk;
    a :class:`BagWarning` on the result's ``warnings`` says what was recovered and lost (a
    directory without metadata.yaml gets one too).

    Raises:
        BagError: a missing path, an empty bag, a bag without our topics (the text lists the
            topics it has), a bag recording one of our types with another message definition
            than the installed one, or an unreadable bag.
    """
    bag, files, meta = _locate(Path(path))
    defs = message_definitions()
    if files and all(f.stat().st_size == 0 for f in files):
        raise BagError(f'{bag}: empty bag (its storage files are 0 bytes): nothing was '
                       f'recorded')
    found: list[BagWarning] = []
    if all(mcap_complete(f) for f in files):
        if meta is None and bag.is_dir():
            found.append(BagWarning(bag, 'no metadata.yaml; reading the .mcap files alone '
                                         '(`ros2 bag reindex` can recreate it)'))
            raws = [_read_with_rosbags(f) for f in files]
            raw = RawBag(conns={}, messages=[])
            for r in raws:
                base = len(raw.conns)
                raw.conns.update({base + i: c for i, c in r.conns.items()})
                raw.messages += [(base + i, t, d) for i, t, d in r.messages]
        else:
            raw = _read_with_rosbags(bag)
    else:
        raw, warning = recover_files(files, meta is not None, bag)
        found += [warning] if warning is not None else []
    contents = _decode(bag, raw, defs)
    contents.warnings = found
    return contents


def _decode(bag: Path, raw: RawBag, defs: MessageDefinitions) -> BagContents:
    counts: dict[int, int] = dict.fromkeys(raw.conns, 0)
    for cid, _, _ in raw.messages:
        counts[cid] += 1
    if not raw.messages:
        what = ', '.join(f'{c.topic} ({c.msgtype})' for c in raw.conns.values()) or 'no topics'
        raise BagError(f'{bag}: empty bag: no messages ({what}); nothing was recorded, or the '
                       f'recorder was killed before its first chunk was written')
    role_of_type = {t: k for k, t in TOPIC_TYPES.items()}
    ours: dict[str, list[int]] = {}
    others: dict[str, str] = {}
    for cid, c in raw.conns.items():
        if c.msgtype in role_of_type:
            ours.setdefault(role_of_type[c.msgtype], []).append(cid)
        else:
            others[c.topic] = c.msgtype
    if not ours:
        listed = ', '.join(f'{c.topic} ({c.msgtype}, {counts[i]} messages)'
                           for i, c in raw.conns.items())
        raise BagError(f'{bag}: none of our topics ({", ".join(TOPIC_TYPES.values())}) is in '
                       f'this bag; it has: {listed}. Record with sim_node (bag_path:=...) or '
                       f'`ros2 bag record -s mcap /traffic_state /accel_cmd /episode_event`')
    topics: dict[str, str] = {}
    for role, cids in ours.items():
        names = sorted({raw.conns[i].topic for i in cids})
        if len(names) > 1:
            raise BagError(f'{bag}: several topics carry {TOPIC_TYPES[role]}: {names}; keep '
                           f'one of them (e.g. record again with only one)')
        topics[role] = names[0]
        for i in cids:
            _check_definition(bag, raw.conns[i], defs)
    cid_role = {i: role for role, cids in ours.items() for i in cids}
    messages: dict[str, list[BagMessage]] = {k: [] for k in TOPIC_TYPES}
    for cid, t, data in raw.messages:
        name = cid_role.get(cid)
        if name is None:
            continue
        c = raw.conns[cid]
        try:
            msg = defs.store.deserialize_cdr(data, c.msgtype)
        except Exception as exc:
            raise BagError(f'{bag}: message {len(messages[name])} on {c.topic} at '
                           f'{t} ns does not decode as {c.msgtype} ({exc})') from exc
        messages[name].append(BagMessage(c.topic, t, msg, data))
    for msgs in messages.values():
        msgs.sort(key=lambda m: m.log_time_ns)
    return BagContents(path=bag, messages=messages, topics=topics, complete=raw.complete,
                       other_topics=others)



"""Reading our topics from a rosbag2 MCAP bag (a directory or a single .mcap file).

Each MCAP file is read on its own: an intact one (a valid summary) with rosbags, which checks
every chunk's CRC; a truncated one, and an intact one rosbags refuses (a damaged chunk), by the
checked scan of :mod:`intersection_sim.bags.recovery`, which drops what fails its checks.
metadata.yaml only names the files (its counts are compared with what the files hold). What was
read only in part comes back as data, :attr:`BagContents.warnings`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from intersection_sim.bags.errors import BagError, BagWarning, one_line
from intersection_sim.bags.messages import (
    TOPIC_TYPES,
    MessageDefinitions,
    dependencies,
    message_definitions,
)
from intersection_sim.bags.recovery import (
    MAX_CHUNK_WARNINGS,
    FileScan,
    RawBag,
    RawConnection,
    Summary,
    read_summary,
    scan_file,
)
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


# Fields appended to our messages since their first release. A bag whose definition lacks
# only these, at the end, is still read (with its own definition; the fields read 0).
ADDED_FIELDS = {
    'tmaml_msgs/msg/EpisodeEvent': ('duplicate_commands', 'late_commands',
                                    'mismatched_commands', 'vetoes'),
}


def _check_definition(bag: Path, conn: RawConnection,
                      defs: MessageDefinitions) -> tuple[Any, BagWarning] | None:
    """Raise BagError when the bag's definition of one of our types differs from ours.

    Returns:
        None when it is ours; for an earlier release of the type (lacking only trailing
        :data:`ADDED_FIELDS`), a type store that decodes it and a warning saying so.
    """
    if conn.msgdef.strip():
        try:
            theirs = get_types_from_msg(conn.msgdef, conn.msgtype)
        except Exception as exc:
            raise BagError(f'{bag}: the stored definition of {conn.msgtype} on {conn.topic} '
                           f'does not parse ({exc}); the bag is damaged or not from this '
                           f'project') from exc
        ours = get_types_from_msg(defs.schema(conn.msgtype), conn.msgtype)
        earlier = _earlier_release(conn.msgtype, ours, theirs)
        if earlier:
            store = get_typestore(Stores.EMPTY)
            store.register(theirs)
            return store, BagWarning(bag, (
                f'{conn.topic} was recorded with an earlier {conn.msgtype} without '
                f'{list(earlier)}: those read 0'))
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
    return None


def _earlier_release(msgtype: str, ours: Any, theirs: Any) -> tuple[str, ...]:
    """Return the trailing added fields ``theirs`` lacks, if that is all it lacks (else ())."""
    added = ADDED_FIELDS.get(msgtype, ())
    mine, stored = ours[msgtype], theirs.get(msgtype)
    if not added or stored is None or list(stored[0]) != list(mine[0]):
        return ()
    fields, theirs_fields = list(mine[1]), list(stored[1])
    for n in range(1, len(added) + 1):
        lacking = tuple(added[-n:])
        if [f[0] for f in fields[-n:]] == list(lacking) and theirs_fields == fields[:-n]:
            deps_same = all(theirs.get(t) is not None and list(theirs[t][1]) == list(ours[t][1])
                            for t in ours if t != msgtype)
            return lacking if deps_same else ()
    return ()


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
    MCAP file has no summary (the recorder was killed) is read up to its last complete chunk,
    and a chunk that fails its checks (CRC, sizes, framing) is dropped; a :class:`BagWarning`
    on the result's ``warnings`` says what was recovered and lost (a directory without
    metadata.yaml, or with one that does not describe its files, gets one too).

    Raises:
        BagError: a missing path, an empty bag, a bag without our topics (the text lists the
            topics it has), a bag recording one of our types with another message definition
            than the installed one, or an unreadable bag.
    """
    bag, _, raw, found = read_raw(path)
    contents = _decode(bag, raw, message_definitions())
    contents.warnings = found + contents.warnings
    return contents


def read_raw(path: str | os.PathLike[str]) -> tuple[Path, list[Path], RawBag,
                                                     list[BagWarning]]:
    """Read a bag's channels and undecoded messages, all topics (see :func:`read_bag`).

    Returns:
        the bag (directory or file), its MCAP files, what was read, and the warnings.

    Raises:
        BagError: a missing path, a bag whose files are all empty, a path that is not a bag.
    """
    bag, files, meta = _locate(Path(path))
    try:
        sizes = [f.stat().st_size for f in files]
    except OSError as exc:
        raise BagError(f'{bag}: cannot read its storage files ({exc})') from exc
    if files and not any(sizes):
        raise BagError(f'{bag}: empty bag (its storage files are 0 bytes): nothing was '
                       f'recorded')
    found: list[BagWarning] = []
    raw = RawBag(conns={}, messages=[])
    cut: list[tuple[str, FileScan]] = []
    for f in files:
        part, scan, notes = _read_file(f)
        if scan is not None:
            cut.append((f.name, scan))
        found += _damage_warnings(bag, f.name, notes, part, tally=scan is None)
        raw.extend(part)
    if cut:       # it says whether metadata.yaml is missing too
        found.insert(0, _truncation_warning(bag, raw, meta is not None, cut))
    elif meta is None and bag.is_dir():
        found.insert(0, BagWarning(bag, 'no metadata.yaml; reading the .mcap files alone '
                                        '(`ros2 bag reindex` can recreate it)'))
    if meta is not None and raw.complete:
        found += _metadata_warnings(bag, meta, raw)
    return bag, files, raw, found


def _read_file(path: Path) -> tuple[RawBag, FileScan | None, list[str]]:
    """Read one MCAP file: with rosbags when it is intact, else by the checked scan.

    Intact means a summary whose CRC matches: rosbags reads by its chunk index (and checks
    every chunk's CRC). A summary without CRC (a writer may leave it 0) cannot be trusted, a
    damaged index would skip chunks silently: such a file is read by the scan alone.

    Returns:
        what was read; the scan when the file has no footer (a killed writer: the caller's
        truncation warning describes it), else None; notes on what was damaged and dropped.
    """
    summary = read_summary(path)
    refused = ''
    if summary.ok and summary.crc:
        try:
            raw = _read_with_rosbags(path)
        except BagError as exc:
            refused = one_line(str(exc.__cause__ or exc))
        else:
            if summary.message_count in (None, len(raw.messages)):
                return raw, None, []
            summary = Summary(problem=f'its summary counts {summary.message_count} messages, '
                                      f'rosbags read {len(raw.messages)} by its index')
    trusted = summary.ok and summary.crc
    try:
        scan = scan_file(path, summary if trusted else None)
    except OSError as exc:
        raise BagError(f'{path}: cannot be read ({exc})') from exc
    notes = list(scan.dropped)
    scan.raw.complete = summary.ok and scan.data_end and not scan.dropped
    if refused and not scan.dropped and scan.data_end:
        notes.append(f'rosbags could not read it ({refused}); every record was read one by '
                     f'one and passed its checks')
    elif summary.problem:
        notes.append(f'{summary.problem}; its data section was read record by record')
    scan.raw.dropped += [f'{path.name}: {text}' for text in scan.dropped]
    if scan.stop:
        scan.raw.problems.append(f'{path.name}: {scan.stop}')
        if summary.ok or summary.problem:
            notes.append(f'the read stopped {scan.size - scan.read_to} bytes before the end '
                         f'of the file, the rest is lost: {scan.stop}')
    return scan.raw, (None if summary.ok or summary.problem else scan), notes


def _damage_warnings(bag: Path, name: str, notes: list[str], raw: RawBag,
                     tally: bool) -> list[BagWarning]:
    """One warning per note (a dropped chunk...; the first few, the rest summed up).

    ``tally`` adds a line with the messages recovered (a truncated file has it in the
    truncation warning instead).
    """
    out = [BagWarning(bag, f'{name}: {text}') for text in notes[:MAX_CHUNK_WARNINGS]]
    if len(notes) > MAX_CHUNK_WARNINGS:
        out.append(BagWarning(bag, f'{name}: {len(notes) - MAX_CHUNK_WARNINGS} more damaged '
                                   f'chunks or records dropped'))
    if tally and notes and not raw.complete:
        out.append(BagWarning(bag, f'{name}: {len(raw.messages)} messages recovered; to keep '
                                   f'a clean copy, write them to a new bag with '
                                   f'intersection_sim.bags.repair_bag'))
    return out


def _truncation_warning(bag: Path, raw: RawBag, had_metadata: bool,
                        cut: list[tuple[str, FileScan]]) -> BagWarning:
    notes = []
    for name, s in cut:
        if s.stop.startswith(('not an MCAP file', 'empty')):
            notes.append(f'{name}: {s.stop}')
            continue
        what = ('its data section is whole, the summary' if s.data_end else
                'an unfinished chunk, or the summary')
        notes.append(f'{name}: read {s.chunks} complete chunks; the last {s.size - s.read_to} '
                     f'of {s.size} bytes ({what}) could not be read'
                     + (f': {s.stop}' if s.stop else ''))
    missing = '' if had_metadata else ' and no metadata.yaml'
    return BagWarning(
        bag, f'truncated bag (the writer was stopped before closing it: no MCAP '
        f'summary{missing}); recovered {len(raw.messages)} messages, the rest was lost. '
        f'{"; ".join(notes)}. To keep a clean copy, write the recovered messages to a new '
        f'bag with intersection_sim.bags.repair_bag (or use `mcap recover` / '
        f'`ros2 bag reindex`).')


def _metadata_warnings(bag: Path, meta: dict[str, Any], raw: RawBag) -> list[BagWarning]:
    """Say when metadata.yaml's message counts are not what the files hold."""
    held: dict[str, int] = {}
    for cid, _, _ in raw.messages:
        topic = raw.conns[cid].topic
        held[topic] = held.get(topic, 0) + 1
    try:
        said = {str(t['topic_metadata']['name']): int(t['message_count'])
                for t in meta.get('topics_with_message_count') or []}
        total = int(meta.get('message_count', sum(said.values())))
    except (TypeError, KeyError, ValueError, AttributeError):
        return [BagWarning(bag, 'metadata.yaml: its topics_with_message_count or message_count '
                                'do not parse; read the files alone (`ros2 bag reindex` '
                                'rewrites it)')]
    if total == len(raw.messages) and all(said.get(t, 0) == n for t, n in held.items()) and \
            all(held.get(t, 0) == n for t, n in said.items()):
        return []
    differ = sorted(t for t in {*said, *held} if said.get(t, 0) != held.get(t, 0))
    parts = ', '.join(f'{t}: {said.get(t, 0)} said, {held.get(t, 0)} held' for t in differ[:5])
    return [BagWarning(bag, f'metadata.yaml does not describe its files: it says '
                            f'{total} messages, the files hold {len(raw.messages)}'
                            f'{f" ({parts})" if parts else ""}; the files were read as they '
                            f'are (`ros2 bag reindex` rewrites metadata.yaml)')]


def _decode(bag: Path, raw: RawBag, defs: MessageDefinitions) -> BagContents:
    counts: dict[int, int] = dict.fromkeys(raw.conns, 0)
    for cid, _, _ in raw.messages:
        counts[cid] += 1
    if not raw.messages and raw.dropped:
        said = '; '.join(raw.dropped[:3]) + ('; ...' if len(raw.dropped) > 3 else '')
        raise BagError(f'{bag}: no message could be read: the bag is damaged ({said}'
                       f'{"; " if raw.problems else ""}{"; ".join(raw.problems)})')
    if not raw.messages:
        what = ', '.join(f'{c.topic} ({c.msgtype})' for c in raw.conns.values()) or 'no topics'
        why = (f', or its files are damaged ({"; ".join(raw.problems)})' if raw.problems
               else '')
        raise BagError(f'{bag}: empty bag: no messages ({what}); nothing was recorded, or the '
                       f'recorder was killed before its first chunk was written{why}')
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
    stores: dict[int, Any] = {}              # connection -> the store of an earlier release
    notes: list[BagWarning] = []
    for role, cids in ours.items():
        names = sorted({raw.conns[i].topic for i in cids})
        if len(names) > 1:
            raise BagError(f'{bag}: several topics carry {TOPIC_TYPES[role]}: {names}; keep '
                           f'one of them (e.g. record again with only one)')
        topics[role] = names[0]
        for i in cids:
            earlier = _check_definition(bag, raw.conns[i], defs)
            if earlier is not None:
                stores[i] = earlier[0]
                notes.append(earlier[1])
    cid_role = {i: role for role, cids in ours.items() for i in cids}
    messages: dict[str, list[BagMessage]] = {k: [] for k in TOPIC_TYPES}
    for cid, t, data in raw.messages:
        name = cid_role.get(cid)
        if name is None:
            continue
        c = raw.conns[cid]
        try:
            msg = stores.get(cid, defs.store).deserialize_cdr(data, c.msgtype)
        except Exception as exc:
            raise BagError(f'{bag}: message {len(messages[name])} on {c.topic} at '
                           f'{t} ns does not decode as {c.msgtype} ({exc})') from exc
        messages[name].append(BagMessage(c.topic, t, msg, data))
    for msgs in messages.values():
        msgs.sort(key=lambda m: m.log_time_ns)
    return BagContents(path=bag, messages=messages, topics=topics, complete=raw.complete,
                       other_topics=others, warnings=notes)



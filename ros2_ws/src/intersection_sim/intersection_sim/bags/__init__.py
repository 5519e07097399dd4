"""rosbag2 (MCAP storage) recording and reading of the simulator's topics, without rclpy.

A bag is a directory as ``ros2 bag record -s mcap`` writes it (DESIGN.md 7):

* ``<bag>/<bag name>_0.mcap``: MCAP with profile ``ros2``; one ``ros2msg`` schema per type
  (the package's own .msg text, then for each dependency a line of 80 ``=``, a line
  ``MSG: pkg/Type`` and that type's .msg text, as rosbag2's
  ``docs/message_definition_encoding.md`` describes); channels with message encoding ``cdr`` and
  the metadata ``offered_qos_profiles`` (required by the MCAP ros2 profile) and
  ``topic_type_hash``. The storage file is named ``<bag name>_0.mcap`` like rosbag2's own
  files (``ros2 bag reindex`` only finds files named ``*_<N>.mcap``; rosbags would name it
  ``<bag name>.mcap``); metadata.yaml's ``relative_file_paths`` names it.
* ``<bag>/metadata.yaml``: rosbag2 version 9 (Jazzy), QoS profiles serialised with names.

Chunks are small (32 KiB by default, about 4 s of the simulator's traffic at 10 Hz) and every
completed chunk is handed to the operating system at once, so a writer killed without closing
loses at most the chunk it was filling; :meth:`BagWriter.flush` ends a chunk early (sim_node
calls it at the end of every episode). :func:`read_bag` recovers such a truncated bag: it reads
every complete chunk and warns (:class:`BagWarning`) how much was recovered and lost.

Our message definitions come from the installed ``tmaml_msgs`` package (``share/tmaml_msgs/msg``,
found through the ament index), so the .msg files are the single source; std_msgs and
builtin_interfaces definitions come from their installed packages too when present, else from
rosbags' built-in Jazzy type store.
"""

from __future__ import annotations

import functools
import io
import math
import os
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import yaml
from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rosbags.interfaces import Nodetype
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from intersection_sim.conversions import snapshot_from_msg
from intersection_sim.state import OUTCOME_NAMES, TrafficSnapshot

TOPIC_TYPES: dict[str, str] = {
    'traffic_state': 'tmaml_msgs/msg/TrafficState',
    'accel_cmd': 'tmaml_msgs/msg/AccelCommand',
    'episode_event': 'tmaml_msgs/msg/EpisodeEvent',
}
"""The recorded topics (relative names, as the nodes use them) and their message types."""

OUR_TYPES = ('tmaml_msgs/msg/VehicleState', 'tmaml_msgs/msg/TrafficState',
             'tmaml_msgs/msg/AccelCommand', 'tmaml_msgs/msg/EpisodeEvent')
METADATA_VERSION = 9              # rosbag2 metadata.yaml version written by Jazzy
DEFAULT_CHUNK_SIZE = 32 * 1024    # bytes of messages per MCAP chunk
SEPARATOR = '=' * 80
MCAP_MAGIC = b'\x89MCAP0\r\n'
# rmw's "infinite" duration (RMW_DURATION_INFINITE) as rosbag2 writes it: sec, nsec.
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}


class BagError(RuntimeError):
    """A bag that cannot be written or read; the text names the problem and the fix."""


class BagWarning(UserWarning):
    """A bag was read only in part (truncated) or without its metadata.yaml."""


@dataclass(frozen=True)
class OfferedQos:
    """The QoS a recorded topic's publisher offered (what a replay should offer again)."""

    depth: int
    reliability: str = 'reliable'
    history: str = 'keep_last'
    durability: str = 'volatile'

    def as_dict(self) -> dict[str, Any]:
        """Serialise as rosbag2 version 9 does (enum names, infinite durations)."""
        return {'history': self.history, 'depth': self.depth, 'reliability': self.reliability,
                'durability': self.durability, 'deadline': dict(_INFINITE),
                'lifespan': dict(_INFINITE), 'liveliness': 'automatic',
                'liveliness_lease_duration': dict(_INFINITE),
                'avoid_ros_namespace_conventions': False}


# The QoS of sim_node and planner_node: reliable, keep last 10 for states and commands,
# keep last 100 for episode events.
DEFAULT_QOS: dict[str, OfferedQos] = {
    'traffic_state': OfferedQos(depth=10),
    'accel_cmd': OfferedQos(depth=10),
    'episode_event': OfferedQos(depth=100),
}


# -- message definitions -------------------------------------------------------------------
def _short(typename: str) -> str:
    """``pkg/msg/Type`` -> ``pkg/Type`` (the form of ``MSG:`` lines)."""
    pkg, _, name = typename.split('/')
    return f'{pkg}/{name}'


def _dependencies(store: Typestore, typename: str) -> list[str]:
    """Message types ``typename`` uses, directly or not, depth first, each once."""
    out: list[str] = []

    def visit(name: str) -> None:
        for _, desc in store.fielddefs[name][1]:
            sub = desc[1][0] if desc[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE) else desc
            if sub[0] == Nodetype.NAME and sub[1] not in out:
                out.append(sub[1])
                visit(sub[1])

    visit(typename)
    return out


def _installed_msg_text(typename: str) -> str | None:
    """Read the installed .msg file of ``typename`` (None when its package is not found)."""
    pkg, _, name = typename.split('/')
    try:
        path = Path(get_package_share_directory(pkg)) / 'msg' / f'{name}.msg'
    except (PackageNotFoundError, ValueError, LookupError):
        return None
    return path.read_text() if path.is_file() else None


@dataclass
class MessageDefinitions:
    """Our message types: a rosbags type store, ros2msg schema texts and RIHS01 hashes."""

    store: Typestore
    texts: dict[str, str]            # typename -> .msg text
    schemas: dict[str, str] = field(default_factory=dict)
    hashes: dict[str, str] = field(default_factory=dict)

    def schema(self, typename: str) -> str:
        """Return the ros2msg schema of ``typename``: its text, then each dependency's."""
        if typename not in self.schemas:
            parts = [self._text(typename)]
            for dep in _dependencies(self.store, typename):
                parts.append(f'{SEPARATOR}\nMSG: {_short(dep)}\n{self._text(dep)}')
            self.schemas[typename] = ''.join(parts)
        return self.schemas[typename]

    def rihs01(self, typename: str) -> str:
        """Return the RIHS01 type hash (what rosidl puts in the type description)."""
        if typename not in self.hashes:
            self.hashes[typename] = self.store.hash_rihs01(typename)
        return self.hashes[typename]

    def _text(self, typename: str) -> str:
        if typename not in self.texts:
            text = _installed_msg_text(typename)
            if text is None:       # rosbags' canonical text of a standard type
                text = self.store.generate_msgdef(typename, ros_version=2)[0].split(
                    SEPARATOR)[0]
            self.texts[typename] = text
        text = self.texts[typename]
        return text if text.endswith('\n') else text + '\n'


@functools.cache
def message_definitions() -> MessageDefinitions:
    """Build (once) the definitions of our types from the installed tmaml_msgs .msg files.

    Raises:
        BagError: tmaml_msgs is not installed or a .msg file does not parse.
    """
    store = get_typestore(Stores.ROS2_JAZZY)
    texts: dict[str, str] = {}
    types: dict[str, Any] = {}
    for name in OUR_TYPES:
        text = _installed_msg_text(name)
        if text is None:
            raise BagError(f'cannot find {name} ({_short(name)}.msg under share/tmaml_msgs/msg): '
                           f'build and source the workspace (make setup; source '
                           f'scripts/env.sh or ros2_ws/install/setup.bash)')
        texts[name] = text
        try:
            types.update(get_types_from_msg(text, name))
        except Exception as exc:
            raise BagError(f'{name}: the installed .msg file does not parse: {exc}') from exc
    store.register(types)
    return MessageDefinitions(store=store, texts=texts)


# -- writing -------------------------------------------------------------------------------
def _bag_metadata(file_name: str, topics: list[dict[str, Any]], counts: list[int],
                  start: int, end: int) -> dict[str, Any]:
    total = sum(counts)
    duration = {'nanoseconds': max(0, end - start)}
    starting = {'nanoseconds_since_epoch': start if total else 0}
    return {'rosbag2_bagfile_information': {
        'version': METADATA_VERSION,
        'storage_identifier': 'mcap',
        'duration': duration,
        'starting_time': starting,
        'message_count': total,
        'topics_with_message_count': [{'topic_metadata': t, 'message_count': n}
                                      for t, n in zip(topics, counts, strict=True)],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [file_name],
        'files': [{'path': file_name, 'starting_time': dict(starting),
                   'duration': dict(duration), 'message_count': total}],
        'custom_data': {},
        'ros_distro': os.environ.get('ROS_DISTRO', 'jazzy'),
    }}


class BagWriter:
    """Record ``traffic_state``, ``accel_cmd`` and ``episode_event`` into a rosbag2 MCAP bag.

    Use as a context manager (``with BagWriter(path) as bag: bag.write(...)``) or call
    :meth:`open` and :meth:`close`. ``topics`` maps each of :data:`TOPIC_TYPES`' names to the
    topic name stored in the bag (default ``/<name>``, what the nodes' relative names resolve
    to in the root namespace); ``qos`` gives the offered QoS recorded per topic; ``serialize``
    turns a message object that is neither bytes nor a rosbags message into CDR bytes (a node
    passes ``rclpy.serialization.serialize_message``; this module never imports rclpy).
    """

    def __init__(self, path: str | os.PathLike[str] | None = None, *,
                 chunk_size: int = DEFAULT_CHUNK_SIZE,
                 topics: Mapping[str, str] | None = None,
                 qos: Mapping[str, OfferedQos] | None = None,
                 serialize: Callable[[Any], bytes] | None = None) -> None:
        """Configure the writer; nothing is created before :meth:`open`."""
        unknown = sorted(set(topics or {}) - set(TOPIC_TYPES))
        unknown += sorted(set(qos or {}) - set(TOPIC_TYPES))
        if unknown:
            raise BagError(f'unknown topics {unknown}: BagWriter records {sorted(TOPIC_TYPES)}')
        self.path = Path(path) if path is not None else None
        self.chunk_size = int(chunk_size)
        self.topics = {k: (topics or {}).get(k, f'/{k}') for k in TOPIC_TYPES}
        self.qos = {k: (qos or {}).get(k, DEFAULT_QOS[k]) for k in TOPIC_TYPES}
        self.serialize = serialize
        self.counts = dict.fromkeys(TOPIC_TYPES, 0)
        self._defs: MessageDefinitions | None = None
        self._file: io.BufferedWriter | None = None
        self._mcap: McapWriter | None = None
        self._channels: dict[str, int] = {}
        self._start = 2**63 - 1
        self._end = 0

    @property
    def is_open(self) -> bool:
        """Whether the bag is open for writing."""
        return self._mcap is not None

    @property
    def storage_path(self) -> Path:
        """The MCAP file inside the bag directory."""
        if self.path is None:
            raise BagError('BagWriter has no path: call open(path) first')
        return self.path / f'{self.path.name}_0.mcap'

    def open(self, path: str | os.PathLike[str] | None = None) -> BagWriter:
        """Create the bag directory and its MCAP file, write header, schemas and channels.

        Raises:
            BagError: no path, the path exists and is not an empty directory, or the message
                definitions cannot be found.
        """
        if self.is_open:
            raise BagError(f'bag {self.path} is already open')
        if path is not None:
            self.path = Path(path)
        if self.path is None:
            raise BagError('BagWriter.open needs a path (the bag directory to create)')
        if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise BagError(f'{self.path} exists already: record into a new directory (rosbag2 '
                           f'never overwrites a bag) or delete the old one')
        self._defs = message_definitions()
        self.path.mkdir(parents=True, exist_ok=True)
        self._file = self.storage_path.open('xb')
        self._mcap = McapWriter(self._file, chunk_size=self.chunk_size,
                                compression=CompressionType.NONE)
        self._mcap.start(profile='ros2', library='intersection_sim.bags (mcap python)')
        schema_ids: dict[str, int] = {}
        for name, typename in TOPIC_TYPES.items():
            if typename not in schema_ids:
                schema_ids[typename] = self._mcap.register_schema(
                    typename, 'ros2msg', self._defs.schema(typename).encode())
            qos = yaml.safe_dump([self.qos[name].as_dict()], sort_keys=False).strip()
            self._channels[name] = self._mcap.register_channel(
                self.topics[name], 'cdr', schema_ids[typename],
                {'offered_qos_profiles': qos,
                 'topic_type_hash': self._defs.rihs01(typename)})
        self._file.flush()
        return self

    def write(self, topic: str, data: Any, stamp_ns: int) -> None:
        """Append one message of ``topic`` (a name of :data:`TOPIC_TYPES`) logged at ``stamp_ns``.

        ``data`` is the serialised CDR message (bytes, as rclpy's ``serialize_message`` or a raw
        subscription gives it), a rosbags message object of the topic's type, or any message
        ``serialize`` (constructor argument) accepts.

        Raises:
            BagError: the bag is not open, an unknown topic, a negative stamp or a message
                that cannot be serialised.
        """
        if self._mcap is None or self._file is None or self._defs is None:
            raise BagError(f'bag {self.path} is not open: call open() first')
        name = topic.lstrip('/')
        if name not in TOPIC_TYPES:
            raise BagError(f'unknown topic {topic!r}: BagWriter records {sorted(TOPIC_TYPES)}')
        stamp = int(stamp_ns)
        if stamp < 0:
            raise BagError(f'negative log time {stamp} ns for {topic}')
        raw = self._to_bytes(name, data)
        before = self._file.tell()
        self._mcap.add_message(self._channels[name], log_time=stamp, data=raw,
                               publish_time=stamp, sequence=self.counts[name])
        if self._file.tell() != before:     # a chunk was completed: hand it to the OS now
            self._file.flush()
        self.counts[name] += 1
        self._start = min(self._start, stamp)
        self._end = max(self._end, stamp)

    def _to_bytes(self, name: str, data: Any) -> bytes:
        if isinstance(data, (bytes, bytearray, memoryview)):
            return bytes(data)
        assert self._defs is not None
        typename = TOPIC_TYPES[name]
        if isinstance(data, self._defs.store.types[typename]):
            return bytes(self._defs.store.serialize_cdr(data, typename))
        if self.serialize is None:
            raise BagError(f'{name}: cannot serialise a {type(data).__name__}; pass CDR bytes '
                           f'(rclpy.serialization.serialize_message) or give BagWriter a '
                           f'serialize function')
        return bytes(self.serialize(data))

    def flush(self) -> None:
        """End the current chunk and hand the file's bytes to the OS (survives a kill)."""
        if self._mcap is None or self._file is None:
            return
        # mcap's Writer has no public "end chunk"; this private method exists in the pinned
        # mcap 1.6.0 (requirements/core.txt). Without it only the file buffer is flushed.
        end_chunk = getattr(self._mcap, '_Writer__finalize_chunk', None)
        if end_chunk is not None:
            end_chunk()
        self._file.flush()

    def close(self) -> None:
        """Write the MCAP summary and metadata.yaml; a second call does nothing."""
        if self._mcap is None or self._file is None or self.path is None:
            return
        file_name = self.storage_path.name
        assert self._defs is not None
        topics = [{'name': self.topics[k], 'type': t, 'serialization_format': 'cdr',
                   'offered_qos_profiles': [self.qos[k].as_dict()],
                   'type_description_hash': self._defs.rihs01(t)}
                  for k, t in TOPIC_TYPES.items()]
        counts = [self.counts[k] for k in TOPIC_TYPES]
        meta = _bag_metadata(file_name, topics, counts, self._start, self._end)
        mcap, self._mcap = self._mcap, None
        try:
            # rosbag2 also stores the metadata inside the MCAP file.
            mcap.add_metadata('rosbag2', {'serialized_metadata': yaml.safe_dump(
                meta['rosbag2_bagfile_information'], sort_keys=False)})
            mcap.finish()
        finally:
            self._file.close()
            self._file = None
        tmp = self.path / 'metadata.yaml.tmp'
        tmp.write_text(yaml.safe_dump(meta, sort_keys=False))
        tmp.replace(self.path / 'metadata.yaml')

    def __enter__(self) -> BagWriter:
        """Open the bag (unless already open)."""
        if not self.is_open:
            self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        """Close the bag, also after an exception (what was written stays readable)."""
        self.close()


# -- reading -------------------------------------------------------------------------------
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

    def events(self) -> list[dict[str, Any]]:
        """Return the recorded episode events as dicts (see :func:`event_to_dict`)."""
        return [event_to_dict(m.msg) for m in self.messages['episode_event']]


def state_to_snapshot(msg: Any) -> TrafficSnapshot:
    """Convert a decoded TrafficState (rosbags or rclpy) with conversions' validation.

    Raises:
        intersection_sim.conversions.InvalidMessageError: a value the planner would refuse.
    """
    return snapshot_from_msg(msg)


_EVENT_FIELDS = ('episode_id', 'seed', 'outcome', 'layout', 'num_vehicles', 'policy', 'steps',
                 'duration', 'episode_return', 'min_ttc', 'max_abs_jerk', 'fallback_steps',
                 'rejected_commands')


def event_to_dict(msg: Any) -> dict[str, Any]:
    """Convert an EpisodeEvent to a results JSONL line of the simulator (``as_dict``)."""
    d = {k: getattr(msg, k) for k in _EVENT_FIELDS}
    for k in ('episode_id', 'seed', 'outcome', 'num_vehicles', 'steps', 'fallback_steps',
              'rejected_commands'):
        d[k] = int(d[k])
    for k in ('duration', 'episode_return', 'min_ttc', 'max_abs_jerk'):
        d[k] = float(d[k])
    d['outcome_name'] = OUTCOME_NAMES.get(d['outcome'], f'unknown ({d["outcome"]})')
    if math.isinf(d['min_ttc']):
        d['min_ttc'] = None
    return d


@dataclass
class _Conn:
    topic: str
    msgtype: str
    msgdef: str            # ros2msg schema text ('' when the bag has none)
    digest: str            # RIHS01 hash ('' when unknown)


@dataclass
class _Raw:
    conns: dict[int, _Conn]
    messages: list[tuple[int, int, bytes]]     # connection id, log time, data
    complete: bool = True


def _mcap_complete(path: Path) -> bool:
    """Whether an MCAP file ends with a footer and a summary (the writer closed it)."""
    try:
        with path.open('rb') as f:
            f.seek(-len(MCAP_MAGIC), io.SEEK_END)
            if f.read() != MCAP_MAGIC:
                return False
            f.seek(0)
            return SeekingReader(f).get_summary() is not None
    except Exception:   # a cut file fails in many ways; all mean "not complete"
        return False


def _read_with_rosbags(path: Path) -> _Raw:
    """Read an intact bag directory or MCAP file with rosbags' Reader."""
    raw = _Raw(conns={}, messages=[])
    try:
        with Reader(path) as reader:
            for c in reader.connections:
                raw.conns[c.id] = _Conn(c.topic, c.msgtype, c.msgdef.data or '', c.digest or '')
            for c, t, data in reader.messages():
                raw.messages.append((c.id, t, bytes(data)))
    except BagError:
        raise
    except Exception as exc:
        raise BagError(f'{path}: rosbags cannot read the bag ({type(exc).__name__}: {exc}); if '
                       f'its metadata.yaml is damaged, delete it and read the .mcap file '
                       f'again (the file alone is enough)') from exc
    return raw


def _recover(files: list[Path], had_metadata: bool, bag: Path) -> _Raw:
    """Read every complete record of possibly truncated MCAP files; warn what was lost."""
    raw = _Raw(conns={}, messages=[], complete=False)
    notes = []
    for file in files:
        data = file.read_bytes()
        if not data:
            notes.append(f'{file.name} is empty (0 bytes)')
            continue
        stream = io.BytesIO(data)
        good_end = 0
        chunks = 0
        schemas: dict[int, Schema] = {}
        ids: dict[int, int] = {}                  # channel id in this file -> our id
        error = ''
        try:
            for record in StreamReader(stream, emit_chunks=True).records:
                inner = breakup_chunk(record) if isinstance(record, Chunk) else [record]
                for r in inner:
                    if isinstance(r, Schema):
                        schemas[r.id] = r
                    elif isinstance(r, Channel):
                        s = schemas.get(r.schema_id)
                        cid = len(raw.conns) + 1
                        ids[r.id] = cid
                        raw.conns[cid] = _Conn(
                            r.topic, s.name if s else '', s.data.decode() if s else '',
                            r.metadata.get('topic_type_hash', ''))
                    elif isinstance(r, Message) and r.channel_id in ids:
                        raw.messages.append((ids[r.channel_id], r.log_time, bytes(r.data)))
                chunks += isinstance(record, Chunk)
                good_end = stream.tell()
            good_end = stream.tell()          # the closing magic after the footer
        except Exception as exc:   # the cut: whatever the reader trips over there
            error = f'{type(exc).__name__}'
        if good_end < len(data):
            notes.append(f'{file.name}: read {chunks} complete chunks; the last '
                         f'{len(data) - good_end} of {len(data)} bytes (an unfinished chunk, '
                         f'or the summary) could not be read{f" ({error})" if error else ""}')
    if raw.messages or raw.conns:
        missing = '' if had_metadata else ' and no metadata.yaml'
        warnings.warn(
            f'{bag}: truncated bag (the writer was stopped before closing it: no MCAP '
            f'summary{missing}); recovered {len(raw.messages)} messages, the rest was lost. '
            f'{"; ".join(notes)}. To keep a clean copy, write the recovered messages to a new '
            f'bag with intersection_sim.bags.repair_bag (or use `mcap recover` / '
            f'`ros2 bag reindex`).', BagWarning, stacklevel=3)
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


def _check_definition(bag: Path, conn: _Conn, defs: MessageDefinitions) -> None:
    """Raise BagError when the bag's definition of one of our types differs from ours."""
    if conn.msgdef.strip():
        try:
            theirs = get_types_from_msg(conn.msgdef, conn.msgtype)
        except Exception as exc:
            raise BagError(f'{bag}: the stored definition of {conn.msgtype} on {conn.topic} '
                           f'does not parse ({exc}); the bag is damaged or not from this '
                           f'project') from exc
        ours = get_types_from_msg(defs.schema(conn.msgtype), conn.msgtype)
        for typename in [conn.msgtype, *_dependencies(defs.store, conn.msgtype)]:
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
    MCAP file has no summary (the recorder was killed) is read up to its last complete chunk
    with a :class:`BagWarning`.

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
    if all(_mcap_complete(f) for f in files):
        if meta is None and bag.is_dir():
            warnings.warn(f'{bag}: no metadata.yaml; reading the .mcap files alone (`ros2 bag '
                          f'reindex` can recreate it)', BagWarning, stacklevel=2)
            raws = [_read_with_rosbags(f) for f in files]
            raw = _Raw(conns={}, messages=[])
            for r in raws:
                base = len(raw.conns)
                raw.conns.update({base + i: c for i, c in r.conns.items()})
                raw.messages += [(base + i, t, d) for i, t, d in r.messages]
        else:
            raw = _read_with_rosbags(bag)
    else:
        raw = _recover(files, meta is not None, bag)
    return _decode(bag, raw, defs)


def _decode(bag: Path, raw: _Raw, defs: MessageDefinitions) -> BagContents:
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


def iter_messages(path: str | os.PathLike[str]) -> Iterator[tuple[str, BagMessage]]:
    """Yield (topic name, message) of every message of our topics in log-time order."""
    yield from read_bag(path).ordered()


def repair_bag(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> int:
    """Copy what :func:`read_bag` can read of ``src`` into a new, complete bag ``dst``.

    Returns:
        the number of messages written.
    """
    contents = read_bag(src)
    n = 0
    with BagWriter(dst, topics=contents.topics) as out:
        for name, m in contents.ordered():
            out.write(name, m.raw, m.log_time_ns)
            n += 1
    return n

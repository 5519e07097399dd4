"""Recording our topics into a rosbag2 MCAP bag (what ``ros2 bag record -s mcap`` writes).

A bag is a directory (DESIGN.md 7):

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
calls it at the end of every episode).
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import yaml
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from intersection_sim.bags.errors import BagError, BagWarning
from intersection_sim.bags.messages import TOPIC_TYPES, MessageDefinitions, message_definitions
from intersection_sim.bags.reader import read_bag

METADATA_VERSION = 9              # rosbag2 metadata.yaml version written by Jazzy
DEFAULT_CHUNK_SIZE = 32 * 1024    # bytes of messages per MCAP chunk
# rmw's "infinite" duration (RMW_DURATION_INFINITE) as rosbag2 writes it: sec, nsec.
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}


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
# keep last 100 for episode events, which are transient local (late joiners get them).
DEFAULT_QOS: dict[str, OfferedQos] = {
    'traffic_state': OfferedQos(depth=10),
    'accel_cmd': OfferedQos(depth=10),
    'episode_event': OfferedQos(depth=100, durability='transient_local'),
}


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


@dataclass(frozen=True)
class Repaired:
    """What :func:`repair_bag` copied.

    Attributes:
        messages: messages written into the new bag.
        warnings: what reading the source lost (a truncated bag), as :func:`read_bag` says.
    """

    messages: int
    warnings: tuple[BagWarning, ...]


def repair_bag(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> Repaired:
    """Copy what :func:`read_bag` can read of ``src`` into a new, complete bag ``dst``.

    (It lives with the writer, not in :mod:`~intersection_sim.bags.recovery`, because it
    needs the reader, which uses the recovery.)

    Returns:
        the number of messages written and the warnings of reading ``src``.
    """
    contents = read_bag(src)
    n = 0
    with BagWriter(dst, topics=contents.topics) as out:
        for name, m in contents.ordered():
            out.write(name, m.raw, m.log_time_ns)
            n += 1
    return Repaired(n, tuple(contents.warnings))

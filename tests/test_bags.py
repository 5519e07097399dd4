"""rosbag2 MCAP bags: BagWriter, read_bag, bad bags, and sim_node recording (DESIGN.md 7).

Bags are written from rclpy-serialised tmaml_msgs messages of a real simulator episode and
read back three ways: read_bag (rosbags with the type store of the installed .msg files),
rosbags' AnyReader (types from the definitions stored in the bag) and the independent
``mcap`` + ``mcap_ros2`` decoder.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import time
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs')
yaml = pytest.importorskip('yaml')

from ament_index_python.packages import get_package_share_directory  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from ros_helpers import RosTestbed, stale_build_note  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.interfaces import Nodetype  # noqa: E402
from rosbags.rosbag2 import Writer  # noqa: E402
from rosbags.rosbag2.enums import StoragePlugin  # noqa: E402
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402

from intersection_sim.bags import (  # noqa: E402
    SEPARATOR,
    TOPIC_TYPES,
    BagError,
    BagWarning,
    BagWriter,
    bag_info,
    message_definitions,
    read_bag,
    repair_bag,
)
from intersection_sim.conversions import snapshot_to_msg  # noqa: E402
from intersection_sim.env import IntersectionEnv  # noqa: E402
from intersection_sim.state import Outcome  # noqa: E402
from tmaml_msgs.msg import (  # noqa: E402
    AccelCommand,
    EpisodeEvent,
    TrafficState,
    VehicleState,
)
from tmaml_planner.cli.launcher import read_results, run_closed_loop  # noqa: E402

pytestmark = pytest.mark.ros
# The CDR bytes written for each message (by id): rclpy leaves alignment padding bytes
# uninitialised, so serialising the same message twice may give different bytes.
RAW: dict[int, bytes] = {}

T0 = 1_700_000_000_000_000_000          # ns, log time of the first message


def _share() -> Path:
    return Path(get_package_share_directory('tmaml_msgs'))


# -- messages of one real episode -------------------------------------------------------------
def _episode_messages(seed: int = 4) -> list[tuple[str, Any, int]]:
    """(topic, rclpy message, log time) of a simulator episode as sim_node would record it."""
    env = IntersectionEnv()
    snap, _ = env.reset(seed=seed, options={'episode_id': 3})
    out: list[tuple[str, Any, int]] = []
    t = T0

    def event(outcome: int, steps: int, ret: float, ttc: float) -> EpisodeEvent:
        e = EpisodeEvent(episode_id=3, seed=seed, outcome=outcome, layout=snap.layout,
                         num_vehicles=len(snap.others), policy='test', steps=steps,
                         duration=steps * 0.1, episode_return=ret, min_ttc=ttc)
        e.header.stamp = Time(sec=t // 10**9, nanosec=t % 10**9)
        e.header.frame_id = 'map'
        return e

    out.append(('episode_event', event(EpisodeEvent.OUTCOME_STARTED, 0, 0.0, math.inf), t))
    for step in range(400):
        t += 1000
        stamp = Time(sec=t // 10**9, nanosec=t % 10**9)
        out.append(('traffic_state', snapshot_to_msg(snap, TrafficState, VehicleState,
                                                     stamp=stamp), t))
        accel = 1.5 if step % 7 else -2.25
        cmd = AccelCommand(step=snap.step, episode_id=snap.episode_id, acceleration=accel,
                           source=AccelCommand.SOURCE_POLICY, policy='test')
        cmd.header.stamp = stamp
        cmd.header.frame_id = 'map'
        t += 500
        out.append(('accel_cmd', cmd, t))
        snap, _, term, trunc, info = env.step(accel)
        if term or trunc:
            break
    t += 1000
    m = info['metrics']
    out.append(('episode_event', event(int(info['outcome']), int(m['steps']),
                                       float(m['return']), 1.25), t))
    return out


@pytest.fixture(scope='module')
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[tuple[str, Any, int]]]:
    """Write a bag with BagWriter in small chunks (so it has several); return it, messages."""
    path = tmp_path_factory.mktemp('bags') / 'episode'
    msgs = _episode_messages()
    with BagWriter(path, chunk_size=8 * 1024) as bag:
        for topic, msg, t in msgs:
            raw = serialize_message(msg)
            RAW[id(msg)] = raw
            bag.write(topic, raw, t)
    return path, msgs


def _fields(msg: Any) -> list[str]:
    return list(msg.get_fields_and_field_types())


def assert_same(written: Any, got: Any, where: str = 'msg') -> None:
    """Compare an rclpy message with a decoded one field by field (recursively)."""
    for name in _fields(written):
        a, b = getattr(written, name), getattr(got, name)
        if hasattr(a, 'get_fields_and_field_types'):
            assert_same(a, b, f'{where}.{name}')
        elif isinstance(a, list):
            assert len(a) == len(b), f'{where}.{name}: {len(a)} != {len(b)} items'
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                assert_same(x, y, f'{where}.{name}[{i}]')
        else:
            assert a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)), \
                f'{where}.{name}: wrote {a!r}, read {b!r}'


def _by_topic(msgs: list[tuple[str, Any, int]]) -> dict[str, list[tuple[Any, int]]]:
    out: dict[str, list[tuple[Any, int]]] = {k: [] for k in TOPIC_TYPES}
    for topic, msg, t in msgs:
        out[topic].append((msg, t))
    return out


# -- round trips ---------------------------------------------------------------------------
def test_read_bag_returns_what_was_written(written) -> None:
    path, msgs = written
    got = read_bag(path)
    assert got.complete and got.path == path and got.warnings == []   # intact: no warning
    assert got.topics == {k: f'/{k}' for k in TOPIC_TYPES}
    expected = _by_topic(msgs)
    for topic in TOPIC_TYPES:
        assert len(got[topic]) == len(expected[topic]), topic
        for (msg, t), rec in zip(expected[topic], got[topic], strict=True):
            assert rec.log_time_ns == t and rec.topic == f'/{topic}'
            assert rec.raw == RAW[id(msg)]
            assert_same(msg, rec.msg, topic)
    # Log-time order across topics, as written.
    assert [(name, m.log_time_ns) for name, m in got.ordered()] == [(k, t) for k, _, t in msgs]
    # Traffic states convert to the simulator's snapshots exactly (conversions' validation).
    env = IntersectionEnv()
    snap, _ = env.reset(seed=4, options={'episode_id': 3})
    snaps = got.snapshots()
    assert snaps[0] == snap
    for cmd, s in zip(got['accel_cmd'][:-1], snaps[1:], strict=False):
        snap = env.step(cmd.msg.acceleration)[0]
        assert s == snap
    events = got.events()
    assert events[0].outcome == Outcome.STARTED and events[0].as_dict()['outcome_name'] == \
        'started'
    assert events[0].as_dict()['min_ttc'] == 'inf' and events[1].min_ttc == 1.25


def test_rosbags_anyreader_decodes_with_the_stored_definitions(written) -> None:
    """AnyReader builds its types from the bag's own schemas, not from our type store."""
    path, msgs = written
    expected = _by_topic(msgs)
    with AnyReader([path]) as reader:
        got: dict[str, list[tuple[Any, int]]] = {k: [] for k in TOPIC_TYPES}
        for conn, t, raw in reader.messages():
            got[conn.topic.lstrip('/')].append((reader.deserialize(raw, conn.msgtype), t))
    for topic in TOPIC_TYPES:
        assert [t for _, t in got[topic]] == [t for _, t in expected[topic]]
        for (msg, _), (dec, _) in zip(expected[topic], got[topic], strict=True):
            assert_same(msg, dec, topic)


def test_mcap_ros2_decoder_reads_it_independently(written) -> None:
    path, msgs = written
    expected = _by_topic(msgs)
    got: dict[str, list[tuple[Any, int]]] = {k: [] for k in TOPIC_TYPES}
    with (path / f'{path.name}_0.mcap').open('rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        for schema, channel, message, decoded in reader.iter_decoded_messages(
                log_time_order=True):
            assert schema.encoding == 'ros2msg' and channel.message_encoding == 'cdr'
            got[channel.topic.lstrip('/')].append((decoded, message.log_time))
    assert header.profile == 'ros2'
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.chunk_count > 3, 'small chunks: several expected'
    assert summary.statistics.message_count == len(msgs)
    for topic in TOPIC_TYPES:
        assert [t for _, t in got[topic]] == [t for _, t in expected[topic]]
        for (msg, _), (dec, _) in zip(expected[topic], got[topic], strict=True):
            assert_same(msg, dec, topic)


def _expected_qos(depth: int, durability: str = 'volatile') -> dict[str, Any]:
    inf = {'sec': 9223372036, 'nsec': 854775807}
    return {'history': 'keep_last', 'depth': depth, 'reliability': 'reliable',
            'durability': durability, 'deadline': inf, 'lifespan': inf,
            'liveliness': 'automatic', 'liveliness_lease_duration': inf,
            'avoid_ros_namespace_conventions': False}


def _rosidl_hash(typename: str) -> str:
    name = typename.split('/')[-1]
    data = json.loads((_share() / 'msg' / f'{name}.json').read_text())
    return next(h['hash_string'] for h in data['type_hashes'] if h['type_name'] == typename)


def test_metadata_yaml_is_rosbag2_version_9(written) -> None:
    path, msgs = written
    info = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['version'] == 9
    assert info['storage_identifier'] == 'mcap'
    # The storage file name `ros2 bag reindex` finds (*_<N>.mcap), named in the metadata.
    assert info['relative_file_paths'] == ['episode_0.mcap']
    assert sorted(p.name for p in path.iterdir()) == ['episode_0.mcap', 'metadata.yaml']
    assert info['message_count'] == len(msgs)
    assert info['starting_time'] == {'nanoseconds_since_epoch': msgs[0][2]}
    assert info['duration'] == {'nanoseconds': msgs[-1][2] - msgs[0][2]}
    assert info['files'] == [{'path': 'episode_0.mcap', 'starting_time': info['starting_time'],
                              'duration': info['duration'], 'message_count': len(msgs)}]
    assert info['compression_format'] == '' and info['compression_mode'] == ''
    counts = {k: len(v) for k, v in _by_topic(msgs).items()}
    depths = {'traffic_state': (10,), 'accel_cmd': (10,),
              'episode_event': (100, 'transient_local')}
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert sorted(topics) == sorted(f'/{k}' for k in TOPIC_TYPES)
    for name, typename in TOPIC_TYPES.items():
        t = topics[f'/{name}']
        assert t['message_count'] == counts[name]
        meta = t['topic_metadata']
        assert meta['type'] == typename
        assert meta['serialization_format'] == 'cdr'
        assert meta['offered_qos_profiles'] == [_expected_qos(*depths[name])]
        # The RIHS01 hash rosidl generated for the installed package.
        assert meta['type_description_hash'] == _rosidl_hash(typename)


def test_mcap_schemas_and_channels_follow_the_ros2_profile(written) -> None:
    path, _ = written
    with (path / f'{path.name}_0.mcap').open('rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    schemas = {s.name: s for s in summary.schemas.values()}
    assert sorted(schemas) == sorted(TOPIC_TYPES.values())
    depths = {'traffic_state': (10,), 'accel_cmd': (10,),
              'episode_event': (100, 'transient_local')}
    for channel in summary.channels.values():
        name = channel.topic.lstrip('/')
        schema = summary.schemas[channel.schema_id]
        assert schema.name == TOPIC_TYPES[name] and schema.encoding == 'ros2msg'
        assert channel.message_encoding == 'cdr'
        assert yaml.safe_load(channel.metadata['offered_qos_profiles']) == [
            _expected_qos(*depths[name])]
        assert channel.metadata['topic_type_hash'] == _rosidl_hash(schema.name)
    # Schema text: the package's own .msg, then each dependency after 80 '=' and MSG: line.
    text = schemas['tmaml_msgs/msg/TrafficState'].data.decode()
    own = (_share() / 'msg' / 'TrafficState.msg').read_text()
    assert text.startswith(own)
    sections = text.split(f'{SEPARATOR}\n')
    assert sections[0] == own
    headers = sorted(s.splitlines()[0] for s in sections[1:])
    assert headers == ['MSG: builtin_interfaces/Time', 'MSG: std_msgs/Header',
                       'MSG: tmaml_msgs/VehicleState']
    vehicle = next(s for s in sections if s.startswith('MSG: tmaml_msgs/VehicleState'))
    assert vehicle.split('\n', 1)[1] == (_share() / 'msg' / 'VehicleState.msg').read_text()
    assert all(line == SEPARATOR for line in text.splitlines() if line.startswith('===='))


def test_writer_refuses_bad_use(tmp_path: Path) -> None:
    with pytest.raises(BagError, match='unknown topic'):
        with BagWriter(tmp_path / 'a') as bag:
            bag.write('cmd_vel', b'\x00\x01\x00\x00', 1)
    (tmp_path / 'b').mkdir()
    (tmp_path / 'b' / 'x').write_text('')
    with pytest.raises(BagError, match='exists already'):
        BagWriter(tmp_path / 'b').open()
    with pytest.raises(BagError, match='cannot serialise'):
        with BagWriter(tmp_path / 'c') as bag:
            bag.write('accel_cmd', AccelCommand(), 1)
    # With a serializer, rclpy messages go in directly.
    with BagWriter(tmp_path / 'd', serialize=serialize_message) as bag:
        bag.write('/accel_cmd', AccelCommand(step=7), 5)
    assert read_bag(tmp_path / 'd')['accel_cmd'][0].msg.step == 7


# -- bad bags ------------------------------------------------------------------------------
def test_missing_path(tmp_path: Path) -> None:
    with pytest.raises(BagError, match='no such bag'):
        read_bag(tmp_path / 'nope')


def test_empty_bags(tmp_path: Path) -> None:
    with BagWriter(tmp_path / 'empty'):
        pass
    with pytest.raises(BagError, match='empty bag: no messages'):
        read_bag(tmp_path / 'empty')
    (tmp_path / 'zero').mkdir()
    (tmp_path / 'zero' / 'zero_0.mcap').write_bytes(b'')
    with pytest.raises(BagError, match='empty bag'):
        read_bag(tmp_path / 'zero')
    (tmp_path / 'nothing').mkdir()
    with pytest.raises(BagError, match='not a rosbag2 MCAP bag'):
        read_bag(tmp_path / 'nothing')


def _rosbags_bag(path: Path, topic: str, typename: str, store: Any, msgs: list[Any]) -> None:
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection(topic, typename, typestore=store)
        for i, m in enumerate(msgs):
            w.write(conn, T0 + i, store.serialize_cdr(m, typename))


def test_bag_without_our_topics_lists_what_it_has(tmp_path: Path) -> None:
    store = get_typestore(Stores.ROS2_JAZZY)
    string = store.types['std_msgs/msg/String']
    _rosbags_bag(tmp_path / 'chatter', '/chatter', 'std_msgs/msg/String', store,
                 [string(data='hi'), string(data='there')])
    with pytest.raises(BagError, match='none of our topics') as err:
        read_bag(tmp_path / 'chatter')
    assert '/chatter (std_msgs/msg/String, 2 messages)' in str(err.value)


@pytest.mark.parametrize(('changed', 'extra'), [
    ('tmaml_msgs/msg/AccelCommand', 'float64 jerk\n'),
    ('tmaml_msgs/msg/VehicleState', 'float64 jerk\n'),     # a dependency of TrafficState
])
def test_bag_with_another_message_definition(tmp_path: Path, changed: str, extra: str) -> None:
    """A bag recorded with an older/newer tmaml_msgs: the error names the type and field."""
    defs = message_definitions()
    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for name in ('tmaml_msgs/msg/VehicleState', 'tmaml_msgs/msg/TrafficState',
                 'tmaml_msgs/msg/AccelCommand'):
        text = defs.texts[name] + (extra if name == changed else '')
        types.update(get_types_from_msg(text, name))
    store.register(types)
    topic, typename = (('/accel_cmd', 'tmaml_msgs/msg/AccelCommand') if 'Accel' in changed
                       else ('/traffic_state', 'tmaml_msgs/msg/TrafficState'))
    _rosbags_bag(tmp_path / 'old', topic, typename, store, [_default(store, typename)])
    with pytest.raises(BagError, match='different definition') as err:
        read_bag(tmp_path / 'old')
    text = str(err.value)
    assert f'definition of {changed} than the installed one' in text
    assert "fields only in the bag: ['jerk']" in text


def _default(store: Any, typename: str) -> Any:
    """Build a ``typename`` message of zeros and empty values (rosbags needs every field)."""
    cls = store.types[typename]
    values = {}
    for name, desc in store.fielddefs[typename][1]:
        if desc[0] == Nodetype.BASE:
            base = desc[1][0]
            values[name] = '' if base == 'string' else False if base == 'bool' else 0
        elif desc[0] == Nodetype.NAME:
            values[name] = _default(store, desc[1])
        else:
            values[name] = []
    return cls(**values)


def test_truncated_bag_recovers_a_prefix_with_a_warning(written, tmp_path: Path) -> None:
    """A killed writer: cut at 60 %, no metadata.yaml; complete chunks come back, warned."""
    path, msgs = written
    data = (path / f'{path.name}_0.mcap').read_bytes()
    cut = tmp_path / 'cut'
    cut.mkdir()
    (cut / 'cut_0.mcap').write_bytes(data[:int(0.6 * len(data))])
    got = read_bag(cut)
    assert not got.complete
    [warning] = got.warnings
    assert isinstance(warning, BagWarning) and warning.path == cut
    assert re.match(rf'{re.escape(str(cut))}: truncated bag .*no metadata\.yaml.*recovered '
                    rf'(\d+) messages, the rest was lost', str(warning))
    n = sum(len(v) for v in got.messages.values())
    assert f'recovered {n} messages' in str(warning)
    assert 0.4 * len(msgs) < n < 0.6 * len(msgs)
    # Exactly a prefix of what was written, in order, field by field.
    assert [(name, m.log_time_ns) for name, m in got.ordered()] == \
        [(k, t) for k, _, t in msgs[:n]]
    for (topic, msg, _), (_, rec_msg) in zip(msgs[:n], got.ordered(), strict=True):
        assert_same(msg, rec_msg.msg, topic)
    # A repaired copy is a complete bag with the same messages, read without a warning.
    repaired = repair_bag(cut, tmp_path / 'repaired')
    assert repaired.messages == n
    assert [str(w) for w in repaired.warnings] == [str(warning)]
    again = read_bag(tmp_path / 'repaired')
    assert again.complete and again.warnings == []
    assert [m.raw for _, m in again.ordered()] == [m.raw for _, m in got.ordered()]


def test_complete_mcap_without_metadata_yaml_reads_with_a_warning(written, tmp_path) -> None:
    path, msgs = written
    copy = tmp_path / 'nometa'
    copy.mkdir()
    shutil.copy(path / f'{path.name}_0.mcap', copy / 'nometa_0.mcap')
    got = read_bag(copy)
    assert got.complete
    assert [str(w) for w in got.warnings] == [
        f'{copy}: no metadata.yaml; reading the .mcap files alone (`ros2 bag reindex` can '
        f'recreate it)']
    assert [(k, m.log_time_ns) for k, m in got.ordered()] == [(k, t) for k, _, t in msgs]
    # A bare .mcap file reads too (no warning: there is no directory to expect metadata in).
    bare = read_bag(copy / 'nometa_0.mcap')
    assert bare.warnings == []
    assert sum(len(v) for v in bare.messages.values()) == len(msgs)


def test_flush_puts_everything_on_disk(tmp_path: Path) -> None:
    """After flush() a copy of the open file (as a kill would leave it) holds every message."""
    msgs = _episode_messages()[:41]
    bag = BagWriter(tmp_path / 'open').open()
    for topic, msg, t in msgs:
        bag.write(topic, serialize_message(msg), t)
    bag.flush()
    snapshot = tmp_path / 'killed'
    snapshot.mkdir()
    shutil.copy(bag.storage_path, snapshot / 'killed_0.mcap')
    bag.close()
    got = read_bag(snapshot)
    assert len(got.warnings) == 1 and f'recovered {len(msgs)} messages' in str(got.warnings[0])
    assert [(k, m.log_time_ns) for k, m in got.ordered()] == [(k, t) for k, _, t in msgs]


# -- damaged bags: streaming recovery, CRCs ----------------------------------------------------
def _chunk_index(mcap: Path) -> list[Any]:
    """Return the chunk index of a complete MCAP file (offsets, lengths, times), in file order."""
    with mcap.open('rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)


def _copy(data: bytes, dst: Path, meta: Path | None = None) -> Path:
    """Write ``data`` as the MCAP file of a new bag directory ``dst`` (metadata.yaml too)."""
    dst.mkdir()
    name = f'{dst.name}_0.mcap'
    if meta is not None:
        shutil.copy(meta, dst / 'metadata.yaml')
        [name] = yaml.safe_load(meta.read_text())['rosbag2_bagfile_information'][
            'relative_file_paths']
    (dst / name).write_bytes(data)
    return dst


def _flip(data: bytes, offset: int) -> bytes:
    out = bytearray(data)
    out[offset] ^= 0x04
    return bytes(out)


def _records(got: Any) -> list[tuple[str, int, bytes]]:
    return [(m.topic, m.log_time_ns, m.raw) for _, m in got.ordered()]


def _written_records(msgs: list[tuple[str, Any, int]]) -> list[tuple[str, int, bytes]]:
    return [(f'/{k}', t, RAW[id(m)]) for k, m, t in msgs]


def _in_chunk(msgs: list[tuple[str, Any, int]], chunk: Any) -> list[tuple[str, Any, int]]:
    return [m for m in msgs if chunk.message_start_time <= m[2] <= chunk.message_end_time]


@pytest.mark.timeout(30)
def test_a_huge_sparse_file_is_read_quickly_without_loading_it(written, tmp_path) -> None:
    """64 GiB: a truncated bag with a zero (sparse) tail, a header alone, all zeros.

    Recovery streams the file and stops at the first record that is not valid, so each
    read takes well under a second and never holds more than one record in memory.
    """
    path, msgs = written
    data = (path / f'{path.name}_0.mcap').read_bytes()
    huge = 64 * 2**30
    cut = _copy(data[:int(0.6 * len(data))], tmp_path / 'cut')
    tail = _copy(data[:int(0.6 * len(data))], tmp_path / 'tail')
    os.truncate(tail / 'tail_0.mcap', huge)
    if (tail / 'tail_0.mcap').stat().st_blocks * 512 > 2**30:
        pytest.skip('this file system does not keep sparse files sparse')
    t0 = time.monotonic()
    got = read_bag(tail)
    assert time.monotonic() - t0 < 5.0
    assert _records(got) == _records(read_bag(cut))       # the same prefix as without the tail
    # The unfinished chunk now reaches into the zeros: dropped as damaged (its CRC).
    warning, unfinished = (str(w) for w in got.warnings)
    assert 'truncated bag' in warning and 'does not start a record (opcode 0x00)' in warning
    assert f'of {huge} bytes' in warning
    assert 'damaged chunk' in unfinished and 'CRC mismatch' in unfinished
    header = _copy(data[:64], tmp_path / 'header')        # magic and header record only
    os.truncate(header / 'header_0.mcap', huge)
    zeros = tmp_path / 'zeros'
    zeros.mkdir()
    (zeros / 'zeros_0.mcap').touch()
    os.truncate(zeros / 'zeros_0.mcap', huge)
    t0 = time.monotonic()
    with pytest.raises(BagError, match='empty bag.*opcode 0x00'):
        read_bag(header)
    with pytest.raises(BagError, match='not an MCAP file.*zeroed or sparse'):
        read_bag(zeros)
    assert time.monotonic() - t0 < 5.0


def test_a_flipped_byte_in_a_chunk_of_a_truncated_bag_drops_that_chunk(written,
                                                                       tmp_path) -> None:
    """The chunk's CRC no longer matches: its messages are lost and counted, none changes.

    (Before, recovery did not check CRCs: a flipped bit silently changed a recorded value.)
    """
    path, msgs = written
    mcap = path / f'{path.name}_0.mcap'
    data = mcap.read_bytes()
    chunks = _chunk_index(mcap)
    second = chunks[1]
    # A byte of a message inside the second chunk (past its header), in a file cut at 80 %.
    bad = _flip(data[:int(0.8 * len(data))], second.chunk_start_offset + second.chunk_length // 2)
    got = read_bag(_copy(bad, tmp_path / 'flipped'))
    lost = _in_chunk(msgs, second)
    assert lost
    kept = [r for r in _written_records(msgs) if r[1] not in {t for _, _, t in lost}]
    # Exactly the written messages outside that chunk, up to the cut, byte for byte.
    assert _records(got) == kept[:len(_records(got))]
    assert set(_records(got)) <= set(_written_records(msgs))
    assert not got.complete
    truncated, dropped = got.warnings
    assert 'truncated bag' in str(truncated)
    assert re.search(rf'damaged chunk at bytes {second.chunk_start_offset}-\d+ dropped \(CRC '
                     rf'mismatch: stored 0x[0-9a-f]{{8}}, computed 0x[0-9a-f]{{8}}\): '
                     rf'{len(lost)} messages lost$', str(dropped)), str(dropped)


def test_a_flipped_byte_in_a_complete_bag_drops_that_chunk(written, tmp_path) -> None:
    """A chunk CRC fails: rosbags refuses the file; read_bag reads the rest by the chunk index."""
    path, msgs = written
    mcap = path / f'{path.name}_0.mcap'
    data = mcap.read_bytes()
    third = _chunk_index(mcap)[2]
    bag = _copy(_flip(data, third.chunk_start_offset + third.chunk_length - 100),
                tmp_path / 'flipped', path / 'metadata.yaml')
    got = read_bag(bag)
    lost = _in_chunk(msgs, third)
    assert _records(got) == [r for r in _written_records(msgs)
                             if r[1] not in {t for _, _, t in lost}]
    assert not got.complete
    dropped, tally = (str(w) for w in got.warnings)
    assert f'{len(lost)} messages lost' in dropped and 'CRC mismatch' in dropped
    assert f'{len(msgs) - len(lost)} messages recovered' in tally and 'repair_bag' in tally
    # A damaged record length too (a scan from the start would lose its way there): the
    # chunk index still finds every other chunk.
    length_field = third.chunk_start_offset + 1 + 7     # the top byte of the record length
    got = read_bag(_copy(_flip(_flip(data, third.chunk_start_offset + 100), length_field),
                         tmp_path / 'length'))
    assert _records(got) == [r for r in _written_records(msgs)
                             if r[1] not in {t for _, _, t in lost}]
    assert f'{len(lost)} messages lost (by its message index)' in str(got.warnings[1])
    # The repaired copy is complete and reads without warnings.
    repaired = repair_bag(bag, tmp_path / 'repaired')
    assert repaired.messages == len(msgs) - len(lost)
    assert read_bag(tmp_path / 'repaired').warnings == []


def test_a_damaged_summary_is_not_trusted(written, tmp_path) -> None:
    """A flipped byte in the summary (its CRC): every message is read by scanning the data."""
    path, msgs = written
    mcap = path / f'{path.name}_0.mcap'
    data = mcap.read_bytes()
    summary_start = int.from_bytes(data[-37 + 9:-37 + 17], 'little')
    got = read_bag(_copy(_flip(data, summary_start + 40), tmp_path / 'summary',
                         path / 'metadata.yaml'))
    assert _records(got) == _written_records(msgs)
    warning, tally = (str(w) for w in got.warnings)
    assert 'its summary is damaged (CRC mismatch' in warning
    assert 'its data section was read record by record' in warning
    assert f'{len(msgs)} messages recovered' in tally and not got.complete


def test_bag_errors_and_warnings_are_one_line(written, tmp_path) -> None:
    """One line each, whatever the quoted exceptions span (found by tests/test_bag_fuzz.py).

    YAML's error text spans lines, and so did the BagError quoting it: trainer_node logged
    a bad bag over several lines.
    """
    path, _ = written
    bag = _copy((path / f'{path.name}_0.mcap').read_bytes(), tmp_path / 'garbage',
                path / 'metadata.yaml')
    (bag / 'metadata.yaml').write_text('rosbag2_bagfile_information: {version: [9\n  : ]]')
    with pytest.raises(BagError, match='unreadable rosbag2 metadata') as err:
        read_bag(bag)
    assert '\n' not in str(err.value) and 'column' in str(err.value)
    assert str(BagError('a\n  b\tc')) == 'a b c'
    assert BagWarning(bag, 'lost\nthis').message == 'lost this'


def test_a_summary_without_crc_is_not_trusted(written, tmp_path) -> None:
    """A summary CRC of 0 (a writer may leave it so): the summary is not used.

    A damaged summary could mislead rosbags (a type name changed in its schema copy, a chunk
    skipped by its index), so such a file is read record by record, every chunk checked, and
    nothing is lost or renamed.
    """
    path, msgs = written
    data = bytearray((path / f'{path.name}_0.mcap').read_bytes())
    data[-12:-8] = bytes(4)                                  # the footer's summary CRC
    summary_start = int.from_bytes(data[-37 + 9:-37 + 17], 'little')
    at = data.index(b'tmaml_msgs/msg/TrafficState', summary_start)
    data[at + 15] ^= 0x01                                    # 'msg' -> 'lsg' in the summary
    got = read_bag(_copy(bytes(data), tmp_path / 'nocrc'))
    assert _records(got) == _written_records(msgs)
    assert got.complete and got.other_topics == {}
    assert [str(w) for w in got.warnings] == [
        f'{tmp_path / "nocrc"}: no metadata.yaml; reading the .mcap files alone (`ros2 bag '
        f'reindex` can recreate it)']


def test_metadata_yaml_that_does_not_describe_the_files_is_said(written, tmp_path) -> None:
    path, msgs = written
    bag = _copy((path / f'{path.name}_0.mcap').read_bytes(), tmp_path / 'lying')
    meta = yaml.safe_load((path / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    info['relative_file_paths'] = ['lying_0.mcap']
    info['message_count'] = 7
    info['topics_with_message_count'][0]['message_count'] = 3
    (bag / 'metadata.yaml').write_text(yaml.safe_dump(meta))
    got = read_bag(bag)
    assert _records(got) == _written_records(msgs)          # the files, as they are
    [warning] = got.warnings
    name = info['topics_with_message_count'][0]['topic_metadata']['name']
    n = sum(1 for k, _, _ in msgs if f'/{k}' == name)
    assert (f'metadata.yaml does not describe its files: it says 7 messages, the files hold '
            f'{len(msgs)} ({name}: 3 said, {n} held)') in str(warning)


def test_compressed_chunks_are_checked_too(written, tmp_path) -> None:
    """An lz4 bag cut short, and one with a flipped byte in a compressed chunk."""
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter
    path, msgs = written
    defs = message_definitions()
    mcap = tmp_path / 'lz4.mcap'
    with mcap.open('wb') as f:
        w = McapWriter(f, chunk_size=8 * 1024, compression=CompressionType.LZ4)
        w.start(profile='ros2', library='test')
        channels = {}
        for topic, typename in TOPIC_TYPES.items():
            sid = w.register_schema(typename, 'ros2msg', defs.schema(typename).encode())
            channels[topic] = w.register_channel(f'/{topic}', 'cdr', sid,
                                                 {'topic_type_hash': defs.rihs01(typename)})
        for topic, msg, t in msgs:
            w.add_message(channels[topic], log_time=t, data=RAW[id(msg)], publish_time=t)
        w.finish()
    data = mcap.read_bytes()
    assert _records(read_bag(mcap)) == _written_records(msgs)
    (tmp_path / 'cut.mcap').write_bytes(data[:len(data) // 2])
    cut = read_bag(tmp_path / 'cut.mcap')
    assert 0 < len(_records(cut)) < len(msgs)
    assert _records(cut) == _written_records(msgs)[:len(_records(cut))]
    first = _chunk_index(mcap)[0]
    assert first.compression == 'lz4'
    (tmp_path / 'flip.mcap').write_bytes(_flip(data, first.chunk_start_offset + 200)[
        :len(data) // 2])
    with pytest.raises(BagError, match='damaged chunk at bytes .* dropped .*their channel was '
                                       'defined only in a damaged chunk'):
        read_bag(tmp_path / 'flip.mcap')      # the first chunk defines every channel


# -- sim_node recording ----------------------------------------------------------------------
@pytest.mark.timeout(90)
def test_sim_node_records_the_closed_loop(bed: RosTestbed) -> None:
    """Lockstep, 2 episodes, rule-based planner: the bag agrees with the simulator's results."""
    bag_path = bed.tmp / 'run_bag'
    results = run_closed_loop(bed.tmp / 'run', policy='rule_based', episodes=2, seed=20_000,
                              timeout=60.0, env=bed.env,
                              extra_sim_params={'bag_path': str(bag_path)})
    assert len(results) == 2, stale_build_note()
    got = read_bag(bag_path)
    assert got.complete and got.warnings == []
    events = [e.as_dict() for e in got.events()]
    assert [(e['episode_id'], e['outcome_name']) for e in events
            if e['outcome_name'] == 'started'] == [(0, 'started'), (1, 'started')]
    ends = [e for e in events if e['outcome_name'] != 'started']
    assert ends == results == read_results(bed.tmp / 'run' / 'episodes.jsonl')
    # Every recorded command answers a recorded state (same episode, step and header).
    states = {(m.msg.episode_id, m.msg.step, m.msg.header.stamp.sec,
               m.msg.header.stamp.nanosec, m.msg.header.frame_id): m.log_time_ns
              for m in got['traffic_state']}
    for c in got['accel_cmd']:
        key = (c.msg.episode_id, c.msg.step, c.msg.header.stamp.sec,
               c.msg.header.stamp.nanosec, c.msg.header.frame_id)
        assert key in states, f'command {key} answers no recorded state'
        assert c.log_time_ns >= states[key]
    # Lockstep: each step of each episode was commanded (steps taken = commands applied).
    answered = {(c.msg.episode_id, c.msg.step) for c in got['accel_cmd']}
    for r in results:
        assert {(r['episode_id'], s) for s in range(r['steps'])} <= answered
    snaps = got.snapshots()
    assert {s.episode_id for s in snaps} == {0, 1}


@pytest.mark.timeout(90)
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM, signal.SIGKILL],
                         ids=['SIGINT', 'SIGTERM', 'SIGKILL'])
def test_sim_node_stopped_by_a_signal_leaves_a_bag(bed: RosTestbed, sig: int) -> None:
    """SIGINT/SIGTERM: a complete bag; SIGKILL: a truncated one, recovered with a warning."""
    bag_path = bed.tmp / 'bag'
    proc = bed.start('intersection_sim', 'sim_node',
                     {'mode': 'realtime', 'rate_hz': 100.0, 'num_episodes': 0,
                      'planner_wait_s': 0.0, 'bag_path': str(bag_path)}, 'sim_node')
    storage = bag_path / 'bag_0.mcap'
    deadline = time.monotonic() + 40.0
    # Wait for a few chunks on disk (no planner: every step is a comfortable-stop fallback).
    while not (storage.exists() and storage.stat().st_size > 100_000):
        assert proc.poll() is None, bed.logs()
        assert time.monotonic() < deadline, f'no bag data after 40 s{bed.logs()}'
        time.sleep(0.1)
    os.killpg(proc.pid, sig)
    assert proc.wait(15.0) is not None
    if sig == signal.SIGKILL:
        assert not (bag_path / 'metadata.yaml').exists()
        got = read_bag(bag_path)
        assert not got.complete
        assert len(got.warnings) == 1 and 'truncated bag' in str(got.warnings[0])
    else:
        assert (bag_path / 'metadata.yaml').exists(), bed.logs()
        got = read_bag(bag_path)
        assert got.complete and got.warnings == []
    states = got['traffic_state']
    assert len(states) > 100
    assert got['episode_event'][0].msg.outcome == EpisodeEvent.OUTCOME_STARTED
    # A realtime run without a planner: steps follow each other within each episode.
    steps = [(m.msg.episode_id, m.msg.step) for m in states]
    for (e0, s0), (e1, s1) in zip(steps, steps[1:], strict=False):
        assert (e1 == e0 and s1 == s0 + 1) or (e1 == e0 + 1 and s1 == 0), (e0, s0, e1, s1)


@pytest.mark.parametrize('added', [
    ('duplicate_commands', 'late_commands', 'mismatched_commands', 'vetoes'),   # the first
    ('vetoes',),                    # the release with the ignored-command counters
])
def test_a_bag_with_the_earlier_episode_event_is_read_with_the_new_counters_zero(
        tmp_path: Path, added: tuple[str, ...]) -> None:
    """Bags recorded before counters were added keep working (those read 0)."""
    defs = message_definitions()
    name = 'tmaml_msgs/msg/EpisodeEvent'
    old_text = ''.join(line for line in defs.texts[name].splitlines(keepends=True)
                       if not line.startswith(tuple(f'uint32 {f}' for f in added)))
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg(old_text, name))
    event = _default(store, name)
    event.episode_id, event.seed, event.outcome, event.steps = 4, 77, Outcome.PASSED, 12
    event.rejected_commands, event.min_ttc = 2, math.inf
    _rosbags_bag(tmp_path / 'old', '/episode_event', name, store, [event])
    got = read_bag(tmp_path / 'old')
    (res,) = got.events()
    assert (res.episode_id, res.seed, res.outcome, res.steps, res.rejected_commands) == \
        (4, 77, Outcome.PASSED, 12, 2)
    assert all(getattr(res, f) == 0 for f in added)
    assert any('earlier tmaml_msgs/msg/EpisodeEvent without' in w.message and
               'those read 0' in w.message for w in got.warnings), got.warnings
    info = bag_info(tmp_path / 'old')
    assert [(e.episode_id, e.outcome, e.steps) for e in info.episodes] == [(4, 'passed', 12)]
    # Any other difference is still refused.
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg(old_text + 'float64 jerk\n', name))
    _rosbags_bag(tmp_path / 'other', '/episode_event', name, store, [_default(store, name)])
    with pytest.raises(BagError, match='different definition'):
        read_bag(tmp_path / 'other')

"""Checked, streaming reading of MCAP files record by record: what a damaged file still holds.

A writer killed without closing leaves an MCAP file without summary (and a bag without
metadata.yaml); a disk or a copy can damage bytes anywhere. :func:`scan_file` reads a file
record by record from the open file (never the whole file at once; memory is bounded by the
largest record, at most :data:`MAX_RECORD` bytes) and checks every record before using it:

* the framing: a known opcode and a length that fits in the file; the first record that is
  not valid (a zero or unknown opcode, a length beyond the end of the file, as a cut, a
  zeroed tail or a sparse file give) ends the read at once, so a 64 GiB zero tail costs
  nothing;
* every chunk: its fields fit its record, its compression is known, the decompressed size
  and the stored CRC of the uncompressed data (``uncompressed_crc``; 0 means the writer did
  not compute one) match, its records are exactly its schemas, channels and messages, each
  message's log time lies inside the chunk's time range and its channel is defined. A chunk
  that fails is dropped as a whole (its schemas and channels are not trusted either) and
  reported with the number of its messages (or its size, when it does not even parse);
* the summary (:func:`read_summary`): its CRC, and that it parses.

:func:`intersection_sim.bags.read_bag` reads an intact file with rosbags (which checks chunk
CRCs too) and uses this scan for files without a valid summary, and for complete files
rosbags refuses; :func:`intersection_sim.bags.repair_bag` writes what was recovered into a new,
complete bag.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

MCAP_MAGIC = b'\x89MCAP0\r\n'
MAX_RECORD = 512 * 2**20      # bytes: a longer record (or decompressed chunk) counts as damage
MAX_CHUNK_WARNINGS = 10       # dropped chunks named one by one per file; the rest summed up

# MCAP opcodes (https://mcap.dev/spec).
HEADER, FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK, MESSAGE_INDEX = 0x01, 0x02, 0x03, 0x04, 0x05, \
    0x06, 0x07
CHUNK_INDEX, STATISTICS, DATA_END = 0x08, 0x0B, 0x0F
_OPCODE_NAMES = {0x01: 'header', 0x02: 'footer', 0x03: 'schema', 0x04: 'channel',
                 0x05: 'message', 0x06: 'chunk', 0x07: 'message index', 0x08: 'chunk index',
                 0x09: 'attachment', 0x0A: 'attachment index', 0x0B: 'statistics',
                 0x0C: 'metadata', 0x0D: 'metadata index', 0x0E: 'summary offset',
                 0x0F: 'data end'}
_FOOTER_SIZE = 9 + 20            # opcode, length, summary start, summary offset start, crc


class DamagedError(ValueError):
    """A record (or the bytes of a chunk) that fails a check; the text says which."""


@dataclass
class RawConnection:
    """A channel as stored: topic, type, schema text and type hash."""

    topic: str
    msgtype: str
    msgdef: str            # ros2msg schema text ('' when the bag has none)
    digest: str            # RIHS01 hash ('' when unknown)


@dataclass
class RawBag:
    """Undecoded channels and messages of one or more MCAP files.

    ``complete`` is False when something was lost (a truncation, a dropped chunk);
    ``problems`` says, per file, where the read stopped before the end of the data, and
    ``dropped`` what was dropped as damaged.
    """

    conns: dict[int, RawConnection]
    messages: list[tuple[int, int, bytes]]     # connection id, log time, data
    complete: bool = True
    problems: list[str] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)

    def extend(self, other: RawBag) -> None:
        """Append ``other``'s connections (renumbered) and messages."""
        base = max(self.conns, default=0)
        self.conns.update({base + i: c for i, c in other.conns.items()})
        self.messages += [(base + i, t, d) for i, t, d in other.messages]
        self.complete = self.complete and other.complete
        self.problems += other.problems
        self.dropped += other.dropped


# -- bounded parsing ---------------------------------------------------------------------------
class _Cursor:
    """Reads little-endian fields from a buffer; never past its end (DamagedError instead)."""

    def __init__(self, buf: bytes, what: str) -> None:
        self.buf, self.pos, self.what = buf, 0, what

    @property
    def left(self) -> int:
        return len(self.buf) - self.pos

    def take(self, n: int) -> bytes:
        if n > self.left:
            raise DamagedError(f'{self.what}: a field of {n} bytes where {self.left} are left')
        out = self.buf[self.pos:self.pos + n]
        self.pos += n
        return out

    def num(self, fmt: str) -> int:
        size = struct.calcsize(fmt)
        (value,) = struct.unpack_from(fmt, self.take(size))
        return int(value)

    def string(self) -> str:
        try:
            return self.take(self.num('<I')).decode('utf-8')
        except UnicodeDecodeError as exc:
            raise DamagedError(f'{self.what}: a string that is not UTF-8') from exc

    def mapping(self) -> dict[str, str]:
        inner = _Cursor(self.take(self.num('<I')), self.what)
        out = {}
        while inner.left:
            key = inner.string()
            out[key] = inner.string()
        return out


@dataclass(frozen=True)
class _Schema:
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class _Channel:
    schema_id: int
    topic: str
    encoding: str
    metadata: dict[str, str]


def _parse_schema(body: bytes) -> tuple[int, _Schema]:
    c = _Cursor(body, 'schema record')
    sid = c.num('<H')
    name, encoding = c.string(), c.string()
    return sid, _Schema(name, encoding, c.take(c.num('<I')))


def _parse_channel(body: bytes) -> tuple[int, _Channel]:
    c = _Cursor(body, 'channel record')
    cid, sid = c.num('<H'), c.num('<H')
    topic, encoding = c.string(), c.string()
    return cid, _Channel(sid, topic, encoding, c.mapping())


def _parse_message(body: bytes) -> tuple[int, int, bytes]:
    """Return (channel id, log time, data) of a message record."""
    if len(body) < 22:
        raise DamagedError(f'message record of {len(body)} bytes (at least 22)')
    cid, _seq, log_time, _pub = struct.unpack_from('<HIQQ', body)
    return cid, log_time, body[22:]


def _records(buf: bytes, what: str, allowed: Callable[[int], bool]) -> list[tuple[int, bytes]]:
    """Split a buffer into (opcode, body) records; it must end exactly at a record's end."""
    out, pos = [], 0
    while pos < len(buf):
        if len(buf) - pos < 9:
            raise DamagedError(f'{what}: {len(buf) - pos} stray bytes at its end')
        op, length = struct.unpack_from('<BQ', buf, pos)
        if not allowed(op):
            raise DamagedError(f'{what}: a record of opcode 0x{op:02x} at byte {pos}')
        if length > len(buf) - pos - 9:
            raise DamagedError(f'{what}: a {_OPCODE_NAMES.get(op, "")} record of {length} '
                               f'bytes at byte {pos}, beyond its end')
        out.append((op, buf[pos + 9:pos + 9 + length]))
        pos += 9 + length
    return out


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == '':
        return data
    if compression == 'lz4':
        import lz4.frame
        dec = lz4.frame.LZ4FrameDecompressor()
        return bytes(dec.decompress(data, max_length=size + 1))
    if compression == 'zstd':
        try:
            from compression import zstd  # type: ignore[import-not-found] # Python >= 3.14
        except ImportError:
            from backports import zstd  # type: ignore[no-redef]
        return bytes(zstd.ZstdDecompressor().decompress(data, max_length=size + 1))
    raise DamagedError(f'unknown chunk compression {compression[:40]!r}')


@dataclass
class _Chunk:
    """A chunk record's header fields and its (still compressed) data."""

    start: int
    end: int
    size: int
    crc: int
    compression: str
    data: bytes


def _parse_chunk(body: bytes) -> _Chunk:
    c = _Cursor(body, 'chunk record')
    start, end, size, crc = c.num('<Q'), c.num('<Q'), c.num('<Q'), c.num('<I')
    compression = c.string()
    data = c.take(c.num('<Q'))
    return _Chunk(start, end, size, crc, compression, data)


def _chunk_records(chunk: _Chunk) -> list[tuple[int, bytes]]:
    """Decompress and check a chunk; return its records (opcode, body).

    Raises:
        DamagedError: any check failed (the text says which).
    """
    if chunk.size > MAX_RECORD:
        raise DamagedError(f'its uncompressed size {chunk.size} is implausible')
    try:
        data = _decompress(chunk.compression, chunk.data, chunk.size)
    except DamagedError:
        raise
    except ImportError as exc:
        raise DamagedError(f'a {chunk.compression} chunk, and no {chunk.compression} '
                           f'decompressor is installed') from exc
    except Exception as exc:       # a decompressor's own error: damaged compressed bytes
        raise DamagedError(f'{chunk.compression} data that does not decompress '
                           f'({type(exc).__name__})') from exc
    if len(data) != chunk.size:
        raise DamagedError(f'{len(data)} bytes uncompressed where its header says '
                           f'{chunk.size}')
    if chunk.crc:
        crc = zlib.crc32(data)
        if crc != chunk.crc:
            raise DamagedError(f'CRC mismatch: stored 0x{chunk.crc:08x}, computed 0x{crc:08x}')
    return _records(data, 'chunk', lambda op: op in (SCHEMA, CHANNEL, MESSAGE))


def _count_messages(chunk: _Chunk) -> int | None:
    """Messages in a chunk that failed its checks, when its records can still be split."""
    try:
        if chunk.size > MAX_RECORD:
            return None
        data = _decompress(chunk.compression, chunk.data, chunk.size)
        records = _records(data, 'chunk', lambda op: op in (SCHEMA, CHANNEL, MESSAGE))
        return sum(op == MESSAGE for op, _ in records)
    except Exception:     # nothing about a damaged chunk is trusted; unknown is the answer
        return None


# -- the summary -------------------------------------------------------------------------------
@dataclass(frozen=True)
class _ChunkIndex:
    offset: int                # of the chunk record (its opcode) in the file
    length: int                # of the chunk record, opcode and length prefix included
    index_length: int          # of the message index records after it


@dataclass
class Summary:
    """An MCAP file's summary (checked), or why the file has none that can be used.

    Attributes:
        ok: the file ends with a footer, magic and a summary whose CRC (when the writer
            computed one) matches and whose records parse: the writer closed it.
        problem: '' when ``ok`` or when the file simply has no footer (a killed writer);
            otherwise what is wrong with its summary.
        schemas, channels: the summary's copies of the file's schemas and channels.
        chunks: the chunk index (where each chunk is).
        data_end: the byte where the summary starts (the data section ends before it).
        crc: whether its CRC was there to check (a writer may leave it 0: then nothing in
            the summary is verified, and the reader compares ``message_count`` with what it
            read).
        message_count: the messages its statistics record counts (None: no statistics).
    """

    ok: bool = False
    problem: str = ''
    schemas: dict[int, _Schema] = field(default_factory=dict)
    channels: dict[int, _Channel] = field(default_factory=dict)
    chunks: list[_ChunkIndex] = field(default_factory=list)
    data_end: int = 0
    crc: bool = False
    message_count: int | None = None


def _parse_chunk_index(body: bytes) -> _ChunkIndex:
    c = _Cursor(body, 'chunk index record')
    c.num('<Q')
    c.num('<Q')
    offset, length = c.num('<Q'), c.num('<Q')
    c.take(c.num('<I'))
    return _ChunkIndex(offset, length, c.num('<Q'))


def read_summary(path: Path) -> Summary:
    """Check the end of an MCAP file: footer, magic, summary CRC and records."""
    try:
        with path.open('rb') as f:
            size = os.fstat(f.fileno()).st_size
            tail = len(MCAP_MAGIC) + _FOOTER_SIZE
            if size < 2 * len(MCAP_MAGIC) + _FOOTER_SIZE:
                return Summary()
            f.seek(size - tail)
            end = f.read(tail)
            if end[-len(MCAP_MAGIC):] != MCAP_MAGIC or end[:9] != struct.pack('<BQ', FOOTER, 20):
                return Summary()
            start, _offsets, crc = struct.unpack_from('<QQI', end, 9)
            footer_at = size - tail
            if start == 0:
                return Summary(problem='it has no summary section')
            if not len(MCAP_MAGIC) <= start <= footer_at or footer_at - start > MAX_RECORD:
                return Summary(problem=f'its footer points to a summary at byte {start}, '
                                       f'outside the file')
            f.seek(start)
            section = f.read(footer_at - start)
    except OSError as exc:
        return Summary(problem=f'it cannot be read ({exc.strerror or exc})')
    if crc:
        got = zlib.crc32(end[:25], zlib.crc32(section))
        if got != crc:
            return Summary(problem=f'its summary is damaged (CRC mismatch: stored '
                                   f'0x{crc:08x}, computed 0x{got:08x})')
    out = Summary(ok=True, data_end=start, crc=bool(crc))
    try:
        for op, body in _records(section, 'summary', lambda op: op in _OPCODE_NAMES):
            if op == SCHEMA:
                sid, schema = _parse_schema(body)
                out.schemas[sid] = schema
            elif op == CHANNEL:
                cid, channel = _parse_channel(body)
                out.channels[cid] = channel
            elif op == CHUNK_INDEX:
                index = _parse_chunk_index(body)
                if not (len(MCAP_MAGIC) <= index.offset and index.length >= 9
                        and index.offset + index.length + index.index_length <= start):
                    raise DamagedError(f'a chunk index entry outside the data section '
                                       f'({index.offset}+{index.length})')
                out.chunks.append(index)
            elif op == STATISTICS:
                out.message_count = _Cursor(body, 'statistics record').num('<Q')
    except DamagedError as exc:
        return Summary(problem=f'its summary does not parse ({exc})')
    return out


# -- the scan ----------------------------------------------------------------------------------
@dataclass
class FileScan:
    """What :func:`scan_file` read from one MCAP file, and what it could not.

    Attributes:
        raw: the channels and messages read.
        chunks: chunks read (all checks passed).
        dropped: one text per dropped chunk or record (what failed, how many messages lost).
        lost: messages known to be lost (in dropped chunks, or of channels defined only in a
            dropped chunk).
        lost_unknown: dropped chunks whose messages could not be counted.
        stop: why the read ended before the end of the data section ('' when it did not).
        read_to: bytes read and checked from the start of the file.
        size: the file's size.
        data_end: whether the data section was read to its end.
    """

    raw: RawBag
    chunks: int = 0
    dropped: list[str] = field(default_factory=list)
    lost: int = 0
    lost_unknown: int = 0
    stop: str = ''
    read_to: int = 0
    size: int = 0
    data_end: bool = False

    @property
    def damaged(self) -> bool:
        """Whether a chunk or record was dropped (not merely the end cut off)."""
        return bool(self.dropped)


class _Scanner:
    """The state of one file's scan: schemas, channels and what was read or dropped."""

    def __init__(self, seed: Summary | None) -> None:
        self.scan = FileScan(raw=RawBag(conns={}, messages=[], complete=False))
        self.schemas: dict[int, _Schema] = dict(seed.schemas) if seed else {}
        self.channels: dict[int, _Channel] = {}
        self.ids: dict[int, int] = {}             # channel id in this file -> connection id
        self.orphans = 0                           # messages of a channel not defined
        for cid, channel in (seed.channels if seed else {}).items():
            self.define(cid, channel)

    def define(self, cid: int, channel: _Channel) -> None:
        """Define a channel, unless its schema is unknown (defined in a dropped chunk).

        The messages of a channel left undefined are counted as lost, not read as a foreign
        topic.
        """
        self.channels.setdefault(cid, channel)
        if cid in self.ids or not (channel.schema_id == 0 or channel.schema_id in self.schemas):
            return
        self.ids[cid] = len(self.scan.raw.conns) + 1
        s = self.schemas.get(channel.schema_id)
        try:
            text = s.data.decode() if s else ''
        except UnicodeDecodeError:
            text = '\ufffd'    # a definition that is not text: the reader's check refuses it
        self.scan.raw.conns[self.ids[cid]] = RawConnection(
            channel.topic, s.name if s else '', text, channel.metadata.get('topic_type_hash', ''))

    def message(self, cid: int, t: int, data: bytes) -> None:
        if cid in self.ids:
            self.scan.raw.messages.append((self.ids[cid], t, data))
        else:
            self.orphans += 1

    def chunk(self, body: bytes) -> tuple[str, int | None]:
        """Check and read one chunk record's body (all of it checked before any is used).

        Returns:
            ('', None) when it was read; else why it was dropped, and its message count when
            its records can still be split (None: unknown).
        """
        chunk: _Chunk | None = None
        try:
            chunk = _parse_chunk(body)
            new_schemas: dict[int, _Schema] = {}
            new_channels: dict[int, _Channel] = {}
            msgs: list[tuple[int, int, bytes]] = []
            for op, rec in _chunk_records(chunk):
                if op == SCHEMA:
                    sid, schema = _parse_schema(rec)
                    new_schemas.setdefault(sid, schema)
                elif op == CHANNEL:
                    cid, channel = _parse_channel(rec)
                    new_channels.setdefault(cid, channel)
                else:
                    cid, t, data = _parse_message(rec)
                    if (chunk.start or chunk.end) and not chunk.start <= t <= chunk.end:
                        raise DamagedError(f"a message logged at {t} ns, outside the chunk's "
                                           f'time range {chunk.start}-{chunk.end}')
                    msgs.append((cid, t, data))
        except DamagedError as exc:
            return str(exc), (_count_messages(chunk) if chunk is not None else None)
        for sid, schema in new_schemas.items():
            self.schemas.setdefault(sid, schema)
        for cid, channel in new_channels.items():
            self.define(cid, channel)
        for m in msgs:
            self.message(*m)
        self.scan.chunks += 1
        return '', None

    def drop_chunk(self, start: int, end: int, why: str, count: int | None,
                   index_count: int | None) -> None:
        """Note a dropped chunk with the messages lost (its own count, else its index's)."""
        by = ''
        if count is None and index_count is not None:
            count, by = index_count, ' (by its message index)'
        if count is None:
            self.scan.lost_unknown += 1
            what = (f'its messages are lost (how many is unknown: the {end - start}-byte chunk '
                    f'does not parse)')
        else:
            self.scan.lost += count
            what = f'{count} messages lost{by}'
        self.scan.dropped.append(f'damaged chunk at bytes {start}-{end} dropped ({why}): {what}')

    def record(self, op: int, body: bytes, start: int) -> None:
        """Read a record outside chunks (schemas, channels, messages; others are skipped)."""
        try:
            if op == SCHEMA:
                sid, schema = _parse_schema(body)
                self.schemas.setdefault(sid, schema)
            elif op == CHANNEL:
                self.define(*_parse_channel(body))
            elif op == MESSAGE:
                self.message(*_parse_message(body))
        except DamagedError as exc:
            self.scan.dropped.append(f'a damaged {_OPCODE_NAMES[op]} record at byte {start} '
                                     f'was skipped ({exc})')

    def finish(self) -> FileScan:
        if self.orphans:
            self.scan.lost += self.orphans
            self.scan.dropped.append(f'{self.orphans} messages dropped: their channel was '
                                     f'defined only in a damaged chunk')
        return self.scan


def _index_count(body: bytes) -> int:
    """Messages a message index record lists."""
    c = _Cursor(body, 'message index')
    c.num('<H')
    return c.num('<I') // 16


def _read_header(f: BinaryIO, pos: int, size: int) -> tuple[int, int, str]:
    """Read and check the opcode and length of the record at ``pos``.

    Returns:
        opcode, length and '' when valid, else why not (a cut, zeros, an unknown opcode).
    """
    if pos == size:
        return 0, 0, f'it ends at byte {pos}, between two records'
    header = f.read(9)
    if len(header) < 9:
        return 0, 0, f'it ends at byte {size}, inside a record header'
    op, length = struct.unpack('<BQ', header)
    name = _OPCODE_NAMES.get(op)
    if name is None:
        zeros = ' (zeros from there on?)' if not any(header) else ''
        return op, length, f'byte {pos} does not start a record (opcode 0x{op:02x}){zeros}'
    if length > size - pos - 9:
        return op, length, (f'a {name} record of {length} bytes starts at byte {pos}, '
                            f'{size - pos - 9} bytes before the end of the file (a cut, or a '
                            f'damaged length)')
    if length > MAX_RECORD:
        return op, length, f'a {name} record of {length} bytes at byte {pos}: implausibly long'
    return op, length, ''


def scan_file(path: Path, seed: Summary | None = None) -> FileScan:
    """Read every record of an MCAP file that passes its checks (see the module docstring).

    Args:
        path: the MCAP file.
        seed: the file's summary when it is valid: its schemas and channels stand in for those
            of a dropped chunk, and its chunk index says where every chunk is, so that a
            damaged chunk (even a damaged record length) costs only that chunk.
    """
    s = _Scanner(seed)
    scan = s.scan
    with path.open('rb') as f:
        size = scan.size = os.fstat(f.fileno()).st_size
        head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            zeros = ' (zeros: a zeroed or sparse file)' if head and not any(head) else ''
            scan.stop = (f'not an MCAP file: it does not start with the MCAP magic{zeros}'
                         if head else 'empty (0 bytes)')
            return s.finish()
        if seed is not None and seed.chunks:
            _scan_indexed(f, s, seed, size)
        else:
            _scan_sequential(f, s, size)
    return s.finish()


def _scan_indexed(f: BinaryIO, s: _Scanner, seed: Summary, size: int) -> None:
    """Read the chunks where the (checked) chunk index says they are."""
    for index in sorted(seed.chunks, key=lambda c: c.offset):
        f.seek(index.offset)
        op, length, why = _read_header(f, index.offset, size)
        end = index.offset + index.length
        if not why and (op != CHUNK or length != index.length - 9):
            why = (f'the chunk index points to byte {index.offset}, where a '
                   f'{_OPCODE_NAMES.get(op, "unknown")} record of {length} bytes starts')
        count = None
        if not why:
            why, count = s.chunk(f.read(length))
        if why:
            s.drop_chunk(index.offset, end, why, count,
                         None if count is not None else
                         _indexed_count(f, end, index.index_length))
    s.scan.read_to = seed.data_end
    s.scan.data_end = True


def _indexed_count(f: BinaryIO, at: int, length: int) -> int | None:
    """Messages the message index records at ``at`` list (None: none there, or damaged)."""
    if not 0 < length <= MAX_RECORD:
        return None
    f.seek(at)
    try:
        records = _records(f.read(length), 'message index', lambda op: op == MESSAGE_INDEX)
        return sum(_index_count(body) for _, body in records)
    except DamagedError:
        return None


def _scan_sequential(f: BinaryIO, s: _Scanner, size: int) -> None:
    """Read record after record from the start; stop at the first that is not valid."""
    scan = s.scan
    pos = len(MCAP_MAGIC)
    # A dropped chunk whose messages could not be counted: (start, end, why, index count).
    pending: tuple[int, int, str] | None = None
    counted: int | None = None
    while True:
        scan.read_to = pos
        op, length, problem = _read_header(f, pos, size)
        if problem:
            scan.stop = problem
            break
        body = f.read(length)
        if len(body) != length:
            scan.stop = f'a {_OPCODE_NAMES[op]} record at byte {pos} could not be read to its end'
            break
        start, pos = pos, pos + 9 + length
        if op == MESSAGE_INDEX and pending is not None:
            try:
                counted = (counted or 0) + _index_count(body)
            except DamagedError:
                pass
            continue
        if pending is not None:
            s.drop_chunk(*pending, None, counted)
            pending, counted = None, None
        if op in (DATA_END, FOOTER):
            scan.read_to = pos
            scan.data_end = True
            break
        if op == CHUNK:
            why, count = s.chunk(body)
            if why and count is None:
                pending = (start, pos, why)
            elif why:
                s.drop_chunk(start, pos, why, count, None)
        else:
            s.record(op, body, start)
    if pending is not None:
        s.drop_chunk(*pending, None, counted)

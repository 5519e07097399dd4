"""Salvage of truncated MCAP files: every complete record up to the cut.

A writer killed without closing leaves an MCAP file without summary (and a bag without
metadata.yaml). :func:`recover_files` reads every complete chunk of such files and says, as a
:class:`BagWarning`, how much was recovered and lost; :func:`intersection_sim.bags.repair_bag`
writes what was recovered into a new, complete bag.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from intersection_sim.bags.errors import BagWarning

MCAP_MAGIC = b'\x89MCAP0\r\n'


@dataclass
class RawConnection:
    """A channel as stored: topic, type, schema text and type hash."""

    topic: str
    msgtype: str
    msgdef: str            # ros2msg schema text ('' when the bag has none)
    digest: str            # RIHS01 hash ('' when unknown)


@dataclass
class RawBag:
    """Undecoded channels and messages of one or more MCAP files."""

    conns: dict[int, RawConnection]
    messages: list[tuple[int, int, bytes]]     # connection id, log time, data
    complete: bool = True


def mcap_complete(path: Path) -> bool:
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


def recover_files(files: list[Path], had_metadata: bool,
                  bag: Path) -> tuple[RawBag, BagWarning | None]:
    """Read every complete record of possibly truncated MCAP files.

    Args:
        files: the MCAP files of the bag.
        had_metadata: whether the bag has a metadata.yaml (said in the warning).
        bag: the bag directory or file, named in the warning.

    Returns:
        what was read, and the warning saying what was recovered and lost (None when
        nothing at all was read: the caller's empty-bag error says so).
    """
    raw = RawBag(conns={}, messages=[], complete=False)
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
                        raw.conns[cid] = RawConnection(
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
    if not (raw.messages or raw.conns):
        return raw, None
    missing = '' if had_metadata else ' and no metadata.yaml'
    return raw, BagWarning(
        bag, f'truncated bag (the writer was stopped before closing it: no MCAP '
        f'summary{missing}); recovered {len(raw.messages)} messages, the rest was lost. '
        f'{"; ".join(notes)}. To keep a clean copy, write the recovered messages to a new '
        f'bag with intersection_sim.bags.repair_bag (or use `mcap recover` / '
        f'`ros2 bag reindex`).')

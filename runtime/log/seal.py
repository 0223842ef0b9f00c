"""Sealing: a log whose writer stopped mid-file (a full disk, a write error) finished in place.

mcap's indexed readers (``make_reader``, Foxglove's and Lichtblick's ``McapIndexedReader``)
start from the footer at the end of the file, and its streaming ``NonSeekingReader`` raises at
a record cut in two: a file without its end opens in neither, whatever the chunks before the
cut hold. So when the recorder cannot write any more (``ENOSPC``, ``EIO``), it does not leave
the file as it is: :func:`seal` reads the file's own records back (without decompressing them:
the chunk headers and message indexes say where each chunk is, which times and how many
messages it holds), cuts it after its last complete chunk (and that chunk's message indexes,
when they are all there) and appends what ``Writer.finish`` would have written: the data end
(with the data section's CRC), the summary (schemas, channels, statistics, chunk and metadata
indexes, summary offsets, with its CRC), the footer and the closing magic. The space this
takes (a few kB plus about 200 bytes per chunk) comes from the bytes of the cut record and
from the recorder's reserve (``writer.SpaceReserve``), released just before.

A file that cannot be sealed (the disk refuses even that) stays as the writer left it:
``stlstm-log recover`` copies it into a new file elsewhere.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from mcap.data_stream import RecordBuilder
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk

from ..core.errors import StlstmError

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_LIMIT = 256 * 2**20


class SealError(StlstmError, OSError):
    """A log that cannot be finished in place (the message names the file)."""


@dataclass(frozen=True)
class SealResult:
    """What :func:`seal` did: the size the file was cut to and what its summary counts."""

    path: str
    cut_bytes: int  # the data section ends here (the last complete record)
    dropped_bytes: int  # bytes after it (a record cut in two), removed
    chunks: int
    messages: int
    already_finished: bool = False

    def format(self) -> str:
        if self.already_finished:
            return f"{self.path}: already finished"
        return (
            f"{self.path}: finished in place after its last complete chunk "
            f"({self.chunks} chunks, {self.messages} messages; {self.dropped_bytes} bytes "
            f"of a record cut in two removed)"
        )


@dataclass
class _Scan:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    chunk_indexes: list[ChunkIndex]
    metadata_indexes: list[MetadataIndex]
    counts: defaultdict[int, int]
    start_ns: int | None = None
    end_ns: int | None = None
    cut: int = 0
    finished: bool = False


def seal(path: str | Path, known: Iterable[Schema | Channel] = ()) -> SealResult:
    """Finish ``path`` in place (see the module doc). ``known``: the schemas and channels
    the writer registered (else they are read from the chunks that define them)."""
    path = Path(path)
    try:
        with open(path, "r+b") as f:
            size = os.fstat(f.fileno()).st_size
            if f.read(MAGIC_SIZE) != MCAP_MAGIC:
                raise SealError(f"{path}: not an MCAP log (no magic): cannot finish it")
            f.seek(0)
            scan = _scan(f, known)
            if scan.finished:
                return SealResult(
                    str(path),
                    size,
                    0,
                    len(scan.chunk_indexes),
                    sum(scan.counts.values()),
                    already_finished=True,
                )
            f.truncate(scan.cut)
            f.seek(0)
            crc = 0
            for block in iter(lambda: f.read(1 << 20), b""):
                crc = zlib.crc32(block, crc)
            f.seek(scan.cut)
            f.write(_ending(scan, crc))
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        if isinstance(exc, SealError):
            raise
        raise SealError(f"{path}: cannot finish it in place: {exc.strerror or exc}") from None
    return SealResult(
        str(path), scan.cut, size - scan.cut, len(scan.chunk_indexes), sum(scan.counts.values())
    )


def _scan(f: BinaryIO, known: Iterable[Schema | Channel]) -> _Scan:
    """Walk the top-level records; stop at the first one that is not whole."""
    scan = _Scan({}, {}, [], [], defaultdict(int))
    for definition in known:
        if isinstance(definition, Schema):
            scan.schemas[definition.id] = definition
        else:
            scan.channels[definition.id] = definition
    records = StreamReader(f, emit_chunks=True, record_size_limit=_RECORD_LIMIT).records
    tell = f.tell
    start = MAGIC_SIZE
    pending: ChunkIndex | None = None  # the last chunk, until its message indexes are read
    pending_counts: dict[int, int] = {}
    pending_cut = start
    while True:
        try:
            record = next(records)
        except StopIteration:
            break
        except (EndOfFile, EOFError, struct.error, McapError, ValueError):
            break
        end = tell()
        if isinstance(record, MessageIndex) and pending is not None:
            pending.message_index_offsets[record.channel_id] = start
            pending.message_index_length = end - pending_cut
            pending_counts[record.channel_id] = len(record.records)
            start = end
            continue
        if pending is not None:  # the chunk before this record is complete, indexes and all
            _commit(scan, pending, pending_counts)
            pending = None
        if isinstance(record, Chunk):
            pending = ChunkIndex(
                message_start_time=record.message_start_time,
                message_end_time=record.message_end_time,
                chunk_start_offset=start,
                chunk_length=end - start,
                message_index_offsets={},
                message_index_length=0,
                compression=record.compression,
                compressed_size=len(record.data),
                uncompressed_size=record.uncompressed_size,
            )
            pending_counts = {}
            pending_cut = end
            if not scan.channels or not scan.schemas:
                _definitions(scan, record)
        elif isinstance(record, Metadata):
            scan.metadata_indexes.append(
                MetadataIndex(offset=start, length=end - start, name=record.name)
            )
        elif isinstance(record, Schema):
            scan.schemas[record.id] = record
        elif isinstance(record, Channel):
            scan.channels[record.id] = record
        elif isinstance(record, DataEnd):
            scan.finished = True
            return scan
        elif not isinstance(record, Header):
            pass  # attachments and other records stay in the data section, unindexed
        start = end
        scan.cut = end
    if pending is not None:  # the last chunk: its message indexes may be incomplete
        record_counts = _chunk_counts(f, pending)
        if record_counts == pending_counts:
            _commit(scan, pending, pending_counts)
            scan.cut = pending_cut + pending.message_index_length
        elif record_counts is not None:
            pending.message_index_offsets, pending.message_index_length = {}, 0
            _commit(scan, pending, record_counts)
            scan.cut = pending_cut
    scan.cut = max(scan.cut, MAGIC_SIZE)
    return scan


def _commit(scan: _Scan, index: ChunkIndex, counts: dict[int, int]) -> None:
    scan.chunk_indexes.append(index)
    for channel_id, n in counts.items():
        scan.counts[channel_id] += n
    if counts:
        scan.start_ns = (
            index.message_start_time
            if scan.start_ns is None
            else min(scan.start_ns, index.message_start_time)
        )
        scan.end_ns = max(scan.end_ns or 0, index.message_end_time)


def _chunk_counts(f: BinaryIO, index: ChunkIndex) -> dict[int, int] | None:
    """Messages per channel inside the chunk at ``index`` (decompressed); None if damaged."""
    f.seek(index.chunk_start_offset)
    try:
        chunk = next(
            StreamReader(
                f,
                skip_magic=True,
                emit_chunks=True,
                record_size_limit=_RECORD_LIMIT,
            ).records
        )
        assert isinstance(chunk, Chunk)
        counts: dict[int, int] = defaultdict(int)
        for record in breakup_chunk(chunk, validate_crc=True):
            if isinstance(record, Message):
                counts[record.channel_id] += 1
        return dict(counts)
    except Exception:
        return None


def _definitions(scan: _Scan, chunk: Chunk) -> None:
    """Schemas and channels defined inside a chunk (when the writer did not pass them)."""
    try:
        for record in breakup_chunk(chunk):
            if isinstance(record, Schema):
                scan.schemas.setdefault(record.id, record)
            elif isinstance(record, Channel):
                scan.channels.setdefault(record.id, record)
    except Exception:
        return


def _ending(scan: _Scan, data_crc: int) -> bytes:
    """Data end, summary, footer and magic, as mcap's ``Writer.finish`` writes them."""
    head = RecordBuilder()
    DataEnd(data_crc).write(head)
    data_end = head.end()
    summary_start = scan.cut + len(data_end)
    out = RecordBuilder()
    offsets: list[SummaryOffset] = []

    def group(opcode: Opcode, records: Iterable[object]) -> None:
        begin = out.count
        for record in records:
            record.write(out)  # type: ignore[attr-defined]
        if out.count > begin:
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + begin,
                    group_length=out.count - begin,
                )
            )

    stats = Statistics(
        message_count=sum(scan.counts.values()),
        schema_count=len(scan.schemas),
        channel_count=len(scan.channels),
        attachment_count=0,
        metadata_count=len(scan.metadata_indexes),
        chunk_count=len(scan.chunk_indexes),
        message_start_time=scan.start_ns or 0,
        message_end_time=scan.end_ns or 0,
        channel_message_counts=dict(scan.counts),
    )
    group(Opcode.SCHEMA, [scan.schemas[k] for k in sorted(scan.schemas)])
    group(Opcode.CHANNEL, [scan.channels[k] for k in sorted(scan.channels)])
    group(Opcode.STATISTICS, [stats])
    group(Opcode.CHUNK_INDEX, scan.chunk_indexes)
    group(Opcode.METADATA_INDEX, scan.metadata_indexes)
    offset_start = summary_start + out.count
    for offset in offsets:
        offset.write(out)
    summary = out.end()
    crc = zlib.crc32(summary)
    crc = zlib.crc32(
        struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, offset_start), crc
    )
    tail = RecordBuilder()
    Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc).write(
        tail
    )
    return data_end + summary + tail.end() + MCAP_MAGIC

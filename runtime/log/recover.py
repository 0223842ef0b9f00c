"""Recovery: a run log that a killed process (or a full disk) left without its end, rewritten
into a valid, indexed MCAP file.

A recorder killed mid-run leaves the header, the schemas, the channels, the metadata and every
chunk it had finished, then a partial chunk and no summary, footer or closing magic. Streaming
readers read such a file up to its last complete record; the indexed readers that viewers use
(mcap's ``make_reader``, ``@mcap/core``'s ``McapIndexedReader`` in Foxglove and Lichtblick)
look for the footer first and refuse it. :func:`recover` streams the file with the runtime's
one reader (``log_reader.LogReader.records``), copies every complete record -- the header's
profile, schemas, channels, metadata, attachments and messages, with their log and publish
times and sequence numbers -- into a new file with mcap's ``Writer`` (chunked, compressed,
indexed: summary, statistics, chunk and message indexes, CRCs), and says what it kept: how many
messages, over how many seconds of log time, and how many bytes at the end were lost.

A finished log recovers to an equivalent copy. Damage inside a file (a chunk whose CRC or
compression is wrong, a length field that points nowhere) does not end the recovery: the copy
resynchronises at the next valid chunk -- the next byte offset that holds a chunk opcode whose
lengths agree with each other and with the file, a known compression, and data that decompresses
to its stated size with its stated CRC -- and goes on from there. Each span it had to skip is
in the result (:class:`Skip`: bytes, chunks, the log-time gap), with the messages lost when the
source's own summary (its statistics and chunk index) survived to say how many there were.
"""

from __future__ import annotations

import mmap
import struct
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import lz4.frame  # type: ignore[import-untyped]
import zstandard
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from ..core.contract import package_version
from ..core.errors import StlstmError
from .reader import RECORD_SIZE_LIMIT, LogReader, LogReadError
from .writer import open_new_output

RECOVERED_BY = "stlstm-log recover"


class RecoverError(StlstmError, OSError):
    """A log that cannot be recovered (not MCAP, unreadable) or an output that cannot be written."""


CHUNK_OPCODE = 0x06
_CHUNK_FIXED_BYTES = 8 + 8 + 8 + 4 + 4  # start and end time, uncompressed size, CRC, len(comp)
_COMPRESSIONS = (b"", b"zstd", b"lz4")


@dataclass(frozen=True)
class Skip:
    """A span of the source that :func:`recover` could not read and stepped over."""

    start_byte: int  # where the unreadable record began
    end_byte: int  # the next valid chunk (or the end of the file)
    reason: str  # the reader's one line
    chunks: int | None = None  # chunks that began inside it (from the source's chunk index)
    after_log_time_ns: int | None = None  # the last message kept before it
    before_log_time_ns: int | None = None  # the first message kept after it

    @property
    def bytes(self) -> int:
        return self.end_byte - self.start_byte

    def format(self) -> str:
        chunks = f"{self.chunks} chunks" if self.chunks is not None else "at least one chunk"
        if self.after_log_time_ns is not None and self.before_log_time_ns is not None:
            gap = (
                f", a gap of {(self.before_log_time_ns - self.after_log_time_ns) / 1e9:.2f} s "
                f"of log time"
            )
        else:
            gap = ""
        return f"bytes {self.start_byte}..{self.end_byte} ({self.bytes} bytes, {chunks}{gap})"


@dataclass
class RecoverResult:
    """What :func:`recover` kept, and what it skipped."""

    source: str
    output: str
    messages: int = 0
    per_topic: Counter[str] = field(default_factory=Counter)
    first_log_time_ns: int | None = None
    last_log_time_ns: int | None = None
    metadata: int = 0
    attachments: int = 0
    truncated: bool = False  # the source ended early (no summary / footer)
    damage: str | None = None  # why the copy stopped before the end, if it did
    source_bytes: int = 0
    good_bytes: int = 0  # how far the source was read (its last complete record's end)
    skips: list[Skip] = field(default_factory=list)  # spans stepped over (damage)
    source_messages: int | None = None  # the source's own statistics, if its summary survived

    @property
    def lost_messages(self) -> int | None:
        """Messages the source's statistics count that were not kept (None: unknown)."""
        if self.source_messages is None:
            return None
        return max(self.source_messages - self.messages, 0)

    @property
    def complete(self) -> bool:
        """Nothing intact was lost: no damage skipped (a record cut by the file's end is not
        intact, so a killed run's log recovers complete)."""
        return self.damage is None and not self.skips

    @property
    def seconds(self) -> float:
        if self.first_log_time_ns is None or self.last_log_time_ns is None:
            return 0.0
        return (self.last_log_time_ns - self.first_log_time_ns) / 1e9

    def format(self) -> str:
        lost = self.source_bytes - self.good_bytes
        if self.skips:
            skipped = sum(s.bytes for s in self.skips)
            lost_msgs = (
                f"{self.lost_messages} of the source's {self.source_messages} messages lost"
                if self.lost_messages is not None
                else "the messages in them lost (the source has no summary to count)"
            )
            state = (
                f"DAMAGE skipped: {len(self.skips)} spans, {skipped} bytes "
                f"({'; '.join(s.format() for s in self.skips)}), {lost_msgs}; "
                f"the first: {self.skips[0].reason}"
            )
        elif self.damage is not None:
            state = f"the copy stopped at damage: {self.damage}"
        elif not self.truncated:
            state = "the log was complete"
        elif lost:
            state = (
                f"the log was cut short: {lost} bytes at its end (a record cut in two) "
                f"could not be kept"
            )
        else:
            state = (
                "the log had no end (summary, indexes, footer): what its recorder still "
                "held in memory, at most one chunk or flush period, was lost with it"
            )
        return (
            f"{self.output}: kept {self.messages} messages over {self.seconds:.1f} s "
            f"({len(self.per_topic)} topics, {self.metadata} metadata records); {state}"
        )


def recover(
    source: str | Path,
    output: str | Path,
    compression: CompressionType = CompressionType.ZSTD,
    chunk_size_bytes: int = 1024 * 1024,
) -> RecoverResult:
    """Copy every complete record of ``source`` into a new indexed MCAP file ``output``.

    ``output`` must not exist (a log is never overwritten). Raises RecoverError when
    ``source`` is not MCAP at all or ``output`` cannot be created.
    """
    source, output = Path(source), Path(output)
    if source.resolve() == output.resolve():
        raise RecoverError(f"{output}: the recovered log must be a new file, not the source")
    result = RecoverResult(str(source), str(output))
    try:
        result.source_bytes = source.stat().st_size
    except OSError as exc:
        raise RecoverError(f"{source}: cannot read: {exc.strerror}") from None
    stream = open_new_output(output, RecoverError)
    try:
        with stream, LogReader(source) as reader:
            copier = _Copier(
                reader,
                Writer(
                    stream,
                    chunk_size=chunk_size_bytes,
                    compression=compression,
                    enable_data_crcs=True,
                ),
                result,
            )
            _copy_resynchronising(source, reader, copier, result)
            copier.finish()
            # a file still being written has grown meanwhile: its size as far as it was read
            result.source_bytes = max(result.source_bytes, result.good_bytes)
    except LogReadError as exc:  # opening the source
        output.unlink(missing_ok=True)
        raise RecoverError(str(exc)) from None
    except OSError as exc:
        output.unlink(missing_ok=True)
        raise RecoverError(f"{output}: write failed: {exc.strerror or exc}") from None
    if (
        (result.damage is not None or result.skips)
        and result.messages == 0
        and result.metadata == 0
    ):
        output.unlink(missing_ok=True)
        raise RecoverError(result.damage or result.skips[0].reason)
    return result


def _copy_resynchronising(
    source: Path, reader: LogReader, copier: _Copier, result: RecoverResult
) -> None:
    """Copy from the start; after damage (or a record that runs past the end of the file
    while valid chunks follow it), go on at the next valid chunk, noting the span skipped."""
    summary = _SourceSummary.read(source)
    result.source_messages = summary.messages
    copier.summary_channels = summary
    start = 0
    with open(source, "rb") as f, _map(f) as data:
        while True:
            reason = None
            try:
                copier.copy(start)
            except LogReadError as exc:
                reason = str(exc)
            result.truncated = reader.truncated
            result.good_bytes = max(result.good_bytes, reader.good_bytes)
            if reason is None and not reader.truncated:
                return  # the end of the file, footer and all
            if reason is None:
                reason = (
                    f"{source}: a record at byte {reader.good_bytes} runs past the end of the file"
                )
            damaged_at = reader.good_bytes
            found = find_next_chunk(data, damaged_at + 1, len(data)) if data is not None else None
            if found is None:
                if reader.truncated and not result.skips:
                    return  # a file cut short at its end: nothing after the cut
                if not reader.truncated:
                    result.skips.append(
                        Skip(
                            damaged_at,
                            len(data) if data is not None else result.source_bytes,
                            reason,
                            summary.chunks_between(damaged_at, None),
                            result.last_log_time_ns,
                        )
                    )
                return
            result.truncated = False
            before = result.last_log_time_ns
            kept = result.messages
            result.skips.append(
                Skip(damaged_at, found, reason, summary.chunks_between(damaged_at, found), before)
            )
            start = found
            copier.after_skip = (len(result.skips) - 1, kept)


def find_next_chunk(data: bytes | mmap.mmap, start: int, end: int) -> int | None:
    """The first offset in ``data[start:end]`` where a whole, valid chunk record begins."""
    at = start
    while True:
        at = data.find(bytes([CHUNK_OPCODE]), at, end)
        if at < 0:
            return None
        if valid_chunk_at(data, at, end):
            return at
        at += 1


def valid_chunk_at(data: bytes | mmap.mmap, at: int, end: int) -> bool:
    """A chunk record at ``at``: opcode, record length, compression name, records length,
    decompressed size and CRC all consistent and inside ``end``."""
    head = at + 1 + 8
    if data[at] != CHUNK_OPCODE or head + _CHUNK_FIXED_BYTES > end:
        return False
    (length,) = struct.unpack_from("<Q", data, at + 1)
    if length < _CHUNK_FIXED_BYTES + 8 or head + length > end or length > RECORD_SIZE_LIMIT:
        return False
    t0, t1, size, crc, name_len = struct.unpack_from("<QQQII", data, head)
    if t0 > t1 or name_len > 8 or size > RECORD_SIZE_LIMIT:
        return False
    name_at = head + _CHUNK_FIXED_BYTES
    compression = bytes(data[name_at : name_at + name_len])
    if compression not in _COMPRESSIONS:
        return False
    (records_len,) = struct.unpack_from("<Q", data, name_at + name_len)
    if _CHUNK_FIXED_BYTES + name_len + 8 + records_len != length:
        return False
    body_at = name_at + name_len + 8
    body = bytes(data[body_at : body_at + records_len])
    try:
        if compression == b"zstd":
            plain = zstandard.ZstdDecompressor().decompress(body, max_output_size=size)
        elif compression == b"lz4":
            plain = lz4.frame.decompress(body)
        else:
            plain = body
    except Exception:
        return False
    return len(plain) == size and (crc == 0 or zlib.crc32(plain) == crc)


class _map:
    """``mmap`` of a file, or None for an empty one (mmap refuses size 0)."""

    def __init__(self, f: BinaryIO) -> None:
        self.f = f
        self.m: mmap.mmap | None = None

    def __enter__(self) -> mmap.mmap | None:
        try:
            self.m = mmap.mmap(self.f.fileno(), 0, access=mmap.ACCESS_READ)
        except (ValueError, OSError):
            self.m = None
        return self.m

    def __exit__(self, *exc: object) -> None:
        if self.m is not None:
            self.m.close()


@dataclass
class _SourceSummary:
    """What the source's own summary says, when its end survived: message count, chunk
    offsets, and its schemas and channels (for messages whose first chunk was damaged)."""

    messages: int | None = None
    chunk_offsets: list[int] = field(default_factory=list)
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    indexed: bool = False

    @classmethod
    def read(cls, path: Path) -> _SourceSummary:
        try:
            with open(path, "rb") as f:
                summary = make_reader(f).get_summary()
        except Exception:
            return cls()
        if summary is None:
            return cls()
        stats = summary.statistics
        return cls(
            stats.message_count if stats is not None else None,
            sorted(c.chunk_start_offset for c in summary.chunk_indexes),
            dict(summary.schemas),
            dict(summary.channels),
            True,
        )

    def chunks_between(self, start: int, end: int | None) -> int | None:
        if not self.indexed:
            return None
        return sum(start <= o and (end is None or o < end) for o in self.chunk_offsets)


class _Copier:
    """Copies records from a reader into a writer, renumbering schemas and channels."""

    def __init__(self, reader: LogReader, writer: Writer, result: RecoverResult) -> None:
        self.reader, self.writer, self.result = reader, writer, result
        self.started = False
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}
        self.topics: dict[int, str] = {}
        self.summary_channels: _SourceSummary | None = None
        self.after_skip: tuple[int, int] | None = None  # (skip index, messages kept before it)

    def start(self, profile: str = "", library: str = "") -> None:
        if not self.started:
            self.writer.start(
                profile=profile,
                library=f"{library} (recovered by {RECOVERED_BY} {package_version()})".strip(),
            )
            self.started = True

    def finish(self) -> None:
        self.start()
        self.writer.finish()

    def copy(self, start_bytes: int = 0) -> None:
        writer, result = self.writer, self.result
        for record in self.reader.records(start_bytes):
            if isinstance(record, Header):
                self.start(record.profile, record.library)
                continue
            self.start()
            if isinstance(record, Schema):
                if record.id not in self.schema_ids:
                    self.schema_ids[record.id] = writer.register_schema(
                        record.name, record.encoding, record.data
                    )
            elif isinstance(record, Channel):
                self._channel(record)
            elif isinstance(record, Message):
                self._message(record)
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
                result.metadata += 1
            elif isinstance(record, Attachment):
                writer.add_attachment(
                    record.create_time, record.log_time, record.name, record.media_type, record.data
                )
                result.attachments += 1
            # the summary side (indexes, statistics, footer) is rebuilt by the writer

    def _channel(self, record: Channel) -> None:
        if record.id not in self.channel_ids:
            self.channel_ids[record.id] = self.writer.register_channel(
                record.topic,
                record.message_encoding,
                self.schema_ids.get(record.schema_id, 0),
                dict(record.metadata),
            )
            self.topics[record.id] = record.topic

    def _from_summary(self, channel_id: int) -> bool:
        """A channel the damaged part defined, taken from the source's summary."""
        known = self.summary_channels
        if known is None or channel_id not in known.channels:
            return False
        channel = known.channels[channel_id]
        schema = known.schemas.get(channel.schema_id)
        if schema is not None and schema.id not in self.schema_ids:
            self.schema_ids[schema.id] = self.writer.register_schema(
                schema.name, schema.encoding, schema.data
            )
        self._channel(channel)
        return True

    def _message(self, record: Message) -> None:
        if record.channel_id not in self.channel_ids and not self._from_summary(record.channel_id):
            raise LogReadError(
                f"{self.reader.path}: a message on channel {record.channel_id}, "
                f"which the file never defines"
            )
        if self.after_skip is not None:  # the first message after a skipped span
            index, _ = self.after_skip
            skip = self.result.skips[index]
            self.result.skips[index] = Skip(
                skip.start_byte,
                skip.end_byte,
                skip.reason,
                skip.chunks,
                skip.after_log_time_ns,
                record.log_time,
            )
            self.after_skip = None
        self.writer.add_message(
            self.channel_ids[record.channel_id],
            log_time=record.log_time,
            data=record.data,
            publish_time=record.publish_time,
            sequence=record.sequence,
        )
        _count(self.result, self.topics[record.channel_id], record.log_time)


def _count(result: RecoverResult, topic: str, log_time_ns: int) -> None:
    result.messages += 1
    result.per_topic[topic] += 1
    if result.first_log_time_ns is None or log_time_ns < result.first_log_time_ns:
        result.first_log_time_ns = log_time_ns
    if result.last_log_time_ns is None or log_time_ns > result.last_log_time_ns:
        result.last_log_time_ns = log_time_ns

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

A finished log recovers to an equivalent copy; damage inside a file (a chunk whose CRC is wrong)
ends the recovery there, keeping what came before, and is said in the result.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from ..core.contract import package_version
from ..core.errors import StlstmError
from .reader import LogReader, LogReadError
from .writer import open_new_output

RECOVERED_BY = "stlstm-log recover"


class RecoverError(StlstmError, OSError):
    """A log that cannot be recovered (not MCAP, unreadable) or an output that cannot be written."""


@dataclass
class RecoverResult:
    """What :func:`recover` kept."""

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
    good_bytes: int = 0  # bytes of the source that were whole

    @property
    def seconds(self) -> float:
        if self.first_log_time_ns is None or self.last_log_time_ns is None:
            return 0.0
        return (self.last_log_time_ns - self.first_log_time_ns) / 1e9

    def format(self) -> str:
        lost = self.source_bytes - self.good_bytes
        if self.damage is not None:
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
                reader, Writer(stream, chunk_size=chunk_size_bytes, compression=compression), result
            )
            try:
                copier.copy()
            except LogReadError as exc:
                result.damage = str(exc)
            copier.finish()
            result.truncated = reader.truncated
            result.good_bytes = reader.good_bytes
            # a file still being written has grown meanwhile: its size as far as it was read
            result.source_bytes = max(result.source_bytes, result.good_bytes)
    except LogReadError as exc:  # opening the source
        output.unlink(missing_ok=True)
        raise RecoverError(str(exc)) from None
    except OSError as exc:
        output.unlink(missing_ok=True)
        raise RecoverError(f"{output}: write failed: {exc.strerror or exc}") from None
    if result.damage is not None and result.messages == 0 and result.metadata == 0:
        output.unlink(missing_ok=True)
        raise RecoverError(result.damage)
    return result


class _Copier:
    """Copies records from a reader into a writer, renumbering schemas and channels."""

    def __init__(self, reader: LogReader, writer: Writer, result: RecoverResult) -> None:
        self.reader, self.writer, self.result = reader, writer, result
        self.started = False
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}
        self.topics: dict[int, str] = {}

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

    def copy(self) -> None:
        writer, result = self.writer, self.result
        for record in self.reader.records():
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
                if record.id not in self.channel_ids:
                    self.channel_ids[record.id] = writer.register_channel(
                        record.topic,
                        record.message_encoding,
                        self.schema_ids.get(record.schema_id, 0),
                        dict(record.metadata),
                    )
                    self.topics[record.id] = record.topic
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

    def _message(self, record: Message) -> None:
        if record.channel_id not in self.channel_ids:
            raise LogReadError(
                f"{self.reader.path}: a message on channel {record.channel_id}, "
                f"which the file never defines"
            )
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

"""The one MCAP reader of stlstm: a run log streamed message by message, in bounded memory.

``stlstm-replay``, the HIL bench and the tests read run logs (``stlstm.runtime.log.writer``)
through :class:`LogReader`: it yields :class:`LogMessage` records in log order, decoded (JSON
topics to dicts, Foxglove topics to their protobuf messages), one chunk in memory at a time
(mcap's ``StreamReader``), so an hours-long log never has to fit in memory. Metadata records
come before the first message in our files (the recorder writes them first in every file):
``LogReader.metadata`` holds those read so far, :func:`read_metadata` reads just them.

JSON messages leave out a field that has no value (``log_schema``: the viewers' subset has no
``null``); the reader gives every field the topic's schema declares, None where it was left
out, so code reading a log sees the same keys in every message.

A file that ends early (a killed process, a full disk) is not an error: the reader stops at
the last complete record and sets ``truncated``. A file that is damaged inside (a chunk whose
CRC or compression is wrong, a record that does not parse) raises :class:`LogReadError` with
one line naming the file and how far it got. :func:`read_log` loads a whole log into lists
(:class:`LogContents`, for tests and short logs: the HIL bench's, the bench's).
"""

from __future__ import annotations

import functools
import json
import os
import struct
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Channel, Chunk, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from ..core.errors import StlstmError

MCAP_MAGIC = b"\x89MCAP0\r\n"

if TYPE_CHECKING:
    from typing_extensions import Self

RECORD_SIZE_LIMIT = 256 * 2**20  # a damaged length field must not make us read gigabytes


class LogReadError(StlstmError, ValueError):
    """An MCAP file that cannot be read back (the message names the file)."""


@dataclass(frozen=True)
class LogMessage:
    """One decoded message: its topic, its log time (ns, UNIX epoch) and its value."""

    topic: str
    log_time_ns: int
    value: Any


class LogReader:
    """Streams one MCAP file (a context manager; iterate it once).

    ``topics``: keep only these (None: all); ``skip_topics``: never decode these (replay skips
    the JPEGs). After iteration ``truncated`` says whether the file ended early and
    ``messages_read`` how many messages it yielded. :meth:`records` gives the raw records
    instead (``stlstm-log recover`` copies them).
    """

    def __init__(
        self,
        path: str | Path,
        topics: Collection[str] | None = None,
        skip_topics: Collection[str] = (),
    ) -> None:
        self.path = Path(path)
        self.topics = frozenset(topics) if topics is not None else None
        self.skip_topics = frozenset(skip_topics)
        self.metadata: dict[str, dict[str, str]] = {}
        self.truncated = False
        self.messages_read = 0
        self.good_bytes = 0
        self.records_seen = 0  # Message records parsed by records(), whatever their topic
        self._file: BinaryIO | None = None
        self._protobuf = DecoderFactory()
        self._decoders: dict[int, Any] = {}  # schema id -> decode(bytes), None: raw bytes

    def __enter__(self) -> Self:
        try:
            f = open(self.path, "rb")
        except OSError as exc:
            raise LogReadError(f"{self.path}: cannot read: {exc.strerror}") from None
        try:
            check_start(f, self.path)
        except LogReadError:
            f.close()
            raise
        except OSError as exc:  # e.g. a pipe: the reader seeks
            f.close()
            raise LogReadError(
                f"{self.path}: cannot read: {exc.strerror or exc} (an MCAP log "
                f"must be a regular file)"
            ) from None
        self._file = f
        return self

    def __exit__(self, *exc: object) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __iter__(self) -> Iterator[LogMessage]:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        for record in self.records():
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                message = self._message(record, channels, schemas)
                if message is not None:
                    self.messages_read += 1
                    yield message

    def records(self, start_bytes: int = 0) -> Iterator[McapRecord]:
        """Every record of the file as mcap parses it (header, schemas, channels, messages,
        metadata, attachments...; a chunk's records one by one), stopping at the end or at the
        last complete record (``truncated``); ``good_bytes``: how far the file is whole.
        Metadata records also land in ``metadata``. Raises LogReadError for damage inside.

        ``start_bytes``: read from this offset instead (the start of a record past the magic:
        ``stlstm-log recover`` goes on there after damage)."""
        if self._file is None:
            raise RuntimeError("LogReader: iterate inside its `with` block")
        self.truncated = False
        self._file.seek(start_bytes)
        self.good_bytes = start_bytes
        records = StreamReader(
            self._file,
            validate_crcs=True,
            skip_magic=start_bytes > 0,
            record_size_limit=RECORD_SIZE_LIMIT,
        ).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except EndOfFile:
                self.truncated = True
                return
            except InvalidMagic:
                raise LogReadError(
                    f"{self.path}: not a readable MCAP file (no MCAP magic)"
                ) from None
            except (struct.error, EOFError) as exc:
                if self._at_end():  # a record cut by the end of the file: mcap reads short
                    self.truncated = True
                    return
                raise LogReadError(self._damaged(exc)) from None
            except (McapError, DecodeError, ValueError, KeyError, MemoryError, RuntimeError) as exc:
                raise LogReadError(self._damaged(exc)) from None
            except Exception as exc:
                raise LogReadError(self._damaged(exc)) from None
            self.good_bytes = self._file.tell()
            if isinstance(record, Message):
                self.records_seen += 1
            elif isinstance(record, Metadata):
                self.metadata[record.name] = dict(record.metadata)
            yield record

    def _message(
        self, record: Message, channels: dict[int, Channel], schemas: dict[int, Schema]
    ) -> LogMessage | None:
        channel = channels.get(record.channel_id)
        if channel is None:
            raise LogReadError(
                f"{self.path}: message {self.messages_read} on channel "
                f"{record.channel_id}, which the file never defines"
            )
        topic = channel.topic
        if topic in self.skip_topics or (self.topics is not None and topic not in self.topics):
            return None
        try:
            value = self._decode(channel, schemas.get(channel.schema_id), record.data)
        except (ValueError, DecodeError, McapError, TypeError) as exc:
            raise LogReadError(
                f"{self.path}: message {self.messages_read} on {topic} does not decode: {exc}"
            ) from None
        return LogMessage(topic, record.log_time, value)

    def _at_end(self) -> bool:
        f = self._file
        return f is not None and not f.closed and f.tell() >= os.fstat(f.fileno()).st_size

    def _damaged(self, exc: BaseException) -> str:
        where = self._file.tell() if self._file is not None and not self._file.closed else "?"
        return (
            f"{self.path}: damaged MCAP data between bytes {self.good_bytes} and {where}, "
            f"after {self.records_seen} messages ({type(exc).__name__}: {exc})"
        )

    def _decode(self, channel: Channel, schema: Schema | None, data: bytes) -> Any:
        if channel.message_encoding == "json":
            value = json.loads(data)
            if isinstance(value, dict):
                for name in _json_fields(schema):  # a field left out (no value) reads as None
                    value.setdefault(name, None)
            return value
        if schema is None:
            return data
        if schema.id not in self._decoders:
            self._decoders[schema.id] = self._protobuf.decoder_for(channel.message_encoding, schema)
        decode = self._decoders[schema.id]
        return data if decode is None else decode(data)


@functools.lru_cache(maxsize=256)
def _schema_fields(encoding: str, data: bytes) -> tuple[str, ...]:
    if encoding != "jsonschema":
        return ()
    try:
        props = json.loads(data).get("properties", {})
    except (ValueError, AttributeError):
        return ()
    return tuple(props) if isinstance(props, dict) else ()


def _json_fields(schema: Schema | None) -> tuple[str, ...]:
    """The top-level properties a JSON topic's schema declares."""
    return () if schema is None else _schema_fields(schema.encoding, schema.data)


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The metadata records at the start of a log (up to its first chunk or message)."""
    metadata: dict[str, dict[str, str]] = {}
    try:
        with open(path, "rb") as f:
            check_start(f, path)
            for record in StreamReader(f, emit_chunks=True).records:
                if isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, (Chunk, Message)):
                    break
    except EndOfFile:
        pass
    except LogReadError:
        raise
    except OSError as exc:
        raise LogReadError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except InvalidMagic:
        raise LogReadError(f"{path}: not a readable MCAP file (no MCAP magic)") from None
    except (McapError, ValueError, struct.error) as exc:
        raise LogReadError(
            f"{path}: damaged MCAP data before its first chunk ({type(exc).__name__}: {exc})"
        ) from None
    return metadata


@dataclass
class LogContents:
    """A whole log in memory: metadata, every message in log order, and per-topic lists.

    For tests and short logs; anything long streams with :class:`LogReader`. Iterating it
    gives the messages in log order, like a LogReader (so replay takes either).
    """

    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: dict[str, list[Any]] = field(default_factory=dict)
    records: list[LogMessage] = field(default_factory=list)
    truncated: bool = False

    def topic(self, name: str) -> list[Any]:
        return self.messages.get(name, [])

    def add(self, message: LogMessage) -> None:
        self.records.append(message)
        self.messages.setdefault(message.topic, []).append(message.value)

    def __iter__(self) -> Iterator[LogMessage]:
        return iter(self.records)


def read_log(path: str | Path, skip_topics: Collection[str] = ()) -> LogContents:
    """Read a whole run log (a finished file, or one a killed process left behind).

    Raises LogReadError naming the file when it is not MCAP or is damaged inside.
    """
    out = LogContents()
    with LogReader(path, skip_topics=skip_topics) as reader:
        for message in reader:
            out.add(message)
        out.metadata = reader.metadata
        out.truncated = reader.truncated
    return out


def check_start(f: BinaryIO, path: str | Path) -> None:
    """Refuse a file with no MCAP log in it: empty, or cut inside the 8-byte magic (mcap's
    reader takes either for a log cut short with nothing in it). Leaves ``f`` at 0."""
    head = f.read(len(MCAP_MAGIC))
    f.seek(0)
    if not head:
        raise LogReadError(f"{path}: empty file (0 bytes): no MCAP log in it")
    if not MCAP_MAGIC.startswith(head):
        raise LogReadError(f"{path}: not a readable MCAP file (no MCAP magic)")
    if len(head) < len(MCAP_MAGIC):
        raise LogReadError(
            f"{path}: {len(head)} bytes, cut inside the MCAP magic: nothing logged in it"
        )


def raw_image_array(msg: RawImage) -> np.ndarray:
    """A logged ``foxglove.RawImage`` (rgb8/bgr8) as an (H, W, 3) uint8 array."""
    return np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, 3)

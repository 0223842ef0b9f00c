"""The run's MCAP recorder: a writer thread behind a bounded queue, so logging never blocks control.

Chunked MCAP files, one per run (or several: rotation, below). Topics (one message per loop
step unless said otherwise):

- ``/camera/image``   ``foxglove.CompressedImage``: the source frame, JPEG (lossy, for people).
- ``/model/input``    ``foxglove.RawImage``: the preprocessed model-input frame, lossless
  (``rgb8``/``bgr8`` at model size): what replay feeds the model, so replay is exact.
- ``/model/output``   JSON: the raw model output (deg) and whether it was valid.
- ``/control/command`` JSON, one per command: why it was due (``kind``: frame, deadline, error,
  end; ``t_mono_ns``: the bus time of the decision), the frame's identity and capture time,
  the faults perception or the deadline gave (``tick_faults``), which runner stage failed,
  what the envelope got and the command it gave (angle, active, state, faults), the clamp it
  applied (``clamp_min_deg``/``clamp_max_deg``), whether its frames went out, and the
  controller's state before it (``before``): the replay record.
- ``/can/tx``         JSON, schema ``stlstm.CanFrame`` (Foxglove has none): every frame sent,
  raw, with its channel and send time; ``/can/<MESSAGE>`` (``/can/STEERING_CMD``,
  ``/can/STEERING_STATUS``): the same frame decoded with the DBC, signals by name
  (``stlstm.runtime.log.can_topics``).
- ``/timing``         JSON: a frame's per-stage durations (ns, ``time.monotonic_ns()``) and
  latency, written once its streaming tail has run (so after its command's records).
- ``/status``         JSON: state, faults, frames, drops, CAN errors, log records dropped.
- ``/log``            ``foxglove.Log``: faults, drops, bus trouble, errors (text).
- metadata ``stlstm.loop_config`` (the ``LoopConfig``: envelope, limits) and ``stlstm.model``
  (contract, files, sha256), written by the loop; ``stlstm.run_config`` (the whole
  ``RunConfig``: source, session, CAN, log) and ``stlstm.source`` (what the source says about
  itself: a camera's negotiated device, driver, card, format, size, rate), written by
  ``stlstm-run``.

Clocks: every message's log time is ``time.time_ns()`` (UNIX epoch) when it was logged, and so
are the publish time and the ``timestamp`` of Foxglove messages, except for the image and CAN
topics. The two image topics carry the frame's capture time (``Frame.capture_ns``, a camera's
driver timestamp) as ``timestamp`` and publish time; the CAN topics carry each frame's own send
time (``SentFrame.t_ns``, taken right after ``send``) as log and publish time. Both are
monotonic, put on the UNIX epoch through one monotonic-to-epoch offset taken when the file is
opened (so they keep their exact spacing). Times inside the JSON bodies name their clock
(``frame_t_ns``: the source's, ``*_ns`` durations and ``t_mono_ns``: monotonic).

Schemas: every JSON topic's schema is in the subset Foxglove and Lichtblick parse
(``stlstm.runtime.log.schema``: one type per field, no ``null``, no union); a value that does
not exist (a NaN output, no failed stage) is left out of the message.

**Off the control path.** ``log_step`` / ``log_event`` / ``add_metadata`` only put an item on
a bounded queue (``LogConfig.queue_records`` items) and return at once; a writer thread encodes
(JPEG, JSON, protobuf) and writes. A full queue (a slow or stalled disk) drops the record and
counts it (``LogStats.dropped``): never a command. An offline (unpaced) run may wait for room
with ``wait_for_room`` before it takes its next frame, so it logs every step.

**Files.** The first file is created exclusively (``O_EXCL``): an existing file is refused, and
a generated default name (``LogConfig.auto_name``: ``logs/run-<time>-000.mcap``) moves to
``run-<time>_2-000.mcap`` etc. when another run took it in the same second. With
``max_file_mb`` a file that reaches that size is finished and the next one started:
``<stem>-001.mcap``, ``-002``... (a stem ending in ``-000`` counts on from it); each file has the
schemas, channels and every metadata record again, so each stands alone, and the writer's
in-memory chunk index (which grows with every chunk) is bounded by the file size.

**Failures.** Before the first file, a folder with less than ``min_free_mb`` free (or a path
that cannot be created) raises :class:`LogSetupError` (one line). During the run the free space
is checked at every flush: below ``min_free_mb`` the file is finished cleanly and logging
stops. A write error (``ENOSPC``, ``EIO``...: the disk filled between two checks, or another
program filled it) stops logging at once, and the file is then finished in place
(``stlstm.runtime.log.seal``): cut after its last complete chunk, with the summary and footer
appended, so mcap's ``make_reader``, its ``NonSeekingReader`` and the viewers open it. The
space for that comes from :class:`SpaceReserve` (``RESERVE_BYTES`` held in the log's folder
from the start, as an unnamed file that disappears with the process) and from the cut-off
bytes. If even that fails the file stays as the writer left it (``stlstm-log recover`` reads
it). Either way the run goes on steering; ``on_error(message)`` is called once (the CLI prints
it and may stop the run) and the message is in ``stats.error``.

A chunk is closed at ``chunk_size_bytes`` or every ``flush_period_s`` (the writer thread's
clock), so a killed process loses about a second.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import cantools
import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import Message as ProtoMessage
from mcap.records import Channel, Schema
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from ..core.config import DEFAULT_DBC_PATH, LogConfig
from ..core.contract import package_version
from ..core.errors import StlstmError
from ..envelope import State
from ..realtime import set_thread_priority
from .can_topics import TOPIC_CAN_TX, CanTopics
from .schema import (
    boolean,
    compact,
    encode_schema,
    enum_integer,
    finite_or_none,
    integer,
    message_schema,
    nanoseconds,
    number,
    obj,
    string,
)

if TYPE_CHECKING:
    from typing_extensions import Self

    from ..can_tx import SentFrame
    from ..steps import StepRecord, StepTimings

TOPIC_IMAGE = "/camera/image"
TOPIC_MODEL_INPUT = "/model/input"
TOPIC_MODEL_OUTPUT = "/model/output"
TOPIC_COMMAND = "/control/command"
TOPIC_TIMING = "/timing"
TOPIC_STATUS = "/status"
TOPIC_LOG = "/log"
METADATA_CONFIG = "stlstm.run_config"
METADATA_LOOP = "stlstm.loop_config"
METADATA_MODEL = "stlstm.model"
METADATA_SOURCE = "stlstm.source"
LOG_NAME = "stlstm-run"

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_LEVELS = {"debug": Log.DEBUG, "info": Log.INFO, "warning": Log.WARNING, "error": Log.ERROR}

_STAGES = ("wait", "preprocess", "infer", "handoff", "envelope", "can", "post", "log", "bus")
# JSON schemas: one plain type per field (``log_schema``), so Foxglove and Lichtblick parse and
# plot them; a value that does not exist is an absent field (the _OPTIONAL ones), never null.
_NUM, _INT, _BOOL, _STR = number(), integer(), boolean(), string()
_STATE = enum_integer({s.value: s.name for s in State}, "envelope state (STEERING_STATUS.STATE)")
_MONO = nanoseconds("time.monotonic_ns()")
_DUR = nanoseconds("duration")
# ``before``: the controller's state before the decision (``Controller.snapshot``); replay
# restores it. ``last_t_ns`` is absent before the first command.
_BEFORE = obj(
    {
        "state": _STATE,
        "angle_deg": number("the rate limiter's angle [deg]"),
        "good_frames": integer("good frames towards going active again"),
        "last_t_ns": nanoseconds("the previous command's bus time, monotonic"),
        "pending": integer("fault bits carried into the next decision"),
    },
    "the controller's state before this decision",
    required=["state", "angle_deg", "good_frames", "pending"],
)
_JSON_SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    TOPIC_MODEL_OUTPUT: (
        "stlstm.ModelOutput",
        {
            "seq": _INT,
            "frame_index": _INT,
            "frame_t_ns": nanoseconds("the source's clock"),
            "steering_deg": _NUM,
            "valid": _BOOL,
            "runner": _STR,
        },
    ),
    TOPIC_COMMAND: (
        "stlstm.Command",
        {
            "seq": _INT,
            "kind": _STR,
            "t_mono_ns": _MONO,
            "capture_ns": _MONO,
            "tick_faults": _INT,
            "frame_index": _INT,
            "frame_t_ns": nanoseconds("the source's clock"),
            "starts_sequence": _BOOL,
            "dropped_since_last": _INT,
            "inference_error": _STR,
            "tail_failed_before": _BOOL,
            "input_deg": _NUM,
            "input_faults": _INT,
            "angle_deg": _NUM,
            "clamp_min_deg": _NUM,
            "clamp_max_deg": _NUM,
            "active": _INT,
            "state": _STATE,
            "state_name": _STR,
            "faults": _INT,
            "can_sent": _BOOL,
            "status_sent": _BOOL,
            "sent_mono_ns": _MONO,
            "can_pending": _BOOL,
            "status_pending": _BOOL,
            "pending_mono_ns": _MONO,
            "owner_refused": _BOOL,
            "reported_mono_ns": _MONO,
            "bus_angle_deg": _NUM,
            "bus_angle_mono_ns": _MONO,
            "before": _BEFORE,
        },
    ),
    TOPIC_TIMING: (
        "stlstm.StepTiming",
        {
            "seq": _INT,
            "frame_index": _INT,
            "wait_ns": _DUR,
            "preprocess_ns": _DUR,
            "infer_ns": _DUR,
            "handoff_ns": _DUR,
            "envelope_ns": _DUR,
            "can_ns": _DUR,
            "post_ns": _DUR,
            "log_ns": _DUR,
            "latency_ns": _DUR,
            "latency_ms": _NUM,
            "bus_ns": _DUR,
            **{f"{stage}_ms": number(f"{stage} [ms]") for stage in _STAGES},
        },
    ),
    TOPIC_STATUS: (
        "stlstm.Status",
        {
            "seq": _INT,
            "state": _STATE,
            "state_name": _STR,
            "faults": _INT,
            "frames": _INT,
            "dropped_total": _INT,
            "dropped_since_last": _INT,
            "can_errors": _INT,
            "can_reopens": _INT,
            "log_dropped": _INT,
            "latency_ms": _NUM,
        },
    ),
}
_OPTIONAL: dict[str, set[str]] = {  # fields absent when there is no value
    TOPIC_MODEL_OUTPUT: {"steering_deg"},
    TOPIC_COMMAND: {
        "input_deg",
        "inference_error",
        "angle_deg",
        "clamp_min_deg",
        "clamp_max_deg",
        "frame_index",
        "frame_t_ns",
        "sent_mono_ns",
        "pending_mono_ns",
        "reported_mono_ns",
        "bus_angle_deg",
        "bus_angle_mono_ns",
    },
    TOPIC_TIMING: {"latency_ms"},
    TOPIC_STATUS: {"latency_ms"},
}
_DESCRIPTIONS = {
    TOPIC_MODEL_OUTPUT: "The model's raw output for one frame (deg, the DBC's angle).",
    TOPIC_COMMAND: "One steering command: why it was due, the envelope's inputs and output.",
    TOPIC_TIMING: "One frame's stage durations (ns, monotonic clock) and latency.",
    TOPIC_STATUS: "The runtime's status after one command.",
}
_PROTO_TOPICS: dict[str, type[ProtoMessage]] = {
    TOPIC_IMAGE: CompressedImage,
    TOPIC_MODEL_INPUT: RawImage,
    TOPIC_LOG: Log,
}


def json_schemas() -> dict[str, tuple[str, dict[str, Any]]]:
    """topic -> (schema name, JSON schema) of the step topics (the CAN ones: ``can_topics``)."""
    return {
        topic: (
            name,
            message_schema(name, _DESCRIPTIONS.get(topic, name), props, _OPTIONAL.get(topic, ())),
        )
        for topic, (name, props) in _JSON_SCHEMAS.items()
    }


PROTO_TOPICS = _PROTO_TOPICS  # topic -> protobuf class (the reader decodes with it)
MAX_NAME_TRIES = 100
RESERVE_BYTES = 4 * 2**20  # room to finish a file after ENOSPC: summary ~ 200 B per chunk
MIN_RESERVE_BYTES = 64 * 2**10
_STOP = object()


class SpaceReserve:
    """``size`` bytes of disk held in ``folder`` by an unnamed file (``O_TMPFILE``): released
    to finish a log when the disk is full, and freed by the kernel when the process ends,
    however it ends. At most a quarter of the free space; where that does not fit, a quarter
    of it, and so on down to ``MIN_RESERVE_BYTES``; on a file system without ``O_TMPFILE`` it
    holds nothing (``held`` 0)."""

    def __init__(self, folder: Path, size: int) -> None:
        self.held = 0
        self._fd: int | None = None
        try:
            size = min(size, shutil.disk_usage(folder).free // 4)  # never the log's own room
            fd = os.open(folder, os.O_TMPFILE | os.O_RDWR, 0o600)
        except (OSError, AttributeError):
            return
        while size >= MIN_RESERVE_BYTES:  # a small disk: as much as fits, down to 64 KiB
            try:
                os.posix_fallocate(fd, 0, size)
            except OSError:
                size //= 4
                continue
            self._fd, self.held = fd, size
            return
        os.close(fd)

    def release(self) -> None:
        if self._fd is not None:
            fd, self._fd, self.held = self._fd, None, 0
            os.close(fd)


class LogSetupError(StlstmError, OSError):
    """The log cannot be started: a path that exists or cannot be created, too little space."""


@dataclass
class LogStats:
    """What the recorder did (read from any thread; the writer thread updates it)."""

    records: int = 0  # steps written
    messages: int = 0  # MCAP messages written, all files
    dropped: int = 0  # steps not logged: the queue was full (the writer could not keep up)
    lost: int = 0  # steps not logged because logging had stopped (error, disk full)
    bytes_written: int = 0  # all files, as finished or as far as written
    files: list[str] = field(default_factory=list)
    error: str | None = None  # why logging stopped, if it did

    def format(self) -> str:
        files = (
            self.files[0]
            if len(self.files) == 1
            else (
                f"{len(self.files)} files {self.files[0]} .. {Path(self.files[-1]).name}"
                if self.files
                else "no file"
            )
        )
        text = (
            f"{files}, {self.records} steps, {self.bytes_written / 1e6:.1f} MB, "
            f"dropped {self.dropped}"
        )
        if self.error:
            text += f"; logging stopped ({self.lost} steps not logged): {self.error}"
        return text


def open_new_file(path: Path) -> BinaryIO:
    """Create ``path`` exclusively for writing (raises FileExistsError if it exists)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    return os.fdopen(fd, "wb")


def open_new_output(path: Path, error: Callable[[str], Exception]) -> BinaryIO:
    """:func:`open_new_file` for a command's output (a recovered log, a candump file): an
    existing file or one that cannot be created raises ``error(one line)``."""
    try:
        return open_new_file(path)
    except FileExistsError:
        raise error(f"{path}: exists; choose a new file") from None
    except OSError as exc:
        raise error(f"{path}: cannot create: {exc.strerror or exc}") from None


def free_bytes(folder: Path) -> int:
    """Free space (bytes) for an unprivileged writer on the file system of ``folder``."""
    return shutil.disk_usage(folder).free


def rotated_path(first: Path, index: int) -> Path:
    """File ``index`` (1, 2, ...) after ``first``: ``<stem>-NNN<suffix>`` (a stem ending in
    ``-000`` counts on from it)."""
    stem = first.stem.removesuffix("-000")
    return first.with_name(f"{stem}-{index:03d}{first.suffix}")


def default_log_path(folder: str | Path = "logs", now: float | None = None) -> Path:
    """``FOLDER/run-<local time>-000.mcap`` (use with ``LogConfig.auto_name``)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    return Path(folder) / f"run-{stamp}-000.mcap"


class _Queue:
    """A bounded FIFO between the loop and the writer thread: ``put`` never blocks."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: deque[Any] = deque()
        self._cond = threading.Condition()

    def put(self, item: Any, force: bool = False) -> bool:
        """Append ``item``; False (and nothing queued) when full, unless ``force``."""
        with self._cond:
            if len(self._items) >= self.size and not force:
                return False
            self._items.append(item)
            self._cond.notify_all()
            return True

    def get(self, timeout_s: float | None) -> Any:
        """The oldest item, or None after ``timeout_s`` (None: wait for one)."""
        with self._cond:
            if not self._items:
                self._cond.wait(None if timeout_s is None else max(timeout_s, 0.0))
            if not self._items:
                return None
            item = self._items.popleft()
            self._cond.notify_all()
            return item

    def wait_for_room(self, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self._items) < self.size, timeout_s)


class McapLogger:
    """Writes one run's MCAP file(s) from a thread (a context manager: leaving it drains the
    queue and finishes the file). See the module doc for files, rotation and failures.

    ``opener(path)`` creates a file for writing (default: exclusively); ``free_bytes(folder)``
    measures free space; ``on_error(message)`` is told once, from the writer thread, that
    logging stopped. ``can_db``: the DBC whose messages get a decoded topic each (default: the
    shipped one); ``can_channel``: the bus channel the frames go out on (recorded with each).
    Raises LogSetupError from ``__enter__``.
    """

    def __init__(
        self,
        path: str | Path,
        config: LogConfig,
        clock_ns: Callable[[], int] = time.time_ns,
        mono_ns: Callable[[], int] = time.monotonic_ns,
        opener: Callable[[Path], BinaryIO] = open_new_file,
        free_bytes: Callable[[Path], int] = free_bytes,
        on_error: Callable[[str], None] | None = None,
        can_db: cantools.database.can.Database | None = None,
        can_channel: str = "",
    ) -> None:
        self.path = Path(path)
        self.config = config
        self._clock_ns, self._mono_ns = clock_ns, mono_ns
        self._can = CanTopics(can_db if can_db is not None else _shipped_dbc())
        self.can_channel = can_channel
        self._clamp_deg = math.nan  # the envelope's clamp (add_metadata: the loop's config)
        self._opener, self._free_bytes, self._on_error = opener, free_bytes, on_error
        self._queue = _Queue(config.queue_records)
        self._thread: threading.Thread | None = None
        self._stream: BinaryIO | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._metadata: dict[str, dict[str, str]] = {}  # written into every file
        self._file_start_bytes = 0
        self._epoch_minus_mono_ns = 0
        self._registered: list[Schema | Channel] = []  # this file's, for sealing it
        self._reserve: SpaceReserve | None = None
        self.stats = LogStats()

    # -------------------------------------------------------------- the loop's side

    @property
    def messages(self) -> int:
        return self.stats.messages

    @property
    def error(self) -> str | None:
        return self.stats.error

    def __enter__(self) -> Self:
        folder = self.path.parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise LogSetupError(
                f"{self.path}: cannot create its folder {folder}: {exc.strerror or exc}"
            ) from None
        self._check_space_at_start(folder)
        self._reserve = SpaceReserve(folder, RESERVE_BYTES)
        self._open_first()
        self._thread = threading.Thread(target=self._run, name="stlstm-log", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, finish the file and stop the thread; safe to call twice.

        A writer stuck in the kernel for longer than ``timeout_s`` is left behind (daemon):
        the file then keeps what reached it.
        """
        if self._thread is None:
            return
        thread, self._thread = self._thread, None
        self._queue.put(_STOP, force=True)
        thread.join(timeout_s)
        if thread.is_alive() and self.stats.error is None:
            self.stats.error = f"the log writer did not finish within {timeout_s:g} s"

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record, written into the current file and every later one (the same
        name again with the same content is written once)."""
        record = {k: str(v) for k, v in data.items()}
        if self._metadata.get(name) == record:
            return
        if name == METADATA_LOOP:  # the envelope's clamp, logged with every command
            self._clamp_deg = _clamp_from(record)
        self._metadata[name] = record
        self._queue.put(("metadata", name, record), force=True)

    def log_step(self, rec: StepRecord) -> bool:
        """Queue one loop step (see the module doc); False when it was dropped. Never blocks.

        The record must not change afterwards (``model_input`` a copy, not a view)."""
        if self.stats.error is not None:
            self.stats.lost += 1
            return False
        if not self._queue.put(("step", self._clock_ns(), rec)):
            self.stats.dropped += 1
            return False
        return True

    def log_timing(self, seq: int, timings: StepTimings) -> bool:
        """Queue one frame's timings (``/timing``; known once its streaming tail ran)."""
        return self._queue.put(("timing", self._clock_ns(), seq, timings))

    def log_event(self, level: str, message: str) -> bool:
        """Queue a ``foxglove.Log`` record (level: debug, info, warning, error)."""
        return self._queue.put(("event", self._clock_ns(), level, message))

    def log_frames(self, frames: list[SentFrame]) -> bool:
        """Queue CAN frames sent outside a step (the bus owner's last STOPPED frames)."""
        return not frames or self._queue.put(("frames", list(frames)), force=True)

    def request_priority(self, rt_priority: int) -> None:
        """Run the writer thread under SCHED_FIFO ``rt_priority`` (``realtime``: a thread of
        ours holding the GIL must not wait behind other processes)."""
        self._queue.put(("priority", rt_priority), force=True)

    def wait_for_room(self, timeout_s: float) -> bool:
        """Wait until a step can be queued (offline runs only, never the control path)."""
        return self.stats.error is not None or self._queue.wait_for_room(timeout_s)

    # -------------------------------------------------------------- the writer thread

    def _run(self) -> None:
        period_ns = int(self.config.flush_period_s * 1e9)
        next_flush = self._mono_ns() + period_ns
        while True:
            # once logging has stopped there is nothing to flush: wait for the next item (or
            # the stop) instead of polling a flush time that never moves again
            stopped = self.stats.error is not None
            item = self._queue.get(None if stopped else (next_flush - self._mono_ns()) / 1e9)
            if item is _STOP:
                break
            if self.stats.error is not None:
                self.stats.lost += item is not None and item[0] == "step"
                continue
            try:
                if item is not None:
                    self._write_item(item)
                if self._mono_ns() >= next_flush:
                    self._file_writer().flush()
                    next_flush = self._mono_ns() + period_ns
                    self._check_space()
                self._maybe_rotate()
            except OSError as exc:
                self._fail(f"{self._current}: write failed: {exc.strerror or exc}", finish=False)
            except Exception as exc:
                self._fail(f"{self._current}: log writer error: {exc!r}", finish=False)
        if self.stats.error is None:
            try:
                self._finish_file()
            except OSError as exc:
                self._fail(
                    f"{self._current}: finishing the file failed: {exc.strerror or exc}",
                    finish=False,
                )
        if self._reserve is not None:
            self._reserve.release()

    def _write_item(self, item: tuple) -> None:
        kind = item[0]
        if kind == "step":
            self._write_step(item[2], item[1])
            self.stats.records += 1
        elif kind == "event":
            self._write_event(item[1], item[2], item[3])
        elif kind == "frames":
            for frame in item[1]:
                self._log_can(frame)
        elif kind == "timing":
            self._write_timing(item[1], item[2], item[3])
        elif kind == "priority":
            refused = set_thread_priority(item[1], 0)
            if refused is not None:
                self._write_event(self._clock_ns(), "warning", f"log writer: {refused}")
        else:
            self._file_writer().add_metadata(item[1], item[2])

    @property
    def _current(self) -> str:
        return self.stats.files[-1] if self.stats.files else str(self.path)

    def _fail(self, message: str, finish: bool) -> None:
        """Stop logging: say why once; ``finish``: the file can still be finished cleanly."""
        if self.stats.error is not None:
            return
        with contextlib.suppress(OSError, ValueError):
            if finish:
                self._finish_file()
            else:
                self._abandon_file()
                message += "; " + self._seal_current()
        self.stats.error = message
        if self._on_error is not None:
            self._on_error(message)

    def _check_space_at_start(self, folder: Path) -> None:
        try:
            free = self._free_bytes(folder)
        except OSError as exc:
            raise LogSetupError(f"{folder}: cannot check free space: {exc.strerror}") from None
        if free < self.config.min_free_mb * 1e6:
            raise LogSetupError(
                f"{folder}: {free / 1e6:.0f} MB free, below the "
                f"{self.config.min_free_mb:g} MB the log needs (--min-free-mb); "
                f"free space or pass --no-mcap"
            )

    def _check_space(self) -> None:
        free = self._free_bytes(Path(self._current).parent)
        if free < self.config.min_free_mb * 1e6:
            self._fail(
                f"{Path(self._current).parent}: {free / 1e6:.0f} MB free, below "
                f"--min-free-mb {self.config.min_free_mb:g}; the log is finished at "
                f"{self._current}",
                finish=True,
            )

    def _maybe_rotate(self) -> None:
        limit = self.config.max_file_mb
        if self._writer is None or limit is None:
            return
        if self._file_stream().tell() - self._file_start_bytes >= limit * 1e6:
            self._finish_file()
            self._open(self._next_path())

    # -------------------------------------------------------------- files

    def _open_first(self) -> None:
        path = self.path
        for attempt in range(1, MAX_NAME_TRIES + 1):
            try:
                self._open(path)
                return
            except FileExistsError:
                if not self.config.auto_name:
                    raise LogSetupError(
                        f"{path}: exists; choose a new --mcap file (a run log is never overwritten)"
                    ) from None
                stem = self.path.stem
                base = stem.removesuffix("-000")
                tail = "-000" if stem.endswith("-000") else ""
                path = self.path.with_name(f"{base}_{attempt + 1}{tail}{self.path.suffix}")
            except OSError as exc:
                raise LogSetupError(
                    f"{path}: cannot create the log: {exc.strerror or exc}"
                ) from None
        raise LogSetupError(f"{self.path}: {MAX_NAME_TRIES} runs already logged under this name")

    def _next_path(self) -> Path:
        first = Path(self.stats.files[0])
        n = len(self.stats.files)
        while True:
            candidate = rotated_path(first, n)
            if not candidate.exists():
                return candidate
            n += 1

    def _open(self, path: Path) -> None:
        """Start a file: header, schemas, channels, every metadata record so far."""
        stream = self._opener(path)
        self._stream = stream
        self._epoch_minus_mono_ns = self._clock_ns() - self._mono_ns()  # one offset per file
        self._file_start_bytes = 0
        self.stats.files.append(str(path))
        self._writer = writer = Writer(
            stream,
            chunk_size=self.config.chunk_size_bytes,
            compression=_COMPRESSION[self.config.compression],
            enable_data_crcs=True,
        )
        writer.start(profile="", library=f"stlstm {package_version()}")
        self._channels = {}
        self._registered = []
        for topic, (name, schema) in {**json_schemas(), **self._can.schemas()}.items():
            self._register(writer, topic, name, "jsonschema", encode_schema(schema), "json")
        for topic, cls in _PROTO_TOPICS.items():
            fds = build_file_descriptor_set(cls).SerializeToString()
            self._register(writer, topic, cls.DESCRIPTOR.full_name, "protobuf", fds, "protobuf")
        for name, record in self._metadata.items():
            writer.add_metadata(name, record)

    def _register(
        self,
        writer: Writer,
        topic: str,
        name: str,
        encoding: str,
        data: bytes,
        message_encoding: str,
    ) -> None:
        sid = writer.register_schema(name, encoding, data)
        cid = writer.register_channel(topic, message_encoding, sid)
        self._channels[topic] = cid
        self._registered += [
            Schema(id=sid, name=name, encoding=encoding, data=data),
            Channel(
                id=cid, topic=topic, message_encoding=message_encoding, schema_id=sid, metadata={}
            ),
        ]

    def _file_writer(self) -> Writer:
        if self._writer is None:
            raise RuntimeError(f"{self._current}: no log file open")
        return self._writer

    def _file_stream(self) -> BinaryIO:
        if self._stream is None:
            raise RuntimeError(f"{self._current}: no log file open")
        return self._stream

    def _finish_file(self) -> None:
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        stream = self._file_stream()
        try:
            writer.finish()
            stream.flush()
        finally:
            self.stats.bytes_written += stream.tell()
            stream.close()

    def _abandon_file(self) -> None:
        """Close after a write error without finishing (the summary would fail too)."""
        self._writer = None
        stream = self._file_stream()
        try:
            self.stats.bytes_written += stream.tell()
        finally:
            with contextlib.suppress(OSError):  # its buffer cannot be written either
                stream.close()

    def _seal_current(self) -> str:
        """Finish the abandoned file in place (``seal``), with the reserve's room."""
        from .seal import SealError, seal

        if self._reserve is not None:
            self._reserve.release()
        try:
            return seal(self._current, self._registered).format()
        except SealError as exc:
            return f"{exc} (stlstm-log recover copies what it holds)"

    # -------------------------------------------------------------- encoding

    def _write_event(self, t_ns: int, level: str, message: str) -> None:
        msg = Log(level=_LEVELS[level], message=message, name=LOG_NAME)
        msg.timestamp.FromNanoseconds(t_ns)
        self._write(TOPIC_LOG, msg.SerializeToString(), t_ns)

    def _write_step(self, rec: StepRecord, t_ns: int) -> None:
        """Everything about one command (see the module doc for the topics).

        Publish times: the images, their frame's capture time; the model output and the
        command, the decision's bus time; the status, its frame's send time (else the
        decision's); the CAN topics, each frame's send time (``_log_can``)."""
        tick, decision, percept = rec.tick, rec.decision, rec.percept
        cmd = decision.command
        frame = percept.frame if percept is not None else None
        decided_ns = self._epoch_ns(tick.t_ns)
        if percept is not None:
            frame = percept.frame
            capture = frame.capture_ns  # the images carry the frame's capture time (epoch)
            stamp_ns = capture + self._epoch_minus_mono_ns if capture else t_ns
            if rec.log_image:
                self._log_jpeg(frame.image_rgb, t_ns, stamp_ns)
            self._log_raw(percept.model_input, rec.color_order, t_ns, stamp_ns)
            self._json(
                TOPIC_MODEL_OUTPUT,
                t_ns,
                {
                    "seq": rec.seq,
                    "frame_index": frame.index,
                    "frame_t_ns": frame.t_ns,
                    "steering_deg": finite_or_none(percept.angle_deg),
                    "valid": percept.valid,
                    "runner": rec.runner,
                },
                decided_ns,
            )
        self._json(
            TOPIC_COMMAND,
            t_ns,
            {
                "seq": rec.seq,
                "kind": tick.kind,
                "t_mono_ns": tick.t_ns,
                "capture_ns": tick.capture_ns,
                "tick_faults": int(tick.faults),
                "frame_index": frame.index if frame is not None else None,
                "frame_t_ns": frame.t_ns if frame is not None else None,
                "starts_sequence": bool(frame is not None and frame.starts_sequence),
                "dropped_since_last": percept.dropped_since_last if percept is not None else 0,
                "inference_error": percept.inference_error if percept is not None else None,
                "tail_failed_before": bool(percept is not None and percept.tail_failed_before),
                "input_deg": finite_or_none(decision.input_deg),
                "input_faults": int(decision.input_faults),
                "angle_deg": finite_or_none(cmd.angle_deg),
                "clamp_min_deg": finite_or_none(-self._clamp_deg),
                "clamp_max_deg": finite_or_none(self._clamp_deg),
                "active": int(cmd.active),
                "state": int(cmd.state),
                "state_name": cmd.state.name,
                "faults": int(cmd.faults),
                "can_sent": rec.command_tx.ok,
                "status_sent": rec.status_tx.ok,
                "sent_mono_ns": (
                    rec.command_tx.frame.t_ns if rec.command_tx.frame is not None else None
                ),
                "can_pending": rec.command_tx.pending,
                "status_pending": rec.status_tx.pending,
                "pending_mono_ns": rec.command_tx.pending_ns or None,
                "owner_refused": rec.late.refused,
                "reported_mono_ns": rec.late.reported_ns or None,
                "bus_angle_deg": finite_or_none(rec.late.bus_angle_deg),
                "bus_angle_mono_ns": rec.late.bus_t_ns or None,
                "before": compact(rec.before),
            },
            decided_ns,
        )
        frames = list(rec.owner_frames) + [
            tx.frame
            for tx in (rec.command_tx, rec.status_tx)
            if tx is not None and tx.frame is not None
        ]
        for sent in sorted(frames, key=lambda f: f.t_ns):  # as they went out
            self._log_can(sent)
        status_frame = rec.status_tx.frame if rec.status_tx is not None else None
        self._json(
            TOPIC_STATUS,
            t_ns,
            {
                "seq": rec.seq,
                "state": int(cmd.state),
                "state_name": cmd.state.name,
                "faults": int(cmd.faults),
                "frames": rec.frames,
                "dropped_total": rec.dropped_total,
                "dropped_since_last": percept.dropped_since_last if percept is not None else 0,
                "can_errors": rec.can_errors,
                "can_reopens": rec.can_reopens,
                "log_dropped": rec.log_dropped,
                "latency_ms": finite_or_none(rec.latency_ns / 1e6),
            },
            self._epoch_ns(status_frame.t_ns) if status_frame is not None else decided_ns,
        )
        for level, text in rec.events:
            self._write_event(t_ns, level, text)

    def _epoch_ns(self, mono_ns: int) -> int:
        """A ``time.monotonic_ns()`` reading on the UNIX epoch (this file's one offset)."""
        return mono_ns + self._epoch_minus_mono_ns

    def _write_timing(self, t_ns: int, seq: int, timings: StepTimings) -> None:
        body = timings.as_dict()
        for stage in _STAGES:  # the same durations in ms: one unit per plot axis
            body[f"{stage}_ms"] = body[f"{stage}_ns"] / 1e6
        self._json(TOPIC_TIMING, t_ns, {"seq": seq, **body})

    def _log_jpeg(self, image_rgb: np.ndarray, t_ns: int, stamp_ns: int) -> None:
        bgr = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)
        ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality])
        msg = CompressedImage(frame_id="camera", format="jpeg", data=jpeg.tobytes() if ok else b"")
        msg.timestamp.FromNanoseconds(stamp_ns)
        self._write(TOPIC_IMAGE, msg.SerializeToString(), t_ns, stamp_ns)

    def _log_raw(self, frame: np.ndarray, color_order: str, t_ns: int, stamp_ns: int) -> None:
        h, w = frame.shape[:2]
        msg = RawImage(
            frame_id="model_input",
            width=w,
            height=h,
            step=w * 3,
            encoding="rgb8" if color_order == "RGB" else "bgr8",
            data=np.ascontiguousarray(frame).tobytes(),
        )
        msg.timestamp.FromNanoseconds(stamp_ns)
        self._write(TOPIC_MODEL_INPUT, msg.SerializeToString(), t_ns, stamp_ns)

    def _log_can(self, frame: SentFrame) -> None:
        """The frame raw (``/can/tx``) and decoded (``/can/<MESSAGE>``), at its send time."""
        sent_ns = self._epoch_ns(frame.t_ns)
        self._json(TOPIC_CAN_TX, sent_ns, self._can.raw(frame, sent_ns, self.can_channel))
        decoded = self._can.decoded(frame, sent_ns, self.can_channel)
        if decoded is not None:
            self._json(decoded[0], sent_ns, decoded[1])

    def _json(
        self, topic: str, t_ns: int, body: dict[str, Any], publish_ns: int | None = None
    ) -> None:
        """A JSON message; None values are left out (an absent field: ``log_schema``)."""
        self._write(topic, json.dumps(compact(body), allow_nan=False).encode(), t_ns, publish_ns)

    def _write(self, topic: str, data: bytes, t_ns: int, publish_ns: int | None = None) -> None:
        self._file_writer().add_message(
            self._channels[topic],
            log_time=t_ns,
            data=data,
            publish_time=t_ns if publish_ns is None else publish_ns,
            sequence=self.stats.messages,
        )
        self.stats.messages += 1


def _shipped_dbc() -> cantools.database.can.Database:
    db = cantools.database.load_file(str(DEFAULT_DBC_PATH))
    assert isinstance(db, cantools.database.can.Database)  # the repository's own file
    return db


def _clamp_from(loop_config: dict[str, str]) -> float:
    """``envelope.max_angle_deg`` of a flattened ``LoopConfig`` (NaN when it has none)."""
    try:
        return float(json.loads(loop_config.get("envelope.max_angle_deg", "NaN")))
    except (TypeError, ValueError):
        return math.nan

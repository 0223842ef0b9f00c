"""Typed configuration of the edge runtime (``stlstm-run``), one dataclass per stage.

Everything is passed explicitly: nothing here reads the environment or a file at import time.
The CLI builds a :class:`RunConfig` from its flags; a library user (``stlstm-bench``, tests)
builds the pieces it needs. ``flatten(config)`` is what the MCAP log stores as metadata, and
``stlstm-replay`` reads the envelope configuration back from there.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

from .angle import AngleError, check_steering_ratio
from .errors import UsageError

_Config = typing.TypeVar("_Config", bound="DataclassInstance")

RUNTIME_DIR = Path(__file__).resolve().parent.parent  # runtime/, above core/
DEFAULT_MODEL_PATH = RUNTIME_DIR / "assets" / "stlstm-edge.onnx"
DEFAULT_DBC_PATH = RUNTIME_DIR / "steering.dbc"
DEFAULT_CAN_INTERFACE = "socketcan"
DEFAULT_CAN_CHANNEL = "vcan0"

GRAPH_OPT_LEVELS = ("disable", "basic", "extended", "all")
SOURCE_KINDS = ("synthetic", "camera", "video", "images", "comma", "udacity", "udacity-ch2")


class ConfigError(UsageError):
    """A configuration value out of its range (the message names the field and the range); the
    values come from flags, so a usage error (exit status 2)."""


@dataclass(frozen=True)
class Range:
    """An allowed numeric range, written once and used by the config checks and the CLI flags.

    ``lo``/``hi`` inclusive unless ``lo_open``/``hi_open``; ``integer``: whole numbers only.
    NaN and infinities are never in a range.
    """

    lo: float
    hi: float
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False
    unit: str = ""

    def __str__(self) -> str:
        lo = f"{'(' if self.lo_open else '['}{_fmt(self.lo)}"
        hi = f"{_fmt(self.hi)}{')' if self.hi_open else ']'}"
        kind = "an integer" if self.integer else "a number"
        return f"{kind} in {lo}, {hi}{' ' + self.unit if self.unit else ''}"

    def contains(self, value: object) -> bool:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if not math.isfinite(value) or (self.integer and value != int(value)):
            return False
        above = value > self.lo if self.lo_open else value >= self.lo
        below = value < self.hi if self.hi_open else value <= self.hi
        return above and below

    def check(self, name: str, value: object) -> None:
        """Raise ConfigError ``NAME VALUE: allowed ...`` unless ``value`` is in the range."""
        if not self.contains(value):
            raise ConfigError(f"{name} {value!r}: allowed {self}")


def _fmt(x: float) -> str:
    return f"{int(x)}" if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


# The ranges (each written once; the CLI flags parse with the same ones, see runtime/cliargs.py).
THREADS = Range(0, 64, integer=True)  # 0: onnxruntime's default
WARMUP_RUNS = Range(0, 1000, integer=True)
RATE_HZ = Range(0, 1000, unit="Hz")  # playback rate; 0: as fast as possible
SEED = Range(0, 2**32 - 1, integer=True)
SYNTHETIC_FRAMES = Range(1, 10_000_000, integer=True)
MAX_FRAMES = Range(1, 10**12, integer=True)
DURATION_S = Range(0, 10**7, lo_open=True, unit="s")
MAX_ANGLE_DEG = Range(0, 3600, lo_open=True, unit="deg")  # and within the DBC (checked at set-up)
MAX_RATE_DEG_S = Range(0, 100_000, lo_open=True, unit="deg/s")
# The command deadline in frame periods: above 1 (a command per frame must fit), at most 2 (a
# missing result goes unnoticed for at most two periods: 100 ms at 20 Hz).
DEADLINE_PERIODS = Range(1, 2, lo_open=True, unit="frame periods")
MAX_LATENCY_PERIODS = Range(0, 2, lo_open=True, unit="frame periods")
END_COMMANDS = Range(1, 100, integer=True)
RT_PRIORITY = Range(3, 98, integer=True)  # SCHED_FIFO; the loop's other threads get 1-2 less
RECOVER_FRAMES = Range(1, 1000, integer=True)
TIMEOUT_S = Range(0, 3600, unit="s")
BACKOFF_S = Range(0, 10, lo_open=True, unit="s")
CHUNK_BYTES = Range(1024, 64 * 2**20, integer=True, unit="bytes")
FLUSH_PERIOD_S = Range(0, 60, lo_open=True, unit="s")
JPEG_QUALITY = Range(1, 100, integer=True)
QUEUE_RECORDS = Range(1, 100_000, integer=True)
MAX_LOG_MB = Range(1, 10**7, unit="MB")
MIN_FREE_MB = Range(0, 10**7, unit="MB")
BITRATE = Range(1, 20_000_000, integer=True, unit="bit/s")  # CAN (FD data phase: up to 20 M)
STEERING_RATIO = Range(0, 100, lo_open=True)  # steering-wheel / road-wheel angle (cars: 10-20)
COMPRESSIONS = ("zstd", "lz4", "none")


@dataclass(frozen=True)
class SessionConfig:
    """How the onnxruntime session is built (``stlstm.runtime.session``)."""

    intra_op_threads: int = 2
    inter_op_threads: int = 1
    graph_optimization: str = "all"  # one of GRAPH_OPT_LEVELS
    warmup_runs: int = 1
    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    # ORT's intra-op threads spin-wait after each run by default. Off here: the streaming split
    # has two sessions (two pools) beside the source thread on a small CPU, and spinning pools
    # steal the cores the next frame needs.
    allow_spinning: bool = False
    mem_arena: bool = True  # onnxruntime's CPU memory arena (enable_cpu_mem_arena)
    # The streaming tail's frame-only part on a thread of its own (the perception thread's
    # priority, one intra-op thread) beside the rest and the next head (runtime/tail_split.py,
    # runner.StreamingRunner).
    tail_thread: bool = False
    # For the profiler, the bench and the exporter (None: off): onnxruntime's per-operator
    # profile written with this file prefix, and the optimised graph it runs written here.
    profile_prefix: str | None = None
    optimized_model_path: str | None = None

    def __post_init__(self) -> None:
        if self.graph_optimization not in GRAPH_OPT_LEVELS:
            raise ConfigError(
                f"graph_optimization must be one of {', '.join(GRAPH_OPT_LEVELS)}, "
                f"found {self.graph_optimization!r}"
            )
        THREADS.check("intra_op_threads", self.intra_op_threads)
        THREADS.check("inter_op_threads", self.inter_op_threads)
        WARMUP_RUNS.check("warmup_runs", self.warmup_runs)


@dataclass(frozen=True)
class EnvelopeConfig:
    """The safety envelope between the model and the bus (``stlstm.runtime.envelope``).

    ``max_rate_deg_per_s`` limits the change of the commanded angle per second of *bus* time
    (the monotonic time between the commands actually sent), so a fast or slow source cannot
    exceed it. ``stale_after_periods`` is the command deadline: a fresh result is due within
    that many frame periods of the previous command, else the inactive command goes out. The
    command falls back to inactive too when the output is not finite, when inference raises,
    when a CAN send failed; it returns to active after ``recover_after_frames`` consecutive
    good frames.

    The limits are in the bus's quantity, the **steering-wheel** angle (degrees, positive =
    left; ``stlstm.runtime.core.angle``), applied after a road-wheel model's output was converted.
    Defaults: 180 deg (half a turn of the wheel) and 200 deg/s. They leave the drives this
    project plays alone (the Udacity CH2 driver: at most 45 deg and 69 deg/s; the synthetic car,
    whose hairpins need up to 168 deg, changes faster than 200 deg/s on 0.1 % of its frames) and
    stop what no lane-keeping command needs: a full turn, or a jump of 10 deg in one 50 ms frame.
    """

    max_angle_deg: float = 180.0
    max_rate_deg_per_s: float = 200.0
    stale_after_periods: float = 1.5
    recover_after_frames: int = 5
    # the limit enforced on the sender's clock is max_rate x rate_margin: a receiver that
    # checks max_rate on its own arrival times over a 250 ms span sees at most max_rate while
    # its arrival jitter stays within 250 ms x (1 / margin - 1) / 2 = 31 ms at each end
    rate_margin: float = 0.8
    start_angle_deg: float = 0.0  # where the rate limiter starts (wheel assumed straight)

    def __post_init__(self) -> None:
        MAX_ANGLE_DEG.check("max_angle_deg", self.max_angle_deg)
        MAX_RATE_DEG_S.check("max_rate_deg_per_s", self.max_rate_deg_per_s)
        DEADLINE_PERIODS.check("stale_after_periods", self.stale_after_periods)
        RECOVER_FRAMES.check("recover_after_frames", self.recover_after_frames)
        Range(0.1, 1.0).check("rate_margin", self.rate_margin)
        Range(-self.max_angle_deg, self.max_angle_deg, unit="deg").check(
            "start_angle_deg", self.start_angle_deg
        )


@dataclass(frozen=True)
class CanConfig:
    """The CAN side (``stlstm.runtime.can_tx``).

    ``interface``/``channel`` None: python-can's own configuration decides (config file,
    ``CAN_INTERFACE``/``CAN_CHANNEL``), falling back to socketcan / vcan0; ``context``: the
    section of python-can's config file (and ``CAN_CONFIG_<context>``) to read. ``bitrate``,
    ``fd``, ``data_bitrate`` and ``bus_args`` (backend options, ``(key, value)`` strings cast
    as python-can's own CLI casts them) go to ``can.Bus`` when given. After a bus error
    the bus is reopened after ``reopen_backoff_initial_s``, doubling up to
    ``reopen_backoff_max_s``: commands are back at most that long after the bus is usable.
    """

    interface: str | None = None
    channel: str | None = None
    context: str | None = None
    bitrate: int | None = None
    fd: bool = False
    data_bitrate: int | None = None
    bus_args: tuple[tuple[str, str], ...] = ()
    dbc_path: str = str(DEFAULT_DBC_PATH)
    send_timeout_s: float = 0.01
    reopen_backoff_initial_s: float = 0.02
    reopen_backoff_max_s: float = 0.1

    def __post_init__(self) -> None:
        if self.bitrate is not None:
            BITRATE.check("bitrate", self.bitrate)
        if self.data_bitrate is not None:
            BITRATE.check("data_bitrate", self.data_bitrate)
            if not self.fd:
                raise ConfigError("data_bitrate: a data-phase bitrate needs CAN FD (--fd)")
        for key, _ in self.bus_args:
            if not key.isidentifier():
                raise ConfigError(
                    f"bus_args: {key!r} is not a backend option name "
                    f"(KEY=VALUE, KEY a python identifier)"
                )
        Range(0, 1, unit="s").check("send_timeout_s", self.send_timeout_s)
        BACKOFF_S.check("reopen_backoff_max_s", self.reopen_backoff_max_s)
        Range(0, self.reopen_backoff_max_s, lo_open=True, unit="s").check(
            "reopen_backoff_initial_s", self.reopen_backoff_initial_s
        )


@dataclass(frozen=True)
class LogConfig:
    """The MCAP recorder (``stlstm.runtime.log.writer``); ``path`` None: no recording.

    ``path``: the first file. ``auto_name``: ``path`` is a generated default name that may be
    changed when it already exists (two runs started in the same second). ``max_file_mb``:
    rotate to ``<stem>-NNN.mcap`` when a file reaches this size (None: one file). Logging stops
    (the run goes on steering, or stops when ``stop_on_error``) when the file system has less
    than ``min_free_mb`` left or a write fails. ``queue_records``: steps waiting for the writer
    thread; beyond that, records are dropped and counted.
    """

    path: str | None = None
    auto_name: bool = False
    # 64 KiB: a kill loses <= ~0.13 s of a 20 Hz run (256 KiB: ~0.46 s) for ~6 % more bytes
    # and no measurable writer CPU (tools/experiments/log_cost.py)
    chunk_size_bytes: int = 64 * 1024
    flush_period_s: float = 1.0  # a killed process loses at most about this much
    jpeg_quality: int = 90
    compression: str = "zstd"  # one of COMPRESSIONS
    queue_records: int = 64
    max_file_mb: float | None = 512.0
    min_free_mb: float = 200.0
    stop_on_error: bool = False

    def __post_init__(self) -> None:
        if self.compression not in COMPRESSIONS:
            raise ConfigError(
                f"compression {self.compression!r}: allowed one of {', '.join(COMPRESSIONS)}"
            )
        CHUNK_BYTES.check("chunk_size_bytes", self.chunk_size_bytes)
        FLUSH_PERIOD_S.check("flush_period_s", self.flush_period_s)
        JPEG_QUALITY.check("jpeg_quality", self.jpeg_quality)
        QUEUE_RECORDS.check("queue_records", self.queue_records)
        if self.max_file_mb is not None:
            MAX_LOG_MB.check("max_file_mb", self.max_file_mb)
        MIN_FREE_MB.check("min_free_mb", self.min_free_mb)


@dataclass(frozen=True)
class SourceConfig:
    """Where frames come from (``stlstm.runtime.sources.files``).

    ``rate_hz`` None: a recording plays at its recorded rate (images: the model's frame rate);
    0: as fast as possible, no frame dropped (offline runs); > 0: that rate.
    """

    kind: str = "synthetic"  # one of SOURCE_KINDS
    path: str = ""  # file / folder / camera index or /dev/videoN
    rate_hz: float | None = None
    camera_format: str | None = None  # force a V4L2 pixel format (fourcc, "YUYV", "MJPG")
    synthetic_seed: int = 0
    synthetic_frames: int = 600

    def __post_init__(self) -> None:
        if self.kind not in SOURCE_KINDS:
            raise ConfigError(f"source kind must be one of {', '.join(SOURCE_KINDS)}")
        if self.rate_hz is not None:
            RATE_HZ.check("rate_hz", self.rate_hz)
        SEED.check("synthetic_seed", self.synthetic_seed)
        SYNTHETIC_FRAMES.check("synthetic_frames", self.synthetic_frames)
        if self.camera_format is not None and not 1 <= len(self.camera_format) <= 4:
            raise ConfigError(
                f"camera_format {self.camera_format!r}: allowed a fourcc of 1-4 "
                f"characters (YUYV, MJPG)"
            )


@dataclass(frozen=True)
class LoopConfig:
    """The streaming loop (``stlstm.runtime.loop``).

    ``stream``: use the model's streaming split when it has one (False: the unrolled graph).
    The run ends after ``max_frames`` processed frames or ``duration_s`` seconds, whichever
    comes first (None: no limit), or at the end of a recording. ``max_latency_periods``: a
    result whose frame was captured longer ago than this many frame periods when its command
    is decided is late (sent inactive). ``end_commands``: inactive commands sent one period
    apart when the run ends, whatever ends it. ``rt_priority``: run the loop's threads under
    SCHED_FIFO (control at this priority, perception and source one below, the log writer two
    below), so that other processes cannot delay a command (None: the normal scheduler).

    ``steering_ratio``: this car's steering-wheel angle / road-wheel angle. The bus carries the
    DBC's quantity (the steering-wheel angle); a model of the road-wheel angle is converted with
    it (``stlstm.runtime.core.angle``) and refused without it. None: no conversion possible.
    """

    stream: bool = True
    max_frames: int | None = None
    duration_s: float | None = None
    first_frame_timeout_s: float = 2.0  # before the first frame (camera start-up): not stale yet
    max_latency_periods: float = 1.0
    end_commands: int = 2
    rt_priority: int | None = None
    envelope: EnvelopeConfig = field(default_factory=EnvelopeConfig)
    log_images: bool = True  # JPEG of every frame into the MCAP (the model input is always logged)
    steering_ratio: float | None = None

    def __post_init__(self) -> None:
        try:
            check_steering_ratio(self.steering_ratio, "steering_ratio")
        except AngleError as exc:
            raise ConfigError(str(exc)) from None
        if self.max_frames is not None:
            MAX_FRAMES.check("max_frames", self.max_frames)
        if self.duration_s is not None:
            DURATION_S.check("duration_s", self.duration_s)
        TIMEOUT_S.check("first_frame_timeout_s", self.first_frame_timeout_s)
        MAX_LATENCY_PERIODS.check("max_latency_periods", self.max_latency_periods)
        END_COMMANDS.check("end_commands", self.end_commands)
        if self.rt_priority is not None:
            RT_PRIORITY.check("rt_priority", self.rt_priority)


@dataclass(frozen=True)
class RunConfig:
    """Everything ``stlstm-run`` needs."""

    model_path: str = str(DEFAULT_MODEL_PATH)
    source: SourceConfig = field(default_factory=SourceConfig)
    session: SessionConfig = field(default_factory=SessionConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    can: CanConfig = field(default_factory=CanConfig)
    log: LogConfig = field(default_factory=LogConfig)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    def to_flat(self) -> dict[str, str]:
        return flatten(self)


def flatten(config: DataclassInstance) -> dict[str, str]:
    """A config dataclass as dotted ``section.field`` keys to JSON-encoded values (MCAP
    metadata is str -> str)."""
    return _flatten(dataclasses.asdict(config))


def from_flat(cls: type[_Config], flat: dict[str, str], prefix: str = "") -> _Config:
    """A config dataclass back from ``flatten`` output (for replay): keys ``prefix`` + dotted
    field names; missing keys keep their defaults, unknown keys are ignored."""
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, object] = {}
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            kwargs[f.name] = from_flat(hint, flat, f"{prefix}{f.name}.")
        elif prefix + f.name in flat:
            value = json.loads(flat[prefix + f.name])
            kwargs[f.name] = tuple(value) if isinstance(value, list) else value
    return cls(**kwargs)


def envelope_from_flat(flat: dict[str, str], prefix: str = "envelope.") -> EnvelopeConfig:
    """The envelope configuration back from ``flatten(LoopConfig)`` output."""
    return from_flat(EnvelopeConfig, flat, prefix)


def _flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = json.dumps(value)
    return out

"""The live camera source: a V4L2 device (``sources.v4l2``) behind :class:`FrameSource`.

:class:`CameraSource` asks the camera for the model's size and rate and takes what it gives:

- **Negotiation** (:func:`negotiate`): of the pixel formats the device offers, those this
  module converts (:data:`CONVERTERS`: packed RGB/BGR, YUYV/UYVY/YVYU, NV12/NV21/YU12/YV12,
  RGB565, 8-bit Bayer, MJPEG/JPEG, grey); of their frame sizes and intervals, the choice that
  (1) reaches the model's frame rate, (2) is at least the requested size (downscaling, never
  upscaling), (3) is the smallest such, (4) needs the cheapest conversion. ``--camera-format``
  forces a format. The driver's answer to ``S_FMT``/``S_PARM`` is what counts: any size is fine
  (preprocessing crops and resizes), any rate is logged. :class:`Negotiated` records it all
  (device, driver, card, bus, format, size, rate, what was asked, the timestamp clock); the CLI
  prints it at start-up and writes it as MCAP metadata (``stlstm.camera``).
- **Timestamps from the driver**: ``Frame.t_ns`` and ``Frame.capture_ns`` are the V4L2 buffer
  timestamp when the driver stamps with ``CLOCK_MONOTONIC`` (uvcvideo, vivid and most others:
  the same clock as ``time.monotonic_ns()``), so frame age and frame→CAN latency run from
  capture; otherwise (or for a timestamp in the future) the dequeue time, said so in
  ``Negotiated.timestamps``.
- **A camera that stops delivering** (no frame for ``stall_timeout_s``, or an error such as
  ``ENODEV`` when it is unplugged): the source closes the device and reopens it with bounded
  exponential backoff (``reopen_backoff_initial_s`` doubling up to ``reopen_backoff_max_s``)
  for as long as the run lasts, and logs each step as an event (``take_events``). Meanwhile it
  delivers nothing: the loop's own deadline sends the inactive command (the fail-safe is the
  loop's, not the camera's), and frames flowing again make it active again.
- **At start-up** a missing, busy, inaccessible or non-capture device, or one without a
  convertible format, is a :class:`SourceError` with one line saying which and what to do.

``stlstm-run --list-cameras`` is :func:`list_cameras` / :func:`format_camera_list`. The device
is reached through ``open_device`` (default :class:`~stlstm.runtime.sources.v4l2.V4l2Device`);
tests pass a fake with the same methods (``tests/runtime/test_camera.py``).
"""

from __future__ import annotations

import errno
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from ..core.errors import StlstmError
from . import v4l2
from .base import Frame, FrameSource, SourceError

# ---------------------------------------------------------------- pixel conversion


class ConversionError(StlstmError, ValueError):
    """A buffer that does not hold a whole frame of its format (short, corrupt JPEG)."""


def _plane(data: bytes, fmt: v4l2.PixelFormat, bytes_per_px: int) -> np.ndarray:
    """A packed (H, W, bytes_per_px) view of a buffer, honouring ``bytes_per_line``."""
    h, w, bpl = fmt.height_px, fmt.width_px, fmt.bytes_per_line or fmt.width_px * bytes_per_px
    if len(data) < bpl * (h - 1) + w * bytes_per_px:
        raise ConversionError(f"{len(data)} bytes, a {w}x{h} {fmt.fourcc} frame needs {bpl * h}")
    rows = np.frombuffer(data, np.uint8, count=min(len(data), bpl * h) // bpl * bpl)
    rows = rows.reshape(-1, bpl)[:h, : w * bytes_per_px]
    if rows.shape[0] < h:
        raise ConversionError(f"{len(data)} bytes: {rows.shape[0]} of {h} rows")
    return rows.reshape(h, w, bytes_per_px)


def _yuv420(data: bytes, fmt: v4l2.PixelFormat, semi_planar: bool) -> np.ndarray:
    """Y plane then chroma (NV12/NV21: one interleaved plane; YU12/YV12: two) as the
    contiguous (3H/2, W) array OpenCV converts."""
    h, w = fmt.height_px, fmt.width_px
    bpl = fmt.bytes_per_line or w
    if h % 2 or w % 2:
        raise ConversionError(f"4:2:0 needs an even size, found {w}x{h}")
    chroma_bpl = bpl if semi_planar else bpl // 2
    need = bpl * h + chroma_bpl * h // 2 * (1 if semi_planar else 2)
    if len(data) < need:
        raise ConversionError(f"{len(data)} bytes, a {w}x{h} {fmt.fourcc} frame needs {need}")
    buf = np.frombuffer(data, np.uint8, count=need)
    y = buf[: bpl * h].reshape(h, bpl)[:, :w]
    rest = buf[bpl * h :]
    if semi_planar:
        c = rest.reshape(h // 2, bpl)[:, :w]
        return np.ascontiguousarray(np.concatenate([y, c]))
    half = chroma_bpl * h // 2
    u = rest[:half].reshape(h // 2, chroma_bpl)[:, : w // 2].reshape(-1)
    v = rest[half:].reshape(h // 2, chroma_bpl)[:, : w // 2].reshape(-1)
    return np.concatenate([y.reshape(-1), u, v]).reshape(h * 3 // 2, w)


def _cvt(code: int, bytes_per_px: int) -> Callable[[bytes, v4l2.PixelFormat], np.ndarray]:
    def convert(data: bytes, fmt: v4l2.PixelFormat) -> np.ndarray:
        plane = _plane(data, fmt, bytes_per_px)
        return cv2.cvtColor(plane[:, :, 0] if bytes_per_px == 1 else plane, code)

    return convert


def _channels(order: tuple[int, int, int], bytes_per_px: int) -> Callable:
    def convert(data: bytes, fmt: v4l2.PixelFormat) -> np.ndarray:
        return np.ascontiguousarray(_plane(data, fmt, bytes_per_px)[:, :, list(order)])

    return convert


def _cvt420(code: int, semi_planar: bool) -> Callable:
    def convert(data: bytes, fmt: v4l2.PixelFormat) -> np.ndarray:
        return cv2.cvtColor(_yuv420(data, fmt, semi_planar), code)

    return convert


def _jpeg(data: bytes, fmt: v4l2.PixelFormat) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if bgr is None:
        raise ConversionError(f"{len(data)} bytes that do not decode as JPEG")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# Limited-range luma (16..235) to full range, for grey cameras that say "limited range".
_LIMITED_TO_FULL = np.clip(np.round((np.arange(256) - 16) * 255.0 / 219.0), 0, 255).astype(np.uint8)


def _grey(data: bytes, fmt: v4l2.PixelFormat) -> np.ndarray:
    """8-bit luma, full range (what vivid and monochrome sensors give), stretched from 16..235
    when the driver says limited range."""
    y = _plane(data, fmt, 1)[:, :, 0]
    if fmt.quantization == v4l2.QUANTIZATION_LIM_RANGE:
        y = _LIMITED_TO_FULL[y]
    return cv2.cvtColor(y, cv2.COLOR_GRAY2RGB)


@dataclass(frozen=True)
class Converter:
    """How one V4L2 pixel format becomes (H, W, 3) uint8 RGB; ``cost``: negotiation rank
    (lower first: no conversion, then packed YUV, planar YUV, 16-bit, Bayer, JPEG, grey)."""

    convert: Callable[[bytes, v4l2.PixelFormat], np.ndarray]
    cost: int


CONVERTERS: dict[str, Converter] = {
    "RGB3": Converter(_channels((0, 1, 2), 3), 0),
    "BGR3": Converter(_channels((2, 1, 0), 3), 0),
    # 32-bit formats, named by their bytes in memory (videodev2.h's "BGRA", ...)
    "AR24": Converter(_channels((2, 1, 0), 4), 1),
    "XR24": Converter(_channels((2, 1, 0), 4), 1),
    "AB24": Converter(_channels((0, 1, 2), 4), 1),
    "XB24": Converter(_channels((0, 1, 2), 4), 1),
    "BA24": Converter(_channels((1, 2, 3), 4), 1),
    "BX24": Converter(_channels((1, 2, 3), 4), 1),
    "RA24": Converter(_channels((3, 2, 1), 4), 1),
    "RX24": Converter(_channels((3, 2, 1), 4), 1),
    "YUYV": Converter(_cvt(cv2.COLOR_YUV2RGB_YUYV, 2), 2),
    "UYVY": Converter(_cvt(cv2.COLOR_YUV2RGB_UYVY, 2), 2),
    "YVYU": Converter(_cvt(cv2.COLOR_YUV2RGB_YVYU, 2), 2),
    "NV12": Converter(_cvt420(cv2.COLOR_YUV2RGB_NV12, True), 3),
    "NV21": Converter(_cvt420(cv2.COLOR_YUV2RGB_NV21, True), 3),
    "YU12": Converter(_cvt420(cv2.COLOR_YUV2RGB_I420, False), 3),
    "YV12": Converter(_cvt420(cv2.COLOR_YUV2RGB_YV12, False), 3),
    "RGBP": Converter(_cvt(cv2.COLOR_BGR5652RGB, 2), 4),
    "BA81": Converter(_cvt(cv2.COLOR_BayerBGGR2RGB, 1), 5),
    "GBRG": Converter(_cvt(cv2.COLOR_BayerGBRG2RGB, 1), 5),
    "GRBG": Converter(_cvt(cv2.COLOR_BayerGRBG2RGB, 1), 5),
    "RGGB": Converter(_cvt(cv2.COLOR_BayerRGGB2RGB, 1), 5),
    "MJPG": Converter(_jpeg, 6),
    "JPEG": Converter(_jpeg, 6),
    "GREY": Converter(_grey, 9),  # last: the model loses its colours
}


def convert_frame(data: bytes, fmt: v4l2.PixelFormat) -> np.ndarray:
    """One buffer of ``fmt`` as (H, W, 3) uint8 RGB; raises ConversionError."""
    converter = CONVERTERS.get(fmt.fourcc)
    if converter is None:
        raise ConversionError(f"pixel format {fmt.fourcc} is not converted here")
    return converter.convert(data, fmt)


# ---------------------------------------------------------------- negotiation


class CaptureDevice(Protocol):
    """What the camera source needs of a device: :class:`~stlstm.runtime.sources.v4l2.V4l2Device`'s
    methods (tests implement them over canned frames)."""

    path: str

    def capabilities(self) -> v4l2.DeviceCaps: ...
    def formats(self) -> list[v4l2.FormatDesc]: ...
    def frame_sizes(self, fmt: str) -> list[v4l2.SizeRange]: ...
    def frame_intervals(
        self, fmt: str, width_px: int, height_px: int
    ) -> list[v4l2.IntervalRange]: ...
    def set_format(self, fmt: str, width_px: int, height_px: int) -> v4l2.PixelFormat: ...
    def get_rate(self) -> v4l2.FrameRate: ...
    def set_rate(self, numerator: int, denominator: int) -> v4l2.FrameRate: ...
    def start(self, buffers: int = 4) -> None: ...
    def read(self, timeout_s: float) -> v4l2.RawFrame | None: ...
    def close(self) -> None: ...


@dataclass(frozen=True)
class CameraRequest:
    """What to ask a camera for: the model's size (after its crop) and frame rate."""

    width_px: int
    height_px: int
    rate_hz: float
    pixel_format: str | None = None  # force this fourcc (--camera-format)


@dataclass(frozen=True)
class Mode:
    """One (format, size, frame interval) a camera can be set to."""

    fourcc: str
    width_px: int
    height_px: int
    interval: tuple[int, int] | None  # (numerator, denominator) s; None: not enumerable

    @property
    def rate_hz(self) -> float | None:
        return self.interval[1] / self.interval[0] if self.interval else None


def _pick_interval(ranges: list[v4l2.IntervalRange], rate_hz: float) -> tuple[int, int] | None:
    """The frame interval nearest ``rate_hz`` from above (the slowest rate that reaches it),
    else the fastest there is."""
    options: list[tuple[int, int]] = []
    for r in ranges:
        if r.step_s is None:
            options.append(r.min_s)
        else:  # stepwise/continuous: the wanted period, clamped into the range
            lo, hi = r.max_rate_hz, r.min_rate_hz
            want = min(max(rate_hz, hi), lo) if lo else rate_hz
            options += [r.min_s, r.max_s, (1000, max(1, round(want * 1000)))]
    options = [o for o in options if o[0] > 0 and o[1] > 0]
    if not options:
        return None
    reaching = [o for o in options if o[1] / o[0] >= rate_hz * 0.999]
    return (
        min(reaching, key=lambda o: o[1] / o[0])
        if reaching
        else max(options, key=lambda o: o[1] / o[0])
    )


def _sized(device: CaptureDevice, formats: list[str], request: CameraRequest) -> list[Mode]:
    """Per convertible format and size range, the size nearest the request (no interval yet),
    best first: covering the request, then smallest (or, not covering, largest), then the
    cheapest conversion."""
    modes = []
    for fmt in formats:
        sizes = device.frame_sizes(fmt)
        if not sizes:  # the driver does not enumerate: ask for the request itself
            modes.append(Mode(fmt, request.width_px, request.height_px, None))
        for size in sizes:
            modes.append(Mode(fmt, *size.fit(request.width_px, request.height_px), None))

    def key(m: Mode) -> tuple:
        covers = m.width_px >= request.width_px and m.height_px >= request.height_px
        area = m.width_px * m.height_px
        return (not covers, area if covers else -area, CONVERTERS[m.fourcc].cost)

    return sorted(modes, key=key)


def choose_mode(device: CaptureDevice, formats: list[str], request: CameraRequest) -> Mode:
    """The best mode (module doc): the first of the sized modes, best first, whose frame
    intervals reach the model's rate (the slowest such); when none does, the fastest.

    Intervals are enumerated lazily, in that order: usually the first mode is the answer
    (cheap under an emulated CPU, where every ioctl counts)."""
    best: Mode | None = None
    for mode in _sized(device, formats, request):
        ivals = (
            device.frame_intervals(mode.fourcc, mode.width_px, mode.height_px)
            if mode.width_px
            else []
        )
        found = replace(mode, interval=_pick_interval(ivals, request.rate_hz))
        rate = found.rate_hz
        if rate is None or rate >= request.rate_hz * 0.999:
            return found
        if best is None or rate > (best.rate_hz or 0.0):
            best = found
    if best is None:
        raise ValueError("no mode to choose from")
    return best


@dataclass(frozen=True)
class Negotiated:
    """What a camera was asked for and what it gave (the MCAP's ``stlstm.camera`` metadata)."""

    device: str
    driver: str
    card: str
    bus_info: str
    fourcc: str
    format_description: str
    width_px: int
    height_px: int
    bytes_per_line: int
    colorspace: int  # V4L2_COLORSPACE_* (8: sRGB)
    quantization: int  # V4L2_QUANTIZATION_* (0: the default for the format, 1: full, 2: limited)
    rate_hz: float  # 0: the driver does not say
    rate_settable: bool
    requested_width_px: int
    requested_height_px: int
    requested_rate_hz: float
    requested_format: str
    timestamps: str = "driver (CLOCK_MONOTONIC)"  # or "dequeue time (...)" when not usable

    def line(self) -> str:
        """One line for the start-up message."""
        rate = f"{self.rate_hz:g} Hz" if self.rate_hz else "rate unknown"
        forced = f", format {self.requested_format}" if self.requested_format else ""
        return (
            f"{self.device}: {self.card} (driver {self.driver}, {self.bus_info}): "
            f"{self.fourcc} {self.width_px}x{self.height_px} at {rate} (asked for "
            f"{self.requested_width_px}x{self.requested_height_px} at "
            f"{self.requested_rate_hz:g} Hz{forced}); timestamps: {self.timestamps}"
        )

    def metadata(self) -> dict[str, str]:
        return {k: str(v) for k, v in asdict(self).items()}


def negotiate(device: CaptureDevice, request: CameraRequest) -> Negotiated:
    """Choose a mode, set it, and return what the driver set. Raises SourceError when the
    device has no convertible format (or not the one forced), OSError from the ioctls."""
    caps = device.capabilities()
    formats = {f.fourcc: f for f in device.formats()}
    where = f"camera {device.path} ({caps.card})"
    if request.pixel_format and request.pixel_format not in formats:
        raise SourceError(
            f"{where}: does not offer pixel format {request.pixel_format} (it "
            f"offers: {', '.join(formats) or 'none'})"
        )
    wanted = [request.pixel_format] if request.pixel_format else list(formats)
    usable = [f for f in wanted if f in CONVERTERS]
    if not usable:
        if request.pixel_format:
            raise SourceError(
                f"{where}: pixel format {request.pixel_format} is not converted "
                f"here (stlstm converts: {', '.join(CONVERTERS)})"
            )
        raise SourceError(
            f"{where}: none of its pixel formats ({', '.join(formats) or 'none'}) "
            f"can be converted (stlstm converts: {', '.join(CONVERTERS)})"
        )
    mode = choose_mode(device, usable, request)
    got = device.set_format(mode.fourcc, mode.width_px, mode.height_px)
    if got.fourcc not in CONVERTERS:
        raise SourceError(
            f"{where}: asked for {mode.fourcc}, the driver set {got.fourcc}, "
            f"which is not converted here"
        )
    rate = device.get_rate()
    if rate.settable and mode.interval is not None:
        rate = device.set_rate(*mode.interval)
    desc = formats.get(got.fourcc)
    return Negotiated(
        device=device.path,
        driver=caps.driver,
        card=caps.card,
        bus_info=caps.bus_info,
        fourcc=got.fourcc,
        format_description=desc.description if desc else "",
        width_px=got.width_px,
        height_px=got.height_px,
        bytes_per_line=got.bytes_per_line,
        colorspace=got.colorspace,
        quantization=got.quantization,
        rate_hz=rate.rate_hz,
        rate_settable=rate.settable,
        requested_width_px=request.width_px,
        requested_height_px=request.height_px,
        requested_rate_hz=request.rate_hz,
        requested_format=request.pixel_format or "",
    )


# ---------------------------------------------------------------- errors in words


def device_path(device: str) -> str:
    """``"0"`` -> ``/dev/video0``; a path stays as it is."""
    return f"/dev/video{device}" if device.isdigit() else device


def describe_os_error(path: str, exc: OSError) -> str:
    """An errno from opening or using a camera, in words with what to do."""
    code = exc.errno
    if code == errno.ENOENT:
        return f"no such device {path} ({_found_hint()})"
    if code == errno.EACCES:
        return (
            f"permission denied on {path} (join the 'video' group: sudo usermod -aG video "
            f"$USER, then log in again)"
        )
    if code == errno.EBUSY:
        return f"busy: another process is capturing from it (fuser -v {path} names it)"
    if code in (errno.ENODEV, errno.ENXIO):
        return "gone (unplugged, or its driver was unloaded)"
    if code == errno.ENOTTY:
        return f"{path} is not a V4L2 device"
    return f"{path}: {exc.strerror or exc}"


def _found_hint(dev_dir: str | Path = "/dev") -> str:
    nodes = v4l2.video_nodes(dev_dir)
    if not nodes:
        return "no /dev/video* device at all: is the camera plugged in? stlstm-run --list-cameras"
    return f"there are: {', '.join(str(n) for n in nodes)}; stlstm-run --list-cameras"


# ---------------------------------------------------------------- the source


@dataclass(frozen=True)
class CameraConfig:
    """A live V4L2 camera: which device, what to ask it, and how to ride out its faults."""

    device: str = "0"  # an index ("0") or a path ("/dev/video0")
    request: CameraRequest = CameraRequest(320, 240, 20.0)
    buffers: int = 4
    stall_timeout_s: float = 1.0  # streaming, no frame this long: closed and reopened
    first_frame_timeout_s: float = 3.0  # after (re)opening, before the stall timeout applies
    reopen_backoff_initial_s: float = 0.1
    reopen_backoff_max_s: float = 2.0
    max_future_ns: int = 5_000_000  # a driver timestamp later than now by more: not usable


Opener = Callable[[str], CaptureDevice]
EventSink = Callable[[str, str], None]


class CameraSource(FrameSource):
    """A live V4L2 camera (see the module doc); frames are RGB at the negotiated size."""

    live = True

    def __init__(
        self,
        config: CameraConfig,
        open_device: Opener = v4l2.V4l2Device,
        on_event: EventSink | None = None,
    ) -> None:
        self.path = device_path(config.device)
        super().__init__(f"camera {self.path}")
        self.config = config
        self._open_device = open_device
        self._on_event = on_event
        self._device: CaptureDevice | None = None
        self._i = 0
        self._reopens = 0
        self._lost_at: float | None = None  # monotonic s when the stream was lost
        self._reopen_at = 0.0
        self._backoff_s = config.reopen_backoff_initial_s
        self._last_frame_at = 0.0
        self._got_frame = False
        self._last_sequence: int | None = None
        self._lost_in_driver = 0
        self._quiet_until: dict[str, float] = {}
        self.stats = {"conversion_errors": 0, "driver_lost_frames": 0}
        try:
            self.negotiated = self._open()
        except OSError as exc:
            raise SourceError(f"camera {self.path}: {describe_os_error(self.path, exc)}") from None

    # -------------------------------------------------- FrameSource

    def describe(self) -> str:
        return self.negotiated.line()

    def metadata(self) -> dict[str, str]:
        return self.negotiated.metadata()

    def close(self) -> None:
        self._close_device()

    def _read_internal(self, timeout_s: float) -> Frame | None:
        if self._device is None:
            self._reopen_when_due(timeout_s)
            return None
        try:
            raw = self._device.read(timeout_s)
        except OSError as exc:
            self._lose("error", f"camera {self.path}: lost: {describe_os_error(self.path, exc)}")
            return None
        now = time.monotonic()
        if raw is None:
            limit = (
                self.config.stall_timeout_s
                if self._got_frame
                else self.config.first_frame_timeout_s
            )
            if now - self._last_frame_at >= limit:
                self._lose(
                    "warning",
                    f"camera {self.path}: stalled: no frame for "
                    f"{now - self._last_frame_at:.1f} s; closing it to reopen",
                )
            return None
        return self._frame(raw, now)

    # -------------------------------------------------- open, lose, reopen

    def _open(self) -> Negotiated:
        """Open, negotiate and start streaming; OSError/SourceError on failure (closed)."""
        device = self._open_device(self.path)
        try:
            caps = device.capabilities()
            if not caps.single_planar_capture:
                kind = (
                    "a multi-planar capture device (not supported)"
                    if caps.is_capture
                    else "not a video capture device"
                )
                raise SourceError(
                    f"camera {self.path}: {caps.card} ({caps.driver}) is {kind}; {_found_hint()}"
                )
            negotiated = negotiate(device, self.config.request)
            device.start(self.config.buffers)
        except BaseException:
            device.close()
            raise
        self._device = device
        self._got_frame = False
        self._last_frame_at = time.monotonic()
        self._last_sequence = None
        self._size = None  # a reopened camera may give another size; preprocessing copes
        return negotiated

    def _close_device(self) -> None:
        device, self._device = self._device, None
        if device is not None:
            device.close()

    def _lose(self, level: str, text: str) -> None:
        """The stream is gone or stuck: close it, schedule a reopen with backoff."""
        self._close_device()
        now = time.monotonic()
        if self._lost_at is None:
            self._lost_at = now
        self._reopen_at = now + self._backoff_s
        self._event(level, f"{text} (reopening in {self._backoff_s:.2f} s)")
        self._backoff_s = min(self._backoff_s * 2, self.config.reopen_backoff_max_s)

    def _reopen_when_due(self, timeout_s: float) -> None:
        wait_s = self._reopen_at - time.monotonic()
        if wait_s > 0:
            time.sleep(min(wait_s, timeout_s))
            return
        self._reopens += 1
        try:
            negotiated = self._open()
        except (OSError, SourceError) as exc:
            text = describe_os_error(self.path, exc) if isinstance(exc, OSError) else str(exc)
            self._lose("warning", f"camera {self.path}: reopen {self._reopens} failed: {text}")
            return
        gone_s = time.monotonic() - (self._lost_at or time.monotonic())
        self._event(
            "info",
            f"camera {self.path}: reopened (attempt {self._reopens}, "
            f"{gone_s:.1f} s after it was lost): {negotiated.line()}",
        )
        if replace(negotiated, timestamps="") != replace(self.negotiated, timestamps=""):
            self._event("warning", f"camera {self.path}: negotiated differently than at start")
        self.negotiated = negotiated

    # -------------------------------------------------- frames

    def _frame(self, raw: v4l2.RawFrame, now: float) -> Frame | None:
        seq_gap = 0 if self._last_sequence is None else raw.sequence - self._last_sequence - 1
        self._last_sequence = raw.sequence
        if seq_gap > 0:
            self._lost_in_driver += seq_gap
            self.stats["driver_lost_frames"] = self._lost_in_driver
            self._event_limited(
                "lost",
                "warning",
                f"camera {self.path}: {seq_gap} frame(s) "
                f"lost before sequence {raw.sequence} ({self._lost_in_driver} "
                f"so far; the driver had no free buffer, or the camera "
                f"skipped them)",
            )
        if raw.error:
            self._event_limited(
                "flag",
                "warning",
                f"camera {self.path}: buffer {raw.sequence} "
                f"flagged as an error by the driver; dropped",
            )
            return None
        n = self.negotiated
        fmt = v4l2.PixelFormat(
            n.fourcc,
            n.width_px,
            n.height_px,
            n.bytes_per_line,
            0,
            0,
            n.colorspace,
            0,
            n.quantization,
        )
        try:
            image = convert_frame(raw.data, fmt)
        except ConversionError as exc:
            self.stats["conversion_errors"] += 1
            self._event_limited(
                "convert", "warning", f"camera {self.path}: frame {raw.sequence} dropped: {exc}"
            )
            return None
        self._got_frame = True
        self._last_frame_at = now
        if self._lost_at is not None:
            self._event(
                "info",
                f"camera {self.path}: frames again, {now - self._lost_at:.1f} s "
                f"after the camera was lost",
            )
            self._lost_at = None
            self._backoff_s = self.config.reopen_backoff_initial_s
        t_ns = self._capture_ns(raw)
        frame = Frame(
            self._i, t_ns, self._checked(image, f"{self.name}: frame {self._i}"), capture_ns=t_ns
        )
        self._i += 1
        return frame

    def _capture_ns(self, raw: v4l2.RawFrame) -> int:
        """The driver's timestamp when it is on the monotonic clock and not in the future."""
        usable = (
            raw.monotonic and 0 < raw.timestamp_ns <= raw.dequeued_ns + self.config.max_future_ns
        )
        if usable:
            return raw.timestamp_ns
        why = "not CLOCK_MONOTONIC" if not raw.monotonic else "in the future"
        text = f"dequeue time (the driver's timestamps are {why})"
        if self.negotiated.timestamps != text:
            self.negotiated = replace(self.negotiated, timestamps=text)
            self._event("warning", f"camera {self.path}: frame times are the {text}")
        return raw.dequeued_ns

    def _event(self, level: str, text: str) -> None:
        self.post_event(level, text)
        if self._on_event is not None:
            self._on_event(level, text)

    def _event_limited(self, key: str, level: str, text: str, every_s: float = 1.0) -> None:
        now = time.monotonic()
        if now >= self._quiet_until.get(key, 0.0):
            self._quiet_until[key] = now + every_s
            self._event(level, text)


# ---------------------------------------------------------------- --list-cameras


@dataclass(frozen=True)
class FormatListing:
    """One format of a listed camera: its sizes with the fastest rate at each."""

    fourcc: str
    description: str
    converted: bool
    sizes: list[tuple[str, float]]  # (size label, max rate Hz; 0: not enumerated)


@dataclass(frozen=True)
class CameraListing:
    """One /dev/videoN node (``error``: why it could not be read)."""

    path: str
    caps: v4l2.DeviceCaps | None
    formats: list[FormatListing]
    error: str = ""


def list_cameras(
    dev_dir: str | Path = "/dev", open_device: Opener = v4l2.V4l2Device
) -> list[CameraListing]:
    """Every ``videoN`` node under ``dev_dir`` with its identity and, for capture nodes, its
    formats, sizes and rates. A node that cannot be opened is listed with the reason."""
    out = []
    for node in v4l2.video_nodes(dev_dir):
        try:
            device = open_device(str(node))
        except OSError as exc:
            out.append(CameraListing(str(node), None, [], describe_os_error(str(node), exc)))
            continue
        try:
            caps = device.capabilities()
            formats = _formats(device) if caps.single_planar_capture else []
            out.append(CameraListing(str(node), caps, formats))
        except OSError as exc:
            out.append(CameraListing(str(node), None, [], describe_os_error(str(node), exc)))
        finally:
            device.close()
    return out


def _formats(device: CaptureDevice) -> list[FormatListing]:
    """Every format; sizes and rates for those stlstm converts (the others by name only)."""
    listed = []
    for f in device.formats():
        sizes = []
        for size in device.frame_sizes(f.fourcc) if f.fourcc in CONVERTERS else []:
            w, h = size.min_width_px, size.min_height_px
            ivals = device.frame_intervals(f.fourcc, w, h)
            sizes.append((size.label(), max((i.max_rate_hz for i in ivals), default=0.0)))
        listed.append(FormatListing(f.fourcc, f.description, f.fourcc in CONVERTERS, sizes))
    return listed


def format_camera_list(cameras: list[CameraListing]) -> str:
    """The listing as text: devices grouped by card and bus like ``v4l2-ctl --list-devices``,
    then each capture node's formats that stlstm converts (``*``) with their sizes and fastest
    rates, and the names of the others."""
    if not cameras:
        return (
            "no V4L2 camera: there is no /dev/video* device (plugged in? a USB camera needs "
            "the uvcvideo module: lsmod | grep uvcvideo)"
        )
    groups: dict[str, list[CameraListing]] = {}
    for cam in cameras:
        key = f"{cam.caps.card} ({cam.caps.bus_info})" if cam.caps else "unreadable"
        groups.setdefault(key, []).append(cam)
    lines = []
    for key, cams in groups.items():
        lines.append(f"{key}:")
        for cam in cams:
            if cam.caps is None:
                lines.append(f"\t{cam.path}: {cam.error}")
                continue
            what = (
                "video capture"
                if cam.caps.single_planar_capture
                else (
                    "multi-planar capture (not supported)"
                    if cam.caps.is_capture
                    else "not a capture device"
                )
            )
            lines.append(f"\t{cam.path}: {what}, driver {cam.caps.driver} {cam.caps.version}")
            for f in (f for f in cam.formats if f.converted):
                sizes = " ".join(f"{label}@{rate:g}" if rate else label for label, rate in f.sizes)
                lines.append(f"\t  * {f.fourcc:<7} {f.description:<28} {sizes}")
            others = [f.fourcc for f in cam.formats if not f.converted]
            if others:
                lines.append(f"\t    also offered, not converted: {', '.join(others)}")
        lines.append("")
    capture = [c for c in cameras if c.caps is not None and c.caps.single_planar_capture]
    lines.append(
        f"{len(capture)} capture device(s); * = a pixel format stlstm-run converts; "
        "sizes as WxH@fastest Hz"
    )
    return "\n".join(lines)

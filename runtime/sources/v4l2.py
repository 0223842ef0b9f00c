"""The Linux V4L2 capture API, spoken directly: ioctls on ``/dev/videoN`` (stdlib only).

What :class:`stlstm.runtime.sources.camera.CameraSource` and ``stlstm-run --list-cameras``
need from the kernel, and nothing more: ``VIDIOC_QUERYCAP`` (driver, card, bus), the formats,
frame sizes and frame intervals a device offers (``VIDIOC_ENUM_FMT`` / ``ENUM_FRAMESIZES`` /
``ENUM_FRAMEINTERVALS``), setting and reading back the format and frame interval (``S_FMT`` /
``G_FMT``, ``S_PARM`` / ``G_PARM``), memory-mapped streaming (``REQBUFS``, ``QUERYBUF``,
``QBUF`` / ``DQBUF``, ``STREAMON`` / ``STREAMOFF``) with the driver's buffer timestamp,
sequence number and flags, and controls (``QUERYCTRL`` / ``G_CTRL`` / ``S_CTRL``).

Why not OpenCV's V4L2 backend (``cv2.CAP_V4L2``) for the capture: it waits for a frame up to a
process-wide ``OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT`` in whole seconds (10 by default, read once),
sets integer frame rates only, hides the device's name, formats and sizes, the buffer's
sequence number and its timestamp's clock (``CAP_PROP_POS_MSEC`` is the timestamp, without the
flags that say whether it is ``CLOCK_MONOTONIC``), and turns a busy or unplugged device into a
bare ``False`` plus a warning on stderr. Why not ``linuxpy`` (PyPI): GPL-3.0, which the edge
runtime's dependencies are not, and in beta. Pixel conversion and JPEG decoding stay with
OpenCV (``stlstm.runtime.sources.camera``).

The structures are those of ``linux/videodev2.h`` on 64-bit Linux (x86_64, aarch64); the ioctl
numbers are computed from their sizes the way ``_IOWR`` does. Errors are ``OSError`` with the
kernel's errno (``ENODEV``: unplugged, ``EBUSY``: another process streams, ``ENOTTY``: not a
V4L2 device); callers word them (``camera.py``).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import mmap
import os
import re
import select
import time
from ctypes import c_char, c_int32, c_int64, c_uint8, c_uint32, c_uint64
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from typing_extensions import Self

# ---------------------------------------------------------------- linux/videodev2.h

BUF_TYPE_VIDEO_CAPTURE = 1
MEMORY_MMAP = 1
FIELD_ANY, FIELD_NONE = 0, 1

CAP_VIDEO_CAPTURE = 0x00000001
CAP_VIDEO_CAPTURE_MPLANE = 0x00001000
CAP_STREAMING = 0x04000000
CAP_DEVICE_CAPS = 0x80000000
CAP_TIMEPERFRAME = 0x1000  # v4l2_captureparm.capability

QUANTIZATION_DEFAULT, QUANTIZATION_FULL_RANGE, QUANTIZATION_LIM_RANGE = 0, 1, 2

FMT_FLAG_COMPRESSED = 0x0001
FMT_FLAG_EMULATED = 0x0002

FRMSIZE_TYPE_DISCRETE, FRMSIZE_TYPE_CONTINUOUS, FRMSIZE_TYPE_STEPWISE = 1, 2, 3
FRMIVAL_TYPE_DISCRETE, FRMIVAL_TYPE_CONTINUOUS, FRMIVAL_TYPE_STEPWISE = 1, 2, 3

BUF_FLAG_ERROR = 0x00000040
BUF_FLAG_TIMESTAMP_MASK = 0x0000E000
BUF_FLAG_TIMESTAMP_MONOTONIC = 0x00002000
BUF_FLAG_TSTAMP_SRC_MASK = 0x00070000
BUF_FLAG_TSTAMP_SRC_SOE = 0x00010000

CTRL_FLAG_DISABLED = 0x0001
CTRL_FLAG_NEXT_CTRL = 0x80000000
CTRL_TYPE_NAMES = {
    1: "int",
    2: "bool",
    3: "menu",
    4: "button",
    5: "int64",
    6: "ctrl_class",
    7: "string",
    8: "bitmask",
    9: "intmenu",
}


class Capability(ctypes.Structure):
    _fields_ = [
        ("driver", c_char * 16),
        ("card", c_char * 32),
        ("bus_info", c_char * 32),
        ("version", c_uint32),
        ("capabilities", c_uint32),
        ("device_caps", c_uint32),
        ("reserved", c_uint32 * 3),
    ]


class FmtDesc(ctypes.Structure):
    _fields_ = [
        ("index", c_uint32),
        ("type", c_uint32),
        ("flags", c_uint32),
        ("description", c_char * 32),
        ("pixelformat", c_uint32),
        ("mbus_code", c_uint32),
        ("reserved", c_uint32 * 3),
    ]


class _FrmSizeDiscrete(ctypes.Structure):
    _fields_ = [("width", c_uint32), ("height", c_uint32)]


class _FrmSizeStepwise(ctypes.Structure):
    _fields_ = [
        ("min_width", c_uint32),
        ("max_width", c_uint32),
        ("step_width", c_uint32),
        ("min_height", c_uint32),
        ("max_height", c_uint32),
        ("step_height", c_uint32),
    ]


class _FrmSizeUnion(ctypes.Union):
    _fields_ = [("discrete", _FrmSizeDiscrete), ("stepwise", _FrmSizeStepwise)]


class FrmSizeEnum(ctypes.Structure):
    _fields_ = [
        ("index", c_uint32),
        ("pixel_format", c_uint32),
        ("type", c_uint32),
        ("u", _FrmSizeUnion),
        ("reserved", c_uint32 * 2),
    ]


class Fract(ctypes.Structure):
    _fields_ = [("numerator", c_uint32), ("denominator", c_uint32)]


class _FrmIvalStepwise(ctypes.Structure):
    _fields_ = [("min", Fract), ("max", Fract), ("step", Fract)]


class _FrmIvalUnion(ctypes.Union):
    _fields_ = [("discrete", Fract), ("stepwise", _FrmIvalStepwise)]


class FrmIvalEnum(ctypes.Structure):
    _fields_ = [
        ("index", c_uint32),
        ("pixel_format", c_uint32),
        ("width", c_uint32),
        ("height", c_uint32),
        ("type", c_uint32),
        ("u", _FrmIvalUnion),
        ("reserved", c_uint32 * 2),
    ]


class PixFormat(ctypes.Structure):
    _fields_ = [
        ("width", c_uint32),
        ("height", c_uint32),
        ("pixelformat", c_uint32),
        ("field", c_uint32),
        ("bytesperline", c_uint32),
        ("sizeimage", c_uint32),
        ("colorspace", c_uint32),
        ("priv", c_uint32),
        ("flags", c_uint32),
        ("ycbcr_enc", c_uint32),
        ("quantization", c_uint32),
        ("xfer_func", c_uint32),
    ]


class _FormatUnion(ctypes.Union):
    # raw_data[200]; the kernel's union also holds struct v4l2_window (pointers): 8-aligned.
    _fields_ = [("pix", PixFormat), ("raw_data", c_uint8 * 200), ("_align", c_uint64)]


class Format(ctypes.Structure):
    _fields_ = [("type", c_uint32), ("fmt", _FormatUnion)]


class CaptureParm(ctypes.Structure):
    _fields_ = [
        ("capability", c_uint32),
        ("capturemode", c_uint32),
        ("timeperframe", Fract),
        ("extendedmode", c_uint32),
        ("readbuffers", c_uint32),
        ("reserved", c_uint32 * 4),
    ]


class _StreamParmUnion(ctypes.Union):
    _fields_ = [("capture", CaptureParm), ("raw_data", c_uint8 * 200)]


class StreamParm(ctypes.Structure):
    _fields_ = [("type", c_uint32), ("parm", _StreamParmUnion)]


class RequestBuffers(ctypes.Structure):
    _fields_ = [
        ("count", c_uint32),
        ("type", c_uint32),
        ("memory", c_uint32),
        ("capabilities", c_uint32),
        ("flags", c_uint8),
        ("reserved", c_uint8 * 3),
    ]


class Timeval(ctypes.Structure):
    _fields_ = [("tv_sec", c_int64), ("tv_usec", c_int64)]


class Timecode(ctypes.Structure):
    _fields_ = [
        ("type", c_uint32),
        ("flags", c_uint32),
        ("frames", c_uint8),
        ("seconds", c_uint8),
        ("minutes", c_uint8),
        ("hours", c_uint8),
        ("userbits", c_uint8 * 4),
    ]


class _BufferM(ctypes.Union):
    _fields_ = [
        ("offset", c_uint32),
        ("userptr", ctypes.c_ulong),
        ("planes", ctypes.c_void_p),
        ("fd", c_int32),
    ]


class Buffer(ctypes.Structure):
    _fields_ = [
        ("index", c_uint32),
        ("type", c_uint32),
        ("bytesused", c_uint32),
        ("flags", c_uint32),
        ("field", c_uint32),
        ("timestamp", Timeval),
        ("timecode", Timecode),
        ("sequence", c_uint32),
        ("memory", c_uint32),
        ("m", _BufferM),
        ("length", c_uint32),
        ("reserved2", c_uint32),
        ("request_fd", c_int32),
    ]


class QueryCtrl(ctypes.Structure):
    _fields_ = [
        ("id", c_uint32),
        ("type", c_uint32),
        ("name", c_char * 32),
        ("minimum", c_int32),
        ("maximum", c_int32),
        ("step", c_int32),
        ("default_value", c_int32),
        ("flags", c_uint32),
        ("reserved", c_uint32 * 2),
    ]


class Control(ctypes.Structure):
    _fields_ = [("id", c_uint32), ("value", c_int32)]


_IOC_WRITE, _IOC_READ = 1, 2


def _ioc(direction: int, nr: int, struct: type | int) -> int:
    """``_IOC(dir, 'V', nr, sizeof(struct))`` of ``asm-generic/ioctl.h``."""
    size = struct if isinstance(struct, int) else ctypes.sizeof(struct)
    return (direction << 30) | (size << 16) | (ord("V") << 8) | nr


_RW = _IOC_READ | _IOC_WRITE
VIDIOC_QUERYCAP = _ioc(_IOC_READ, 0, Capability)
VIDIOC_ENUM_FMT = _ioc(_RW, 2, FmtDesc)
VIDIOC_G_FMT = _ioc(_RW, 4, Format)
VIDIOC_S_FMT = _ioc(_RW, 5, Format)
VIDIOC_REQBUFS = _ioc(_RW, 8, RequestBuffers)
VIDIOC_QUERYBUF = _ioc(_RW, 9, Buffer)
VIDIOC_QBUF = _ioc(_RW, 15, Buffer)
VIDIOC_DQBUF = _ioc(_RW, 17, Buffer)
VIDIOC_STREAMON = _ioc(_IOC_WRITE, 18, 4)
VIDIOC_STREAMOFF = _ioc(_IOC_WRITE, 19, 4)
VIDIOC_G_PARM = _ioc(_RW, 21, StreamParm)
VIDIOC_S_PARM = _ioc(_RW, 22, StreamParm)
VIDIOC_G_CTRL = _ioc(_RW, 27, Control)
VIDIOC_S_CTRL = _ioc(_RW, 28, Control)
VIDIOC_QUERYCTRL = _ioc(_RW, 36, QueryCtrl)
VIDIOC_ENUM_FRAMESIZES = _ioc(_RW, 74, FrmSizeEnum)
VIDIOC_ENUM_FRAMEINTERVALS = _ioc(_RW, 75, FrmIvalEnum)


def fourcc(code: str) -> int:
    """``v4l2_fourcc``: 'YUYV' -> its 32-bit code (shorter codes are padded with blanks)."""
    raw = code.ljust(4).encode("ascii")
    if len(raw) != 4:
        raise ValueError(f"a fourcc has 4 characters, found {code!r}")
    return raw[0] | raw[1] << 8 | raw[2] << 16 | raw[3] << 24


def fourcc_name(code: int) -> str:
    """The 4 characters of a fourcc code (trailing blanks dropped; '-BE' for big-endian)."""
    chars = bytes((code >> s) & 0x7F for s in (0, 8, 16, 24)).decode("ascii", "replace")
    return chars.rstrip() + ("-BE" if code & (1 << 31) else "")


# ---------------------------------------------------------------- plain data


@dataclass(frozen=True)
class DeviceCaps:
    """What ``VIDIOC_QUERYCAP`` says about a device node."""

    driver: str
    card: str
    bus_info: str
    version: str  # kernel version of the driver, "6.1.194"
    device_caps: int

    @property
    def is_capture(self) -> bool:
        return bool(self.device_caps & (CAP_VIDEO_CAPTURE | CAP_VIDEO_CAPTURE_MPLANE))

    @property
    def single_planar_capture(self) -> bool:
        return bool(self.device_caps & CAP_VIDEO_CAPTURE)

    @property
    def streaming(self) -> bool:
        return bool(self.device_caps & CAP_STREAMING)


@dataclass(frozen=True)
class FormatDesc:
    """One pixel format a device offers (``VIDIOC_ENUM_FMT``)."""

    fourcc: str
    description: str
    compressed: bool
    emulated: bool


@dataclass(frozen=True)
class SizeRange:
    """Frame sizes of one format: a discrete size (min = max, step 0) or a stepwise range."""

    min_width_px: int
    min_height_px: int
    max_width_px: int
    max_height_px: int
    step_width_px: int = 0
    step_height_px: int = 0

    @property
    def discrete(self) -> bool:
        return self.min_width_px == self.max_width_px and self.min_height_px == self.max_height_px

    def fit(self, width_px: int, height_px: int) -> tuple[int, int]:
        """The size of this range nearest to (width, height), at least that size if it can."""

        def one(want: int, lo: int, hi: int, step: int) -> int:
            value = min(max(want, lo), hi)
            if step > 1:
                value = lo + -(-(value - lo) // step) * step  # round up onto the grid
                value = min(value, hi - (hi - lo) % step)
            return value

        return (
            one(width_px, self.min_width_px, self.max_width_px, self.step_width_px),
            one(height_px, self.min_height_px, self.max_height_px, self.step_height_px),
        )

    def label(self) -> str:
        if self.discrete:
            return f"{self.min_width_px}x{self.min_height_px}"
        return (
            f"{self.min_width_px}x{self.min_height_px} to {self.max_width_px}x{self.max_height_px}"
        )


@dataclass(frozen=True)
class IntervalRange:
    """Frame intervals (seconds per frame, a fraction) of one format and size."""

    min_s: tuple[int, int]  # (numerator, denominator): the shortest interval (fastest rate)
    max_s: tuple[int, int]
    step_s: tuple[int, int] | None = None  # None: discrete (min = max)

    @property
    def max_rate_hz(self) -> float:
        return self.min_s[1] / self.min_s[0] if self.min_s[0] else 0.0

    @property
    def min_rate_hz(self) -> float:
        return self.max_s[1] / self.max_s[0] if self.max_s[0] else 0.0


@dataclass(frozen=True)
class PixelFormat:
    """The format a device is set to (``VIDIOC_G_FMT`` / ``S_FMT``)."""

    fourcc: str
    width_px: int
    height_px: int
    bytes_per_line: int
    size_image: int
    field: int
    colorspace: int
    ycbcr_enc: int
    quantization: int


@dataclass(frozen=True)
class FrameRate:
    """The frame interval a device is set to (``VIDIOC_G_PARM``); ``settable``: the driver
    has ``V4L2_CAP_TIMEPERFRAME`` (else the rate is its own and may be 0/unknown)."""

    numerator: int
    denominator: int
    settable: bool

    @property
    def rate_hz(self) -> float:
        return self.denominator / self.numerator if self.numerator else 0.0


@dataclass(frozen=True)
class ControlInfo:
    """One control (``VIDIOC_QUERYCTRL``)."""

    id: int
    name: str
    type: str
    minimum: int
    maximum: int
    default: int


@dataclass
class RawFrame:
    """One dequeued buffer: its bytes (a copy), the driver's sequence number, timestamp and
    flags. ``timestamp_ns`` is the driver's clock: ``CLOCK_MONOTONIC`` (= ``time.monotonic_ns()``)
    when ``monotonic``."""

    data: bytes
    sequence: int
    timestamp_ns: int
    flags: int
    dequeued_ns: int  # time.monotonic_ns() when DQBUF returned it

    @property
    def monotonic(self) -> bool:
        return self.flags & BUF_FLAG_TIMESTAMP_MASK == BUF_FLAG_TIMESTAMP_MONOTONIC

    @property
    def start_of_exposure(self) -> bool:
        return self.flags & BUF_FLAG_TSTAMP_SRC_MASK == BUF_FLAG_TSTAMP_SRC_SOE

    @property
    def error(self) -> bool:
        return bool(self.flags & BUF_FLAG_ERROR)


# ---------------------------------------------------------------- the device


def _text(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


class V4l2Device:
    """One open ``/dev/videoN`` (a context manager). Every method raises ``OSError`` with the
    kernel's errno; ``open`` too (``ENOENT``: no such node, ``EACCES``: not permitted)."""

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        self.fd = os.open(self.path, os.O_RDWR | os.O_NONBLOCK)
        self._maps: list[mmap.mmap] = []
        self._streaming = False
        self._poll: select.poll | None = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop streaming, unmap and close; never raises (the device may be gone already)."""
        if self.fd < 0:
            return
        with contextlib.suppress(OSError):
            self.stop()
        os.close(self.fd)
        self.fd = -1

    def _ioctl(self, request: int, arg: ctypes.Structure | ctypes.c_int) -> None:
        fcntl.ioctl(self.fd, request, arg, True)

    # -------------------------------------------------- identity and what it offers

    def capabilities(self) -> DeviceCaps:
        cap = Capability()
        self._ioctl(VIDIOC_QUERYCAP, cap)
        v = cap.version
        caps = cap.device_caps if cap.capabilities & CAP_DEVICE_CAPS else cap.capabilities
        return DeviceCaps(
            _text(cap.driver),
            _text(cap.card),
            _text(cap.bus_info),
            f"{v >> 16}.{(v >> 8) & 0xFF}.{v & 0xFF}",
            caps,
        )

    def formats(self) -> list[FormatDesc]:
        out = []
        for i in range(256):
            desc = FmtDesc(index=i, type=BUF_TYPE_VIDEO_CAPTURE)
            if not self._enum(VIDIOC_ENUM_FMT, desc):
                break
            out.append(
                FormatDesc(
                    fourcc_name(desc.pixelformat),
                    _text(desc.description),
                    bool(desc.flags & FMT_FLAG_COMPRESSED),
                    bool(desc.flags & FMT_FLAG_EMULATED),
                )
            )
        return out

    def frame_sizes(self, fmt: str) -> list[SizeRange]:
        out = []
        for i in range(256):
            size = FrmSizeEnum(index=i, pixel_format=fourcc(fmt))
            if not self._enum(VIDIOC_ENUM_FRAMESIZES, size):
                break
            if size.type == FRMSIZE_TYPE_DISCRETE:
                d = size.u.discrete
                out.append(SizeRange(d.width, d.height, d.width, d.height))
            else:
                s = size.u.stepwise
                step = size.type == FRMSIZE_TYPE_STEPWISE
                out.append(
                    SizeRange(
                        s.min_width,
                        s.min_height,
                        s.max_width,
                        s.max_height,
                        s.step_width if step else 1,
                        s.step_height if step else 1,
                    )
                )
                break  # a stepwise/continuous answer is the only one
        return out

    def frame_intervals(self, fmt: str, width_px: int, height_px: int) -> list[IntervalRange]:
        out = []
        for i in range(256):
            ival = FrmIvalEnum(index=i, pixel_format=fourcc(fmt), width=width_px, height=height_px)
            if not self._enum(VIDIOC_ENUM_FRAMEINTERVALS, ival):
                break
            if ival.type == FRMIVAL_TYPE_DISCRETE:
                d = ival.u.discrete
                out.append(
                    IntervalRange((d.numerator, d.denominator), (d.numerator, d.denominator))
                )
            else:
                s = ival.u.stepwise
                out.append(
                    IntervalRange(
                        (s.min.numerator, s.min.denominator),
                        (s.max.numerator, s.max.denominator),
                        (s.step.numerator, s.step.denominator),
                    )
                )
                break
        return out

    def _enum(self, request: int, arg: ctypes.Structure) -> bool:
        """One step of a VIDIOC_ENUM_* walk: False at its end (EINVAL)."""
        try:
            self._ioctl(request, arg)
        except OSError as exc:
            if exc.errno in (errno.EINVAL, errno.ENOTTY):
                return False
            raise
        return True

    # -------------------------------------------------- format and rate

    def get_format(self) -> PixelFormat:
        fmt = Format(type=BUF_TYPE_VIDEO_CAPTURE)
        self._ioctl(VIDIOC_G_FMT, fmt)
        return _pix(fmt.fmt.pix)

    def set_format(self, fmt: str, width_px: int, height_px: int) -> PixelFormat:
        """Ask for a format; returns what the driver set (it may change size or format)."""
        f = Format(type=BUF_TYPE_VIDEO_CAPTURE)
        f.fmt.pix.width, f.fmt.pix.height = width_px, height_px
        f.fmt.pix.pixelformat, f.fmt.pix.field = fourcc(fmt), FIELD_ANY
        self._ioctl(VIDIOC_S_FMT, f)
        return _pix(f.fmt.pix)

    def get_rate(self) -> FrameRate:
        parm = StreamParm(type=BUF_TYPE_VIDEO_CAPTURE)
        self._ioctl(VIDIOC_G_PARM, parm)
        c = parm.parm.capture
        return FrameRate(
            c.timeperframe.numerator,
            c.timeperframe.denominator,
            bool(c.capability & CAP_TIMEPERFRAME),
        )

    def set_rate(self, numerator: int, denominator: int) -> FrameRate:
        """Ask for a frame interval (numerator/denominator s); returns what the driver set."""
        parm = StreamParm(type=BUF_TYPE_VIDEO_CAPTURE)
        parm.parm.capture.timeperframe.numerator = numerator
        parm.parm.capture.timeperframe.denominator = denominator
        self._ioctl(VIDIOC_S_PARM, parm)
        return self.get_rate()

    # -------------------------------------------------- controls

    def controls(self) -> list[ControlInfo]:
        out = []
        qc = QueryCtrl(id=CTRL_FLAG_NEXT_CTRL)
        while self._enum(VIDIOC_QUERYCTRL, qc):
            if not qc.flags & CTRL_FLAG_DISABLED:
                out.append(
                    ControlInfo(
                        qc.id,
                        _text(qc.name),
                        CTRL_TYPE_NAMES.get(qc.type, "?"),
                        qc.minimum,
                        qc.maximum,
                        qc.default_value,
                    )
                )
            qc = QueryCtrl(id=qc.id | CTRL_FLAG_NEXT_CTRL)
        return out

    def control(self, name: str) -> ControlInfo:
        """The control called ``name`` (case-insensitive); KeyError naming those there are."""
        found = self.controls()
        for ctrl in found:
            if ctrl.name.lower() == name.lower():
                return ctrl
        raise KeyError(
            f"{self.path}: no control {name!r} (there are: "
            f"{', '.join(c.name for c in found) or 'none'})"
        )

    def get_control(self, control_id: int) -> int:
        ctrl = Control(id=control_id)
        self._ioctl(VIDIOC_G_CTRL, ctrl)
        return ctrl.value

    def set_control(self, control_id: int, value: int) -> None:
        self._ioctl(VIDIOC_S_CTRL, Control(id=control_id, value=value))

    # -------------------------------------------------- streaming

    def start(self, buffers: int = 4) -> None:
        """Memory-mapped streaming with ``buffers`` buffers, all queued, stream on."""
        req = RequestBuffers(count=buffers, type=BUF_TYPE_VIDEO_CAPTURE, memory=MEMORY_MMAP)
        self._ioctl(VIDIOC_REQBUFS, req)
        if req.count < 1:
            raise OSError(errno.ENOMEM, "the driver gave no capture buffer")
        try:
            for i in range(req.count):
                buf = Buffer(index=i, type=BUF_TYPE_VIDEO_CAPTURE, memory=MEMORY_MMAP)
                self._ioctl(VIDIOC_QUERYBUF, buf)
                self._maps.append(
                    mmap.mmap(
                        self.fd, buf.length, mmap.MAP_SHARED, mmap.PROT_READ, offset=buf.m.offset
                    )
                )
                self._ioctl(VIDIOC_QBUF, buf)
            self._ioctl(VIDIOC_STREAMON, ctypes.c_int(BUF_TYPE_VIDEO_CAPTURE))
        except OSError:
            self._release()
            raise
        self._streaming = True
        self._poll = select.poll()
        self._poll.register(self.fd, select.POLLIN | select.POLLPRI | select.POLLERR)

    def read(self, timeout_s: float) -> RawFrame | None:
        """The next filled buffer (copied out, the buffer queued again), None after
        ``timeout_s`` without one. ``OSError(ENODEV)`` when the device went away."""
        if self._poll is None:
            raise OSError(errno.EINVAL, "not streaming")
        events = self._poll.poll(max(0, int(timeout_s * 1000)))
        if not events:
            return None
        buf = Buffer(type=BUF_TYPE_VIDEO_CAPTURE, memory=MEMORY_MMAP)
        try:
            self._ioctl(VIDIOC_DQBUF, buf)
        except BlockingIOError:
            if events[0][1] & (select.POLLERR | select.POLLHUP):
                raise OSError(errno.ENODEV, os.strerror(errno.ENODEV)) from None
            return None
        dequeued_ns = time.monotonic_ns()
        ts = buf.timestamp  # read before QBUF, which writes the queued state back into buf
        frame = RawFrame(
            self._maps[buf.index][: buf.bytesused],
            buf.sequence,
            ts.tv_sec * 1_000_000_000 + ts.tv_usec * 1000,
            buf.flags,
            dequeued_ns,
        )
        self._ioctl(VIDIOC_QBUF, buf)
        return frame

    def stop(self) -> None:
        """Stream off and free the buffers (a no-op when not streaming)."""
        if self._streaming:
            self._streaming = False
            try:
                self._ioctl(VIDIOC_STREAMOFF, ctypes.c_int(BUF_TYPE_VIDEO_CAPTURE))
            finally:
                self._release()

    def _release(self) -> None:
        for m in self._maps:
            m.close()
        self._maps.clear()
        self._poll = None
        with contextlib.suppress(OSError):  # gone already: the kernel frees them at close
            self._ioctl(
                VIDIOC_REQBUFS,
                RequestBuffers(count=0, type=BUF_TYPE_VIDEO_CAPTURE, memory=MEMORY_MMAP),
            )


def _pix(p: PixFormat) -> PixelFormat:
    return PixelFormat(
        fourcc_name(p.pixelformat),
        p.width,
        p.height,
        p.bytesperline,
        p.sizeimage,
        p.field,
        p.colorspace,
        p.ycbcr_enc,
        p.quantization,
    )


# ---------------------------------------------------------------- listing


def video_nodes(dev_dir: str | Path = "/dev") -> list[Path]:
    """The ``videoN`` nodes under ``dev_dir``, in number order."""
    nodes = [p for p in Path(dev_dir).glob("video*") if re.fullmatch(r"video\d+", p.name)]
    return sorted(nodes, key=lambda p: int(p.name[5:]))

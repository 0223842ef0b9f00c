"""Frame sources (video, images, recordings, synthetic; the camera: ``camera.py``), the mailbox.

Like python-can's ``BusABC``: the abstract :class:`FrameSource` owns ``read(timeout_s)`` — the
timeout and the pacing — and calls the backend's ``_read_internal()``. Backends here:
:class:`VideoSource` (any file OpenCV decodes),
:class:`ImageFolderSource` (sorted image files) and :class:`DriveSource` (any
``stlstm.runtime.data`` drive: synthetic, comma.ai HDF5, Udacity simulator CSV, Udacity
challenge-2 folder). Every source is a
context manager and gives (H, W, 3) uint8 **RGB** frames of one constant size; a frame that
cannot be decoded or changes size raises :class:`SourceError` naming the file / index.

Pacing: a recording plays at its recorded rate (its timestamps) unless ``rate_hz`` says
otherwise (> 0: that rate; 0: as fast as possible). A live camera paces itself. A paced
source that fell more than ``MAX_LAG_NS`` behind (a stalled read) resumes at its rate from
there, like a camera would, instead of bursting to catch up.

:class:`SourceReader` reads a source in its own thread into a single-slot
:class:`FrameMailbox`: the latest frame wins and a frame the loop had no time for is dropped
and counted, never queued. An unpaced (``rate_hz=0``) source is read losslessly instead: the
reader waits for the slot, so an offline run processes every frame.

Clocks: ``Frame.t_ns`` is the source's own clock (a recording's timestamps; for a camera the
driver's capture timestamp, ``CLOCK_MONOTONIC``); ``Frame.capture_ns`` is the start of the
frame's latency on ``time.monotonic_ns()``: the capture time when the source knows it (a camera:
the driver's timestamp), else when ``read()`` handed the frame over (for an unpaced source,
when the loop took it from the lossless mailbox: an offline run's frames wait for the loop, and
that wait is not latency).

Events: a source that rides out trouble by itself (a camera reopening) says so with
``post_event(level, text)``; the loop drains ``take_events()`` into the log. ``describe()`` and
``metadata()`` say what the source is (a camera: what it negotiated) for the start-up line and
the log's metadata.

The live camera is :class:`stlstm.runtime.sources.camera.CameraSource` (V4L2, its own module).
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import cv2

from ..core.config import SourceConfig
from ..core.contract import ModelContract
from ..data.base import DataError, Drive
from ..data.imagefile import read_image_rgb
from ..data.spec import DataSpec, load_drives
from .base import (  # noqa: F401  (re-exported: the sources' names)
    MAX_LAG_NS,
    EndOfSource,
    Frame,
    FrameSource,
    SourceError,
)

if TYPE_CHECKING:
    from typing_extensions import Self

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff")


class DriveSource(FrameSource):
    """Recorded drives (``stlstm.runtime.data``: synthetic, comma.ai, Udacity, Udacity CH2),
    played in order.

    The drives' timestamps are made continuous (each drive starts one period after the previous
    ends), pacing restarts at each drive, and a drive's first frame says it starts a new
    sequence (``Frame.starts_sequence``: the loop never runs a window across two drives).
    """

    def __init__(
        self, drives: Sequence[Drive], rate_hz: float | None = None, name: str = ""
    ) -> None:
        if not drives:
            raise SourceError(f"{name or 'recording'}: no drives (no frames) to play")
        super().__init__(name or drives[0].source or drives[0].name, rate_hz)
        self.drives = list(drives)
        self._drive = 0
        self._i = 0
        self._index = 0
        self._offset_ns = 0

    def close(self) -> None:
        for drive in self.drives:
            close = getattr(drive.read_frame, "close", None)
            if callable(close):
                close()

    def _read_internal(self, timeout_s: float) -> Frame | None:
        while self._drive < len(self.drives) and self._i >= len(self.drives[self._drive]):
            self._next_drive()
        if self._drive >= len(self.drives):
            raise EndOfSource
        drive, i = self.drives[self._drive], self._i
        where = f"{drive.source or drive.name}: frame {i}"
        try:
            image = drive.read_frame(i)
        except DataError as exc:
            raise SourceError(f"{where}: {exc}") from None
        self._checked(image, where)
        if image.shape[:2] != (drive.frame_height_px, drive.frame_width_px):
            raise SourceError(
                f"{where}: frame is {image.shape[1]}x{image.shape[0]}, the drive "
                f"says {drive.frame_width_px}x{drive.frame_height_px}"
            )
        self._i += 1
        self._index += 1
        t_ns = self._offset_ns + int(drive.timestamps_ns[i] - drive.timestamps_ns[0])
        return Frame(
            self._index - 1,
            t_ns,
            image,
            label_deg=float(drive.steering_deg[i]),
            starts_sequence=i == 0 and self._drive > 0,
        )

    def _next_drive(self) -> None:
        drive = self.drives[self._drive]
        if len(drive):
            period_ns = int(1e9 / drive.rate_hz) if drive.rate_hz > 0 else 0
            self._offset_ns += int(drive.timestamps_ns[-1] - drive.timestamps_ns[0]) + period_ns
        self._drive += 1
        self._i = 0
        self._restart_pacing()


class VideoSource(FrameSource):
    """A video file OpenCV can decode (e.g. MJPG in .avi); recorded rate = the file's FPS."""

    def __init__(self, path: str | Path, rate_hz: float | None = None) -> None:
        path = Path(path)
        super().__init__(str(path), rate_hz)
        if not path.is_file():
            raise SourceError(f"{path}: video file not found")
        self._cap = cv2.VideoCapture(str(path))
        if not self._cap.isOpened():
            raise SourceError(f"{path}: OpenCV cannot open this video")
        fps = self._cap.get(cv2.CAP_PROP_FPS)
        if not fps or not math.isfinite(fps) or fps <= 0:
            if rate_hz is None:
                raise SourceError(f"{path}: the video states no frame rate; pass --rate HZ")
            fps = rate_hz or 1.0
        self.recorded_rate_hz = float(fps)
        self._i = 0

    def close(self) -> None:
        self._cap.release()

    def _read_internal(self, timeout_s: float) -> Frame | None:
        ok, bgr = self._cap.read()
        if not ok:
            if self._i == 0:
                raise SourceError(f"{self.name}: no decodable frame in the video")
            raise EndOfSource
        image = self._checked(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), f"{self.name}: frame {self._i}")
        frame = Frame(self._i, round(self._i * 1e9 / self.recorded_rate_hz), image)
        self._i += 1
        return frame


class ImageFolderSource(FrameSource):
    """Image files of a folder in name order; they have no rate: ``recorded_rate_hz`` is given
    (the CLI passes the model's frame rate)."""

    def __init__(
        self, folder: str | Path, recorded_rate_hz: float, rate_hz: float | None = None
    ) -> None:
        folder = Path(folder)
        super().__init__(str(folder), rate_hz)
        if not folder.is_dir():
            raise SourceError(f"{folder}: not a folder of images")
        self.files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise SourceError(f"{folder}: no image files ({', '.join(IMAGE_SUFFIXES)})")
        self.recorded_rate_hz = recorded_rate_hz
        self._i = 0

    def _read_internal(self, timeout_s: float) -> Frame | None:
        if self._i >= len(self.files):
            raise EndOfSource
        path = self.files[self._i]
        try:
            rgb = read_image_rgb(path)  # a file cut short is refused, not decoded half grey
        except DataError as exc:
            raise SourceError(str(exc)) from None
        image = self._checked(rgb, str(path))
        frame = Frame(self._i, round(self._i * 1e9 / self.recorded_rate_hz), image)
        self._i += 1
        return frame


def camera_request(
    height_px: int, width_px: int, crop_top_frac: float, crop_bottom_frac: float
) -> tuple[int, int]:
    """The (width, height) to ask a camera for, so that the crop leaves the model's size."""
    keep = 1.0 - crop_top_frac - crop_bottom_frac
    return width_px, round(height_px / keep)


class FrameMailbox:
    """A single slot between the reader thread and the loop.

    Realtime (``lossless`` False): ``put`` replaces an unread frame and counts it in
    ``dropped``. Lossless: ``put`` waits until the slot is free. ``close(error)`` ends it: the
    last frame is still handed out, then ``get`` raises ``error`` or EndOfSource.
    """

    def __init__(self, lossless: bool = False) -> None:
        self.lossless = lossless
        self.dropped = 0
        self.delivered = 0
        self._slot: Frame | None = None
        self._closed = False
        self._error: BaseException | None = None
        self._cond = threading.Condition()

    def put(self, frame: Frame) -> None:
        with self._cond:
            if self.lossless and self._slot is not None:
                while self._slot is not None and not self._closed:
                    self._cond.wait()
            if self._closed:
                return
            if self._slot is not None:
                self.dropped += 1
            self._slot = frame
            self._cond.notify_all()

    def get(self, timeout_s: float) -> Frame | None:
        """The latest frame, or None when none came within ``timeout_s``."""
        with self._cond:
            if self._slot is None and not self._closed:
                self._cond.wait(timeout_s)
            if self._slot is not None:
                frame, self._slot = self._slot, None
                if self.lossless:  # offline: the loop's own wait for the frame is not latency
                    frame.capture_ns = time.monotonic_ns()
                self.delivered += 1
                self._cond.notify_all()
                return frame
            if self._closed:
                raise self._error if self._error is not None else EndOfSource()
            return None

    def waiting(self) -> bool:
        """Whether a frame waits in the slot (delivered by the source, not yet taken)."""
        with self._cond:
            return self._slot is not None

    def close(self, error: BaseException | None = None) -> None:
        with self._cond:
            self._closed = True
            self._error = error
            self._cond.notify_all()


class SourceReader:
    """Reads ``source`` in a daemon thread into a :class:`FrameMailbox` (a context manager).

    The mailbox is lossless when the source is not realtime (``rate_hz=0``). ``on_start`` runs
    first in the reader thread.
    """

    def __init__(
        self,
        source: FrameSource,
        poll_s: float = 0.05,
        on_start: Callable[[], object] | None = None,
    ) -> None:
        self.source = source
        self._on_start = on_start
        self.mailbox = FrameMailbox(lossless=not source.realtime)
        self._poll_s = poll_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stlstm-source", daemon=True)

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self.mailbox.close()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        if self._on_start is not None:
            self._on_start()  # e.g. the thread's scheduling (``realtime``)
        try:
            while not self._stop.is_set():
                frame = self.source.read(self._poll_s)
                if frame is not None:
                    self.mailbox.put(frame)
        except EndOfSource:
            self.mailbox.close()
        except SourceError as exc:  # handed to the loop's thread, raised there
            self.mailbox.close(exc)
        except Exception as exc:
            what = " ".join(f"{type(self.source).__name__} {self.source.describe()}".split())
            detail = "".join(traceback.format_exception_only(type(exc), exc)).strip()
            self.mailbox.close(
                SourceError(f"the source ({what}) failed: {detail}\n{traceback.format_exc()}")
            )


def open_source(
    config: SourceConfig,
    contract: ModelContract,
    on_event: Callable[[str, str], None] | None = None,
) -> FrameSource:
    """The source ``config`` names, sized and paced for the model ``contract``; ``on_event``
    also gets a camera's events as they happen (the CLI prints them).

    Raises SourceError (or ``DataError`` from the dataset readers) naming the file.
    """
    kind, rate = config.kind, config.rate_hz
    if kind == "camera":
        from .camera import CameraConfig, CameraRequest, CameraSource

        width_px, height_px = camera_request(
            contract.input_height_px,
            contract.input_width_px,
            contract.crop_top_frac,
            contract.crop_bottom_frac,
        )
        request = CameraRequest(width_px, height_px, contract.frame_rate_hz, config.camera_format)
        return CameraSource(
            CameraConfig(device=config.path or "0", request=request), on_event=on_event
        )
    if kind == "video":
        return VideoSource(config.path, rate)
    if kind == "images":
        return ImageFolderSource(config.path, contract.frame_rate_hz, rate)
    if kind in ("comma", "udacity", "udacity-ch2"):  # recordings: the dataset readers
        return DriveSource(load_drives(DataSpec(kind, config.path)), rate, name=config.path)
    from ..data.synthetic import SyntheticDrive

    drive = SyntheticDrive(n_frames=config.synthetic_frames, seed=config.synthetic_seed)
    return DriveSource([drive.as_drive()], rate, name=drive.name)

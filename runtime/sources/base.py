"""The frame types every source shares: :class:`Frame`, :class:`FrameSource` (the abstract
source: ``read(timeout_s)``, pacing, events), :class:`SourceError` and :class:`EndOfSource`.

Like python-can's ``BusABC``: the abstract :class:`FrameSource` owns ``read(timeout_s)`` — the
timeout and the pacing — and calls the backend's ``_read_internal()``. A paced source that fell
more than ``MAX_LAG_NS`` behind (a stalled read) resumes at its rate from there, like a camera
would, instead of bursting to catch up. Clocks: see ``files``.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..core.errors import StlstmError

if TYPE_CHECKING:
    from typing_extensions import Self

MAX_LAG_NS = 200_000_000  # a paced source this late restarts its pacing instead of bursting


class SourceError(StlstmError, RuntimeError):
    """A source that cannot be opened, or a frame that is corrupt or of the wrong size."""


class EndOfSource(Exception):
    """The recording has no more frames."""


@dataclass
class Frame:
    """One source frame: (H, W, 3) uint8 RGB, its index, and its timestamps (see module doc)."""

    index: int
    t_ns: int
    image_rgb: np.ndarray
    capture_ns: int = 0
    label_deg: float = math.nan
    starts_sequence: bool = False  # the first frame of a new recording (not consecutive)


class FrameSource(ABC):
    """A source of RGB frames; ``read(timeout_s)`` returns a Frame, None on timeout, or raises
    EndOfSource / SourceError. Backends implement ``_read_internal``."""

    live = False  # a camera: frames come at their own pace, never paced here

    def __init__(self, name: str, rate_hz: float | None = None) -> None:
        self.name = name
        self.rate_hz = rate_hz
        self._pending: Frame | None = None
        # Pacing origin: (monotonic ns, frame t_ns, frames delivered) when pacing (re)started.
        self._origin: tuple[int, int, int] | None = None
        self._delivered = 0
        self._size: tuple[int, int] | None = None  # (H, W) of the first frame
        self._events: deque[tuple[str, str]] = deque(maxlen=1000)

    @property
    def realtime(self) -> bool:
        """True when frames arrive in real time (and may be dropped); False when unpaced."""
        return self.live or self.rate_hz != 0

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the device or files."""

    def describe(self) -> str:
        """One line about what the source is and how it is set up ("" when nothing to say)."""
        return ""

    def metadata(self) -> dict[str, str]:
        """What the log's metadata should record about the source (empty: nothing)."""
        return {}

    def post_event(self, level: str, text: str) -> None:
        """Queue an event (level: info, warning, error) for the loop's log; thread-safe."""
        self._events.append((level, text))

    def take_events(self) -> list[tuple[str, str]]:
        """The events posted since the last call, oldest first."""
        out = []
        while self._events:
            out.append(self._events.popleft())
        return out

    def read(self, timeout_s: float) -> Frame | None:
        """The next frame when it is due (paced), or None after ``timeout_s`` seconds."""
        if self._pending is None:
            self._pending = self._read_internal(timeout_s)
            if self._pending is None:
                return None
        wait_ns = self._due_ns(self._pending) - time.monotonic_ns()
        if wait_ns > timeout_s * 1e9:
            time.sleep(timeout_s)
            return None
        if wait_ns > 0:
            time.sleep(wait_ns * 1e-9)
        frame, self._pending = self._pending, None
        if not frame.capture_ns:  # a camera knows its capture time; recordings start here
            frame.capture_ns = time.monotonic_ns()
        self._delivered += 1
        return frame

    @abstractmethod
    def _read_internal(self, timeout_s: float) -> Frame | None:
        """The next frame (``capture_ns`` unset), None on timeout; raises EndOfSource."""

    def _restart_pacing(self) -> None:
        """Pace the next frame as if it were the first (a recording made of several drives)."""
        self._origin = None

    def _due_ns(self, frame: Frame) -> int:
        if self.live or self.rate_hz == 0:
            return 0
        if self._origin is None:
            self._origin = (time.monotonic_ns(), frame.t_ns, self._delivered)
        start_ns, start_t_ns, start_count = self._origin
        if self.rate_hz is None:
            due_ns = start_ns + (frame.t_ns - start_t_ns)
        else:
            due_ns = start_ns + round((self._delivered - start_count) * 1e9 / self.rate_hz)
        if time.monotonic_ns() - due_ns > MAX_LAG_NS:  # stalled: resume at the rate, no burst
            self._origin = None
            return self._due_ns(frame)
        return due_ns

    def _checked(self, image_rgb: np.ndarray, where: str) -> np.ndarray:
        """``image_rgb`` if it is (H, W, 3) uint8 of the source's size; else SourceError."""
        if image_rgb.dtype != np.uint8 or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
            raise SourceError(
                f"{where}: expected an (H, W, 3) uint8 RGB frame, found "
                f"{image_rgb.dtype} {image_rgb.shape}"
            )
        size = image_rgb.shape[:2]
        if self._size is None:
            self._size = size
        elif size != self._size:
            raise SourceError(
                f"{where}: frame is {size[1]}x{size[0]} (W x H), expected "
                f"{self._size[1]}x{self._size[0]} like the frames before it"
            )
        return image_rgb

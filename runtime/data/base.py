"""Shared types of the data layer: a drive (one continuous recording) and a clip index.

numpy only (plus h5py/OpenCV in the readers): the edge runtime replays recordings through these
same readers, so nothing here may import torch.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from ..core.angle import QUANTITIES, AngleConvention
from ..core.contract import FRAME_RATE_HZ
from ..core.errors import StlstmError

NATIVE_HEIGHT_PX = 160  # comma.ai / Udacity / synthetic native frame: 320x160 (W x H)
NATIVE_WIDTH_PX = 320


class DataError(StlstmError, ValueError):
    """Bad input data: the message names the file (and row or field) and what was expected."""


@dataclass
class Drive:
    """One continuous recording, frames in time order.

    ``read_frame(i)`` returns frame ``i`` as an (H, W, 3) uint8 RGB array (read lazily: a
    comma.ai file is never loaded whole). ``timestamps_ns`` are integer nanoseconds on the
    recording's own clock; ``steering_deg`` is the label of each frame (float32) in degrees,
    positive = left (ISO 8855), of the quantity ``steering_quantity`` (``core.angle``:
    the steering-wheel or the road-wheel angle). The loader has converted unit and sign; the
    quantity it states, never implies.
    """

    name: str
    timestamps_ns: np.ndarray  # (N,) int64
    steering_deg: np.ndarray  # (N,) float32
    frame_height_px: int
    frame_width_px: int
    rate_hz: float
    read_frame: Callable[[int], np.ndarray]
    steering_quantity: str  # stlstm.runtime.core.angle.STEERING_WHEEL or ROAD_WHEEL
    source: str = ""  # file or spec it came from, for error messages

    def __post_init__(self) -> None:
        # A rate the runtime could not run at is a loader that misread the timestamps' unit
        # (a comma log in ms: 0.02 Hz); said here, not after a training, at export.
        # (One frame alone has no rate: a loader may give it 0, and it makes no clip.)
        if len(self) >= 2 and not FRAME_RATE_HZ.contains(self.rate_hz):
            raise DataError(
                f"{self.source or self.name}: frame rate {self.rate_hz:.3g} Hz from "
                f"its timestamps, allowed {FRAME_RATE_HZ} (timestamps in another "
                f"unit than the loader reads?)"
            )

    def __len__(self) -> int:
        return int(self.timestamps_ns.shape[0])

    @property
    def label_convention(self) -> AngleConvention:
        return AngleConvention(self.steering_quantity)


def check_unique_timestamps(csv_path: object, rows: Iterable[tuple[int, int]]) -> None:
    """DataError naming the CSV and both rows when a timestamp is listed twice (a frame twice);
    ``rows``: (line, t_ns) pairs."""
    seen: dict[int, int] = {}
    for line, t_ns in rows:
        if t_ns in seen:
            raise DataError(
                f"{csv_path}: row {line}: timestamp {t_ns} already at row "
                f"{seen[t_ns]} (a frame listed twice)"
            )
        seen[t_ns] = line


def label_convention(drives: list[Drive]) -> AngleConvention:
    """The one convention of ``drives``' labels; DataError when they state none or differ."""
    if not drives:
        raise DataError("no drives: no labels to state a steering quantity")
    found = {d.steering_quantity for d in drives}
    if len(found) > 1:
        raise DataError(
            "drives label different quantities ("
            + ", ".join(f"{d.source or d.name}: {d.steering_quantity}" for d in drives[:4])
            + ")"
        )
    quantity = found.pop()
    if quantity not in QUANTITIES:
        d = drives[0]
        raise DataError(
            f"{d.source or d.name}: steering quantity must be one of "
            f"{', '.join(QUANTITIES)}, found {quantity!r}"
        )
    return AngleConvention(quantity)


@dataclass(frozen=True)
class ClipRef:
    """A clip: frames ``end - clip_len + 1 .. end`` of ``drive``; target = label at ``end``."""

    drive: int
    end: int

"""Udacity self-driving-car simulator recordings (``driving_log.csv`` + ``IMG/``) as Drives.

The simulator writes a CSV with no header and 7 columns
``center, left, right, steering, throttle, brake, speed``; image paths are absolute paths of the
recording machine (usually Windows, ``C:\\...\\IMG\\center_*.jpg``), some fields have a leading
space. Only the centre camera is used: each path is resolved **by file name** against the
``IMG/`` folder next to the CSV (left/right files may be absent). Capture times come from the
file names ``center_YYYY_MM_DD_HH_MM_SS_mmm.jpg`` (integer ns, the recording machine's local
clock read as UTC). A CSV holding several recordings is split into separate Drives wherever the
time goes backwards or jumps by more than ``max_gap_s``.

Labels: the simulator's normalised steering in [-1, 1] is its **road-wheel** angle, +-1 =
+-``steering_full_scale_deg`` (25 deg), positive = steer right. The loader converts it to the
project's convention (``stlstm.runtime.core.angle``): degrees, **positive = left** (the value is
negated), and states the quantity, ``road_wheel_angle``: a model trained on it predicts the
road-wheel angle, which the runtime puts on the bus only with an explicit steering ratio.

CSV fields, labels and file existence are checked at load; frames are read lazily with
``imagefile.read_image_rgb`` (a JPEG cut short is refused, not half grey), and a corrupt JPEG
or a frame that is not 320x160 raises DataError naming the file when it is read.
"""

from __future__ import annotations

import calendar
import csv
import itertools
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.angle import ROAD_WHEEL
from .base import (
    NATIVE_HEIGHT_PX,
    NATIVE_WIDTH_PX,
    DataError,
    Drive,
    check_unique_timestamps,
)
from .imagefile import read_image_rgb

CSV_NAME = "driving_log.csv"
IMG_DIR = "IMG"
N_COLUMNS = 7
COLUMNS = ("center", "left", "right", "steering", "throttle", "brake", "speed")
_NAME_RE = re.compile(
    r"center_(\d{4})_(\d{2})_(\d{2})_(\d{2})_(\d{2})_(\d{2})_(\d{3})\.jpe?g$", re.IGNORECASE
)


@dataclass(frozen=True)
class UdacityConfig:
    """How a driving_log.csv is read."""

    steering_full_scale_deg: float = 25.0  # road-wheel angle = -steering * this (positive left)
    max_gap_s: float = 1.0  # a larger jump between rows starts a new Drive
    max_abs_steering: float = 1.0  # the simulator's normalised range


@dataclass(frozen=True)
class _Row:
    line: int  # 1-based line number in the CSV
    image: Path
    t_ns: int
    steering_deg: float


def resolve_csv(path: str | Path) -> Path:
    """The CSV itself, or ``driving_log.csv`` inside a folder. Raises DataError if missing."""
    p = Path(path)
    if p.is_dir():
        p = p / CSV_NAME
    if not p.is_file():
        raise DataError(f"{p}: Udacity driving log not found (expected a {CSV_NAME} or its folder)")
    return p


def image_time_ns(file_name: str) -> int:
    """Capture time (int ns) from ``center_YYYY_MM_DD_HH_MM_SS_mmm.jpg``; ValueError if not."""
    m = _NAME_RE.search(file_name)
    if m is None:
        raise ValueError(f"expected center_YYYY_MM_DD_HH_MM_SS_mmm.jpg, found {file_name!r}")
    y, mo, d, h, mi, s, ms = (int(g) for g in m.groups())
    if not (1 <= mo <= 12 and 1 <= d <= 31 and h < 24 and mi < 60 and s < 61):
        raise ValueError(f"impossible date/time in {file_name!r}")
    seconds = calendar.timegm((y, mo, d, h, mi, s, 0, 0, 0))
    return seconds * 1_000_000_000 + ms * 1_000_000


def _file_name(field: str) -> str:
    """Last component of a Windows or POSIX path."""
    return re.split(r"[\\/]", field.strip())[-1]


def _parse_row(csv_path: Path, line: int, fields: list[str], cfg: UdacityConfig) -> _Row:
    where = f"{csv_path}: row {line}"
    if len(fields) != N_COLUMNS:
        raise DataError(
            f"{where}: expected {N_COLUMNS} columns ({', '.join(COLUMNS)}), found {len(fields)}"
        )
    name = _file_name(fields[0])
    try:
        t_ns = image_time_ns(name)
    except ValueError as exc:
        raise DataError(f"{where}, field center: {exc}") from None
    image = csv_path.parent / IMG_DIR / name
    if not image.is_file():
        raise DataError(f"{where}, field center: image not found: {image}")
    raw = fields[3].strip()
    try:
        steering = float(raw)
    except ValueError:
        raise DataError(f"{where}, field steering: expected a number, found {raw!r}") from None
    if not math.isfinite(steering) or abs(steering) > cfg.max_abs_steering + 1e-6:
        raise DataError(
            f"{where}, field steering: expected a finite value in "
            f"[-{cfg.max_abs_steering:g}, {cfg.max_abs_steering:g}], found {raw!r}"
        )
    # The simulator's positive is a right turn; the project's is left (ISO 8855).
    return _Row(line, image, t_ns, -steering * cfg.steering_full_scale_deg)


def _read_rows(csv_path: Path, cfg: UdacityConfig) -> list[_Row]:
    rows: list[_Row] = []
    with open(csv_path, newline="", encoding="utf-8", errors="replace") as fh:
        for line, fields in enumerate(csv.reader(fh, skipinitialspace=True), start=1):
            if not fields or all(not f.strip() for f in fields):
                continue  # blank line
            if line == 1 and fields[0].strip().lower() == "center":
                continue  # the header of Udacity's sample data, when present
            rows.append(_parse_row(csv_path, line, fields, cfg))
    if len(rows) < 2:
        raise DataError(f"{csv_path}: expected at least 2 data rows, found {len(rows)}")
    return rows


class UdacityFrameReader:
    """``read_frame`` of one Udacity Drive: frame i = ``read_image_rgb(paths[i])``."""

    def __init__(self, paths: list[Path]):
        self.paths = paths

    def __call__(self, i: int) -> np.ndarray:
        if not 0 <= i < len(self.paths):
            raise DataError(f"Udacity drive: frame index {i} out of range [0, {len(self.paths)})")
        path = self.paths[i]
        rgb = read_image_rgb(path)  # raises DataError for a missing, corrupt or cut file
        if rgb.shape[:2] != (NATIVE_HEIGHT_PX, NATIVE_WIDTH_PX):
            raise DataError(
                f"{path}: expected a {NATIVE_WIDTH_PX}x{NATIVE_HEIGHT_PX} image, "
                f"found {rgb.shape[1]}x{rgb.shape[0]}"
            )
        return rgb


def _split_points(t_ns: np.ndarray, max_gap_s: float) -> list[int]:
    """Row indices where a new drive starts: time goes backwards/stalls or jumps > max_gap_s."""
    dt = np.diff(t_ns)
    breaks = np.nonzero((dt <= 0) | (dt > max_gap_s * 1e9))[0] + 1
    return [0, *breaks.tolist(), len(t_ns)]


def load_udacity(csv_path: str | Path, config: UdacityConfig | None = None) -> list[Drive]:
    """Drives of a Udacity ``driving_log.csv`` (or the folder holding it), in file order.

    Raises DataError (naming the file and row) for a missing CSV or image, a row without 7
    columns, a bad file name (no timestamp), a NaN / non-numeric / out-of-range steering value,
    a timestamp listed twice (the same frame twice: a drive would restart at it).
    """
    cfg = config or UdacityConfig()
    path = resolve_csv(csv_path)
    rows = _read_rows(path, cfg)
    check_unique_timestamps(path, ((r.line, r.t_ns) for r in rows))
    t_ns = np.array([r.t_ns for r in rows], dtype=np.int64)
    steering = np.array([r.steering_deg for r in rows], dtype=np.float32)
    cuts = _split_points(t_ns, cfg.max_gap_s)
    all_dt = np.diff(t_ns)
    fallback_period_ns = float(np.median(all_dt[all_dt > 0])) if (all_dt > 0).any() else 0.0
    drives = []
    for k, (a, b) in enumerate(itertools.pairwise(cuts)):
        dt = np.diff(t_ns[a:b])
        period_ns = float(np.median(dt)) if dt.size else fallback_period_ns
        drives.append(
            Drive(
                name=f"udacity:{path.parent.name}:{k}",
                timestamps_ns=t_ns[a:b].copy(),
                steering_deg=steering[a:b].copy(),
                frame_height_px=NATIVE_HEIGHT_PX,
                frame_width_px=NATIVE_WIDTH_PX,
                rate_hz=1e9 / period_ns if period_ns > 0 else 0.0,
                read_frame=UdacityFrameReader([r.image for r in rows[a:b]]),
                steering_quantity=ROAD_WHEEL,
                source=f"{path} rows {rows[a].line}-{rows[b - 1].line}",
            )
        )
    return drives

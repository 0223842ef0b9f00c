"""Udacity self-driving-car challenge 2 recordings (real car, ``center/*.jpg`` + labels) as Drives.

A folder with the centre-camera frames in ``center/`` and one of two label files:

- the challenge's own ``CH2_final_evaluation.csv`` (any ``*.csv`` with this header):
  ``frame_id,steering_angle[,public]``, ``frame_id`` = the camera timestamp in nanoseconds and
  the image ``center/<frame_id>.jpg``, ``public`` (a leaderboard marker) ignored;
- the community export ``interpolated.csv``:
  ``index,timestamp,width,height,frame_id,filename,angle,torque,speed,...``, one row per frame
  of each camera; only rows whose ``frame_id`` is ``center_camera`` are used, ``timestamp`` in
  nanoseconds, the image at ``filename`` (relative to the folder). Columns are found by name.

``steering_angle`` / ``angle`` is the **steering-wheel** angle in **radians**, positive = left
(the car's drive-by-wire steering report). The loader gives degrees, positive = left, quantity
``steering_wheel_angle``: the bus's own quantity (``stlstm.runtime.core.angle``), no conversion.

Time comes from the timestamps (integer ns): rows are taken in file order, a jump of more than
``max_gap_s`` or time going backwards starts a new Drive, and each Drive's rate is the median
of its periods (20 Hz for CH2). A timestamp seen twice is a bad row. Frames may be any size (the
challenge published 640x480; copies are often downscaled): each Drive's size is its first
frame's, and every frame of the Drive must have it. CSV fields, values and the existence of
every image are checked at load, a bad row named by file and line; frames are read lazily with
``imagefile.read_image_rgb`` (whole files only, BGR -> RGB).
"""

from __future__ import annotations

import csv
import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.angle import STEERING_WHEEL
from .base import DataError, Drive, check_unique_timestamps
from .imagefile import read_image_rgb

CHALLENGE_CSV = "CH2_final_evaluation.csv"
INTERPOLATED_CSV = "interpolated.csv"
IMAGE_DIR = "center"
CENTER_CAMERA = "center_camera"
CHALLENGE_COLUMNS = ("frame_id", "steering_angle")  # then optionally "public"
INTERPOLATED_COLUMNS = ("timestamp", "frame_id", "filename", "angle")  # the ones read
FORMAT_CHALLENGE = "challenge"
FORMAT_INTERPOLATED = "interpolated"


@dataclass(frozen=True)
class Ch2Config:
    """How a challenge-2 folder is read."""

    max_gap_s: float = 1.0  # a larger jump between rows starts a new Drive
    max_abs_angle_rad: float = 4 * math.pi  # two steering-wheel turns either way: beyond = corrupt


@dataclass(frozen=True)
class _Row:
    line: int  # 1-based line number in the CSV (the header is line 1)
    image: Path
    t_ns: int
    angle_deg: float


def find_label_file(path: str | Path) -> Path:
    """The label CSV of a challenge-2 folder (or ``path`` itself when it is a CSV file).

    A folder: ``interpolated.csv`` or ``CH2_final_evaluation.csv``, else the one ``*.csv`` whose
    header is a challenge-2 header. Raises DataError naming what was found.
    """
    p = Path(path)
    if p.is_file():
        return p
    if not p.is_dir():
        raise DataError(
            f"{p}: no such folder (expected a Udacity challenge-2 folder with "
            f"{IMAGE_DIR}/ and {CHALLENGE_CSV} or {INTERPOLATED_CSV})"
        )
    known = [p / n for n in (INTERPOLATED_CSV, CHALLENGE_CSV) if (p / n).is_file()]
    if len(known) == 2:
        raise DataError(
            f"{p}: both {INTERPOLATED_CSV} and {CHALLENGE_CSV}: name the label file "
            f"(udacity-ch2:{p / INTERPOLATED_CSV})"
        )
    if known:
        return known[0]
    candidates = [c for c in sorted(p.glob("*.csv")) if _sniff_format(c) is not None]
    if len(candidates) == 1:
        return candidates[0]
    found = ", ".join(c.name for c in candidates) or "none"
    raise DataError(
        f"{p}: expected one label file ({CHALLENGE_CSV}: "
        f"{','.join(CHALLENGE_COLUMNS)}[,public], or {INTERPOLATED_CSV}), found {found}"
    )


def _header(path: Path) -> list[str]:
    try:
        with open(path, newline="", encoding="utf-8", errors="replace") as fh:
            first = next(csv.reader(fh), [])
    except OSError as exc:
        raise DataError(f"{path}: cannot read: {exc.strerror}") from None
    return [f.strip().lower() for f in first]


def _sniff_format(path: Path) -> str | None:
    header = _header(path)
    if tuple(header[:2]) == CHALLENGE_COLUMNS and len(header) <= 3:
        return FORMAT_CHALLENGE
    if all(c in header for c in INTERPOLATED_COLUMNS):
        return FORMAT_INTERPOLATED
    return None


def _number(where: str, name: str, raw: str, kind: type) -> float | int:
    try:
        value = kind(raw.strip())
    except ValueError:
        expected = "an integer" if kind is int else "a number"
        raise DataError(f"{where}, field {name}: expected {expected}, found {raw!r}") from None
    if kind is float and not math.isfinite(value):
        raise DataError(f"{where}, field {name}: expected a finite number, found {raw!r}")
    return value


def _angle_deg(where: str, name: str, raw: str, cfg: Ch2Config) -> float:
    rad = float(_number(where, name, raw, float))
    if abs(rad) > cfg.max_abs_angle_rad:
        raise DataError(
            f"{where}, field {name}: expected a steering-wheel angle in radians "
            f"within +-{cfg.max_abs_angle_rad:.3g}, found {raw.strip()!r}"
        )
    return math.degrees(rad)


def _image(where: str, name: str, path: Path) -> Path:
    if not path.is_file():
        raise DataError(f"{where}, field {name}: image not found: {path}")
    return path


def _timestamp(where: str, name: str, raw: str) -> int:
    t_ns = int(_number(where, name, raw, int))
    if t_ns <= 0:
        raise DataError(
            f"{where}, field {name}: expected a positive timestamp in ns, found {raw!r}"
        )
    return t_ns


def _read_rows(csv_path: Path, cfg: Ch2Config) -> list[_Row]:
    fmt = _sniff_format(csv_path)
    if fmt is None:
        raise DataError(
            f"{csv_path}: row 1: expected the header {','.join(CHALLENGE_COLUMNS)}"
            f"[,public] or one with {','.join(INTERPOLATED_COLUMNS)}, found "
            f"{','.join(_header(csv_path)) or 'an empty file'}"
        )
    root = csv_path.parent
    rows: list[_Row] = []
    with open(csv_path, newline="", encoding="utf-8", errors="replace") as fh:
        reader = csv.reader(fh)
        header = [f.strip().lower() for f in next(reader)]
        col = {name: header.index(name) for name in header}
        for line, fields in enumerate(reader, start=2):
            if not fields or all(not f.strip() for f in fields):
                continue  # blank line
            where = f"{csv_path}: row {line}"
            if len(fields) != len(header):
                raise DataError(
                    f"{where}: expected {len(header)} columns "
                    f"({','.join(header)}), found {len(fields)}"
                )
            if fmt == FORMAT_CHALLENGE:
                frame_id = fields[0].strip()
                t_ns = _timestamp(where, "frame_id", frame_id)
                angle = _angle_deg(where, "steering_angle", fields[1], cfg)
                image = _image(where, "frame_id", root / IMAGE_DIR / f"{t_ns}.jpg")
            else:
                if fields[col["frame_id"]].strip() != CENTER_CAMERA:
                    continue  # left / right camera rows
                t_ns = _timestamp(where, "timestamp", fields[col["timestamp"]])
                angle = _angle_deg(where, "angle", fields[col["angle"]], cfg)
                image = _image(where, "filename", root / fields[col["filename"]].strip())
            rows.append(_Row(line, image, t_ns, angle))
    if len(rows) < 2:
        what = "center_camera rows" if fmt == FORMAT_INTERPOLATED else "data rows"
        raise DataError(f"{csv_path}: expected at least 2 {what}, found {len(rows)}")
    check_unique_timestamps(csv_path, ((r.line, r.t_ns) for r in rows))
    return rows


class Ch2FrameReader:
    """``read_frame`` of one challenge-2 Drive: ``read_image_rgb(paths[i])``.

    Whole files only, all of one size.
    """

    def __init__(self, paths: list[Path], height_px: int, width_px: int):
        self.paths = paths
        self.height_px = height_px
        self.width_px = width_px

    def __call__(self, i: int) -> np.ndarray:
        if not 0 <= i < len(self.paths):
            raise DataError(
                f"Udacity CH2 drive: frame index {i} out of range [0, {len(self.paths)})"
            )
        rgb = read_image_rgb(self.paths[i])
        if rgb.shape[:2] != (self.height_px, self.width_px):
            raise DataError(
                f"{self.paths[i]}: image is {rgb.shape[1]}x{rgb.shape[0]}, expected "
                f"{self.width_px}x{self.height_px} like the drive's first frame"
            )
        return rgb


def _split_points(t_ns: np.ndarray, max_gap_s: float) -> list[int]:
    """Row indices where a new drive starts: time goes backwards or jumps > max_gap_s."""
    dt = np.diff(t_ns)
    breaks = np.nonzero((dt <= 0) | (dt > max_gap_s * 1e9))[0] + 1
    return [0, *breaks.tolist(), len(t_ns)]


def load_udacity_ch2(path: str | Path, config: Ch2Config | None = None) -> list[Drive]:
    """Drives of a challenge-2 folder (or its label CSV), in file order.

    Raises DataError (naming the file and row) for a missing label file or image, an unknown
    header, a row with the wrong column count, a non-numeric / non-finite / out-of-range angle
    or timestamp, a duplicated timestamp, or a first frame that cannot be decoded.
    """
    cfg = config or Ch2Config()
    csv_path = find_label_file(path)
    rows = _read_rows(csv_path, cfg)
    t_ns = np.array([r.t_ns for r in rows], dtype=np.int64)
    angle = np.array([r.angle_deg for r in rows], dtype=np.float32)
    drives = []
    for k, (a, b) in enumerate(itertools.pairwise(_split_points(t_ns, cfg.max_gap_s))):
        first = read_image_rgb(rows[a].image)
        h, w = first.shape[:2]
        dt = np.diff(t_ns[a:b])
        rate_hz = 1e9 / float(np.median(dt)) if dt.size else 0.0
        drives.append(
            Drive(
                name=f"udacity-ch2:{csv_path.parent.name}:{k}",
                timestamps_ns=t_ns[a:b].copy(),
                steering_deg=angle[a:b].copy(),
                frame_height_px=h,
                frame_width_px=w,
                rate_hz=rate_hz,
                read_frame=Ch2FrameReader([r.image for r in rows[a:b]], h, w),
                steering_quantity=STEERING_WHEEL,
                source=f"{csv_path} rows {rows[a].line}-{rows[b - 1].line}",
            )
        )
    return drives

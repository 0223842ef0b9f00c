"""comma.ai research dataset (``camera/<name>.h5`` + ``log/<name>.h5``) as streamed Drives.

Camera file: dataset ``X``, uint8 ``N x 3 x 160 x 320`` (channels first), 20 Hz. Log file: signals
at 100 Hz, among them ``steering_angle`` (deg, the steering-wheel angle, positive = left),
``speed`` (m/s), ``times`` (s) and ``cam1_ptr`` (the camera frame index of each log row).
The label is already the project's convention (``stlstm.runtime.core.angle``): the steering-wheel
angle in degrees, positive = left; it is kept as it is.

Alignment: the label of frame k is the mean ``steering_angle`` of the log rows whose ``cam1_ptr``
rounds to k (about 5 rows at 100 Hz); its timestamp is the earliest ``times`` of those rows (or
k / 20 Hz when the log has no ``times``). Frames with no log row are dropped; a recording is split
into separate Drives wherever frames are missing or time does not increase.

Streaming: only the log (small) is read at load time; ``X`` is never read whole. Each Drive's
``read_frame`` is a ``CommaFrameReader`` that opens the camera file lazily (again in a forked
worker: every DataLoader worker holds its own handles), reads one ``X[k]`` per call and transposes
it CHW -> HWC. A process keeps at most ``MAX_OPEN_CAMERA_FILES`` camera files open (the least
recently read is closed first), so a data set of thousands of files (comma2k19) stays within the
open-file limit, and the Drives of one file share its handle.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ..core.angle import STEERING_WHEEL
from .base import NATIVE_HEIGHT_PX, NATIVE_WIDTH_PX, DataError, Drive

CAMERA_RATE_HZ = 20.0
CAMERA_DATASET = "X"
LOG_STEERING = "steering_angle"
LOG_FRAME_PTR = "cam1_ptr"
LOG_TIMES = "times"
MAX_OPEN_CAMERA_FILES = 64  # per process (each DataLoader worker is one)


class _OpenFiles:
    """This process's open camera files, least recently read first (reset after a fork: a
    child never uses its parent's handles)."""

    def __init__(self, limit: int):
        self.limit = limit
        self.pid = -1
        self.files: OrderedDict[Path, h5py.File] = OrderedDict()

    def get(self, path: Path) -> h5py.File:
        if self.pid != os.getpid():  # a fresh process: the inherited handles are not ours
            self.files = OrderedDict()
            self.pid = os.getpid()
        f = self.files.get(path)
        if f is not None:
            self.files.move_to_end(path)
            return f
        try:
            f = h5py.File(path, "r")
        except OSError as exc:
            raise DataError(f"{path}: cannot open camera file ({exc})") from None
        self.files[path] = f
        while len(self.files) > self.limit:
            _, oldest = self.files.popitem(last=False)
            oldest.close()
        return f

    def close(self, path: Path) -> None:
        if self.pid == os.getpid():
            f = self.files.pop(path, None)
            if f is not None:
                f.close()

    def open_paths(self) -> list[Path]:
        return list(self.files) if self.pid == os.getpid() else []


OPEN_CAMERA_FILES = _OpenFiles(MAX_OPEN_CAMERA_FILES)


@dataclass(frozen=True)
class CommaConfig:
    """How a comma.ai recording is read."""

    camera_rate_hz: float = CAMERA_RATE_HZ
    max_abs_steering_deg: float = 1000.0  # larger values are treated as corrupt labels


class CommaFrameReader:
    """``read_frame`` of one comma Drive: frame i = ``X[frame_index[i]]`` as (160, 320, 3) uint8.

    Holds the path and the frame indices only; the h5 file is opened on first read, in each
    process that reads (``OPEN_CAMERA_FILES``). Picklable. ``close()`` releases the file.
    """

    def __init__(self, camera_path: Path, frame_index: np.ndarray):
        self.camera_path = Path(camera_path)
        self.frame_index = np.asarray(frame_index, dtype=np.int64)

    def _dataset(self) -> h5py.Dataset:
        return OPEN_CAMERA_FILES.get(self.camera_path)[CAMERA_DATASET]

    def __call__(self, i: int) -> np.ndarray:
        if not 0 <= i < self.frame_index.shape[0]:
            raise DataError(
                f"{self.camera_path}: frame index {i} out of range [0, {self.frame_index.shape[0]})"
            )
        k = int(self.frame_index[i])
        chw = self._dataset()[k]
        if chw.shape != (3, NATIVE_HEIGHT_PX, NATIVE_WIDTH_PX):
            raise DataError(
                f"{self.camera_path}: X[{k}]: expected shape (3, {NATIVE_HEIGHT_PX}, "
                f"{NATIVE_WIDTH_PX}), found {chw.shape}"
            )
        return np.ascontiguousarray(chw.transpose(1, 2, 0))

    def close(self) -> None:
        OPEN_CAMERA_FILES.close(self.camera_path)


def camera_files(root: str | Path) -> list[tuple[Path, Path]]:
    """(camera, log) path pairs under ``root`` (a folder with ``camera/`` and ``log/``) or for a
    single camera file ``.../camera/<name>.h5`` (log at ``../log/<name>.h5``). Raises DataError."""
    p = Path(root)
    if p.is_file():
        cams = [p]
    elif (p / "camera").is_dir():
        cams = sorted((p / "camera").glob("*.h5"))
        if not cams:
            raise DataError(f"{p / 'camera'}: no .h5 camera files found")
    else:
        raise DataError(
            f"{p}: not a comma.ai dataset (expected a folder with camera/ and log/, or a "
            f"camera/<name>.h5 file)"
        )
    pairs = []
    for cam in cams:
        log = cam.parent.parent / "log" / cam.name
        if not log.is_file():
            raise DataError(f"{cam}: log file not found (expected {log})")
        pairs.append((cam, log))
    return pairs


def _camera_frame_count(cam: Path) -> int:
    try:
        with h5py.File(cam, "r") as f:
            if CAMERA_DATASET not in f:
                raise DataError(f"{cam}: no dataset '{CAMERA_DATASET}' (found {sorted(f.keys())})")
            x = f[CAMERA_DATASET]
            expected = (3, NATIVE_HEIGHT_PX, NATIVE_WIDTH_PX)
            if x.ndim != 4 or tuple(x.shape[1:]) != expected or x.dtype != np.uint8:
                raise DataError(
                    f"{cam}: {CAMERA_DATASET}: expected uint8 N x {' x '.join(map(str, expected))}"
                    f", found {x.dtype} {' x '.join(map(str, x.shape))}"
                )
            return int(x.shape[0])
    except OSError as exc:
        raise DataError(f"{cam}: cannot open camera file ({exc})") from None


def _read_log(log: Path, cfg: CommaConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """cam1_ptr (int64), steering_angle (float64), times (float64 s or None), all 1-D."""
    try:
        with h5py.File(log, "r") as f:
            for key in (LOG_FRAME_PTR, LOG_STEERING):
                if key not in f:
                    raise DataError(f"{log}: no dataset '{key}' (found {sorted(f.keys())})")
            ptr = np.asarray(f[LOG_FRAME_PTR][()], dtype=np.float64).reshape(-1)
            steer = np.asarray(f[LOG_STEERING][()], dtype=np.float64).reshape(-1)
            times = (
                np.asarray(f[LOG_TIMES][()], dtype=np.float64).reshape(-1)
                if LOG_TIMES in f
                else None
            )
    except OSError as exc:
        raise DataError(f"{log}: cannot open log file ({exc})") from None
    for key, arr in ((LOG_STEERING, steer), (LOG_TIMES, times)):
        if arr is not None and arr.shape != ptr.shape:
            raise DataError(
                f"{log}: {key}: expected {ptr.shape[0]} rows like {LOG_FRAME_PTR}, "
                f"found {arr.shape[0]}"
            )
    for key, arr in ((LOG_FRAME_PTR, ptr), (LOG_STEERING, steer), (LOG_TIMES, times)):
        if arr is None:
            continue
        bad = np.nonzero(~np.isfinite(arr))[0]
        if bad.size:
            raise DataError(
                f"{log}: {key}: row {bad[0]}: expected a finite number, found {arr[bad[0]]}"
            )
    big = np.nonzero(np.abs(steer) > cfg.max_abs_steering_deg)[0]
    if big.size:
        raise DataError(
            f"{log}: {LOG_STEERING}: row {big[0]}: expected |angle| <= "
            f"{cfg.max_abs_steering_deg:g} deg, found {steer[big[0]]}"
        )
    return np.rint(ptr).astype(np.int64), steer, times


def _align(
    ptr: np.ndarray, steer: np.ndarray, times: np.ndarray | None, n_frames: int, rate_hz: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames that have log rows: (frame_index, steering_deg mean, t_ns earliest)."""
    ok = (ptr >= 0) & (ptr < n_frames)
    ptr, steer = ptr[ok], steer[ok]
    count = np.bincount(ptr, minlength=n_frames)
    frames = np.nonzero(count)[0]
    mean = np.bincount(ptr, weights=steer, minlength=n_frames)[frames] / count[frames]
    if times is not None:
        t_first = np.full(n_frames, np.inf)
        np.minimum.at(t_first, ptr, times[ok])
        t_ns = np.rint(t_first[frames] * 1e9).astype(np.int64)
    else:
        t_ns = np.rint(frames * (1e9 / rate_hz)).astype(np.int64)
    return frames.astype(np.int64), mean.astype(np.float32), t_ns


def _load_pair(cam: Path, log: Path, cfg: CommaConfig) -> list[Drive]:
    n_frames = _camera_frame_count(cam)
    ptr, steer, times = _read_log(log, cfg)
    frames, steering_deg, t_ns = _align(ptr, steer, times, n_frames, cfg.camera_rate_hz)
    if frames.size == 0:
        raise DataError(
            f"{log}: no {LOG_FRAME_PTR} row points at a frame of {cam} "
            f"(expected values in [0, {n_frames}))"
        )
    breaks = np.nonzero((np.diff(frames) != 1) | (np.diff(t_ns) <= 0))[0] + 1
    cuts = [0, *breaks.tolist(), frames.size]
    drives = []
    for k in range(len(cuts) - 1):
        a, b = cuts[k], cuts[k + 1]
        dt = np.diff(t_ns[a:b])
        rate_hz = 1e9 / float(np.median(dt)) if dt.size else cfg.camera_rate_hz
        drives.append(
            Drive(
                name=f"comma:{cam.stem}:{k}",
                timestamps_ns=t_ns[a:b],
                steering_deg=steering_deg[a:b],
                frame_height_px=NATIVE_HEIGHT_PX,
                frame_width_px=NATIVE_WIDTH_PX,
                rate_hz=rate_hz,
                read_frame=CommaFrameReader(cam, frames[a:b]),
                steering_quantity=STEERING_WHEEL,
                source=f"{cam} frames {frames[a]}-{frames[b - 1]}",
            )
        )
    return drives


def load_comma(root: str | Path, config: CommaConfig | None = None) -> list[Drive]:
    """Drives of a comma.ai research dataset folder, or of one camera file (log beside it).

    Raises DataError for a missing file, a camera file without a uint8 N x 3 x 160 x 320 ``X``, a
    log without ``cam1_ptr`` / ``steering_angle``, non-finite values (naming the row), or a log
    that points at no frame.
    """
    cfg = config or CommaConfig()
    drives: list[Drive] = []
    for cam, log in camera_files(root):
        drives.extend(_load_pair(cam, log, cfg))
    return drives


def close_drives(drives: list[Drive]) -> None:
    """Close the camera files the comma Drives among ``drives`` hold open (others: no-op)."""
    for d in drives:
        close = getattr(d.read_frame, "close", None)
        if callable(close):
            close()

"""Tiny on-disk data fixtures for tests: a Udacity driving_log.csv with JPEGs, a comma.ai h5 pair.

Pure helpers that WRITE into a directory you give them (e.g. pytest's ``tmp_path``) and return
the path to hand to a loader. Frame i is recognisable: Udacity JPEG i is a flat colour of
``udacity_frame_level(i)`` (all channels, JPEG keeps it within a few levels); comma frame i has
channel c filled with ``comma_frame_value(i, c)`` and pixel (row 0, col 1) of channel 0 set to
255 (to check the CHW -> HWC transpose).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np

UDACITY_PERIOD_MS = 75
UDACITY_WINDOWS_DIR = r"C:\Users\someone\Desktop\sim data\IMG"
COMMA_LOG_ROWS_PER_FRAME = 5  # 100 Hz log, 20 Hz camera


def udacity_frame_level(i: int) -> int:
    """Grey level of Udacity fixture frame i."""
    return (20 + 17 * i) % 236


def udacity_steering(i: int, n_frames: int) -> float:
    """Normalised steering of fixture row i: a ramp from -1 to 1 (row 0 = -1, last = +1)."""
    return -1.0 + 2.0 * i / max(n_frames - 1, 1)


def udacity_file_name(t_ms: int) -> str:
    """``center_YYYY_MM_DD_HH_MM_SS_mmm.jpg`` for ``t_ms`` ms after 2024-01-31 22:05:00."""
    sec, ms = divmod(t_ms, 1000)
    minute, sec = divmod(sec, 60)
    hour, minute = divmod(minute + 5, 60)
    return f"center_2024_01_31_{22 + hour:02d}_{minute:02d}_{sec:02d}_{ms:03d}.jpg"


def write_udacity_fixture(
    dirpath: str | Path, n_frames: int = 12, gap_at: int | None = None, gap_s: float = 10.0
) -> Path:
    """Write ``driving_log.csv`` + ``IMG/center_*.jpg`` (320x160) into dirpath; return the CSV.

    The simulator's quirks: no header, absolute Windows paths, a leading space in every field
    after the first, left/right images named but absent. Rows are 75 ms apart; ``gap_at=k``
    inserts a jump of ``gap_s`` seconds before row k (so the loader splits there).
    """
    root = Path(dirpath)
    img_dir = root / "IMG"
    img_dir.mkdir(parents=True, exist_ok=True)
    lines = []
    t_ms = 0
    for i in range(n_frames):
        if gap_at is not None and i == gap_at:
            t_ms += int(gap_s * 1000)
        name = udacity_file_name(t_ms)
        frame = np.full((160, 320, 3), udacity_frame_level(i), np.uint8)
        cv2.imwrite(str(img_dir / name), frame)
        win = UDACITY_WINDOWS_DIR
        fields = [
            f"{win}\\{name}",
            f"{win}\\{name.replace('center_', 'left_')}",
            f"{win}\\{name.replace('center_', 'right_')}",
            f"{udacity_steering(i, n_frames):.6g}",
            "0.5",
            "0",
            "30.1",
        ]
        lines.append(", ".join(fields))
        t_ms += UDACITY_PERIOD_MS
    csv_path = root / "driving_log.csv"
    csv_path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return csv_path


def comma_frame_value(i: int, channel: int) -> int:
    """Value of channel ``channel`` of comma fixture frame i (before the marker pixel)."""
    return (3 * i + 60 * channel + 1) % 251


def comma_steering(k: int, row: int) -> float:
    """steering_angle (deg) of the ``row``-th log row (0..4) pointing at frame k."""
    return 2.0 * k - 10.0 + 0.1 * row


def write_comma_fixture(
    dirpath: str | Path,
    n_frames: int = 20,
    name: str = "tiny",
    skip_frames: tuple[int, ...] = (),
    with_times: bool = True,
) -> Path:
    """Write ``camera/<name>.h5`` and ``log/<name>.h5`` under dirpath; return dirpath.

    Camera ``X``: uint8 (n_frames, 3, 160, 320), one chunk per frame. Log at 100 Hz: 5 rows per
    frame, ``cam1_ptr`` = k (float, as in the real set), ``steering_angle`` = comma_steering(k,
    row) (so frame k's mean label is 2k - 9.8), ``speed``, and ``times`` (s, from 1000.0) unless
    ``with_times`` is False. Frames in ``skip_frames`` get no log row.
    """
    root = Path(dirpath)
    (root / "camera").mkdir(parents=True, exist_ok=True)
    (root / "log").mkdir(parents=True, exist_ok=True)
    x = np.empty((n_frames, 3, 160, 320), np.uint8)
    for i in range(n_frames):
        for c in range(3):
            x[i, c] = comma_frame_value(i, c)
        x[i, 0, 0, 1] = 255
    with h5py.File(root / "camera" / f"{name}.h5", "w") as f:
        f.create_dataset("X", data=x, chunks=(1, 3, 160, 320))
    ptr, steer, times = [], [], []
    for k in range(n_frames):
        for row in range(COMMA_LOG_ROWS_PER_FRAME):
            if k in skip_frames:
                continue
            ptr.append(float(k))
            steer.append(comma_steering(k, row))
            times.append(1000.0 + (k * COMMA_LOG_ROWS_PER_FRAME + row) / 100.0)
    with h5py.File(root / "log" / f"{name}.h5", "w") as f:
        f.create_dataset("cam1_ptr", data=np.array(ptr, np.float64))
        f.create_dataset("steering_angle", data=np.array(steer, np.float64))
        f.create_dataset("speed", data=np.full(len(ptr), 12.5))
        if with_times:
            f.create_dataset("times", data=np.array(times, np.float64))
    return root


CH2_START_NS = 1_479_425_441_182_877_835  # the first frame of CH2_001
CH2_PERIOD_NS = 50_000_000  # 20 Hz


def ch2_angle_rad(i: int) -> float:
    """Steering-wheel angle (rad, positive = left) of CH2 fixture frame i: rows 0-2 steer right,
    the rest left, up to +0.5 rad at row 11."""
    return -0.3 + 0.8 * i / 11.0


def ch2_times_ns(n_frames: int, gap_at: int | None = None, gap_s: float = 2.0) -> list[int]:
    """Camera timestamps (ns) of the fixture: 20 Hz with +-1.4 ms of jitter, as the real drive,
    and a jump of ``gap_s`` before frame ``gap_at``."""
    out, t = [], CH2_START_NS
    for i in range(n_frames):
        if gap_at is not None and i == gap_at:
            t += int(gap_s * 1e9)
        out.append(t + (1_400_000 if i % 2 else -1_400_000))
        t += CH2_PERIOD_NS
    return out


def write_ch2_fixture(
    dirpath: str | Path,
    n_frames: int = 12,
    fmt: str = "challenge",
    size_wh: tuple[int, int] = (320, 240),
    gap_at: int | None = None,
    gap_s: float = 2.0,
) -> Path:
    """A Udacity challenge-2 folder: ``center/<ns>.jpg`` (frame i a flat grey of
    ``udacity_frame_level(i)``, ``size_wh``) and its labels ``ch2_angle_rad(i)`` at
    ``ch2_times_ns``, as the challenge's ``CH2_final_evaluation.csv`` (``fmt="challenge"``) or
    the community ``interpolated.csv`` (``fmt="interpolated"``: left/right camera rows between
    the centre ones, as that export has them). Returns the folder."""
    root = Path(dirpath)
    (root / "center").mkdir(parents=True, exist_ok=True)
    w, h = size_wh
    times = ch2_times_ns(n_frames, gap_at, gap_s)
    for i, t in enumerate(times):
        cv2.imwrite(
            str(root / "center" / f"{t}.jpg"), np.full((h, w, 3), udacity_frame_level(i), np.uint8)
        )
    if fmt == "challenge":
        lines = ["frame_id,steering_angle,public"]
        lines += [f"{t},{ch2_angle_rad(i):.10g},{i % 2}" for i, t in enumerate(times)]
        (root / "CH2_final_evaluation.csv").write_text("\n".join(lines) + "\n")
    elif fmt == "interpolated":
        lines = ["index,timestamp,width,height,frame_id,filename,angle,torque,speed,lat,long,alt"]
        k = 0
        for i, t in enumerate(times):
            for cam in ("left_camera", "center_camera", "right_camera"):
                folder = cam.split("_")[0]
                lines.append(
                    f"{k},{t + (cam != 'center_camera')},640,480,{cam},{folder}/{t}.jpg,"
                    f"{ch2_angle_rad(i):.10g},0.25,12.5,37.4,-122.3,-40.0"
                )
                k += 1
        (root / "interpolated.csv").write_text("\n".join(lines) + "\n")
    else:
        raise ValueError(f"fmt: 'challenge' or 'interpolated', not {fmt!r}")
    return root

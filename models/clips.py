"""Clips over Drives: index, train/validation/test blocks in time, and reading a clip's frames.

A clip is ``clip_len`` consecutive frames of one drive, its target the label at the last frame.
A clip never crosses a drive boundary or a time gap: consecutive timestamps further apart than
``GAP_FACTOR`` x the drive's median period, or not increasing. The split is contiguous in time,
never interleaved: per drive, the last ``test_fraction`` of the frames is the test block
(reported, never used to choose anything), the ``val_fraction`` before it the validation block
(model selection, early stopping), the rest, first in time, training; no clip straddles a cut
(neighbouring frames are nearly identical, so an interleaved split would leak). With
``test_fraction`` 0 there is no test block and the last ``val_fraction`` is validation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..runtime.data.base import ClipRef, DataError, Drive

GAP_FACTOR = 2.5


def gap_after(drive: Drive, gap_factor: float = GAP_FACTOR) -> np.ndarray:
    """(N-1,) bool: True where frames j and j+1 are not consecutive in time."""
    t_ns = np.asarray(drive.timestamps_ns, dtype=np.int64)
    dt = t_ns[1:] - t_ns[:-1]  # np.diff, whose numpy 2.4 stub types int64 differences as timedelta
    if dt.size == 0:
        return np.zeros(0, bool)
    positive = dt[dt > 0]
    period = float(np.median(positive)) if positive.size else 0.0
    return (dt <= 0) | (dt > gap_factor * period)


def _valid_ends(drive: Drive, clip_len: int, lo: int, hi: int) -> np.ndarray:
    """Frame indices e in [lo + clip_len - 1, hi) whose clip [e - clip_len + 1, e] has no gap."""
    n = min(hi, len(drive))
    if n - lo < clip_len:
        return np.zeros(0, np.int64)
    gaps = np.concatenate([[0], np.cumsum(gap_after(drive))])  # gaps[j] = gaps before frame j
    ends = np.arange(lo + clip_len - 1, n)
    ok = gaps[ends] == gaps[ends - clip_len + 1]
    return ends[ok]


def _check_clip_len(clip_len: int) -> None:
    if not isinstance(clip_len, (int, np.integer)) or clip_len < 1:
        raise DataError(f"clip_len: expected an integer >= 1, found {clip_len!r}")


def clip_refs(drives: list[Drive], clip_len: int) -> list[ClipRef]:
    """Every clip of ``clip_len`` consecutive frames of each drive, in drive and time order."""
    _check_clip_len(clip_len)
    refs: list[ClipRef] = []
    for k, d in enumerate(drives):
        refs.extend(ClipRef(k, int(e)) for e in _valid_ends(d, clip_len, 0, len(d)))
    return refs


def _sources(drives: list[Drive]) -> str:
    names = sorted({d.source or d.name for d in drives})
    shown = ", ".join(names[:3]) + (f" (+{len(names) - 3} more)" if len(names) > 3 else "")
    return shown or "no drives"


@dataclass(frozen=True)
class Blocks:
    """The clips of each block, in drive and time order (``test`` empty without a test block)."""

    train: list[ClipRef]
    val: list[ClipRef]
    test: list[ClipRef]


def block_cuts(n_frames: int, val_fraction: float, test_fraction: float) -> tuple[int, int]:
    """(val_start, test_start) frame indices of a drive of ``n_frames`` frames: training is
    [0, val_start), validation [val_start, test_start), test [test_start, n_frames)."""
    test_start = n_frames - round(test_fraction * n_frames)
    return test_start - round(val_fraction * n_frames), test_start


def fraction_flags_error(val_fraction: float, test_fraction: float) -> str | None:
    """The usage error of ``--val-fraction`` and ``--test-fraction`` that leave no frame to
    train on (stlstm-train and stlstm-data refuse them in their parsers), or None."""
    if val_fraction + test_fraction < 1.0:
        return None
    return (
        f"--val-fraction {val_fraction:g} + --test-fraction {test_fraction:g}: the two must "
        "sum to less than 1 (frames must remain to train on)"
    )


def check_fractions(val_fraction: float, test_fraction: float) -> None:
    """Raises DataError unless val in (0, 1), test in [0, 1) and val + test < 1."""
    if not 0.0 < val_fraction < 1.0:
        raise DataError(f"val_fraction: expected a value in (0, 1), found {val_fraction}")
    if not 0.0 <= test_fraction < 1.0:
        raise DataError(f"test_fraction: expected a value in [0, 1), found {test_fraction}")
    if val_fraction + test_fraction >= 1.0:
        raise DataError(
            f"val_fraction {val_fraction:g} + test_fraction {test_fraction:g} = "
            f"{val_fraction + test_fraction:g}: the two must sum to less than 1 "
            f"(frames must remain to train on)"
        )


def split_blocks(
    drives: list[Drive], clip_len: int, val_fraction: float = 0.2, test_fraction: float = 0.0
) -> Blocks:
    """Train, validation and test clips: per drive three contiguous blocks in time.

    Raises DataError for fractions out of range, or when the training or validation block (or,
    with ``test_fraction`` > 0, the test block) would be empty (naming the data source).
    """
    _check_clip_len(clip_len)
    check_fractions(val_fraction, test_fraction)
    train: list[ClipRef] = []
    val: list[ClipRef] = []
    test: list[ClipRef] = []
    for k, d in enumerate(drives):
        n = len(d)
        val_start, test_start = block_cuts(n, val_fraction, test_fraction)
        train.extend(ClipRef(k, int(e)) for e in _valid_ends(d, clip_len, 0, val_start))
        val.extend(ClipRef(k, int(e)) for e in _valid_ends(d, clip_len, val_start, test_start))
        test.extend(ClipRef(k, int(e)) for e in _valid_ends(d, clip_len, test_start, n))
    blocks = [("training", train), ("validation", val)]
    if test_fraction > 0:
        blocks.append(("test", test))
    for name, refs in blocks:
        if not refs:
            total = sum(len(d) for d in drives)
            raise DataError(
                f"{_sources(drives)}: empty {name} split ({len(drives)} drives, {total} frames, "
                f"clip_len {clip_len}, val_fraction {val_fraction}, test_fraction "
                f"{test_fraction}): need more frames per drive"
            )
    return Blocks(train, val, test)


def split_train_val(
    drives: list[Drive], clip_len: int, val_fraction: float = 0.2, test_fraction: float = 0.0
) -> tuple[list[ClipRef], list[ClipRef]]:
    """(train, val) clips of ``split_blocks`` (the test block left out, never returned here).

    Raises DataError when the fractions are out of range or a block would be empty.
    """
    blocks = split_blocks(drives, clip_len, val_fraction, test_fraction)
    return blocks.train, blocks.val


def read_clip(
    drives: list[Drive], ref: ClipRef, clip_len: int, out: np.ndarray | None = None
) -> np.ndarray:
    """Frames ``ref.end - clip_len + 1 .. ref.end`` of ``ref.drive``: (clip_len, H, W, 3) uint8.

    ``out``, when given, is a preallocated array of that shape written in place. Raises DataError
    for a clip outside its drive or a frame of the wrong shape.
    """
    d = drives[ref.drive]
    start = ref.end - clip_len + 1
    if start < 0 or ref.end >= len(d):
        raise DataError(
            f"{d.name}: clip ending at {ref.end} (len {clip_len}) outside [0, {len(d)})"
        )
    shape = (clip_len, d.frame_height_px, d.frame_width_px, 3)
    if out is None:
        out = np.empty(shape, np.uint8)
    for t in range(clip_len):
        frame = d.read_frame(start + t)
        if frame.shape != shape[1:]:
            raise DataError(
                f"{d.source or d.name}: frame {start + t}: expected shape "
                f"{shape[1:]}, found {frame.shape}"
            )
        out[t] = frame
    return out


def clip_targets(drives: list[Drive], refs: list[ClipRef]) -> np.ndarray:
    """(len(refs),) float32 steering_deg at each clip's last frame."""
    return np.array([drives[r.drive].steering_deg[r.end] for r in refs], dtype=np.float32)

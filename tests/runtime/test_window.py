"""The preallocated 3-frame window."""

from __future__ import annotations

import numpy as np
import pytest

from stlstm.runtime.core.preprocess import FrameError, FrameGeometry, preprocess_frame
from stlstm.runtime.window import FrameWindow

GEOM = FrameGeometry(height_px=8, width_px=16, crop_top_frac=0.25)


def frame(level: int) -> np.ndarray:
    return np.full((32, 64, 3), level, np.uint8)


def test_push_keeps_the_last_frames_oldest_first_in_one_buffer():
    win = FrameWindow(3, GEOM)
    buffer = win.clip
    assert buffer.shape == (1, 3, 8, 16, 3) and not win.full
    for level in (10, 20, 30, 40):
        win.push(frame(level))
    assert win.full and win.frames_seen == 4
    assert win.clip is buffer  # never reallocated
    assert [int(win.clip[0, t].mean()) for t in range(3)] == [20, 30, 40]
    assert np.shares_memory(win.newest, buffer) and win.newest.shape == (1, 8, 16, 3)
    assert win.newest.flags.c_contiguous


def test_push_preprocesses_per_the_geometry():
    rng = np.random.default_rng(0)
    src = rng.integers(0, 256, (32, 64, 3), dtype=np.uint8)
    win = FrameWindow(3, GEOM)
    win.push(src)
    assert np.array_equal(win.clip[0, -1], preprocess_frame(src, GEOM))


def test_a_bad_frame_leaves_the_window_untouched():
    win = FrameWindow(3, GEOM)
    for level in (1, 2, 3):
        win.push(frame(level))
    before = win.clip.copy()
    with pytest.raises(FrameError, match="expected"):
        win.push(np.zeros((32, 64), np.uint8))
    with pytest.raises(FrameError, match="uint8"):
        win.push(np.zeros((32, 64, 3), np.float32))
    assert np.array_equal(win.clip, before) and win.frames_seen == 3


def test_push_preprocessed_checks_the_model_size():
    win = FrameWindow(3, GEOM)
    win.push_preprocessed(np.full((8, 16, 3), 7, np.uint8))
    assert int(win.clip[0, -1].mean()) == 7
    with pytest.raises(FrameError, match=r"\(8, 16, 3\)"):
        win.push_preprocessed(np.zeros((9, 16, 3), np.uint8))


def test_reset_and_clip_len_one():
    win = FrameWindow(1, GEOM)
    win.push(frame(5))
    assert win.full
    win.reset()
    assert not win.full and win.clip.max() == 0
    with pytest.raises(ValueError):
        FrameWindow(0, GEOM)

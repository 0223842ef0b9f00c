"""Tests of clip indexing, the train/val split and clip reading (stlstm.models.clips)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stlstm.models.clips import (
    clip_refs,
    clip_targets,
    gap_after,
    read_clip,
    split_blocks,
    split_train_val,
)
from stlstm.runtime.data.base import ClipRef, DataError, Drive
from stlstm.runtime.data.udacity import load_udacity
from tests.fixtures_data import write_udacity_fixture


def _drive(t_ms: list[int], name: str = "d") -> Drive:
    """A drive whose frame i is filled with i and whose label is i (deg)."""
    n = len(t_ms)
    return Drive(
        name=name,
        timestamps_ns=np.array(t_ms, np.int64) * 1_000_000,
        steering_deg=np.arange(n, dtype=np.float32),
        frame_height_px=4,
        frame_width_px=6,
        rate_hz=20.0,
        read_frame=lambda i: np.full((4, 6, 3), i, np.uint8),
        steering_quantity="steering_wheel_angle",
        source=f"test:{name}",
    )


def _regular(n: int, name: str = "d") -> Drive:
    return _drive([50 * i for i in range(n)], name)


def test_clips_of_one_drive() -> None:
    refs = clip_refs([_regular(6)], 3)
    assert refs == [ClipRef(0, e) for e in (2, 3, 4, 5)]


def test_clips_never_cross_drive_boundary() -> None:
    drives = [_regular(4, "a"), _regular(3, "b"), _regular(2, "c")]
    refs = clip_refs(drives, 3)
    assert refs == [ClipRef(0, 2), ClipRef(0, 3), ClipRef(1, 2)]
    assert all(r.end - 2 >= 0 for r in refs)


def test_clips_never_cross_time_gap() -> None:
    t = [0, 50, 100, 150, 400, 450, 500, 550]  # a 250 ms hole after frame 3 (5x the period)
    d = _drive(t)
    assert np.nonzero(gap_after(d))[0].tolist() == [3]
    ends = [r.end for r in clip_refs([d], 3)]
    assert ends == [2, 3, 6, 7]
    for e in ends:
        window = np.diff(d.timestamps_ns[e - 2 : e + 1])
        assert window.max() <= 2.5 * 50_000_000


def test_small_jitter_is_not_a_gap() -> None:
    d = _drive([0, 50, 110, 150, 200, 260])  # +-10 ms jitter: < 2.5 x median
    assert len(clip_refs([d], 3)) == 4


def test_time_going_backwards_is_a_gap() -> None:
    d = _drive([0, 50, 100, 60, 110, 160])
    assert [r.end for r in clip_refs([d], 3)] == [2, 5]


def test_clip_len_one_and_bad() -> None:
    assert len(clip_refs([_regular(5)], 1)) == 5
    with pytest.raises(DataError, match="clip_len"):
        clip_refs([_regular(5)], 0)


def test_split_is_contiguous_and_not_interleaved() -> None:
    drives = [_regular(100, "a"), _regular(50, "b")]
    train, val = split_train_val(drives, 3, val_fraction=0.2)
    for k, n in ((0, 100), (1, 50)):
        cut = n - round(0.2 * n)
        tr = [r.end for r in train if r.drive == k]
        va = [r.end for r in val if r.drive == k]
        assert max(tr) < cut  # every training frame before the cut
        assert min(va) - 2 >= cut  # every validation frame at or after it: no straddling clip
        assert tr == list(range(2, cut)) and va == list(range(cut + 2, n))  # contiguous blocks
    assert not set(train) & set(val)


def test_split_respects_gaps() -> None:
    d = _drive([50 * i for i in range(20)] + [5000 + 50 * i for i in range(20)])
    train, val = split_train_val([d], 3, 0.25)
    for r in train + val:
        assert not gap_after(d)[r.end - 2 : r.end].any()


def test_empty_split_names_source() -> None:
    with pytest.raises(DataError, match=r"test:tiny: empty validation split"):
        split_train_val([_regular(6, "tiny")], 3, 0.2)  # 1 val frame < clip_len
    with pytest.raises(DataError, match="val_fraction"):
        split_train_val([_regular(60)], 3, 0.0)


def _frames_of(refs: list[ClipRef], drive: int) -> set[int]:
    return {i for r in refs if r.drive == drive for i in range(r.end - 2, r.end + 1)}


def test_three_blocks_contiguous_in_time_and_disjoint() -> None:
    drives = [_regular(100, "a"), _regular(50, "b")]
    b = split_blocks(drives, 3, val_fraction=0.2, test_fraction=0.2)
    for k, n in ((0, 100), (1, 50)):
        tr, va, te = (_frames_of(x, k) for x in (b.train, b.val, b.test))
        assert not tr & va and not va & te and not tr & te  # no frame, so no clip, in two blocks
        assert max(tr) < min(va) and max(va) < min(te)  # train, then validation, then test
        val_start, test_start = n - round(0.4 * n), n - round(0.2 * n)
        assert [r.end for r in b.train if r.drive == k] == list(range(2, val_start))
        assert [r.end for r in b.val if r.drive == k] == list(range(val_start + 2, test_start))
        assert [r.end for r in b.test if r.drive == k] == list(range(test_start + 2, n))
    # without a test block, the validation block is the one split_train_val always gave
    assert split_train_val(drives, 3, 0.2) == (
        split_blocks(drives, 3, 0.2, 0.0).train,
        split_blocks(drives, 3, 0.2, 0.0).val,
    )
    assert split_blocks(drives, 3, 0.2, 0.0).test == []
    # with one, the validation block moves before it: it is not the last 20 % any more
    assert split_train_val(drives, 3, 0.2, 0.2) == (b.train, b.val)


def test_blocks_never_cross_a_gap() -> None:
    t = [50 * i for i in range(30)] + [9000 + 50 * i for i in range(30)]  # one hole at frame 30
    d = _drive(t)
    b = split_blocks([d], 3, 0.2, 0.2)
    assert b.train and b.val and b.test
    for r in b.train + b.val + b.test:
        assert not gap_after(d)[r.end - 2 : r.end].any()
    assert not any(r.end - 2 < 30 <= r.end for r in b.train)  # the clip over the hole is gone


def test_empty_or_bad_test_block_refused() -> None:
    with pytest.raises(DataError, match=r"test:tiny: empty test split"):
        split_blocks([_regular(20, "tiny")], 3, 0.2, 0.05)  # 1 test frame < clip_len
    with pytest.raises(DataError, match="sum to less than 1"):
        split_blocks([_regular(60)], 3, 0.5, 0.5)
    with pytest.raises(DataError, match="test_fraction"):
        split_blocks([_regular(60)], 3, 0.2, -0.1)


def test_read_clip_frames_and_target() -> None:
    drives = [_regular(5, "a"), _regular(7, "b")]
    ref = ClipRef(1, 4)
    clip = read_clip(drives, ref, 3)
    assert clip.shape == (3, 4, 6, 3) and clip.dtype == np.uint8
    assert [int(clip[t, 0, 0, 0]) for t in range(3)] == [2, 3, 4]
    out = np.zeros((3, 4, 6, 3), np.uint8)
    assert read_clip(drives, ref, 3, out=out) is out and int(out[2, 0, 0, 0]) == 4
    np.testing.assert_array_equal(clip_targets(drives, [ref, ClipRef(0, 2)]), [4.0, 2.0])
    with pytest.raises(DataError, match="outside"):
        read_clip(drives, ClipRef(0, 1), 3)


def test_on_udacity_fixture_with_gap(tmp_path: Path) -> None:
    drives = load_udacity(write_udacity_fixture(tmp_path, n_frames=12, gap_at=5))
    refs = clip_refs(drives, 3)
    assert [(r.drive, r.end) for r in refs] == [(0, 2), (0, 3), (0, 4)] + [
        (1, e) for e in range(2, 7)
    ]
    assert read_clip(drives, refs[-1], 3).shape == (3, 160, 320, 3)

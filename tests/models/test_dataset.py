"""ClipDataset: clip shapes, labels, frame order, the per-drive cache, bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from stlstm.models.clips import clip_refs, split_train_val
from stlstm.models.dataset import ClipDataset, check_cache_fits
from stlstm.runtime.core.preprocess import FrameGeometry
from stlstm.runtime.data.base import ClipRef, DataError
from stlstm.runtime.data.synthetic import MAX_ROAD_WHEEL_DEG, STEERING_RATIO, synthetic_drives
from stlstm.runtime.data.udacity import load_udacity
from tests.fixtures_data import udacity_frame_level, write_udacity_fixture

GEOM = FrameGeometry(16, 32)


@pytest.fixture()
def udacity(tmp_path):
    return load_udacity(write_udacity_fixture(tmp_path, n_frames=12))


def test_clip_shapes_labels_and_frame_order(udacity):
    refs = clip_refs(udacity, 3)
    ds = ClipDataset(udacity, refs, GEOM, clip_len=3)
    assert len(ds) == 10  # 12 frames, clips of 3
    clip, target = ds[0]
    assert clip.shape == (3, 16, 32, 3) and clip.dtype == torch.uint8
    assert target.shape == (1,) and target.dtype == torch.float32
    for k, ref in enumerate(refs):
        assert ds.targets_deg[k] == pytest.approx(float(udacity[0].steering_deg[ref.end]))
        levels = [round(float(f.float().mean())) for f in ds[k][0]]
        expected = [udacity_frame_level(i) for i in range(ref.end - 2, ref.end + 1)]
        assert np.allclose(levels, expected, atol=3), (levels, expected)  # oldest frame first
    clips, targets = ds.batch([0, 5, 9])
    assert clips.shape == (3, 3, 16, 32, 3) and targets.shape == (3, 1)
    assert torch.equal(clips[1], ds[5][0])


def test_one_frame_model_sees_the_last_frame_of_each_clip(udacity):
    refs = clip_refs(udacity, 3)
    three = ClipDataset(udacity, refs, GEOM, clip_len=3)
    one = ClipDataset(udacity, refs, GEOM, clip_len=1)
    assert np.array_equal(one.targets_deg, three.targets_deg)
    for k in range(len(refs)):
        assert one[k][0].shape == (1, 16, 32, 3)
        assert torch.equal(one[k][0][0], three[k][0][-1])


def test_each_frame_is_read_once(udacity):
    reads: list[int] = []
    original = udacity[0].read_frame

    def counting(i: int) -> np.ndarray:
        reads.append(i)
        return original(i)

    udacity[0].read_frame = counting
    ds = ClipDataset(udacity, clip_refs(udacity, 3), GEOM, clip_len=3)
    for _epoch in range(3):
        for k in range(len(ds)):
            ds[k]
    assert sorted(reads) == list(range(12))
    assert ds.cached_frames() == 12


def test_synthetic_split_dataset():
    drives = synthetic_drives(n_frames=120, seed=1, segment_frames=60)
    _train, val = split_train_val(drives, 3, 0.25)
    ds = ClipDataset(drives, val, FrameGeometry(16, 32), clip_len=3)
    ds.warm()
    assert ds.cached_frames() == 2 * 15  # the last quarter of each 60-frame drive
    clips, targets = ds.batch(np.arange(len(ds)))
    assert clips.shape == (len(val), 3, 16, 32, 3)
    assert clips.float().std() > 5  # real images, not blank
    assert np.isfinite(targets.numpy()).all()
    assert targets.abs().max() <= STEERING_RATIO * MAX_ROAD_WHEEL_DEG  # steering-wheel deg


def test_nan_label_is_named(udacity):
    udacity[0].steering_deg[4] = np.nan
    with pytest.raises(DataError, match=r"row 4: steering label is nan"):
        ClipDataset(udacity, clip_refs(udacity, 3), GEOM, clip_len=3)


def test_ref_outside_drive(udacity):
    with pytest.raises(DataError, match=r"clip ending at row 1 .len 3. outside"):
        ClipDataset(udacity, [ClipRef(0, 1)], GEOM, clip_len=3)


def test_wrong_image_size_and_corrupt_image(tmp_path):
    csv = write_udacity_fixture(tmp_path, n_frames=12)
    drives = load_udacity(csv)
    images = sorted((tmp_path / "IMG").glob("center_*.jpg"))
    cv2.imwrite(str(images[5]), np.zeros((50, 100, 3), np.uint8))
    images[7].write_bytes(b"\xff\xd8 not really a jpeg")
    ds = ClipDataset(drives, clip_refs(drives, 3), GEOM, clip_len=3)
    with pytest.raises(DataError, match=images[5].name):
        ds[3]  # frames 3, 4, 5
    with pytest.raises(DataError, match=images[7].name):
        ds[6]  # frames 6, 7, 8


def test_streamed_dataset_reads_the_same_clips_and_keeps_nothing(udacity):
    refs = clip_refs(udacity, 3)
    cached = ClipDataset(udacity, refs, GEOM, clip_len=3)
    streamed = ClipDataset(udacity, refs, GEOM, clip_len=3, cache=False)
    clips, targets, idx = streamed.__getitems__([4, 0, 9])
    ref_clips, ref_targets = cached.batch([4, 0, 9])
    assert torch.equal(clips, ref_clips) and torch.equal(targets, ref_targets)
    assert idx.tolist() == [4, 0, 9] and idx.dtype == torch.int64
    streamed.warm()
    assert streamed.cached_frames() == 0 and streamed.cache_bytes() == 0


def test_cache_size_is_known_before_reading_and_checked(udacity):
    ds = ClipDataset(udacity, clip_refs(udacity, 3)[:4], GEOM, clip_len=3)  # frames 0..5
    assert ds.frames_needed() == 6 and ds.cache_bytes() == 6 * 16 * 32 * 3
    assert ds.cached_frames() == 0  # nothing read yet
    check_cache_fits([ds], processes=2, available_bytes=4 * ds.cache_bytes())
    with pytest.raises(DataError, match=r"pass --workers N to stream them"):
        check_cache_fits([ds], processes=3, available_bytes=4 * ds.cache_bytes())

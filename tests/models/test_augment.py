"""Training-time augmentation (models/augment.py): what each change does to pixels and labels."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stlstm.models.augment import AugmentConfig, AugmentError, augment_batch, smoothed_targets
from stlstm.runtime.data.base import ClipRef, Drive


def _batch(b: int = 8, t: int = 3, h: int = 6, w: int = 10) -> tuple[torch.Tensor, torch.Tensor]:
    """Clips whose column c holds 20 * c + (frame index), so moves can be read back."""
    cols = torch.arange(w, dtype=torch.int32) * 20
    clips = cols.view(1, 1, 1, w, 1) + torch.arange(t, dtype=torch.int32).view(1, t, 1, 1, 1)
    clips = clips.expand(b, t, h, w, 3).to(torch.uint8).clone()
    targets = torch.linspace(-10, 10, b).view(b, 1)
    return clips, targets


def test_off_by_default_is_the_identity():
    clips, y = _batch()
    out, oy = augment_batch(clips, y, AugmentConfig(), torch.Generator().manual_seed(0))
    assert out is clips and oy is y


def test_shift_moves_content_and_corrects_the_label():
    clips, y = _batch(b=64)
    cfg = AugmentConfig(shift_px=3, shift_deg_per_px=1.5)
    out, oy = augment_batch(clips, y, cfg, torch.Generator().manual_seed(1))
    for k in range(64):
        # column 5 of the output shows column 5 - s of the input: s from the pixel values
        s = 5 - int(out[k, 0, 0, 5, 0]) // 20
        assert -3 <= s <= 3
        expected = torch.roll(clips[k], s, dims=2)
        lo, hi = max(s, 0), 10 + min(s, 0)  # columns not filled from the edge
        assert torch.equal(out[k, :, :, lo:hi], expected[:, :, lo:hi])
        # content moved right (s > 0): the car points left of the road: steer right (lower).
        assert float(oy[k]) == pytest.approx(float(y[k]) - 1.5 * s)
    assert len({5 - int(out[k, 0, 0, 5, 0]) // 20 for k in range(64)}) == 7  # every shift drawn
    assert torch.equal(y, _batch(b=64)[1])  # the caller's targets untouched


def test_flip_mirrors_and_negates():
    clips, y = _batch(b=64)
    out, oy = augment_batch(clips, y, AugmentConfig(flip=True), torch.Generator().manual_seed(2))
    flipped = [k for k in range(64) if int(out[k, 0, 0, 0, 0]) == 180]
    assert 16 < len(flipped) < 48
    for k in range(64):
        if k in flipped:
            assert torch.equal(out[k], clips[k].flip(2)) and float(oy[k]) == -float(y[k])
        else:
            assert torch.equal(out[k], clips[k]) and float(oy[k]) == float(y[k])


def test_photometric_keeps_labels_and_is_one_draw_per_clip():
    clips, y = _batch(b=16)
    cfg = AugmentConfig(brightness=0.3, contrast=0.2, saturation=0.2)
    out, oy = augment_batch(clips, y, cfg, torch.Generator().manual_seed(3))
    assert torch.equal(oy, y) and out.dtype == torch.uint8 and out.shape == clips.shape
    assert not torch.equal(out, clips)
    gains = out.float().mean(dim=(2, 3, 4)) / clips.float().mean(dim=(2, 3, 4))  # (B, T)
    assert float((gains.max(1).values - gains.min(1).values).max()) < 0.03  # same for T frames
    assert float(gains[:, 0].std()) > 0.02  # but different between clips


def test_bad_settings_are_refused():
    with pytest.raises(AugmentError, match="brightness: expected a value in \\[0, 1\\)"):
        AugmentConfig(brightness=1.5)
    with pytest.raises(AugmentError, match="shift_px: expected >= 0"):
        AugmentConfig(shift_px=-1)


def test_smoothed_targets_stay_inside_a_gap_free_stretch():
    t_ms = [0, 50, 100, 150, 200, 1200, 1250, 1300]  # a gap before frame 5
    drive = Drive(
        "d",
        np.array(t_ms, np.int64) * 1_000_000,
        np.array([0, 0, 3, 0, 0, 9, 9, 0], np.float32),
        2,
        2,
        20.0,
        lambda i: np.zeros((2, 2, 3), np.uint8),
        "steering_wheel_angle",
    )
    refs = [ClipRef(0, e) for e in (2, 4, 5, 7)]
    np.testing.assert_allclose(smoothed_targets([drive], refs, 1), [3, 0, 9, 0])
    # 3 frames centred: frame 2: (0+3+0)/3; frame 4: (0+0)/2 (frame 5 is past the gap);
    # frame 5: (9+9)/2 (frame 4 is before it); frame 7: (9+0)/2.
    np.testing.assert_allclose(smoothed_targets([drive], refs, 3), [1, 0, 9, 4.5])

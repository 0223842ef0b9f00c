"""Training-time augmentation of clip batches, and smoothed training targets (real footage).

Applied by ``stlstm-train`` to training batches only (validation and every evaluation see the
frames and labels as they are). A batch is ``(B, T, H, W, 3)`` uint8 RGB clips at the model's
input size plus ``(B, 1)`` float32 targets in degrees; every clip gets one draw, the same for its
T frames (a clip is 0.1 s of one drive: its frames share the light and the camera pose).

- **Photometric**: brightness (a gain), contrast (around the clip's mean) and saturation (around
  each pixel's grey), each a uniform factor in ``1 +- amount``. The label does not change.
- **Horizontal shift** by up to ``shift_px`` model-input pixels (edge pixels repeated): for small
  angles a shift is a yaw rotation of the camera, of ``atan(shift * fov_width / width)``... so
  the steering that brings the car back changes with it: ``shift_deg_per_px`` degrees of label
  per pixel (positive shift = image content moved right = the car points left of where it did =
  it must steer right: the label decreases). 0 disables the correction (a pure shift).
- **Mirror** (``flip``): left-right, the label negated. On real roads it also moves the car to
  the other side of the road, so it is an option to measure, not a default.

``smoothed_targets``: the label averaged over a centred window of ``frames`` frames of its drive
(never across a time gap), for a training target with less sensor noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..runtime.core.errors import StlstmError
from ..runtime.data.base import ClipRef, Drive
from .clips import gap_after


class AugmentError(StlstmError, ValueError):
    """An augmentation setting out of its range."""


@dataclass(frozen=True)
class AugmentConfig:
    """Per-clip random changes of a training batch (all off by default)."""

    brightness: float = 0.0  # gain in [1 - b, 1 + b]
    contrast: float = 0.0
    saturation: float = 0.0
    shift_px: int = 0  # horizontal shift in [-shift_px, shift_px] model-input pixels
    shift_deg_per_px: float = 0.0  # label change per pixel of shift (see module doc)
    flip: bool = False  # mirror half the clips, label negated

    def __post_init__(self) -> None:
        for name in ("brightness", "contrast", "saturation"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise AugmentError(f"augment {name}: expected a value in [0, 1), found {value}")
        if self.shift_px < 0:
            raise AugmentError(f"augment shift_px: expected >= 0, found {self.shift_px}")

    @property
    def active(self) -> bool:
        return bool(
            self.brightness or self.contrast or self.saturation or self.shift_px or self.flip
        )


def _uniform(gen: torch.Generator, n: int, amount: float) -> torch.Tensor:
    return 1.0 + amount * (2.0 * torch.rand(n, generator=gen) - 1.0)


def _photometric(x: torch.Tensor, cfg: AugmentConfig, gen: torch.Generator) -> torch.Tensor:
    """x: (B, T, H, W, 3) float 0..255."""
    b = x.shape[0]
    view = (b, 1, 1, 1, 1)
    if cfg.saturation:
        grey = x.mean(dim=-1, keepdim=True)
        x = grey + (x - grey) * _uniform(gen, b, cfg.saturation).view(view)
    if cfg.contrast:
        mean = x.mean(dim=(1, 2, 3, 4), keepdim=True)
        x = mean + (x - mean) * _uniform(gen, b, cfg.contrast).view(view)
    if cfg.brightness:
        x = x * _uniform(gen, b, cfg.brightness).view(view)
    return x


def _shift(clips: torch.Tensor, shifts: torch.Tensor) -> torch.Tensor:
    """Shift each clip horizontally by ``shifts[k]`` pixels (positive: content moves right),
    repeating the edge column."""
    b, _, _, w, _ = clips.shape
    cols = torch.arange(w).view(1, w) - shifts.view(b, 1)  # source column of each output column
    cols = cols.clamp(0, w - 1)
    index = cols.view(b, 1, 1, w, 1).expand(-1, clips.shape[1], clips.shape[2], -1, 3)
    return torch.gather(clips, 3, index)


def augment_batch(
    clips: torch.Tensor, targets: torch.Tensor, cfg: AugmentConfig, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """A randomly changed copy of a training batch: (B, T, H, W, 3) uint8, (B, 1) float32."""
    if not cfg.active:
        return clips, targets
    b = clips.shape[0]
    targets = targets.clone()
    if cfg.shift_px:
        shifts = torch.randint(-cfg.shift_px, cfg.shift_px + 1, (b,), generator=gen)
        clips = _shift(clips, shifts)
        targets -= cfg.shift_deg_per_px * shifts.view(b, 1).to(targets.dtype)
    if cfg.flip:
        mirror = torch.rand(b, generator=gen) < 0.5
        clips = torch.where(mirror.view(b, 1, 1, 1, 1), clips.flip(3), clips)
        targets = torch.where(mirror.view(b, 1), -targets, targets)
    if cfg.brightness or cfg.contrast or cfg.saturation:
        x = _photometric(clips.float(), cfg, gen)
        clips = x.round_().clamp_(0, 255).to(torch.uint8)
    return clips, targets


def smoothed_targets(drives: list[Drive], refs: list[ClipRef], frames: int) -> np.ndarray:
    """(len(refs),) float32: each clip's label averaged over the ``frames`` frames centred on
    its last frame, within its drive and its gap-free stretch (shorter windows at the edges).
    ``frames`` <= 1: the labels themselves."""
    out = np.array([drives[r.drive].steering_deg[r.end] for r in refs], dtype=np.float32)
    if frames <= 1:
        return out
    half = frames // 2
    cache: dict[int, np.ndarray] = {}
    for k, r in enumerate(refs):
        if r.drive not in cache:
            cache[r.drive] = _smooth_drive(drives[r.drive], half)
        out[k] = cache[r.drive][r.end]
    return out


def _smooth_drive(drive: Drive, half: int) -> np.ndarray:
    y = drive.steering_deg.astype(np.float64)
    segment = np.concatenate([[0], np.cumsum(gap_after(drive))])  # stretch id of each frame
    out = np.empty_like(y)
    for i in range(len(y)):
        lo, hi = max(i - half, 0), min(i + half + 1, len(y))
        window = slice(lo, hi)
        same = segment[window] == segment[i]
        out[i] = y[window][same].mean()
    return out.astype(np.float32)

"""George Hotz's comma.ai steering CNN (``train_steering_model.py``), as docs/design.md gives it.

    frame (N, 1, H, W, 3) uint8 RGB, last frame only -> x / 127.5 - 1
      -> Conv 16 8x8 /4 'same' -> ELU -> Conv 32 5x5 /2 'same' -> ELU -> Conv 64 5x5 /2 'same'
      -> Flatten -> Dropout 0.2 -> ELU -> Dense 512 -> Dropout 0.5 -> ELU -> Dense 1  (N, 1) degrees

Keras' 'same' padding with a stride pads asymmetrically (the extra row/column goes after);
``same_pad`` reproduces it so the layer sizes are the original's (160x320 -> 12,800 features).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .stlstm import normalize_u8


@dataclass(frozen=True)
class HotzConfig:
    preset: str
    height_px: int
    width_px: int
    clip_len: int = 1


def same_pad(size: int, kernel: int, stride: int) -> tuple[int, int, int]:
    """Keras 'same': (pad_before, pad_after, output_size) along one axis."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2, out


class SameConv2d(nn.Module):
    """Conv2d with Keras 'same' padding for a fixed input size."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int, in_hw: tuple[int, int]):
        super().__init__()
        top, bottom, out_h = same_pad(in_hw[0], kernel, stride)
        left, right, out_w = same_pad(in_hw[1], kernel, stride)
        self.pad = (left, right, top, bottom)
        self.out_hw = (out_h, out_w)
        self.conv = nn.Conv2d(cin, cout, kernel, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x, self.pad))


class HotzCNN(nn.Module):
    """Input (N, 1, H, W, 3) uint8 RGB (NTHWC, clip of one frame); output (N, 1) degrees."""

    def __init__(self, config: HotzConfig):
        super().__init__()
        self.config = config
        self.conv1 = SameConv2d(3, 16, 8, 4, (config.height_px, config.width_px))
        self.conv2 = SameConv2d(16, 32, 5, 2, self.conv1.out_hw)
        self.conv3 = SameConv2d(32, 64, 5, 2, self.conv2.out_hw)
        h, w = self.conv3.out_hw
        self.drop1 = nn.Dropout(0.2)
        self.dense = nn.Linear(64 * h * w, 512)
        self.drop2 = nn.Dropout(0.5)
        self.out = nn.Linear(512, 1)

    def forward(self, clip: torch.Tensor) -> torch.Tensor:
        x = normalize_u8(clip[:, -1]).permute(0, 3, 1, 2)  # last frame, NHWC -> NCHW
        x = F.elu(self.conv1(x))
        x = F.elu(self.conv2(x))
        x = self.conv3(x).flatten(1)
        x = self.dense(F.elu(self.drop1(x)))
        return self.out(F.elu(self.drop2(x)))

"""NVIDIA PilotNet (DAVE-2, Bojarski et al. 2016), as docs/design.md gives it.

    frame (N, 1, 66, 200, 3) uint8 RGB, last frame only -> YUV (BT.601) -> x / 127.5 - 1
      -> Conv 24/36/48 5x5 /2 -> Conv 64/64 3x3 (all 'valid', ELU)          (N, 64, 1, 18)
      -> Flatten 1152 -> FC 100 -> FC 50 -> FC 10 (ELU) -> FC 1              (N, 1) degrees

The colour conversion is a fixed 1x1 convolution inside the model, so every model of the project
takes the same RGB input and the runtime's preprocessing stays model-agnostic.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

# BT.601 full-range RGB -> YUV (Y in 0..255, U and V centred on 128).
_RGB_TO_YUV = torch.tensor(
    [[0.299, 0.587, 0.114], [-0.168736, -0.331264, 0.5], [0.5, -0.418688, -0.081312]]
)
_YUV_OFFSET = torch.tensor([0.0, 128.0, 128.0])


@dataclass(frozen=True)
class PilotNetConfig:
    preset: str
    height_px: int = 66
    width_px: int = 200
    clip_len: int = 1


def _valid_out(size: int, kernel: int, stride: int) -> int:
    return (size - kernel) // stride + 1


class PilotNet(nn.Module):
    """Input (N, 1, H, W, 3) uint8 RGB (NTHWC); output (N, 1) degrees."""

    rgb_to_yuv: torch.Tensor  # (3, 3) buffers (register_buffer)
    yuv_offset: torch.Tensor  # (3,)

    def __init__(self, config: PilotNetConfig):
        super().__init__()
        self.config = config
        self.register_buffer("rgb_to_yuv", _RGB_TO_YUV.clone())
        self.register_buffer("yuv_offset", _YUV_OFFSET.clone())
        specs = [(3, 24, 5, 2), (24, 36, 5, 2), (36, 48, 5, 2), (48, 64, 3, 1), (64, 64, 3, 1)]
        self.convs = nn.ModuleList(nn.Conv2d(ci, co, k, s) for ci, co, k, s in specs)
        h, w = config.height_px, config.width_px
        for _, _, k, s in specs:
            h, w = _valid_out(h, k, s), _valid_out(w, k, s)
        if h < 1 or w < 1:
            raise ValueError(f"PilotNet: input {config.height_px}x{config.width_px} is too small")
        self.fcs = nn.ModuleList(
            [nn.Linear(64 * h * w, 100), nn.Linear(100, 50), nn.Linear(50, 10), nn.Linear(10, 1)]
        )

    def forward(self, clip: torch.Tensor) -> torch.Tensor:
        rgb = clip[:, -1].float()  # (N, H, W, 3), 0..255
        yuv = rgb @ self.rgb_to_yuv.T + self.yuv_offset
        x = (yuv / 127.5 - 1.0).permute(0, 3, 1, 2)
        for conv in self.convs:
            x = F.elu(conv(x))
        x = x.flatten(1)
        for fc in self.fcs[:-1]:
            x = F.elu(fc(x))
        return self.fcs[-1](x)

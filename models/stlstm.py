"""The spatiotemporal LSTM (ST-LSTM) of the paper, sections II-III, as docs/design.md gives it.

clip (N, 3, H, W, 3) uint8 RGB -> x / 127.5 - 1
  -> 4 x [ConvLSTM (kernel 3, 8 filters, peephole cell) -> BatchNorm]     (N, 3, 8, H, W)
  -> Conv3D (kernel 3, 3 filters, 'valid', over time x height x width)    (N, 3, 1, H-2, W-2)
  -> [avg-pool p x p, edge presets only] -> flatten
  -> Dense 512 -> LeakyReLU(0.2) -> Dropout(0.5) -> Dense 1               (N, 1) degrees
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .convlstm import ConvLSTMCell, ConvLSTMLayer


@dataclass(frozen=True)
class STLSTMConfig:
    """One ST-LSTM preset. The paper fixes everything but the input size and the pooling."""

    preset: str
    height_px: int
    width_px: int
    clip_len: int = 3
    layers: int = 4
    filters: int = 8
    kernel: int = 3
    conv3d_filters: int = 3
    pool: int = 1  # average pooling before the flatten (1 = none, as in the paper)
    dense_units: int = 512
    leaky_slope: float = 0.2
    dropout: float = 0.5

    @property
    def flat_features(self) -> int:
        t = self.clip_len - self.kernel + 1
        h = (self.height_px - self.kernel + 1) // self.pool
        w = (self.width_px - self.kernel + 1) // self.pool
        return self.conv3d_filters * t * h * w


def normalize_u8(clip: torch.Tensor) -> torch.Tensor:
    """uint8 (or float 0..255) pixels to [-1, 1], as Hotz's Lambda(x / 127.5 - 1)."""
    return clip.float() / 127.5 - 1.0


class STLSTM(nn.Module):
    """The ST-LSTM. Input (N, T, H, W, 3) uint8 RGB (NTHWC); output (N, 1) steering, degrees."""

    def __init__(self, config: STLSTMConfig):
        super().__init__()
        self.config = c = config
        # The clip as contiguous NCHW per step (a copy) rather than the NTHWC input's strided
        # view, so that every cell's elementwise gate arithmetic, with the peepholes' (F, H, W)
        # weights, runs on one memory layout (tools/train_throughput.py: lever "contiguous")
        self.contiguous_input = False
        self.convlstm = nn.ModuleList()
        self.bn = nn.ModuleList()
        in_ch = 3
        for _ in range(c.layers):
            self.convlstm.append(ConvLSTMLayer(in_ch, c.filters, c.kernel, c.height_px, c.width_px))
            self.bn.append(nn.BatchNorm2d(c.filters))
            in_ch = c.filters
        self.conv3d = nn.Conv3d(c.filters, c.conv3d_filters, c.kernel)  # 'valid'
        self.dense = nn.Linear(c.flat_features, c.dense_units)
        self.dropout = nn.Dropout(c.dropout)
        self.out = nn.Linear(c.dense_units, 1)

    def stages(self) -> list[tuple[ConvLSTMCell, nn.BatchNorm2d]]:
        """Each layer's ConvLSTM cell and the BatchNorm after it (``ModuleList`` items typed)."""
        out = []
        for layer, bn in zip(self.convlstm, self.bn, strict=False):
            if not isinstance(layer, ConvLSTMLayer) or not isinstance(bn, nn.BatchNorm2d):
                raise TypeError(f"ST-LSTM layer is {type(layer).__name__}/{type(bn).__name__}")
            out.append((layer.cell, bn))
        return out

    def features(self, clip: torch.Tensor) -> torch.Tensor:
        """The 4 ConvLSTM+BN layers: (N, T, H, W, 3) -> (N, T, F, H, W)."""
        x = normalize_u8(clip).permute(0, 1, 4, 2, 3)  # NTHWC -> NTCHW
        if self.contiguous_input:
            x = x.contiguous()
        for layer, bn in zip(self.convlstm, self.bn, strict=False):
            y = layer(x)  # (N, T, F, H, W)
            n, t = y.shape[:2]
            x = bn(y.flatten(0, 1)).unflatten(0, (n, t))  # BatchNorm over batch, time, H, W
        return x

    def head(self, feats: torch.Tensor) -> torch.Tensor:
        """Conv3D + dense head: (N, T, F, H, W) -> (N, 1)."""
        z = self.conv3d(feats.transpose(1, 2))  # (N, F, T, H, W) -> (N, 3, 1, H-2, W-2)
        if self.config.pool > 1:
            z = F.avg_pool2d(z.flatten(1, 2), self.config.pool)
        z = F.leaky_relu(self.dense(z.flatten(1)), self.config.leaky_slope)
        return self.out(self.dropout(z))

    def forward(self, clip: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(clip))

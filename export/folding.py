"""Folded weights: the constants of the exported ST-LSTM graphs, computed once from the torch model.

BatchNorm (eval) after ConvLSTM layer ``l`` is a per-channel affine map ``y = s * h + b``. It feeds
layer ``l+1``'s input convolution W_x, a zero-padded 'same' convolution, so:

    W_x * (s h + b) = (W_x s) * h + (W_x * b)

The scale folds into the weights exactly. The shift term ``W_x * b`` is a per-channel constant in
the interior but not at the border (the zero padding is not shifted), so it cannot go into the
conv bias. It is kept exactly as a per-channel Add on the conv's input instead:

    W_x * (s h + b) = (W_x s) * (h + b / s)        (zero padding: y = 0 <=> h + b/s = 0)

one Add over F channels, no bias map to store. Where a BatchNorm scale is (near) zero, b / s does
not exist: that layer falls back to a per-position bias map (4F, H, W) added after the conv.
The last layer's BatchNorm feeds the Conv3D, a 'valid' convolution: there both scale and shift
fold into its weights and bias.

The Conv3D (kernel 3, over the 3 steps) has exactly one output step, so it is a 2-D convolution
over the channel stack [y_1, y_2, y_3] (channel index t*F + f): that is how the graphs compute it.

Everything is computed in float64 and stored as float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..models.stlstm import STLSTM, STLSTMConfig

MIN_SCALE = 1e-12  # below this a BatchNorm scale counts as zero: b / s is not used
MAX_PRE_SHIFT = 1e6


def bn_affine(bn: nn.BatchNorm2d) -> tuple[np.ndarray, np.ndarray]:
    """(scale, shift), float64 (C,): eval-mode BatchNorm as ``s * x + b``.

    Raises ValueError for a BatchNorm without running statistics (``track_running_stats=False``).
    """
    if bn.running_var is None or bn.running_mean is None:
        raise ValueError("BatchNorm without running statistics cannot be folded")
    var = bn.running_var.detach().double()
    mean = bn.running_mean.detach().double()
    gamma = bn.weight.detach().double() if bn.weight is not None else torch.ones_like(var)
    beta = bn.bias.detach().double() if bn.bias is not None else torch.zeros_like(var)
    scale = gamma / torch.sqrt(var + bn.eps)
    return scale.numpy(), (beta - mean * scale).numpy()


def shift_bias_map(
    weight: np.ndarray, shift: np.ndarray, height_px: int, width_px: int
) -> np.ndarray:
    """``W * b`` for a constant image of per-channel value ``shift``, zero-padded 'same'.

    Returns (O, H, W).
    """
    k = weight.shape[-1]
    img = torch.from_numpy(shift).double().view(1, -1, 1, 1).expand(1, -1, height_px, width_px)
    out = F.conv2d(img, torch.from_numpy(weight).double(), padding=k // 2)
    return out[0].numpy()


@dataclass
class FoldedCell:
    """One ConvLSTM layer with the BatchNorm of the layer below folded into its input weights.

    Gates = conv(X + in_shift, w_x) [+ conv(H, w_h)] + bias, gate order (i, f, c, o) along the
    4F channels. ``w_xh`` is [w_x, w_h] stacked on input channels: one conv over Concat(X, H).
    ``in_shift`` (1, C_in, 1, 1) is None for layer 1 (its input is not BatchNorm'd); with
    ``bias_map`` (1, 4F, H, W) set (the zero-scale fallback) it is None and ``bias`` is unused.
    """

    filters: int
    kernel: int
    w_x: np.ndarray
    w_xh: np.ndarray
    bias: np.ndarray
    in_shift: np.ndarray | None
    bias_map: np.ndarray | None
    w_cif: np.ndarray  # (2, F, H, W): peephole weights of the i and f gates
    w_co: np.ndarray  # (1, F, H, W)


@dataclass
class FoldedSTLSTM:
    """All constants of an ST-LSTM graph (unrolled or streaming)."""

    config: STLSTMConfig
    cells: list[FoldedCell]
    conv3d_w64: np.ndarray  # (3, T*F, k, k) float64, channel t*F + f, BatchNorm NOT folded
    conv3d_b64: np.ndarray  # (3,)
    last_scale64: np.ndarray  # (F,)
    last_shift64: np.ndarray
    dense_w: np.ndarray  # (units, flat)
    dense_b: np.ndarray
    out_w: np.ndarray  # (1, units)
    out_b: np.ndarray

    def head_conv(self, folded_steps: tuple[bool, ...]) -> tuple[np.ndarray, np.ndarray, int]:
        """The Conv3D as a 2-D conv over [y_1..y_T]: (weight, bias, stride).

        Step t's BatchNorm is folded in when ``folded_steps[t]`` (its input is the raw H), else
        its input is already BatchNorm'd. With pooling p > 1 the average pool is folded in too:
        the mean of p x p neighbouring outputs of a k x k conv is one (k+p-1)^2 conv of stride p
        (exact, floor mode: both give (H-k+1)//p rows).
        """
        w = self.conv3d_w64.copy()
        b = self.conv3d_b64.copy()
        nf = self.config.filters
        for t, fold in enumerate(folded_steps):
            if not fold:
                continue
            sl = slice(t * nf, (t + 1) * nf)
            b += np.einsum("ocyx,c->o", w[:, sl], self.last_shift64)
            w[:, sl] *= self.last_scale64[None, :, None, None]
        p = self.config.pool
        if p > 1:
            o, ci, k, _ = w.shape
            pooled = np.zeros((o, ci, k + p - 1, k + p - 1))
            for dy in range(p):
                for dx in range(p):
                    pooled[:, :, dy : dy + k, dx : dx + k] += w / (p * p)
            w = pooled
        return w.astype(np.float32), b.astype(np.float32), p


def _f32(t: torch.Tensor | np.ndarray) -> np.ndarray:
    arr = t.detach().cpu().numpy() if isinstance(t, torch.Tensor) else t
    return np.ascontiguousarray(arr, dtype=np.float32)


def fold_stlstm(net: STLSTM) -> FoldedSTLSTM:
    """Fold a (trained, any mode) ST-LSTM's BatchNorms into plain constants (eval semantics)."""
    c = net.config
    cells: list[FoldedCell] = []
    prev_affine: tuple[np.ndarray, np.ndarray] | None = None  # the BN feeding this layer
    for cell, bn in net.stages():
        w_x = cell.conv_x.weight.detach().double().numpy()
        bias = cell.bias_x.detach().double().numpy()
        w_h = cell.conv_h.weight.detach().double().numpy()
        bias_map = in_shift = None
        if prev_affine is not None:
            scale, shift = prev_affine
            if np.all(np.abs(scale) > MIN_SCALE) and np.all(np.abs(shift / scale) < MAX_PRE_SHIFT):
                in_shift = (shift / scale).reshape(1, -1, 1, 1)
            else:
                bias_map = shift_bias_map(w_x, shift, c.height_px, c.width_px) + bias[:, None, None]
            w_x = w_x * scale[None, :, None, None]
        peep_if = torch.stack([cell.w_ci, cell.w_cf]).detach()
        cells.append(
            FoldedCell(
                filters=c.filters,
                kernel=c.kernel,
                w_x=_f32(w_x),
                w_xh=_f32(np.concatenate([w_x, w_h], axis=1)),
                bias=_f32(bias),
                in_shift=None if in_shift is None else _f32(in_shift),
                bias_map=None if bias_map is None else _f32(bias_map[None]),
                w_cif=_f32(peep_if),
                w_co=_f32(cell.w_co.detach()[None]),
            )
        )
        prev_affine = bn_affine(bn)
    if prev_affine is None:
        raise ValueError("an ST-LSTM without ConvLSTM layers cannot be folded")
    last_scale, last_shift = prev_affine
    if net.conv3d.bias is None:
        raise ValueError("the ST-LSTM's Conv3D has no bias")
    w3 = net.conv3d.weight.detach().double()  # (3, F, T, k, k)
    o, f, t, kh, kw = w3.shape
    if t != c.clip_len:
        raise ValueError(f"Conv3D time kernel {t} != clip_len {c.clip_len}: not one output step")
    w2 = w3.permute(0, 2, 1, 3, 4).reshape(o, t * f, kh, kw).numpy()  # channel t*F + f
    return FoldedSTLSTM(
        config=c,
        cells=cells,
        conv3d_w64=w2,
        conv3d_b64=net.conv3d.bias.detach().double().numpy(),
        last_scale64=last_scale,
        last_shift64=last_shift,
        dense_w=_f32(net.dense.weight),
        dense_b=_f32(net.dense.bias),
        out_w=_f32(net.out.weight),
        out_b=_f32(net.out.bias),
    )

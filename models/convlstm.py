"""The ConvLSTM cell of the paper (equations 1-5, equation 3 as corrected in docs/design.md).

    i_t = sigmoid(W_xi * X_t + W_hi * H_{t-1} + W_ci o C_{t-1} + b_i)          (1)
    f_t = sigmoid(W_xf * X_t + W_hf * H_{t-1} + W_cf o C_{t-1} + b_f)          (2)
    C_t = f_t o C_{t-1} + i_t o tanh(W_xc * X_t + W_hc * H_{t-1} + b_c)        (3)
    o_t = sigmoid(W_xo * X_t + W_ho * H_{t-1} + W_co o C_t + b_o)              (4)
    H_t = o_t o tanh(C_t)                                                       (5)

``*`` is a 'same' 2-D convolution, ``o`` the Hadamard product: the peephole weights W_c* have the
shape of the cell state (filters, H, W). The four input convolutions W_x* are one Conv2d with
4*filters outputs in gate order (i, f, c, o) and bias; the recurrent W_h* likewise, without bias.

No hidden state lives in the module between calls: a sequence starts from the zero state, and the
recurrence is a plain Python loop over the clip, so tracing unrolls it into plain operations.
A zero state is passed as ``None``: then W_h* H and the peephole terms vanish exactly, which the
exporter's streaming split relies on.

``fused_gates`` (off by default: it measured slower, docs/training.md) computes W_x* X + W_h* H as
one convolution over the channels of X and H side by side, with the two weights concatenated on the
fly: the same parameters (so every checkpoint loads and the exporter reads them as before), one
convolution and its backward per step instead of two plus an add (``tools/train_throughput.py``
measures what that buys).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

GATES = ("i", "f", "c", "o")


class ConvLSTMCell(nn.Module):
    """One ConvLSTM step. Shapes: x (N, C_in, H, W) -> h, c (N, F, H, W)."""

    def __init__(self, in_channels: int, filters: int, kernel: int, height_px: int, width_px: int):
        super().__init__()
        self.filters = filters
        self.fused_gates = False  # one convolution over [X, H] (module docstring)
        self.pad = pad = kernel // 2
        self.conv_x = nn.Conv2d(in_channels, 4 * filters, kernel, padding=pad, bias=True)
        self.conv_h = nn.Conv2d(filters, 4 * filters, kernel, padding=pad, bias=False)
        # Peephole (Hadamard) weights, one per cell-state element.
        self.w_ci = nn.Parameter(torch.zeros(filters, height_px, width_px))
        self.w_cf = nn.Parameter(torch.zeros(filters, height_px, width_px))
        self.w_co = nn.Parameter(torch.zeros(filters, height_px, width_px))
        with torch.no_grad():  # forget-gate bias 1: the usual LSTM initialisation
            self.bias_x.zero_()
            self.bias_x[filters : 2 * filters].fill_(1.0)

    @property
    def bias_x(self) -> torch.Tensor:
        """The input convolution's bias (4F,), gates i, f, c, o (the recurrent one has none)."""
        bias = self.conv_x.bias
        if bias is None:
            raise TypeError("ConvLSTMCell.conv_x has no bias")
        return bias

    def forward(
        self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if state is None:
            gates = self.conv_x(x)
        elif self.fused_gates:
            h_prev, c_prev = state
            weight = torch.cat([self.conv_x.weight, self.conv_h.weight], dim=1)
            gates = F.conv2d(torch.cat([x, h_prev], dim=1), weight, self.bias_x, padding=self.pad)
        else:
            h_prev, c_prev = state
            gates = self.conv_x(x) + self.conv_h(h_prev)
        g_i, g_f, g_c, g_o = torch.split(gates, self.filters, dim=1)
        if state is None:  # C_{t-1} = 0: the peephole and forget terms vanish
            c = torch.sigmoid(g_i) * torch.tanh(g_c)
        else:
            i = torch.sigmoid(g_i + self.w_ci * c_prev)  # (1)
            f = torch.sigmoid(g_f + self.w_cf * c_prev)  # (2)
            c = f * c_prev + i * torch.tanh(g_c)  # (3), corrected
        o = torch.sigmoid(g_o + self.w_co * c)  # (4)
        h = o * torch.tanh(c)  # (5)
        return h, c


class ConvLSTMLayer(nn.Module):
    """A ConvLSTM over a clip, returning every step's H: (N, T, C, H, W) -> (N, T, F, H, W)."""

    def __init__(self, in_channels: int, filters: int, kernel: int, height_px: int, width_px: int):
        super().__init__()
        self.cell = ConvLSTMCell(in_channels, filters, kernel, height_px, width_px)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        state: tuple[torch.Tensor, torch.Tensor] | None = None
        outputs = []
        for t in range(x.shape[1]):  # unrolled over the (static) clip length
            state = self.cell(x[:, t], state)
            outputs.append(state[0])
        return torch.stack(outputs, dim=1)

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

``manual_gates`` (off by default until measured, docs/training.md) runs equations (1)-(5) of one
step as ``GateUpdate``, an autograd Function with its own backward: tanh(x) as 2 sigmoid(2x) - 1
(one transcendental kernel instead of a slower one), the sigmoids of i, f and the candidate as
one call, and a backward of plain products over the saved activations that writes the four
gates' gradients into one tensor (no split backward's concatenation). It runs only while
training in fp32; evaluation, export and tracing take the plain path (``gate_update``), whose
results it equals to float rounding (``tests/models/test_convlstm.py``).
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
        self.manual_gates = False  # equations (1)-(5) as GateUpdate (module docstring)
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
        c_prev = None if state is None else state[1]
        if state is None:
            gates = self.conv_x(x)
        elif self.fused_gates:
            weight = torch.cat([self.conv_x.weight, self.conv_h.weight], dim=1)
            gates = F.conv2d(torch.cat([x, state[0]], dim=1), weight, self.bias_x, padding=self.pad)
        else:
            gates = self.conv_x(x) + self.conv_h(state[0])
        peepholes = (self.w_ci, self.w_cf, self.w_co)
        if self.manual_gates and _manual_applies(gates, c_prev, self):
            h, c = GateUpdate.apply(gates, c_prev, *peepholes)
            return h, c
        return gate_update(gates, c_prev, *peepholes, filters=self.filters)


def gate_update(
    gates: torch.Tensor,
    c_prev: torch.Tensor | None,
    w_ci: torch.Tensor,
    w_cf: torch.Tensor,
    w_co: torch.Tensor,
    filters: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Equations (1)-(5), the plain path: the gates' pre-activations (N, 4F, H, W) in order i, f,
    c, o and C_{t-1} (N, F, H, W) or None (the zero state) -> H_t, C_t."""
    g_i, g_f, g_c, g_o = torch.split(gates, filters, dim=1)
    if c_prev is None:  # C_{t-1} = 0: the peephole and forget terms vanish
        c = torch.sigmoid(g_i) * torch.tanh(g_c)
    else:
        i = torch.sigmoid(g_i + w_ci * c_prev)  # (1)
        f = torch.sigmoid(g_f + w_cf * c_prev)  # (2)
        c = f * c_prev + i * torch.tanh(g_c)  # (3), corrected
    o = torch.sigmoid(g_o + w_co * c)  # (4)
    h = o * torch.tanh(c)  # (5)
    return h, c


def _manual_applies(gates: torch.Tensor, c_prev: torch.Tensor | None, cell: ConvLSTMCell) -> bool:
    """GateUpdate only for an fp32 training step outside tracing and export."""
    tensors = [gates, cell.w_ci] if c_prev is None else [gates, c_prev, cell.w_ci]
    return (
        cell.training
        and torch.is_grad_enabled()
        and not torch.jit.is_tracing()
        and not torch.onnx.is_in_onnx_export()
        and all(t.dtype == torch.float32 for t in tensors)
    )


class GateUpdate(torch.autograd.Function):
    """Equations (1)-(5) from the gates' pre-activations (N, 4F, H, W) in order i, f, c, o and
    C_{t-1} (N, F, H, W) or None (the zero state), with the peepholes (F, H, W): -> H_t, C_t."""

    @staticmethod
    def forward(
        ctx: torch.autograd.function.FunctionCtx,
        gates: torch.Tensor,
        c_prev: torch.Tensor | None,
        w_ci: torch.Tensor,
        w_cf: torch.Tensor,
        w_co: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        n_f = w_ci.shape[0]
        pre = gates[:, : 3 * n_f].clone()
        if c_prev is not None:
            pre[:, :n_f].addcmul_(w_ci, c_prev)
            pre[:, n_f : 2 * n_f].addcmul_(w_cf, c_prev)
        pre[:, 2 * n_f :].mul_(2.0)
        act = torch.sigmoid_(pre)  # i, f and (1 + tanh(g_c)) / 2
        i, f, s = act.split(n_f, dim=1)
        t = s.mul(2.0).sub_(1.0)  # tanh(g_c)
        c = i * t if c_prev is None else torch.addcmul(f * c_prev, i, t)
        o = torch.sigmoid_(torch.addcmul(gates[:, 3 * n_f :], w_co, c))
        tc = torch.sigmoid_(c * 2.0).mul_(2.0).sub_(1.0)  # tanh(C_t)
        h = o * tc
        saved = (i, f, t, o, tc, c, w_ci, w_cf, w_co)
        ctx.save_for_backward(*saved, *(() if c_prev is None else (c_prev,)))
        return h, c

    @staticmethod
    def backward(
        ctx: torch.autograd.function.FunctionCtx,
        dh: torch.Tensor,
        dc_out: torch.Tensor,
    ) -> tuple[torch.Tensor | None, ...]:
        # (autograd materialises an unused output's gradient as zeros: neither is None)
        i, f, t, o, tc, c, w_ci, w_cf, w_co, *rest = ctx.saved_tensors  # type: ignore[attr-defined]
        c_prev = rest[0] if rest else None
        n_f = w_ci.shape[0]
        dgates = c.new_empty((c.shape[0], 4 * n_f, *c.shape[2:]))
        dgi, dgf, dgc, dgo = dgates.split(n_f, dim=1)
        torch.mul(dh * tc, o * (1.0 - o), out=dgo)  # (4) through o
        dc = dh * o * (1.0 - tc * tc)  # (5) through tanh(C_t)
        dc += dc_out
        dc.addcmul_(dgo, w_co)  # (4)'s peephole
        torch.mul(dc * t, i * (1.0 - i), out=dgi)  # (3) through i
        torch.mul(dc * i, 1.0 - t * t, out=dgc)  # (3) through tanh(g_c)
        d_w_co = (dgo * c).sum(0)
        if c_prev is None:
            dgf.zero_()
            return dgates, None, None, None, d_w_co
        torch.mul(dc * c_prev, f * (1.0 - f), out=dgf)  # (3) through f
        dc_prev = dc * f
        dc_prev.addcmul_(dgi, w_ci).addcmul_(dgf, w_cf)  # (1), (2)'s peepholes
        d_w_ci = (dgi * c_prev).sum(0)
        d_w_cf = (dgf * c_prev).sum(0)
        return dgates, dc_prev, d_w_ci, d_w_cf, d_w_co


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

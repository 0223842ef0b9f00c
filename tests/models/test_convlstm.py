"""The ConvLSTM cell against an independent numpy computation of the paper's equations 1-5."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from stlstm.models.convlstm import ConvLSTMCell, ConvLSTMLayer

N, CIN, F, H, W, K = 2, 3, 4, 5, 6, 3


def conv_same(x: np.ndarray, w: np.ndarray, b: np.ndarray | None) -> np.ndarray:
    """'same' 2-D cross-correlation, written out: x (N, C, H, W), w (O, C, k, k) -> (N, O, H, W)."""
    n, c, h, wd = x.shape
    o, _, k, _ = w.shape
    p = k // 2
    xp = np.zeros((n, c, h + 2 * p, wd + 2 * p))
    xp[:, :, p : p + h, p : p + wd] = x
    out = np.zeros((n, o, h, wd))
    for dy in range(k):
        for dx in range(k):
            patch = xp[:, :, dy : dy + h, dx : dx + wd]  # (N, C, H, W)
            out += np.einsum("nchw,oc->nohw", patch, w[:, :, dy, dx])
    if b is not None:
        out += b[None, :, None, None]
    return out


def sigmoid(z: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-z))


def reference_step(cell: ConvLSTMCell, x, h_prev, c_prev):
    """Equations (1)-(5) with the corrected (3), each gate's weights taken apart by name."""
    wx = cell.conv_x.weight.detach().double().numpy()
    bx = cell.bias_x.detach().double().numpy()
    wh = cell.conv_h.weight.detach().double().numpy()
    wci, wcf, wco = (p.detach().double().numpy() for p in (cell.w_ci, cell.w_cf, cell.w_co))
    gate = {g: slice(k * F, (k + 1) * F) for k, g in enumerate("ifco")}

    def pre(g):  # W_xg * X_t + W_hg * H_{t-1} + b_g
        return conv_same(x, wx[gate[g]], bx[gate[g]]) + conv_same(h_prev, wh[gate[g]], None)

    i = sigmoid(pre("i") + wci * c_prev)  # (1)
    f = sigmoid(pre("f") + wcf * c_prev)  # (2)
    c = f * c_prev + i * np.tanh(pre("c"))  # (3)
    o = sigmoid(pre("o") + wco * c)  # (4)
    h = o * np.tanh(c)  # (5)
    return h, c


@pytest.fixture()
def cell() -> ConvLSTMCell:
    torch.manual_seed(0)
    cell = ConvLSTMCell(CIN, F, K, H, W)
    with torch.no_grad():  # non-zero peepholes and biases, so every term is exercised
        for p in (cell.w_ci, cell.w_cf, cell.w_co):
            p.normal_(0.0, 0.5)
        cell.bias_x.normal_(0.0, 0.5)
    return cell


def test_step_with_state_matches_equations(cell):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(N, CIN, H, W))
    h_prev = rng.normal(scale=0.5, size=(N, F, H, W))
    c_prev = rng.normal(scale=1.0, size=(N, F, H, W))
    h_ref, c_ref = reference_step(cell, x, h_prev, c_prev)

    def as_t(a):
        return torch.tensor(a, dtype=torch.float32)

    with torch.no_grad():
        h, c = cell(as_t(x), (as_t(h_prev), as_t(c_prev)))
    np.testing.assert_allclose(c.numpy(), c_ref, atol=1e-5)
    np.testing.assert_allclose(h.numpy(), h_ref, atol=1e-5)
    assert np.abs(c_ref).max() > 0.1  # a non-trivial state, not a vanishing one


def test_zero_state_path_equals_explicit_zero_state(cell):
    rng = np.random.default_rng(2)
    x = rng.normal(size=(N, CIN, H, W))
    zeros = np.zeros((N, F, H, W))
    h_ref, c_ref = reference_step(cell, x, zeros, zeros)
    with torch.no_grad():
        h, c = cell(torch.tensor(x, dtype=torch.float32), None)
    np.testing.assert_allclose(c.numpy(), c_ref, atol=1e-5)
    np.testing.assert_allclose(h.numpy(), h_ref, atol=1e-5)


def test_peephole_weights_matter(cell):
    x = torch.randn(N, CIN, H, W)
    state = (torch.randn(N, F, H, W), torch.randn(N, F, H, W))
    with torch.no_grad():
        h1, _ = cell(x, state)
        cell.w_cf.zero_()
        h2, _ = cell(x, state)
    assert (h1 - h2).abs().max() > 1e-3


def test_layer_unrolls_the_recurrence(cell):
    layer = ConvLSTMLayer(CIN, F, K, H, W)
    layer.cell.load_state_dict(cell.state_dict())
    rng = np.random.default_rng(3)
    seq = rng.normal(size=(N, 3, CIN, H, W))
    h = c = np.zeros((N, F, H, W))
    expected = []
    for t in range(3):
        h, c = reference_step(layer.cell, seq[:, t], h, c)
        expected.append(h)
    with torch.no_grad():
        out = layer(torch.tensor(seq, dtype=torch.float32))
    assert out.shape == (N, 3, F, H, W)
    np.testing.assert_allclose(out.numpy(), np.stack(expected, axis=1), atol=1e-5)


def test_forget_bias_initialised_to_one():
    cell = ConvLSTMCell(CIN, F, K, H, W)
    b = cell.bias_x.detach()
    assert torch.all(b[F : 2 * F] == 1.0) and torch.all(b[:F] == 0.0)


@pytest.mark.parametrize("lever", ["fused_gates", "manual_gates", "contiguous_input"])
def test_throughput_levers_compute_the_same_step(lever: str) -> None:
    """The ST-LSTM with the gates as one convolution over [X, H], or its input made contiguous
    NCHW, gives the output and the gradients of the plain path, from the same parameters."""
    from stlstm.models.registry import build_model
    from stlstm.models.stlstm import STLSTM

    torch.manual_seed(0)
    plain = build_model("stlstm", "tiny").train()
    lifted = build_model("stlstm", "tiny").train()
    lifted.load_state_dict(plain.state_dict())
    with torch.no_grad():  # non-zero peepholes, so every term of the cell is exercised
        for net in (plain, lifted):
            for name, p in net.named_parameters():
                if name.endswith(("w_ci", "w_cf", "w_co")):
                    p.copy_(torch.linspace(-0.5, 0.5, p.numel()).reshape(p.shape))
    if lever in ("fused_gates", "manual_gates"):
        for m in lifted.modules():
            if isinstance(m, ConvLSTMCell):
                setattr(m, lever, True)
    else:
        assert isinstance(lifted, STLSTM)
        lifted.contiguous_input = True
    clip = torch.randint(0, 256, (4, 3, 16, 32, 3), dtype=torch.uint8)
    outs = []
    for net in (plain, lifted):
        torch.manual_seed(1)  # the same dropout mask
        y = net(clip)
        y.square().sum().backward()
        outs.append(
            (
                y.detach(),
                {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None},
            )
        )
    torch.testing.assert_close(outs[1][0], outs[0][0], rtol=1e-5, atol=1e-5)
    assert outs[0][1].keys() == outs[1][1].keys()
    for name, g in outs[0][1].items():
        torch.testing.assert_close(outs[1][1][name], g, rtol=1e-4, atol=1e-5, msg=name)
    assert lifted.state_dict().keys() == plain.state_dict().keys()  # checkpoints unchanged


@pytest.mark.parametrize("zero_state", [False, True])
def test_gate_update_backward_is_the_gradient_of_its_forward(zero_state: bool) -> None:
    """GateUpdate's hand-written backward against finite differences (float64), from a zero
    state and from a non-zero one, and its forward against equations (1)-(5) written out."""
    from stlstm.models.convlstm import GateUpdate

    gen = torch.Generator().manual_seed(4)

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen, dtype=torch.float64, requires_grad=True)

    gates, c_prev = rand(2, 4 * 3, 4, 5), None if zero_state else rand(2, 3, 4, 5)
    w_ci, w_cf, w_co = rand(3, 4, 5), rand(3, 4, 5), rand(3, 4, 5)
    inputs = (gates, c_prev, w_ci, w_cf, w_co)
    assert torch.autograd.gradcheck(GateUpdate.apply, inputs)  # type: ignore[arg-type]
    g_i, g_f, g_c, g_o = gates.detach().split(3, dim=1)
    c0 = torch.zeros_like(g_i) if c_prev is None else c_prev.detach()
    i = torch.sigmoid(g_i + w_ci.detach() * c0)
    f = torch.sigmoid(g_f + w_cf.detach() * c0)
    c = f * c0 + i * torch.tanh(g_c)
    h = torch.sigmoid(g_o + w_co.detach() * c) * torch.tanh(c)
    h_got, c_got = GateUpdate.apply(gates, c_prev, w_ci, w_cf, w_co)
    torch.testing.assert_close(c_got, c)
    torch.testing.assert_close(h_got, h)


def test_manual_gates_run_only_in_training_and_never_in_a_trace() -> None:
    """The switch takes GateUpdate only for a training step; evaluation (what the exporter runs)
    and tracing keep the plain path, bit for bit."""
    torch.manual_seed(5)
    cell = ConvLSTMCell(CIN, F, K, H, W)
    cell.manual_gates = True
    x, h0, c0 = torch.randn(N, CIN, H, W), torch.randn(N, F, H, W), torch.randn(N, F, H, W)
    h, _ = cell(x, (h0, c0))
    assert type(h.grad_fn).__name__ == "GateUpdateBackward"
    cell.eval()
    h_eval, _ = cell(x, (h0, c0))
    assert type(h_eval.grad_fn).__name__ != "GateUpdateBackward"
    cell.manual_gates = False
    torch.testing.assert_close(cell(x, (h0, c0))[0], h_eval, rtol=0, atol=0)

    class Step(nn.Module):
        def __init__(self, cell: ConvLSTMCell):
            super().__init__()
            self.cell = cell

        def forward(self, a: torch.Tensor, h: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
            return self.cell(a, (h, c))[0]

    cell.train()
    cell.manual_gates = True
    traced = torch.jit.trace(Step(cell), (x, h0, c0))
    assert "prim::PythonOp" not in [n.kind() for n in traced.inlined_graph.nodes()]

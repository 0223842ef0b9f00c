"""The unrolled ONNX graphs: static shapes, plain ops, BatchNorm folded, equal to torch."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from stlstm.export.folding import fold_stlstm, shift_bias_map
from stlstm.export.onnx_export import ExportError, build_graph
from stlstm.export.onnx_graph import OPSET, op_types
from stlstm.export.ortutil import make_session
from stlstm.models.registry import model_spec
from tests.export_fixtures import randomized_model, randomized_stlstm

CASES = [
    ("stlstm", "tiny"),
    ("stlstm", "edge"),
    ("hotz", "tiny"),
    ("hotz", "paper"),
    ("pilotnet", "paper"),
]


def _clips(net, n, seed=0):
    c = net.config
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (n, c.clip_len, c.height_px, c.width_px, 3), dtype=np.uint8)


def _ort(session, clips):
    return np.concatenate([session.run(["steering_deg"], {"clip_u8": c[None]})[0] for c in clips])


@pytest.mark.parametrize("model,preset", CASES)
def test_graph_is_static_plain_and_equals_torch(model, preset):
    net = randomized_model(model, preset)
    graph = build_graph(net)
    onnx.checker.check_model(graph, full_check=True)
    assert {o.domain: o.version for o in graph.opset_import} == {"": OPSET}
    ops = op_types(graph)
    assert not ops & {"Loop", "Scan", "If"}, ops
    assert "BatchNormalization" not in ops and "Dropout" not in ops
    (inp,) = graph.graph.input
    (out,) = graph.graph.output
    c = model_spec(model, preset)
    assert inp.name == "clip_u8" and out.name == "steering_deg"
    assert inp.type.tensor_type.elem_type == onnx.TensorProto.UINT8
    dims = [d.dim_value for d in inp.type.tensor_type.shape.dim]
    assert dims == [1, c.clip_len, c.height_px, c.width_px, 3]
    assert [d.dim_value for d in out.type.tensor_type.shape.dim] == [1, 1]
    clips = _clips(net, 4)
    with torch.no_grad():
        ref = net(torch.from_numpy(clips)).numpy()
    got = _ort(make_session(graph), clips)
    assert got.shape == (4, 1)
    np.testing.assert_allclose(got, ref, atol=1e-4)


def test_stlstm_unrolled_structure():
    """3 steps x 4 layers of gate convs + the Conv3D; step 1 has no recurrent conv (zero state)."""
    net = randomized_stlstm("tiny")
    graph = build_graph(net)
    convs = [n for n in graph.graph.node if n.op_type == "Conv"]
    assert len(convs) == 3 * 4 + 1
    step1 = [n for n in graph.graph.node if n.name.startswith("t1.")]
    assert step1 and not [n for n in step1 if n.op_type == "Concat"]  # no [X, H] at step 1
    inits = {i.name: i for i in graph.graph.initializer}
    w1 = inits["l1.w_x"]
    assert list(w1.dims)[:2] == [4 * net.config.filters, 3]  # step 1: W_x only
    assert list(inits["l2.w_xh"].dims)[1] == 2 * net.config.filters  # later: [W_x, W_h]


def test_batchnorm_statistics_are_really_folded():
    """Different running statistics give different graphs, each equal to its torch model."""
    net = randomized_stlstm("tiny")
    clips = _clips(net, 3, seed=1)
    outs = []
    for shift in (0.0, 0.7):
        with torch.no_grad():
            for _, bn in net.stages():
                assert bn.running_mean is not None
                bn.running_mean.add_(shift)
            ref = net(torch.from_numpy(clips)).numpy()
        got = _ort(make_session(build_graph(net)), clips)
        np.testing.assert_allclose(got, ref, atol=1e-4)
        outs.append(got)
    assert np.abs(outs[0] - outs[1]).max() > 1e-4


def test_bias_map_is_exact_at_the_border():
    """The folded BN shift through a zero-padded conv differs at the border, exactly as torch."""
    rng = np.random.default_rng(0)
    w = rng.normal(size=(4, 2, 3, 3))
    b = np.array([0.5, -1.0])
    m = shift_bias_map(w, b, 5, 6)
    img = torch.from_numpy(b).view(1, 2, 1, 1).expand(1, 2, 5, 6)
    ref = torch.nn.functional.conv2d(img, torch.from_numpy(w), padding=1)[0].numpy()
    np.testing.assert_allclose(m, ref)
    assert not np.allclose(m[:, 0, 0], m[:, 2, 2])  # corner != interior


def test_folded_pool_conv_matches_avgpool():
    net = randomized_stlstm("edge")
    folded = fold_stlstm(net)
    w, b, stride = folded.head_conv((True, True, True))
    assert stride == net.config.pool == 2 and w.shape[-1] == 3 + 2 - 1
    x = torch.randn(1, 3 * net.config.filters, 20, 24, dtype=torch.float64)
    w3, b3 = folded.conv3d_w64, folded.conv3d_b64
    ref = torch.nn.functional.avg_pool2d(
        torch.nn.functional.conv2d(x, torch.from_numpy(w3), torch.from_numpy(b3)), 2
    )
    # the BN-folded weights: undo the BN on the input to compare the pooling fold alone
    s = np.tile(folded.last_scale64, 3)
    sh = np.tile(folded.last_shift64, 3)
    got = torch.nn.functional.conv2d(
        (x - torch.from_numpy(sh).view(1, -1, 1, 1)) / torch.from_numpy(s).view(1, -1, 1, 1),
        torch.from_numpy(w.astype(np.float64)),
        torch.from_numpy(b.astype(np.float64)),
        stride=2,
    )
    np.testing.assert_allclose(got.numpy(), ref.numpy(), atol=1e-4)


def test_unknown_module_is_refused():
    with pytest.raises(ExportError, match="no ONNX exporter for Linear"):
        build_graph(torch.nn.Linear(2, 1))


def test_zero_batchnorm_scale_falls_back_to_an_exact_bias_map():
    """A BN with a zero scale has no b / s: that layer uses a per-position bias map instead."""
    net = randomized_stlstm("tiny")
    with torch.no_grad():
        net.stages()[1][1].weight[0] = 0.0  # feeds layer 3
    folded = fold_stlstm(net)
    assert folded.cells[2].bias_map is not None and folded.cells[2].in_shift is None
    assert folded.cells[1].in_shift is not None and folded.cells[1].bias_map is None
    assert folded.cells[0].in_shift is None and folded.cells[0].bias_map is None
    graph = build_graph(net)
    assert any(n.name.endswith("gates_b/Add") for n in graph.graph.node)
    clips = _clips(net, 3, seed=4)
    with torch.no_grad():
        ref = net(torch.from_numpy(clips)).numpy()
    np.testing.assert_allclose(_ort(make_session(graph), clips), ref, atol=1e-4)


@pytest.mark.slow
def test_paper_preset_exports():
    """The paper's 160x320 ST-LSTM (~75 M parameters, ~300 MB of fp32 weights)."""
    net = randomized_stlstm("paper")
    graph = build_graph(net)
    assert graph.ByteSize() > 250e6 and "BatchNormalization" not in op_types(graph)
    clips = _clips(net, 2, seed=7)
    with torch.no_grad():
        ref = net(torch.from_numpy(clips)).numpy()
    np.testing.assert_allclose(_ort(make_session(graph), clips), ref, atol=1e-4)

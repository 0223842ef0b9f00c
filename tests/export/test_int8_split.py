"""The ST-LSTM's integer graphs: exact algebra, the kernels onnxruntime runs, split == unrolled
to the bit, INT8 close to fp32, and the exporter writing (and the runtime running) them."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from stlstm.export.cli import ExportConfig, main
from stlstm.export.folding import fold_stlstm
from stlstm.export.int8_split import (
    QT,
    SIGMOID_Q,
    TANH_Q,
    QGraph,
    QParams,
    build_int8,
    calibrate,
    int8_cells,
    int8_head_state_names,
    int8_state_shapes,
    int8_tail_state_names,
    reference_tensors,
)
from stlstm.export.onnx_graph import UINT8
from stlstm.export.ortutil import make_session
from stlstm.export.parity import pattern_frames
from stlstm.export.quantize import executed_ops
from stlstm.export.streaming import check_split
from stlstm.export.verify import verify_model
from tests.export_fixtures import make_checkpoint, randomized_stlstm


def clips_of(frames: np.ndarray, n: int) -> np.ndarray:
    return np.stack([frames[i : i + 3] for i in range(0, 3 * n, 3)])


@pytest.fixture(scope="module", params=["tiny", "edge"])
def int8(request):
    net = randomized_stlstm(request.param, seed=4)
    c = net.config
    frames = pattern_frames(240, c.height_px, c.width_px, seed=6)
    folded = fold_stlstm(net)
    cal = calibrate(folded, clips_of(frames, 16))
    return net, frames, cal, build_int8(folded, cal)


def test_qparams_hold_zero_and_round_trip():
    q = QParams.from_range(0.3, 2.0)  # widened to hold 0
    assert q.zero_point == 0 and q.scale == pytest.approx(2.0 / 255)
    q = QParams.from_range(-1.0, 3.0)
    x = np.array([-1.0, 0.0, 1.234, 3.0])
    back = q.scale * (q.quantize(x).astype(np.float64) - q.zero_point)
    assert np.abs(back - x).max() <= q.scale / 2 + 1e-9 and back[1] == 0.0


def test_tanh_is_the_sigmoid_at_twice_the_scale():
    """QLinearSigmoid reading x at 2x its scale, read back as TANH_Q, is tanh(x)."""
    qg = QGraph("t")
    x_q = QParams.from_range(-4.0, 4.0)
    x = QT(qg.g.input("x", UINT8, [256]), x_q)
    for name, t in (("tanh", qg.tanh(x, "th")), ("sigmoid", qg.sigmoid(x, "sg"))):
        qg.g.op("Identity", [t.name], out=name)
        qg.g.output(name, UINT8, [256])
    m = qg.g.build()
    m.opset_import.append(onnx.helper.make_opsetid("com.microsoft", 1))
    q = np.arange(256, dtype=np.uint8)
    th, sg = make_session(m).run(["tanh", "sigmoid"], {"x": q})
    xv = x_q.scale * (q.astype(np.float64) - x_q.zero_point)
    assert np.abs(TANH_Q.scale * (th.astype(np.float64) - TANH_Q.zero_point)
                  - np.tanh(xv)).max() <= 1 / 128
    assert np.abs(SIGMOID_Q.scale * sg.astype(np.float64) - 1 / (1 + np.exp(-xv))).max() <= 1 / 256


def test_onnxruntime_runs_integer_kernels_only(int8):
    """No float convolution or gate arithmetic, no Quantize/Dequantize, and no layout Transpose
    but the one gate-major reorder per convolution output (the conv Transposes cancel)."""
    net, _, _, (unrolled, head, tail) = int8
    layers = net.config.layers
    float_ops = {"Conv", "Mul", "Add", "Sigmoid", "Tanh", "QuantizeLinear", "DequantizeLinear",
                 "DynamicQuantizeLinear", "ReorderInput", "ReorderOutput"}
    counts = {}
    for name, m in (("unrolled", unrolled), ("head", head), ("tail", tail)):
        ops = executed_ops(m)
        assert not float_ops & set(ops), (name, ops)
        counts[name] = ops
    assert counts["head"]["QLinearConv"] == layers + 1 and counts["head"]["QGemm"] == 1
    assert counts["head"]["Transpose"] == layers  # one gate-major reorder per step
    # the tail: layer 1's conv of the frame once for both columns, one conv per column and
    # layer (W_x above and W_h of the next step share it), the two Conv3D shares
    assert counts["tail"]["QLinearConv"] == 1 + 2 * layers + 2
    assert counts["tail"]["Transpose"] == 1 + 2 * layers


def test_split_states_are_uint8_and_follow_the_protocol(int8):
    net, _, _, (_, head, tail) = int8
    shapes = int8_state_shapes(fold_stlstm(net))
    ins = {i.name: i for i in head.graph.input} | {i.name: i for i in tail.graph.input}
    names = int8_head_state_names(4) + int8_tail_state_names(4)
    assert set(ins) == {"frame_u8", *names}
    for name in names:
        t = ins[name].type.tensor_type
        assert t.elem_type == onnx.TensorProto.UINT8
        assert [d.dim_value for d in t.shape.dim] == shapes[name]
    assert sorted(o.name for o in tail.graph.output) == sorted(f"next_{n}" for n in names)


def test_int8_split_equals_the_int8_unrolled_graph_to_the_bit(int8):
    _, frames, _, (unrolled, head, tail) = int8
    res = check_split(make_session(unrolled), make_session(head), make_session(tail),
                      frames[:120])
    assert res.compared == 118 and res.max_abs_diff_deg == 0.0


def test_a_wrong_int8_tail_is_detected(int8):
    """A tail that hands the head column 1's C instead of column 2's fails the exporter's check
    (its default tolerance; the right tail agrees to the bit)."""
    _, frames, _, (unrolled, head, tail) = int8
    bad = onnx.ModelProto()
    bad.CopyFrom(tail)
    for node in bad.graph.node:  # column 2's C stays inside the tail, under another name
        node.output[:] = ["lost_b_c2" if o == "next_b_c2" else o for o in node.output]
        node.input[:] = ["lost_b_c2" if i == "next_b_c2" else i for i in node.input]
    bad.graph.node.append(onnx.helper.make_node("Identity", ["next_a_c2"], ["next_b_c2"]))
    res = check_split(make_session(unrolled), make_session(head), make_session(bad), frames[:40])
    assert res.max_abs_diff_deg > ExportConfig.stream_tol_deg


def test_the_int8_features_track_the_float_ones(int8):
    """The Conv3D output (the dense layer's input) of the integer graph against the float
    reference, over fresh clips: a random model's steering output varies too little to say
    anything (the issue's point), its features do not."""
    net, frames, cal, (unrolled, _, _) = int8
    m = onnx.ModelProto()
    m.CopyFrom(unrolled)
    m.graph.output.append(onnx.helper.make_tensor_value_info("z", onnx.TensorProto.UINT8, None))
    session = make_session(m)
    folded = fold_stlstm(net)
    cells = int8_cells(folded)
    q = cal.qparams("z")
    errs, spread = [], []
    for clip in clips_of(frames[90:], 20):
        z8 = session.run(["z"], {"clip_u8": clip[None]})[0].astype(np.float64)
        with torch.no_grad():
            ref = reference_tensors(folded, cells, clip)["z"][0].permute(1, 2, 0).double().numpy()
        errs.append(np.sqrt(np.mean((q.scale * (z8[0] - q.zero_point) - ref) ** 2)))
        spread.append(ref.std())
    assert np.mean(errs) < 0.03 * np.mean(spread), (np.mean(errs), np.mean(spread))


def test_cli_writes_and_the_runtime_runs_the_int8_split(tmp_path, capsys):
    from stlstm.runtime.config import SessionConfig
    from stlstm.runtime.model_file import load_model
    from stlstm.runtime.preprocess import FrameGeometry
    from stlstm.runtime.runner import StreamingRunner, make_runner
    from stlstm.runtime.window import FrameWindow

    ckpt = make_checkpoint(tmp_path / "c.ckpt", "stlstm", "tiny")
    args = [str(ckpt), "-o", str(tmp_path / "m.onnx"), "--int8", "--data", "synthetic:300:2",
            "--int8-calib-clips", "20", "--int8-val-clips", "20", "--latency-runs", "5",
            "--int8-max-rmse-increase-deg", "100", "--int8-max-rmse-increase-pct", "1e9"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "int8 streaming split: 360 frames in sequence" in text and "= 0 deg" in text
    assert "int8: onnxruntime runs (stream_head): QLinear" in text
    assert "QuantizeLinear x0, DequantizeLinear x0" in text
    c = verify_model(tmp_path / "m.int8.onnx")  # and its split
    assert c.quantization == "int8-qlinear"
    assert (c.stream_head_file, c.stream_tail_file) == ("m.int8.stream_head.onnx",
                                                         "m.int8.stream_tail.onnx")
    assert verify_model(tmp_path / "m.onnx").quantization == "fp32"
    stream = make_runner(load_model(tmp_path / "m.int8.onnx", SessionConfig()))
    unrolled = make_runner(load_model(tmp_path / "m.int8.onnx", SessionConfig(), stream=False))
    assert isinstance(stream, StreamingRunner)
    assert all(v.dtype == np.uint8 for v in stream.state.values())
    windows = [FrameWindow(3, FrameGeometry(16, 32)) for _ in range(2)]
    outs = []
    for f in pattern_frames(12, 16, 32, seed=8):
        for w in windows:
            w.push_preprocessed(f)
        got = stream.infer(windows[0])
        stream.after_send(windows[0])
        ref = unrolled.infer(windows[1])
        assert got.valid == ref.valid
        if got.valid:
            outs.append(got.angle_deg)
            assert got.angle_deg == ref.angle_deg
    assert len(outs) == 10

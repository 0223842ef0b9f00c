"""The ST-LSTM's integer graphs: exact algebra, the kernels onnxruntime runs, split == unrolled
to the bit, INT8 close to fp32, and the exporter writing (and the runtime running) them."""

from __future__ import annotations

import numpy as np
import onnx
import onnx.numpy_helper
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
    pack_4bit,
    reference_tensors,
    unpack_4bit,
)
from stlstm.export.onnx_export import ExportError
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


def _weight_codes(model: onnx.ModelProto) -> list[np.ndarray]:
    inits = {t.name: onnx.numpy_helper.to_array(t) for t in model.graph.initializer}
    return [inits[n.input[3]] for n in model.graph.node if n.op_type in ("QLinearConv", "QGemm")]


def test_weights_are_7bit_by_default_so_no_u8s8_pair_can_saturate(int8):
    """255 x 63 x 2 < 32,767: onnxruntime's vpmaddubsw kernels (x86 AVX2 without VNNI) are
    exact on these weights; 8-bit ones use the full range (exact only with VNNI, AMX, ARM)."""
    net, _, cal, graphs = int8
    folded = fold_stlstm(net)
    for g in graphs:
        codes = _weight_codes(g)
        assert codes and max(int(np.abs(w.astype(np.int32)).max()) for w in codes) == 63
    eight = build_int8(folded, cal, weight_bits=8)
    assert max(int(np.abs(w.astype(np.int32)).max()) for w in _weight_codes(eight[0])) == 127
    with pytest.raises(ExportError, match="weight_bits must be one of"):
        build_int8(folded, cal, weight_bits=6)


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
    assert (
        np.abs(TANH_Q.scale * (th.astype(np.float64) - TANH_Q.zero_point) - np.tanh(xv)).max()
        <= 1 / 128
    )
    assert np.abs(SIGMOID_Q.scale * sg.astype(np.float64) - 1 / (1 + np.exp(-xv))).max() <= 1 / 256


def test_onnxruntime_runs_integer_kernels_only(int8):
    """No float convolution or gate arithmetic, no Quantize/Dequantize, and no layout Transpose
    but the one gate-major reorder per convolution output (the conv Transposes cancel)."""
    net, _, _, (unrolled, head, tail) = int8
    layers = net.config.layers
    float_ops = {
        "Conv",
        "Mul",
        "Add",
        "Sigmoid",
        "Tanh",
        "QuantizeLinear",
        "DequantizeLinear",
        "DynamicQuantizeLinear",
        "ReorderInput",
        "ReorderOutput",
    }
    counts = {}
    for name, m in (("unrolled", unrolled), ("head", head), ("tail", tail)):
        ops = executed_ops(m)
        assert not float_ops & set(ops), (name, ops)
        assert "Pad" not in ops, (name, ops)  # the frame is widened by a Concat (5x faster)
        counts[name] = ops
    assert counts["head"]["QLinearConv"] == layers + 1 and counts["head"]["QGemm"] == 1
    assert counts["head"]["Transpose"] == layers  # one gate-major reorder per step
    assert counts["head"]["Split"] == layers  # ... and one flat Split into the four gates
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
    res = check_split(make_session(unrolled), make_session(head), make_session(tail), frames[:120])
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
    anything (why the features are compared), its features do not."""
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
    from stlstm.runtime.core.config import SessionConfig
    from stlstm.runtime.core.preprocess import FrameGeometry
    from stlstm.runtime.model_file import load_model
    from stlstm.runtime.runner import StreamingRunner, make_runner
    from stlstm.runtime.window import FrameWindow

    ckpt = make_checkpoint(tmp_path / "c.ckpt", "stlstm", "tiny")
    args = [
        str(ckpt),
        "-o",
        str(tmp_path / "m.onnx"),
        "--int8",
        "--data",
        "synthetic:300:2",
        "--int8-calib-clips",
        "20",
        "--int8-val-clips",
        "20",
        "--latency-runs",
        "5",
        "--int8-max-rmse-increase-deg",
        "100",
        "--int8-max-rmse-increase-pct",
        "1e9",
    ]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "int8 streaming split: 360 frames in sequence" in text and "= 0 deg" in text
    assert "int8: onnxruntime runs (stream_head): QLinear" in text
    assert "QuantizeLinear x0, DequantizeLinear x0" in text
    c = verify_model(tmp_path / "m.int8.onnx")  # and its split
    assert c.quantization == "int8-qlinear"
    assert (c.stream_head_file, c.stream_tail_file) == (
        "m.int8.stream_head.onnx",
        "m.int8.stream_tail.onnx",
    )
    assert verify_model(tmp_path / "m.onnx").quantization == "fp32"
    # 7-bit weights by default (exact on every CPU), and the self-test references: the fp32
    # graph's outputs, reproduced here by both files through the graphs the loop runs
    from stlstm.runtime.selftest import check_model

    assert c.int8_weight_bits == 7 and c.selftest_clips == 4
    for name, stream_it in (("m.onnx", True), ("m.int8.onnx", True), ("m.int8.onnx", False)):
        loaded = load_model(tmp_path / name, SessionConfig(), stream=stream_it)
        result = check_model(loaded)
        assert result.clips == 4 and result.max_dev_deg <= loaded.contract.selftest_tol_deg
    assert load_model(tmp_path / "m.onnx", SessionConfig()).contract.selftest_tol_deg == 1e-3
    assert "self-test references: 4 clips" in text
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


def test_4bit_packing_round_trips_within_half_a_step():
    rng = np.random.default_rng(1)
    w = rng.normal(0, 1, (5, 70))  # K not a multiple of the block: padded
    packed, scales = pack_4bit(w, 32)
    assert packed.shape == (5, 3, 16) and packed.dtype == np.uint8 and scales.shape == (15,)
    back = unpack_4bit(packed, scales, 70)
    step = np.repeat(scales.reshape(5, 3), 32, axis=1)[:, :70]
    assert np.all(np.abs(back - w) <= step / 2 + 1e-9)
    assert not np.allclose(back, w)  # 4 bits are not exact


def test_onnxruntime_reads_the_4bit_weights_as_packed():
    """MatMulNBits on pack_4bit's weights = x @ unpack_4bit(...).T (its int8 arithmetic on x
    is the only difference)."""
    rng = np.random.default_rng(2)
    k, n = 200, 6
    w = rng.normal(0, 1, (n, k))
    packed, scales = pack_4bit(w, 32)
    g = QGraph("nbits").g
    x = g.input("x", onnx.TensorProto.FLOAT, [1, k])
    g.op(
        "MatMulNBits",
        [x, g.const(packed, "w", np.uint8), g.const(scales, "s")],
        "y",
        domain="com.microsoft",
        K=k,
        N=n,
        bits=4,
        block_size=32,
        accuracy_level=4,
        out="y",
    )
    g.output("y", onnx.TensorProto.FLOAT, [1, n])
    m = g.build()
    m.opset_import.append(onnx.helper.make_opsetid("com.microsoft", 1))
    xv = rng.random((1, k), dtype=np.float32)
    got = make_session(m).run(["y"], {"x": xv})[0]
    ref = xv.astype(np.float64) @ unpack_4bit(packed, scales, k).T
    assert np.abs(got - ref).max() <= 0.02 * np.abs(ref).max()


def test_the_4bit_dense_split_equals_its_unrolled_graph_and_tracks_the_8bit_one():
    net = randomized_stlstm("tiny", seed=4)
    c = net.config
    frames = pattern_frames(140, c.height_px, c.width_px, seed=6)
    folded = fold_stlstm(net)
    cal = calibrate(folded, clips_of(frames, 16))
    un4, head4, tail4 = build_int8(folded, cal, dense_bits=4)
    assert executed_ops(head4)["MatMulNBits"] == 1 and "QGemm" not in executed_ops(head4)
    res = check_split(make_session(un4), make_session(head4), make_session(tail4), frames[:120])
    assert res.compared == 118 and res.max_abs_diff_deg == 0.0
    un8 = build_int8(folded, cal)[0]
    s4, s8 = make_session(un4), make_session(un8)
    outs = np.array(
        [
            [s.run(None, {"clip_u8": clip[None]})[0].item() for s in (s4, s8)]
            for clip in clips_of(frames[60:], 20)
        ]
    )
    assert np.abs(outs[:, 0] - outs[:, 1]).max() <= 0.05 * np.abs(outs[:, 1]).max() + 1e-6
    assert not np.array_equal(outs[:, 0], outs[:, 1])
    with pytest.raises(ExportError, match="dense_bits"):
        build_int8(folded, cal, dense_bits=2)


def test_cli_writes_a_4bit_dense_and_says_so(tmp_path, capsys):
    from stlstm.runtime.core.config import SessionConfig
    from stlstm.runtime.model_file import load_model
    from stlstm.runtime.runner import StreamingRunner, make_runner

    ckpt = make_checkpoint(tmp_path / "c.ckpt", "stlstm", "tiny")
    args = [
        str(ckpt),
        "-o",
        str(tmp_path / "m.onnx"),
        "--int8",
        "--data",
        "synthetic:300:2",
        "--int8-calib-clips",
        "20",
        "--int8-val-clips",
        "20",
        "--latency-runs",
        "5",
        "--int8-dense-bits",
        "4",
        "--int8-max-rmse-increase-deg",
        "100",
        "--int8-max-rmse-increase-pct",
        "1e9",
    ]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "int8: onnxruntime runs (stream_head):" in text and "MatMulNBits x1" in text
    c = verify_model(tmp_path / "m.int8.onnx")
    assert c.extra["int8_dense_bits"] == "4"
    assert isinstance(
        make_runner(load_model(tmp_path / "m.int8.onnx", SessionConfig())), StreamingRunner
    )
    assert main([*args[:-6], "--int8-dense-bits", "2"]) == 2  # a usage error, one line
    assert "invalid choice" in capsys.readouterr().err

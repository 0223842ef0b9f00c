"""The onnxruntime kernel choices behind the INT8 ST-LSTM graphs (stlstm.export.int8_split),
each measured against its alternative at the paper preset's shapes (160x320, 8 filters):

- widening the frame to 4 channels: Pad vs Concat with a zero channel;
- the Conv3D share: QLinearConv with 3 output channels vs 16 (zero weights) + Slice to 3;
- splitting a convolution's gates: Transpose + Split on (4, H*W, F) (which onnxruntime turns
  into a pixel-major Split) vs Transpose + a flat Split;
- the gate arithmetic: one QLinearAdd / QLinearMul / QLinearSigmoid pass over one gate;
- the Dense 150,732 -> 512: QGemm (transB) vs MatMulInteger vs MatMulNBits (4-bit).

    .venv/bin/python tools/experiments/int8_ops.py [--threads 2] [--runs 30]

Prints the median milliseconds per choice (run it on a quiet machine; compare within one run).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto as TP
from onnx import helper, numpy_helper

H, W, F = 160, 320, 8
HW = H * W
DENSE_IN, DENSE_OUT = 158 * 318 * 3, 512
# nodes, feeds, outputs, initializers
Case = tuple[list[onnx.NodeProto], dict[str, np.ndarray], list[str], list[onnx.TensorProto]]
OUT_TYPE = {"QGemm": TP.FLOAT, "MatMulNBits": TP.FLOAT, "MatMulInteger": TP.INT32}


def _t(name: str, arr: np.ndarray) -> onnx.TensorProto:
    return numpy_helper.from_array(np.asarray(arr), name)


def _vi(name: str, elem: int, shape: Sequence[int] | None) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, elem, None if shape is None else list(shape))


def median_ms(case: Case, threads: int, runs: int) -> float:
    nodes, inputs, outputs, inits = case
    elem = {np.dtype(np.uint8): TP.UINT8, np.dtype(np.float32): TP.FLOAT}
    ins = [_vi(k, elem[v.dtype], v.shape) for k, v in inputs.items()]
    outs = [_vi(o, OUT_TYPE.get(nodes[-1].op_type, TP.UINT8), None) for o in outputs]
    graph = helper.make_graph(nodes, "g", ins, outs, inits)
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)]
    )
    model.ir_version = 8
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.log_severity_level = 3
    s = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    for _ in range(5):
        s.run(None, inputs)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        s.run(None, inputs)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def _qparams() -> list[onnx.TensorProto]:
    return [_t("s", np.float32(0.02)), _t("z", np.uint8(128))]


def qconv(cin: int, cout: int, pad: int, slice_to: int | None = None) -> Case:
    """A 3x3 QLinearConv NHWC (1, H, W, cin) -> cout (onnxruntime cancels the Transposes)."""
    rng = np.random.default_rng(0)
    inits = [
        *_qparams(),
        _t("w", rng.integers(-100, 100, (cout, cin, 3, 3)).astype(np.int8)),
        _t("ws", np.full(cout, 0.01, np.float32)),
        _t("wz", np.zeros(cout, np.int8)),
        _t("b", np.zeros(cout, np.int32)),
    ]
    nodes = [
        helper.make_node("Transpose", ["x"], ["xn"], perm=[0, 3, 1, 2]),
        helper.make_node(
            "QLinearConv",
            ["xn", "s", "z", "w", "ws", "wz", "s", "z", "b"],
            ["yn"],
            kernel_shape=[3, 3],
            pads=[pad] * 4,
        ),
        helper.make_node("Transpose", ["yn"], ["y"], perm=[0, 2, 3, 1]),
    ]
    out = "y"
    if slice_to is not None:
        inits += [
            _t("st", np.array([0], np.int64)),
            _t("en", np.array([slice_to], np.int64)),
            _t("ax", np.array([3], np.int64)),
        ]
        nodes.append(helper.make_node("Slice", ["y", "st", "en", "ax"], ["ys"]))
        out = "ys"
    x = rng.integers(0, 255, (1, H, W, cin), dtype=np.uint8)
    return nodes, {"x": x}, [out], inits


def frame_widen(op: str) -> Case:
    x = np.zeros((1, H, W, 3), np.uint8)
    if op == "Pad":
        inits = [_t("p", np.array([0, 0, 0, 0, 0, 0, 0, 1], np.int64))]
        nodes = [helper.make_node("Pad", ["x", "p"], ["y"])]
    else:
        inits = [_t("zz", np.zeros((1, H, W, 1), np.uint8))]
        nodes = [helper.make_node("Concat", ["x", "zz"], ["y"], axis=3)]
    return nodes, {"x": x}, ["y"], inits


def gate_split(flat: bool) -> Case:
    x = np.zeros((HW, 4, F), np.uint8)
    nodes = [helper.make_node("Transpose", ["x"], ["gm"], perm=[1, 0, 2])]
    inits = [_t("sp", np.ones(4, np.int64))]
    src = "gm"
    if flat:
        inits.append(_t("shape", np.array([4, HW * F], np.int64)))
        nodes.append(helper.make_node("Reshape", ["gm", "shape"], ["gmf"]))
        src = "gmf"
    outs = [f"g{k}" for k in range(4)]
    nodes.append(helper.make_node("Split", [src, "sp"], outs, axis=0))
    return nodes, {"x": x}, outs, inits


def gate_op(op: str) -> Case:
    x = np.zeros((1, HW * F), np.uint8)
    if op == "QLinearSigmoid":
        return (
            [helper.make_node(op, ["a", "s", "z", "s", "z"], ["y"], domain="com.microsoft")],
            {"a": x},
            ["y"],
            _qparams(),
        )
    return (
        [
            helper.make_node(
                op, ["a", "s", "z", "b", "s", "z", "s", "z"], ["y"], domain="com.microsoft"
            )
        ],
        {"a": x, "b": x.copy()},
        ["y"],
        _qparams(),
    )


def dense(kind: str, block: int = 32) -> Case:
    rng = np.random.default_rng(0)
    x8 = rng.integers(0, 255, (1, DENSE_IN), dtype=np.uint8)
    ws = _t("ws", np.full(DENSE_OUT, 0.01, np.float32))
    if kind == "QGemm":
        w = rng.integers(-127, 127, (DENSE_OUT, DENSE_IN), dtype=np.int8)
        inits = [
            *_qparams(),
            _t("w", w),
            ws,
            _t("wz", np.zeros(DENSE_OUT, np.int8)),
            _t("b", np.zeros(DENSE_OUT, np.int32)),
        ]
        return (
            [
                helper.make_node(
                    "QGemm",
                    ["x", "s", "z", "w", "ws", "wz", "b"],
                    ["y"],
                    domain="com.microsoft",
                    transB=1,
                )
            ],
            {"x": x8},
            ["y"],
            inits,
        )
    if kind == "MatMulInteger":
        w = rng.integers(-127, 127, (DENSE_IN, DENSE_OUT), dtype=np.int8)
        inits = [*_qparams(), _t("w", w), _t("wz", np.int8(0))]
        return (
            [helper.make_node("MatMulInteger", ["x", "w", "z", "wz"], ["y"])],
            {"x": x8},
            ["y"],
            inits,
        )
    # MatMulNBits, 4-bit weights, int8 compute (accuracy_level 4)
    kb = (DENSE_IN + block - 1) // block
    inits = [
        _t("w", rng.integers(0, 255, (DENSE_OUT, kb, block // 2), dtype=np.uint8)),
        _t("sc", np.full(DENSE_OUT * kb, 0.01, np.float32)),
    ]
    xf = rng.random((1, DENSE_IN), dtype=np.float32)
    return (
        [
            helper.make_node(
                "MatMulNBits",
                ["x", "w", "sc"],
                ["y"],
                domain="com.microsoft",
                K=DENSE_IN,
                N=DENSE_OUT,
                bits=4,
                block_size=block,
                accuracy_level=4,
            )
        ],
        {"x": xf},
        ["y"],
        inits,
    )


CHOICES: list[tuple[str, list[tuple[str, Callable[[], Case]]]]] = [
    (
        "frame 3 -> 4 channels",
        [("Pad", lambda: frame_widen("Pad")), ("Concat (used)", lambda: frame_widen("Concat"))],
    ),
    (
        "Conv3D share 8 -> 3, valid",
        [
            ("3 outputs", lambda: qconv(F, 3, 0)),
            ("16 outputs + Slice (used)", lambda: qconv(F, 16, 0, 3)),
        ],
    ),
    (
        "gate split (4, H*W, F)",
        [
            ("Transpose + Split", lambda: gate_split(False)),
            ("Transpose + flat Split (used)", lambda: gate_split(True)),
        ],
    ),
    (
        "gate convolution",
        [
            ("frame 4 -> 32", lambda: qconv(4, 32, 1)),
            ("H 8 -> 32", lambda: qconv(F, 32, 1)),
            ("H 8 -> 64 (fused W_x, W_h)", lambda: qconv(F, 64, 1)),
        ],
    ),
    (
        "one pass over one gate (1, H*W*F)",
        [
            ("QLinearAdd", lambda: gate_op("QLinearAdd")),
            ("QLinearMul", lambda: gate_op("QLinearMul")),
            ("QLinearSigmoid", lambda: gate_op("QLinearSigmoid")),
        ],
    ),
    (
        "Dense 150,732 -> 512",
        [
            ("QGemm (used)", lambda: dense("QGemm")),
            ("MatMulInteger", lambda: dense("MatMulInteger")),
            ("MatMulNBits 4-bit, blocks of 32", lambda: dense("MatMulNBits")),
            ("MatMulNBits 4-bit, blocks of 128", lambda: dense("MatMulNBits", 128)),
        ],
    ),
]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=30)
    a = p.parse_args(argv)
    print(f"onnxruntime {ort.__version__}, {a.threads} thread(s), median of {a.runs} runs, ms")
    for title, options in CHOICES:
        print(f"{title}:")
        for label, make in options:
            print(f"  {label:34s} {median_ms(make(), a.threads, a.runs):8.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

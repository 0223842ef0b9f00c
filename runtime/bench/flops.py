"""FLOPs of one ONNX node from its tensor shapes alone (no attributes), so the same function
prices the nodes of a graph and the nodes of onnxruntime's profile events (``ort_profile``).

Counting convention: a multiply-add is 2 FLOPs (Conv, Gemm, MatMul and their integer and fused
forms); every other arithmetic node costs 1 FLOP per output element; reshapes, casts,
(de)quantisation and copies cost 0.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# Nodes priced as 2 * output elements * reduction length, and which input holds what.
CONV_WEIGHT_INPUT = {
    "Conv": 1,
    "ConvInteger": 1,
    "QLinearConv": 3,
    "FusedConv": 1,
    "NhwcConv": 1,
    "NhwcFusedConv": 1,
}
_MATMUL_A_INPUT = {
    "MatMul": 0,
    "MatMulInteger": 0,
    "QLinearMatMul": 0,
    "FusedMatMul": 0,
    "MatMulIntegerToFloat": 0,
    "DynamicQuantizeMatMul": 0,
    "MatMulNBits": 0,
    "Gemm": 0,
    "FusedGemm": 0,
    "QGemm": 0,
}
_ZERO_COST = {
    "Reshape",
    "Transpose",
    "Squeeze",
    "Unsqueeze",
    "Flatten",
    "Concat",
    "Split",
    "Slice",
    "Gather",
    "Identity",
    "Cast",
    "Shape",
    "Constant",
    "ConstantOfShape",
    "Expand",
    "Tile",
    "QuantizeLinear",
    "DequantizeLinear",
    "DynamicQuantizeLinear",
    "Dropout",
    "MemcpyToHost",
    "MemcpyFromHost",
    "ReorderInput",
    "ReorderOutput",
    "Pad",
}
# Nodes whose arithmetic runs on the integer units (priced at the INT8 GEMM rate).
INTEGER_OPS = {
    "QLinearConv",
    "ConvInteger",
    "QGemm",
    "MatMulInteger",
    "MatMulIntegerToFloat",
    "QLinearMatMul",
    "DynamicQuantizeMatMul",
    "QLinearAdd",
    "QLinearMul",
    "QLinearSigmoid",
    "QLinearLeakyRelu",
    "QLinearConcat",
    "QLinearAveragePool",
    "MatMulNBits",
}  # accuracy_level 4: int8 arithmetic on 4-bit weights

Shape = Sequence[int]


def node_flops(
    op_type: str,
    input_shapes: Sequence[Shape | None],
    output_shapes: Sequence[Shape | None],
    weight_shape: Shape | None = None,
) -> tuple[int, str]:
    """(FLOPs, category) of one node from its shapes; category "mac", "elementwise" or "none".

    Conv-like: 2 * |out| * prod(W.shape[1:]) (W is (M, C/group, k...); ``weight_shape`` when
    given, else the profile's input at W's position). MatMul/Gemm-like: 2 * |out| * K with
    K = |A| / prod(A.shape[:-1]) for MatMul and |A| / out.shape[0] for Gemm.
    """
    out = output_shapes[0] if output_shapes else None
    if out is None:
        return 0, "none"
    n_out = int(np.prod(out, dtype=np.int64)) if len(out) else 1
    if op_type in CONV_WEIGHT_INPUT:
        w = weight_shape or _get(input_shapes, CONV_WEIGHT_INPUT[op_type])
        if w is None or len(w) < 3:  # a prepacked weight is left out of a profile's shapes
            return 0, "mac"
        return 2 * n_out * int(np.prod(w[1:], dtype=np.int64)), "mac"
    if op_type in _MATMUL_A_INPUT:
        a = _get(input_shapes, _MATMUL_A_INPUT[op_type])
        if a is None or len(a) == 0:
            return 0, "mac"
        if op_type in ("Gemm", "FusedGemm", "QGemm"):
            k = int(np.prod(a, dtype=np.int64)) // max(int(out[0]), 1)
        else:
            k = int(a[-1])
        return 2 * n_out * k, "mac"
    if op_type in _ZERO_COST:
        return 0, "none"
    return n_out, "elementwise"


def _get(shapes: Sequence[Shape | None], i: int) -> Shape | None:
    return shapes[i] if i < len(shapes) else None

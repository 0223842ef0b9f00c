#!/usr/bin/env python3
"""Re-quantize an exported INT8 ST-LSTM (unrolled + split) from 8-bit to 7-bit weight codes.

    python tools/requantize_int8_7bit.py runtime/assets/stlstm-edge-ch2.int8.onnx

For shipped INT8 files exported before ``--int8-weight-bits`` (8-bit codes, |q| <= 127, which
onnxruntime's vpmaddubsw kernels saturate on x86 without VNNI) when their checkpoint is not at hand:
every QLinearConv and QGemm weight (QDQ: every int8 DequantizeLinear initializer) becomes round(q /
2) clipped to +-63 with twice the scale, its int32 bias round(b / 2) (QDQ: with twice its scale);
the contract gets ``int8_weight_bits`` 7 and a new ``graph_sha256``. The same map on the unrolled
graph and its split keeps them equal to the bit. A fresh export (``stlstm-export --int8``, 7 bits by
default) quantizes from the float weights instead, one rounding less. Then stamp the self-test
(``tools/stamp_selftest.py``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import numpy_helper

from stlstm.export.metadata import read_contract, with_changes, write_contract

# op -> (weight, weight scale, int32 bias) input positions
WEIGHT_INPUTS = {"QLinearConv": (3, 4, 8), "QGemm": (3, 4, 6)}


def requantize(model: onnx.ModelProto) -> int:
    """Halve every integer weight in place; returns how many weight tensors changed."""
    inits = {t.name: t for t in model.graph.initializer}
    roles: dict[str, str] = {}
    for node in model.graph.node:
        positions: tuple[int, ...] = WEIGHT_INPUTS.get(node.op_type, ())
        if node.op_type == "DequantizeLinear" and node.input[0] in inits:  # QDQ: weight, bias
            kind = inits[node.input[0]].data_type
            if kind == onnx.TensorProto.INT8:
                positions = (0, 1)
            elif kind == onnx.TensorProto.INT32:
                roles.setdefault(node.input[0], "bias")
                positions = (-1, 1)
        for role, pos in zip(("w", "scale", "bias"), positions, strict=False):
            if pos < 0:
                continue
            if pos < len(node.input) and node.input[pos]:
                name = node.input[pos]
                if roles.setdefault(name, role) != role:
                    raise ValueError(f"initializer {name} is both a {roles[name]} and a {role}")
    for name, role in roles.items():
        t = inits[name]
        a = numpy_helper.to_array(t)
        if role == "w":
            new = np.clip(np.round(a.astype(np.float64) / 2), -63, 63).astype(np.int8)
        elif role == "scale":
            new = (a * 2).astype(a.dtype)
        else:
            new = np.round(a.astype(np.float64) / 2).astype(np.int32)
        t.CopyFrom(numpy_helper.from_array(new, name))
    return sum(r == "w" for r in roles.values())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", type=Path, help="the unrolled MODEL.int8.onnx (its split follows)")
    args = p.parse_args(argv)
    first = onnx.load(str(args.model))
    contract = read_contract(first, str(args.model))
    if contract.int8_weight_bits == 7:
        print(f"{args.model}: already 7-bit weights")
        return 0
    files = [args.model] + [
        args.model.parent / f for f in (contract.stream_head_file, contract.stream_tail_file) if f
    ]
    for path in files:
        m = onnx.load(str(path))
        n = requantize(m)
        write_contract(m, with_changes(read_contract(m, str(path)), int8_weight_bits=7))
        onnx.checker.check_model(m)
        onnx.save(m, str(path))
        print(f"{path}: {n} weight tensors now 7-bit")
    return 0


if __name__ == "__main__":
    sys.exit(main())

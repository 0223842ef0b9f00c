"""A small ONNX graph builder: static shapes, float32 initializers, one fixed opset.

The exporter writes its graphs with this builder rather than tracing torch, so the graph is
exactly the one designed (ConvLSTM unrolled into plain ops, BatchNorm folded, the streaming
split) and exporting takes well under a second. Every graph of the project uses ``OPSET``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import onnx
from numpy.typing import DTypeLike
from onnx import TensorProto, helper, numpy_helper

# The one ONNX opset of every exported graph (default domain ""). 17 is supported by every
# onnxruntime since 1.12 and has every op used here (Conv, Gemm, Split with a sizes input, ...).
OPSET = 17
IR_VERSION = 8  # the IR version that goes with opset 17; older runtimes read it too

FLOAT = TensorProto.FLOAT
UINT8 = TensorProto.UINT8


class GraphBuilder:
    """Accumulates nodes, initializers, inputs and outputs; ``build()`` returns a ModelProto.

    ``op()`` names each output ``<hint>`` or ``<hint>_<k>`` (unique), unless ``out`` names it
    exactly (the graph outputs). Constants are deduplicated by name hint only, never by value.
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self.inputs: list[onnx.ValueInfoProto] = []
        self.outputs: list[onnx.ValueInfoProto] = []
        self._used: set[str] = set()
        self._cached: dict[str, str] = {}

    def _unique(self, hint: str) -> str:
        name, k = hint, 1
        while name in self._used:
            k += 1
            name = f"{hint}_{k}"
        self._used.add(name)
        return name

    def input(self, name: str, elem_type: int, shape: Sequence[int]) -> str:
        if name in self._used:
            raise ValueError(f"graph input name {name!r} already used")
        self._used.add(name)
        self.inputs.append(helper.make_tensor_value_info(name, elem_type, list(shape)))
        return name

    def output(self, name: str, elem_type: int, shape: Sequence[int]) -> None:
        self.outputs.append(helper.make_tensor_value_info(name, elem_type, list(shape)))

    def const(
        self, value: np.ndarray | Sequence[float] | float, hint: str, dtype: DTypeLike = np.float32
    ) -> str:
        """An initializer (float32 unless ``dtype`` says otherwise, e.g. int64 for shapes)."""
        arr = np.array(value, dtype=dtype, order="C")  # a scalar stays 0-d (QLinear* need it)
        name = self._unique(hint)
        self.initializers.append(numpy_helper.from_array(arr, name))
        return name

    def cached(self, key: str, make: Callable[[], str]) -> str:
        """``make()`` (typically adding an initializer) once per graph; later calls reuse it."""
        if key not in self._cached:
            self._cached[key] = make()
        return self._cached[key]

    def op(
        self,
        op_type: str,
        inputs: Sequence[str],
        hint: str | None = None,
        *,
        out: str | None = None,
        **attrs: Any,
    ) -> str:
        """Add one node with one output; returns its name (``out`` exactly, else from ``hint``)."""
        hint = hint or op_type.lower()
        return self._node(
            op_type, inputs, hint, [out or self._unique(hint)], out is not None, attrs
        )[0]

    def ops(
        self, op_type: str, inputs: Sequence[str], hint: str, n_out: int, **attrs: Any
    ) -> list[str]:
        """Add one node with ``n_out`` outputs (``<hint>.0`` ...); returns their names."""
        outs = [self._unique(f"{hint}.{k}") for k in range(n_out)]
        return self._node(op_type, inputs, hint, outs, False, attrs)

    def _node(
        self,
        op_type: str,
        inputs: Sequence[str],
        hint: str,
        outs: list[str],
        exact: bool,
        attrs: dict[str, Any],
    ) -> list[str]:
        if exact:
            for o in outs:
                if o in self._used:
                    raise ValueError(f"tensor name {o!r} already used")
                self._used.add(o)
        node_name = self._unique(f"{hint}/{op_type}")
        self.nodes.append(helper.make_node(op_type, list(inputs), outs, name=node_name, **attrs))
        return outs

    def build(self, doc: str = "") -> onnx.ModelProto:
        graph = helper.make_graph(
            self.nodes, self.name, self.inputs, self.outputs, initializer=self.initializers
        )
        model = helper.make_model(
            graph,
            opset_imports=[helper.make_opsetid("", OPSET)],
            producer_name="stlstm-export",
            doc_string=doc,
        )
        model.ir_version = IR_VERSION
        return model


def op_types(model: onnx.ModelProto) -> set[str]:
    """Every op type in the model's main graph (the exporter never writes subgraphs)."""
    return {n.op_type for n in model.graph.node}

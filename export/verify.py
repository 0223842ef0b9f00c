"""Verify an exported model file: readable ONNX, a contract present and matching its graph.

``verify_model(path)`` is the exporter's own acceptance check (the runtime has its loader,
``stlstm.runtime.model_file``, which refuses the same files). It raises ``ModelFileError`` (the
runtime's, from ``stlstm.runtime.session``) for a file that is not a complete ONNX model and
``ContractError`` (from ``stlstm.runtime.core.contract``) for a missing contract or one that
contradicts the graph: input/output names, dtypes, shapes, layout, opset, graph kind, and for an
unrolled model with a split, its two halves.
"""

from __future__ import annotations

from pathlib import Path

import onnx
from google.protobuf.message import DecodeError
from onnx import TensorProto

from ..runtime.core.contract import (
    GRAPH_STREAM_HEAD,
    GRAPH_STREAM_TAIL,
    GRAPH_UNROLLED,
    INPUT_LAYOUT_CLIP,
    INPUT_LAYOUT_FRAME,
    ContractError,
    ModelContract,
    check_same_model,
)
from ..runtime.session import ModelFileError
from ..runtime.stream_spec import StreamHalf, TensorSpec, check_stream_protocol
from .metadata import CLIP_INPUT, FRAME_INPUT, QUANTIZATIONS, read_contract


def _load(path: Path) -> onnx.ModelProto:
    if not path.is_file():
        raise ModelFileError(f"{path}: no such model file")
    try:
        model = onnx.load(str(path))
    except (DecodeError, OSError, ValueError, RuntimeError) as e:
        raise ModelFileError(
            f"{path}: not a readable ONNX model (truncated or corrupt: {type(e).__name__})"
        ) from None
    if not model.HasField("graph") or not model.graph.node:
        raise ModelFileError(f"{path}: not an ONNX model (no graph; truncated or corrupt?)")
    try:
        onnx.checker.check_model(model)
    except onnx.checker.ValidationError as e:
        first = str(e).strip().splitlines()[0][:200]
        raise ModelFileError(f"{path}: ONNX checker refuses it: {first}") from None
    return model


def _shape(vi: onnx.ValueInfoProto) -> list[int | str | None]:
    """Each dimension: its size, its symbolic name, or None (unknown), as onnxruntime has it."""
    dims = vi.type.tensor_type.shape.dim
    return [d.dim_value if d.HasField("dim_value") else (d.dim_param or None) for d in dims]


def _dtype(vi: onnx.ValueInfoProto) -> str:
    return TensorProto.DataType.Name(vi.type.tensor_type.elem_type).lower()


def half_of_model(source: str, model: onnx.ModelProto) -> StreamHalf:
    """The adapter for onnx: a graph's inputs and outputs as the runtime's ``StreamHalf``
    (element types named as onnxruntime names them, ``tensor(float)``)."""

    def spec(vi: onnx.ValueInfoProto) -> TensorSpec:
        return TensorSpec(vi.name, f"tensor({_dtype(vi)})", tuple(_shape(vi)))

    g = model.graph
    return StreamHalf(source, tuple(map(spec, g.input)), tuple(map(spec, g.output)))


def _expect(src: str, what: str, vi: onnx.ValueInfoProto, dtype: str, shape: list[int]) -> None:
    if _dtype(vi) != dtype:
        raise ContractError(f"{src}: graph {what} {vi.name!r} is {_dtype(vi)}, expected {dtype}")
    if _shape(vi) != shape:
        raise ContractError(
            f"{src}: graph {what} {vi.name!r} has shape {_shape(vi)}, the contract implies {shape}"
        )


def _check_common(src: str, model: onnx.ModelProto, c: ModelContract) -> None:
    opsets = {o.domain: o.version for o in model.opset_import}
    if opsets.get("", opsets.get("ai.onnx")) != c.opset:
        raise ContractError(f"{src}: contract opset {c.opset} but the graph imports {opsets}")
    if c.quantization not in QUANTIZATIONS:
        raise ContractError(f"{src}: unknown quantization {c.quantization!r}")
    bad = {"Loop", "Scan", "If", "BatchNormalization"} & {n.op_type for n in model.graph.node}
    if bad:
        raise ContractError(f"{src}: graph has {sorted(bad)} nodes (not an stlstm export)")


def _check_unrolled(src: str, model: onnx.ModelProto, c: ModelContract) -> None:
    g = model.graph
    if c.input_layout != INPUT_LAYOUT_CLIP or c.input_name != CLIP_INPUT:
        raise ContractError(
            f"{src}: unrolled graph needs input {CLIP_INPUT!r} ({INPUT_LAYOUT_CLIP}),"
            f" contract says {c.input_name!r} ({c.input_layout})"
        )
    if [i.name for i in g.input] != [c.input_name]:
        raise ContractError(
            f"{src}: graph inputs {[i.name for i in g.input]}, contract says [{c.input_name!r}]"
        )
    _expect(
        src, "input", g.input[0], "uint8", [1, c.clip_len, c.input_height_px, c.input_width_px, 3]
    )
    if [o.name for o in g.output] != [c.output_name]:
        raise ContractError(
            f"{src}: graph outputs {[o.name for o in g.output]}, contract says [{c.output_name!r}]"
        )
    _expect(src, "output", g.output[0], "float", [1, 1])


def _check_stream(src: str, model: onnx.ModelProto, c: ModelContract) -> None:
    """Checks one half of a split against its contract: its frame input and, for the head, its
    steering output (the states: ``check_stream_protocol``, over both halves)."""
    g = model.graph
    if c.input_layout != INPUT_LAYOUT_FRAME or c.input_name != FRAME_INPUT:
        raise ContractError(
            f"{src}: streaming graph needs input {FRAME_INPUT!r} "
            f"({INPUT_LAYOUT_FRAME}), contract says {c.input_name!r} "
            f"({c.input_layout})"
        )
    inputs = {i.name: i for i in g.input}
    if c.input_name not in inputs:
        raise ContractError(
            f"{src}: contract input {c.input_name!r} is not a graph input (found {sorted(inputs)})"
        )
    _expect(
        src, "input", inputs[c.input_name], "uint8", [1, c.input_height_px, c.input_width_px, 3]
    )
    outputs = {o.name: o for o in g.output}
    if c.graph_kind == GRAPH_STREAM_HEAD:
        if c.output_name not in outputs:
            raise ContractError(
                f"{src}: contract output {c.output_name!r} is not a graph output "
                f"(found {sorted(outputs)})"
            )
        _expect(src, "output", outputs[c.output_name], "float", [1, 1])


def _verify_file(path: Path, kind: str | None) -> tuple[onnx.ModelProto, ModelContract]:
    model = _load(path)
    contract = read_contract(model, str(path))
    src = str(path)
    if kind is not None and contract.graph_kind != kind:
        raise ContractError(
            f"{src}: contract graph_kind is {contract.graph_kind!r}, expected {kind!r}"
        )
    _check_common(src, model, contract)
    if contract.graph_kind == GRAPH_UNROLLED:
        _check_unrolled(src, model, contract)
    else:
        _check_stream(src, model, contract)
    return model, contract


def verify_model(path: str | Path, follow_split: bool = True) -> ModelContract:
    """Verify the model at ``path``; returns its contract.

    For an unrolled model naming a streaming split (and ``follow_split``), the two halves are
    verified too: same model fields, and the pair follows the runtime's state protocol
    (``stlstm.runtime.stream_spec.check_stream_protocol``: every state the head and tail read
    is produced by the tail as ``next_<name>`` of its dtype and shape). Raises ModelFileError
    or ContractError.
    """
    path = Path(path)
    _, contract = _verify_file(path, None)
    has_split = bool(contract.stream_head_file or contract.stream_tail_file)
    if contract.graph_kind != GRAPH_UNROLLED or not has_split or not follow_split:
        return contract
    if not (contract.stream_head_file and contract.stream_tail_file):
        raise ContractError(f"{path}: contract names only one half of the streaming split")
    head_path = path.parent / contract.stream_head_file
    tail_path = path.parent / contract.stream_tail_file
    head, head_c = _verify_file(head_path, GRAPH_STREAM_HEAD)
    tail, tail_c = _verify_file(tail_path, GRAPH_STREAM_TAIL)
    for part_path, pc in ((head_path, head_c), (tail_path, tail_c)):
        check_same_model(contract, pc, str(part_path))
    check_stream_protocol(
        half_of_model(str(head_path), head),
        half_of_model(str(tail_path), tail),
        FRAME_INPUT,
        head_c.output_name,
    )
    return contract

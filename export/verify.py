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
from ..runtime.model_file import STATE_DTYPES as RUNTIME_STATE_DTYPES
from ..runtime.model_file import STATE_OUTPUT_PREFIX
from ..runtime.session import ModelFileError
from .metadata import CLIP_INPUT, FRAME_INPUT, QUANTIZATIONS, read_contract

# The runtime's state dtypes ("tensor(float)" ...) as onnx names them ("float" ...).
STATE_DTYPES = tuple(t.removeprefix("tensor(").removesuffix(")") for t in RUNTIME_STATE_DTYPES)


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


def _shape(vi: onnx.ValueInfoProto) -> list[int | str]:
    dims = vi.type.tensor_type.shape.dim
    return [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in dims]


def _dtype(vi: onnx.ValueInfoProto) -> str:
    return TensorProto.DataType.Name(vi.type.tensor_type.elem_type).lower()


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


def _check_stream(
    src: str, model: onnx.ModelProto, c: ModelContract
) -> dict[str, tuple[list[int | str], str]]:
    """Checks one half of a split; returns its state inputs {name: shape}."""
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
        src, "input", inputs.pop(c.input_name), "uint8", [1, c.input_height_px, c.input_width_px, 3]
    )
    states = {}
    for name, vi in inputs.items():
        shape = _shape(vi)
        if _dtype(vi) not in STATE_DTYPES or not all(isinstance(d, int) and d > 0 for d in shape):
            raise ContractError(
                f"{src}: state input {name!r} must be static float32 or uint8, "
                f"found {_dtype(vi)} {shape}"
            )
        states[name] = (shape, _dtype(vi))
    outputs = {o.name: o for o in g.output}
    if c.graph_kind == GRAPH_STREAM_HEAD:
        if c.output_name not in outputs:
            raise ContractError(
                f"{src}: contract output {c.output_name!r} is not a graph output "
                f"(found {sorted(outputs)})"
            )
        _expect(src, "output", outputs[c.output_name], "float", [1, 1])
    else:
        for name, vi in outputs.items():
            if not name.startswith(STATE_OUTPUT_PREFIX):
                raise ContractError(f"{src}: tail output {name!r} is not next_<state>")
            if _dtype(vi) not in STATE_DTYPES:
                raise ContractError(
                    f"{src}: tail output {name!r} is {_dtype(vi)}, expected float or uint8"
                )
    return states


def _verify_file(path: Path, kind: str | None) -> tuple[onnx.ModelProto, ModelContract, dict]:
    model = _load(path)
    contract = read_contract(model, str(path))
    src = str(path)
    if kind is not None and contract.graph_kind != kind:
        raise ContractError(
            f"{src}: contract graph_kind is {contract.graph_kind!r}, expected {kind!r}"
        )
    _check_common(src, model, contract)
    states: dict = {}
    if contract.graph_kind == GRAPH_UNROLLED:
        _check_unrolled(src, model, contract)
    else:
        states = _check_stream(src, model, contract)
    return model, contract, states


def verify_model(path: str | Path, follow_split: bool = True) -> ModelContract:
    """Verify the model at ``path``; returns its contract.

    For an unrolled model naming a streaming split (and ``follow_split``), the two halves are
    verified too: same model fields, and every state the head and tail read is produced by the
    tail as ``next_<name>`` with the same shape. Raises ModelFileError or ContractError.
    """
    path = Path(path)
    _, contract, _ = _verify_file(path, None)
    has_split = bool(contract.stream_head_file or contract.stream_tail_file)
    if contract.graph_kind != GRAPH_UNROLLED or not has_split or not follow_split:
        return contract
    if not (contract.stream_head_file and contract.stream_tail_file):
        raise ContractError(f"{path}: contract names only one half of the streaming split")
    _, head_c, head_states = _verify_file(
        path.parent / contract.stream_head_file, GRAPH_STREAM_HEAD
    )
    tail, tail_c, tail_states = _verify_file(
        path.parent / contract.stream_tail_file, GRAPH_STREAM_TAIL
    )
    for part, pc in ((contract.stream_head_file, head_c), (contract.stream_tail_file, tail_c)):
        check_same_model(contract, pc, str(path.parent / part))
    states = {**head_states, **tail_states}
    produced = {
        o.name[len(STATE_OUTPUT_PREFIX) :]: (_shape(o), _dtype(o)) for o in tail.graph.output
    }
    if set(produced) != set(states):
        raise ContractError(
            f"{path.parent / contract.stream_tail_file}: tail produces next_ for "
            f"{sorted(produced)}, but the halves read {sorted(states)}"
        )
    for name, spec in states.items():
        if produced[name] != spec:
            raise ContractError(
                f"{path.parent / contract.stream_tail_file}: next_{name} is "
                f"{produced[name][1]} {produced[name][0]}, state input {name!r} "
                f"is {spec[1]} {spec[0]}"
            )
    return contract

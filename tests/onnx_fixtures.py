"""Tiny ONNX models with a full stlstm contract, built with onnx.helper, for the runtime tests.

The "mean" model is simple but input-dependent and order-sensitive: with ``m_t`` the mean pixel
of clip frame t (oldest first) in [0, 1], ``steering_deg = (1 m_0 + 2 m_1 + 3 m_2) / 6 * SCALE_DEG
+ OFFSET_DEG``. ``nan_above``: the output is NaN whenever the newest frame's mean exceeds it.
The streaming split obeys the runtime's state protocol and reproduces the unrolled graph:
head(frame, b_y1, b_y2) -> steering_deg; tail(frame, a_y) -> next_a_y = m(frame),
next_b_y1 = a_y, next_b_y2 = m(frame).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper

from stlstm.runtime.core.angle import SIGN_LEFT, STEERING_WHEEL
from stlstm.runtime.core.contract import (
    GRAPH_STREAM_HEAD,
    GRAPH_STREAM_TAIL,
    GRAPH_UNROLLED,
    ModelContract,
    package_version,
)

OPSET = 17
SCALE_DEG = 60.0
OFFSET_DEG = -30.0
HEIGHT_PX, WIDTH_PX, CLIP_LEN, RATE_HZ = 16, 32, 3, 20.0
WEIGHTS = np.array([1.0, 2.0, 3.0], np.float32) / 6.0


def tiny_contract(**changes) -> ModelContract:
    base = ModelContract(
        model="stlstm",
        preset="tiny",
        input_name="clip_u8",
        input_layout="NTHWC",
        input_height_px=HEIGHT_PX,
        input_width_px=WIDTH_PX,
        color_order="RGB",
        clip_len=CLIP_LEN,
        frame_rate_hz=RATE_HZ,
        output_name="steering_deg",
        steering_units="deg",
        steering_quantity=STEERING_WHEEL,
        steering_sign=SIGN_LEFT,
        steering_min_deg=-90.0,
        steering_max_deg=90.0,
        graph_kind=GRAPH_UNROLLED,
        package_version=package_version(),
        opset=OPSET,
        train_data="fixture",
    )
    return dataclasses.replace(base, **changes)


def expected_deg(model_frames: np.ndarray) -> float:
    """The mean model's output on a (clip_len, H, W, 3) uint8 clip (numpy reference)."""
    means = model_frames.reshape(model_frames.shape[0], -1).astype(np.float64).mean(1) / 255.0
    return float(means @ WEIGHTS * SCALE_DEG + OFFSET_DEG)


def _const(name: str, value) -> onnx.NodeProto:
    arr = np.asarray(value, np.float32)
    return helper.make_node(
        "Constant",
        [],
        [name],
        value=helper.make_tensor(
            name + "_t", TensorProto.FLOAT, arr.shape, arr.reshape(-1).tolist()
        ),
    )


def _mean_nodes(src: str, axes: list[int], out: str) -> list[onnx.NodeProto]:
    """out = ReduceMean(float(src) / 255) over ``axes`` (keepdims 0)."""
    return [
        helper.make_node("Cast", [src], [src + "_f"], to=TensorProto.FLOAT),
        _const(src + "_inv255", 1.0 / 255.0),
        helper.make_node("Mul", [src + "_f", src + "_inv255"], [src + "_n"]),
        helper.make_node("ReduceMean", [src + "_n"], [out], axes=axes, keepdims=0),
    ]


def _affine_nodes(weighted: str, out: str, newest_mean: str, nan_above: float | None):
    nodes = [
        _const("scale", SCALE_DEG),
        _const("offset", OFFSET_DEG),
        helper.make_node("Mul", [weighted, "scale"], ["scaled"]),
    ]
    if nan_above is None:
        nodes.append(helper.make_node("Add", ["scaled", "offset"], [out]))
        return nodes
    return [
        *nodes,
        helper.make_node("Add", ["scaled", "offset"], ["finite"]),
        _const("thr", nan_above),
        _const("nan", float("nan")),
        _const("zero", 0.0),
        helper.make_node("Greater", [newest_mean, "thr"], ["bad"]),
        helper.make_node("Where", ["bad", "nan", "zero"], ["poison"]),
        helper.make_node("Add", ["finite", "poison"], [out]),
    ]


def _model(nodes, inputs, outputs, contract: ModelContract | None, name: str) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, name, inputs, outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = 8
    if contract is not None:
        set_contract(model, contract)
    onnx.checker.check_model(model)
    return model


def set_contract(model: onnx.ModelProto, contract: ModelContract) -> onnx.ModelProto:
    """Write ``contract`` into ``model``'s metadata with the graph hash the runtime checks
    (``export/metadata.write_contract``'s way: call it after the last change to the graph)."""
    digest = hashlib.sha256(model.graph.SerializeToString()).hexdigest()
    del model.metadata_props[:]
    helper.set_model_props(model, dataclasses.replace(contract, graph_sha256=digest).to_metadata())
    return model


def unrolled_model(
    contract: ModelContract | None,
    nan_above: float | None = None,
    input_name: str = "clip_u8",
    output_name: str = "steering_deg",
    shape: tuple | None = None,
) -> onnx.ModelProto:
    c = contract or tiny_contract()
    shape = shape or ("N", c.clip_len, c.input_height_px, c.input_width_px, 3)
    weights = np.asarray(WEIGHTS if c.clip_len == CLIP_LEN else np.ones(c.clip_len) / c.clip_len)
    nodes = _mean_nodes(input_name, [2, 3, 4], "means")  # (N, T)
    nodes += [
        _const("w", weights.reshape(-1, 1)),
        helper.make_node("MatMul", ["means", "w"], ["weighted"]),  # (N, 1)
        helper.make_node(
            "Constant",
            [],
            ["last_idx"],
            value=helper.make_tensor("last_idx_t", TensorProto.INT64, [1], [c.clip_len - 1]),
        ),
        helper.make_node("Gather", ["means", "last_idx"], ["newest"], axis=1),  # (N, 1)
    ]
    nodes += _affine_nodes("weighted", output_name, "newest", nan_above)
    return _model(
        nodes,
        [helper.make_tensor_value_info(input_name, TensorProto.UINT8, list(shape))],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, ["N", 1])],
        contract,
        "mean_unrolled",
    )


def stream_models(contract: ModelContract) -> tuple[onnx.ModelProto, onnx.ModelProto]:
    h, w = contract.input_height_px, contract.input_width_px
    frame = helper.make_tensor_value_info("frame_u8", TensorProto.UINT8, [1, h, w, 3])
    state = [
        helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 1]) for n in ("b_y1", "b_y2", "a_y")
    ]
    head_nodes = [
        *_mean_nodes("frame_u8", [1, 2, 3], "m_flat"),
        _const("shape11", np.array([1, 1])),
        helper.make_node("Cast", ["shape11"], ["shape11_i"], to=TensorProto.INT64),
        helper.make_node("Reshape", ["m_flat", "shape11_i"], ["m"]),
        _const("w0", WEIGHTS[0]),
        _const("w1", WEIGHTS[1]),
        _const("w2", WEIGHTS[2]),
        helper.make_node("Mul", ["b_y1", "w0"], ["t0"]),
        helper.make_node("Mul", ["b_y2", "w1"], ["t1"]),
        helper.make_node("Mul", ["m", "w2"], ["t2"]),
        helper.make_node("Sum", ["t0", "t1", "t2"], ["weighted"]),
        *_affine_nodes("weighted", "steering_deg", "m", None),
    ]
    meta: dict[str, Any] = {
        "input_name": "frame_u8",
        "input_layout": "NHWC",
        "stream_head_file": "",
        "stream_tail_file": "",
    }
    head = _model(
        head_nodes,
        [frame, state[0], state[1]],
        [helper.make_tensor_value_info("steering_deg", TensorProto.FLOAT, [1, 1])],
        dataclasses.replace(contract, graph_kind=GRAPH_STREAM_HEAD, **meta),
        "head",
    )
    tail_nodes = [
        *_mean_nodes("frame_u8", [1, 2, 3], "m_flat"),
        _const("shape11", np.array([1, 1])),
        helper.make_node("Cast", ["shape11"], ["shape11_i"], to=TensorProto.INT64),
        helper.make_node("Reshape", ["m_flat", "shape11_i"], ["next_a_y"]),
        helper.make_node("Identity", ["a_y"], ["next_b_y1"]),
        helper.make_node("Identity", ["next_a_y"], ["next_b_y2"]),
    ]
    outs = [
        helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 1])
        for n in ("next_a_y", "next_b_y1", "next_b_y2")
    ]
    tail = _model(
        tail_nodes,
        [frame, state[2]],
        outs,
        dataclasses.replace(contract, graph_kind=GRAPH_STREAM_TAIL, **meta),
        "tail",
    )
    return head, tail


def write_mean_model(
    folder: Path,
    name: str = "mean.onnx",
    stream: bool = False,
    nan_above: float | None = None,
    **contract_changes,
) -> Path:
    """Write the mean model (and its streaming split with ``stream``) into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    stem = name[: -len(".onnx")]
    if stream:
        contract_changes.update(
            stream_head_file=f"{stem}.stream_head.onnx", stream_tail_file=f"{stem}.stream_tail.onnx"
        )
    contract = tiny_contract(**contract_changes)
    onnx.save(unrolled_model(contract, nan_above), folder / name)
    if stream:
        head, tail = stream_models(contract)
        onnx.save(head, folder / contract.stream_head_file)
        onnx.save(tail, folder / contract.stream_tail_file)
    return folder / name

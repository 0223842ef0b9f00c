"""The model contract of an exported graph: built from the checkpoint's header, carried in the
ONNX file's ``metadata_props`` (keys ``stlstm.*``, see ``stlstm.runtime.core.contract``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from typing import Any

import onnx

from ..models.checkpoint import CheckpointMeta, convention_of
from ..runtime.core.contract import (
    COLOR_ORDER,
    GRAPH_STREAM_HEAD,
    GRAPH_STREAM_TAIL,
    GRAPH_UNROLLED,
    INPUT_LAYOUT_CLIP,
    INPUT_LAYOUT_FRAME,
    KEY_PREFIX,
    ModelContract,
    package_version,
)

CLIP_INPUT = "clip_u8"  # unrolled graphs: (1, clip_len, H, W, 3) uint8 RGB, NTHWC
FRAME_INPUT = "frame_u8"  # streaming graphs: (1, H, W, 3) uint8 RGB, NHWC
STEERING_OUTPUT = "steering_deg"  # (1, 1) float32, degrees

QUANT_FP32 = "fp32"
QUANT_INT8 = "int8-qdq"  # static QDQ (onnxruntime.quantization): Hotz, PilotNet
QUANT_INT8_QLINEAR = "int8-qlinear"  # the ST-LSTM's integer graphs (stlstm.export.int8_split)
QUANTIZATIONS = (QUANT_FP32, QUANT_INT8, QUANT_INT8_QLINEAR)

# Names the training side may use for its validation metrics, first match wins.
_RMSE_KEYS = ("val_rmse_deg", "val_rmse", "rmse_deg", "rmse")
_MAE_KEYS = ("val_mae_deg", "val_mae", "mae_deg", "mae")


def _metric(metrics: dict[str, float], keys: tuple[str, ...]) -> float:
    for k in keys:
        v = metrics.get(k)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return float(v)
    return math.nan


def contract_from_meta(
    meta: CheckpointMeta,
    checkpoint_sha256: str,
    opset: int,
    graph_kind: str = GRAPH_UNROLLED,
    quantization: str = QUANT_FP32,
    stream_head_file: str = "",
    stream_tail_file: str = "",
    extra: dict[str, str] | None = None,
) -> ModelContract:
    """The contract of one exported graph of the checkpoint described by ``meta``.

    Unrolled graphs take ``clip_u8`` (NTHWC); the streaming halves take ``frame_u8`` (NHWC).
    The steering quantity, unit and sign come from the checkpoint (CheckpointError when it states
    none).
    ``output_name`` is the model's steering output in all three (the tail itself outputs only
    ``next_*`` states; the runtime checks the halves share the unrolled model's fields).
    """
    streaming = graph_kind in (GRAPH_STREAM_HEAD, GRAPH_STREAM_TAIL)
    convention = convention_of(meta, "checkpoint")
    extras = {
        "checkpoint_epoch": str(meta.epoch),
        "checkpoint_seed": str(meta.seed),
        "train_package_version": meta.package_version,
    }
    for k, v in sorted(meta.metrics.items()):
        extras[f"metric.{k}"] = str(v)
    extras.update(extra or {})
    contract = ModelContract(
        model=meta.model,
        preset=meta.preset,
        input_name=FRAME_INPUT if streaming else CLIP_INPUT,
        input_layout=INPUT_LAYOUT_FRAME if streaming else INPUT_LAYOUT_CLIP,
        input_height_px=meta.height_px,
        input_width_px=meta.width_px,
        color_order=COLOR_ORDER,
        clip_len=meta.clip_len,
        frame_rate_hz=float(meta.frame_rate_hz),
        output_name=STEERING_OUTPUT,
        steering_units=convention.unit,
        steering_quantity=convention.quantity,
        steering_sign=convention.sign,
        steering_min_deg=float(meta.steering_min_deg),
        steering_max_deg=float(meta.steering_max_deg),
        graph_kind=graph_kind,
        crop_top_frac=float(meta.crop_top_frac),
        crop_bottom_frac=float(meta.crop_bottom_frac),
        resize_interp=meta.resize_interp,
        train_data=meta.data_spec,
        val_rmse_deg=_metric(meta.metrics, _RMSE_KEYS),
        val_mae_deg=_metric(meta.metrics, _MAE_KEYS),
        checkpoint_sha256=checkpoint_sha256,
        package_version=package_version(),
        opset=opset,
        quantization=quantization,
        stream_head_file=stream_head_file,
        stream_tail_file=stream_tail_file,
        extra=extras,
    )
    contract.validate("exported model")
    return contract


def write_contract(model: onnx.ModelProto, contract: ModelContract) -> None:
    """Replace the model's ``stlstm.*`` metadata_props with ``contract`` (other keys are kept),
    its ``graph_sha256`` set to the sha256 of the model's graph as it is now (call it once the
    graph is final: the runtime refuses a graph that does not hash to it)."""
    contract = dataclasses.replace(contract, graph_sha256=graph_sha256(model))
    keep = [(p.key, p.value) for p in model.metadata_props if not p.key.startswith(KEY_PREFIX)]
    del model.metadata_props[:]
    for k, v in keep:
        model.metadata_props.add(key=k, value=v)
    for k, v in contract.to_metadata().items():
        model.metadata_props.add(key=k, value=v)


def graph_sha256(model: onnx.ModelProto) -> str:
    """sha256 of the serialized graph: the bytes of ``ModelProto`` field 7 in the saved file."""
    return hashlib.sha256(model.graph.SerializeToString()).hexdigest()


def read_contract(model: onnx.ModelProto, source: str = "model") -> ModelContract:
    """The model's contract; raises ContractError when missing or malformed."""
    props = {p.key: p.value for p in model.metadata_props}
    return ModelContract.from_metadata(props, source=source)


def with_changes(contract: ModelContract, **changes: Any) -> ModelContract:
    """A copy of ``contract`` with fields replaced (``extra`` entries are merged, not replaced)."""
    extra = dict(contract.extra)
    extra.update(changes.pop("extra", {}) or {})
    out = dataclasses.replace(contract, extra=extra, **changes)
    out.validate("exported model")
    return out

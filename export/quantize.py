"""INT8: static QDQ quantization of an unrolled graph, judged on validation accuracy and speed.

``onnxruntime.quantization.quantize_static`` with QuantFormat.QDQ, calibrated (MinMax) on clips
of the training split of the user's data, per-channel int8 weights, uint8 activations. Only the
ops that really run faster in int8 are quantized (``DEFAULT_OP_TYPES``: the convolutions and the
dense layers; onnxruntime's CPU provider fuses DQ -> Conv -> Q into QLinearConv and the Gemms into
QGemm / MatMulInteger, which use AVX-512 VNNI / AMX); the ConvLSTM's elementwise gate arithmetic
stays float. ``executed_ops`` lists what onnxruntime actually runs after its graph optimisation.
The INT8 model is kept only when its validation RMSE is within a user tolerance of the fp32 one.

The ST-LSTM's INT8 is not QDQ: ``stlstm.export.int8_split`` writes its integer graphs (unrolled
and streaming split) directly; ``compare_int8`` and ``executed_ops`` judge both kinds.
"""

from __future__ import annotations

import collections
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)
from onnxruntime.quantization.shape_inference import quant_pre_process

from ..runtime.core.errors import StlstmError
from .metadata import CLIP_INPUT
from .ortutil import make_session, measure_latency
from .parity import LabelledClips, ort_predict

DEFAULT_OP_TYPES = ("Conv", "Gemm", "MatMul")
INT8_KERNELS = {
    "QLinearConv",
    "QGemm",
    "QLinearMatMul",
    "MatMulInteger",
    "MatMulIntegerToFloat",
    "ConvInteger",
    "DynamicQuantizeMatMul",
    "QLinearAdd",
    "QLinearMul",
    "QLinearSigmoid",
    "QLinearLeakyRelu",
    "QLinearConcat",
    "QLinearAveragePool",
    "MatMulNBits",
}


class QuantizeError(StlstmError, ValueError):
    """INT8 quantization failed or lost too much accuracy."""


class ClipCalibrationReader(CalibrationDataReader):
    """Feeds calibration clips (N, T, h, w, 3) uint8 one at a time as ``clip_u8``."""

    def __init__(self, clips: np.ndarray):
        self._clips = clips
        self._next = 0

    def get_next(self) -> dict[str, np.ndarray] | None:
        if self._next >= len(self._clips):
            return None
        clip = self._clips[self._next : self._next + 1]
        self._next += 1
        return {CLIP_INPUT: clip}

    def rewind(self) -> None:
        self._next = 0


def quantize_int8(
    model: onnx.ModelProto,
    calibration_clips: np.ndarray,
    op_types: tuple[str, ...] = DEFAULT_OP_TYPES,
    per_channel: bool = True,
    weight_bits: int = 7,
) -> onnx.ModelProto:
    """The QDQ INT8 version of ``model`` (its metadata_props are NOT carried: re-add them).
    ``weight_bits`` 7: onnxruntime's reduce_range (weights within +-64, so no u8 x s8 pair
    saturates int16 on x86 without VNNI); 8: the full int8 range."""
    if weight_bits not in (7, 8):
        raise QuantizeError(f"weight_bits must be 7 or 8, found {weight_bits}")
    if len(calibration_clips) == 0:
        raise QuantizeError("INT8 calibration needs at least one clip")
    with tempfile.TemporaryDirectory(prefix="stlstm-int8-") as tmp:
        src, pre, out = Path(tmp) / "fp32.onnx", Path(tmp) / "pre.onnx", Path(tmp) / "int8.onnx"
        onnx.save(model, str(src))  # by path: quantize_static rewrites a ModelProto it is given
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        quantize_static(
            str(pre),
            str(out),
            ClipCalibrationReader(calibration_clips),
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=list(op_types),
            per_channel=per_channel,
            reduce_range=weight_bits == 7,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
        )
        q = onnx.load(str(out))
    del q.metadata_props[:]
    onnx.checker.check_model(q)
    return q


def executed_ops(model: onnx.ModelProto, threads: int = 2) -> dict[str, int]:
    """Op types (and counts) of the graph onnxruntime actually runs after optimisation."""
    return dict(
        collections.Counter(
            n.op_type for n in optimized_graph(model, threads).graph.node
        ).most_common()
    )


def optimized_graph(model: onnx.ModelProto, threads: int = 2) -> onnx.ModelProto:
    """The graph onnxruntime runs for ``model`` (all optimisations; ``optimized_model_path``)."""
    with tempfile.TemporaryDirectory(prefix="stlstm-opt-") as tmp:
        path = Path(tmp) / "opt.onnx"
        make_session(model, threads, optimized_model_path=str(path))
        return onnx.load(str(path))


@dataclass(frozen=True)
class Int8Report:
    """fp32 vs INT8 on the validation clips, and their latency on this machine."""

    val_clips: int
    calib_clips: int
    fp32_rmse_deg: float
    int8_rmse_deg: float
    max_abs_diff_deg: float  # |fp32 - int8| prediction, worst clip
    fp32_latency_ms: float  # median
    int8_latency_ms: float
    int8_ops: dict[str, int]

    @property
    def rmse_increase_deg(self) -> float:
        return self.int8_rmse_deg - self.fp32_rmse_deg

    @property
    def rmse_increase_pct(self) -> float:
        """The RMSE increase in percent of the fp32 RMSE (inf when that is 0 and it grew)."""
        if self.fp32_rmse_deg > 0:
            return 100.0 * self.rmse_increase_deg / self.fp32_rmse_deg
        return 0.0 if self.rmse_increase_deg <= 0 else float("inf")

    @property
    def speedup(self) -> float:
        return self.fp32_latency_ms / self.int8_latency_ms if self.int8_latency_ms > 0 else 0.0


def _rmse(pred: np.ndarray, target: np.ndarray) -> float:
    err = pred - target.astype(np.float64)
    return float(np.sqrt(np.mean(err * err))) if np.all(np.isfinite(err)) else float("inf")


def compare_int8(
    fp32: onnx.ModelProto,
    int8: onnx.ModelProto,
    val: LabelledClips,
    calib_clips: int,
    threads: int = 2,
    latency_runs: int = 100,
) -> Int8Report:
    """Validation RMSE of both models on ``val`` and their median latency on one clip."""
    s32, s8 = make_session(fp32, threads), make_session(int8, threads)
    p32, p8 = ort_predict(s32, val.clips), ort_predict(s8, val.clips)
    feeds = {CLIP_INPUT: val.clips[:1]}
    lat32 = measure_latency(s32, feeds, runs=latency_runs).median_ms
    lat8 = measure_latency(s8, feeds, runs=latency_runs).median_ms
    int8_ops = {k: v for k, v in executed_ops(int8, threads).items() if k in INT8_KERNELS}
    return Int8Report(
        val_clips=len(val.clips),
        calib_clips=calib_clips,
        fp32_rmse_deg=_rmse(p32, val.targets_deg),
        int8_rmse_deg=_rmse(p8, val.targets_deg),
        max_abs_diff_deg=float(np.max(np.abs(p32 - p8))) if len(p32) else 0.0,
        fp32_latency_ms=lat32,
        int8_latency_ms=lat8,
        int8_ops=int8_ops,
    )

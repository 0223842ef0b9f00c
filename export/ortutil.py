"""onnxruntime helpers of the export side: one place that builds sessions, and a latency probe.

The exporter's checks (parity, the streaming split, INT8) run the graphs exactly as the edge
does: CPU provider, all graph optimisations, sequential execution, ``threads`` intra-op threads.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import onnx
import onnxruntime as ort


def make_session(model: onnx.ModelProto | bytes | str, threads: int = 2) -> ort.InferenceSession:
    """A CPU session for a ModelProto, its serialized bytes or a file path."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    src = model.SerializeToString() if isinstance(model, onnx.ModelProto) else model
    return ort.InferenceSession(src, sess_options=opts, providers=["CPUExecutionProvider"])


@dataclass(frozen=True)
class Latency:
    """Wall-clock latency of one ``session.run`` over ``runs`` runs, in milliseconds."""

    runs: int
    median_ms: float
    p99_ms: float
    min_ms: float

    def __str__(self) -> str:
        return f"median {self.median_ms:.2f} ms, p99 {self.p99_ms:.2f} ms ({self.runs} runs)"


def measure_latency(
    session: ort.InferenceSession, feeds: dict[str, np.ndarray], runs: int = 200, warmup: int = 10
) -> Latency:
    """Time ``runs`` calls of ``session.run(None, feeds)`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        session.run(None, feeds)
    times = np.empty(runs)
    for k in range(runs):
        t0 = time.perf_counter()
        session.run(None, feeds)
        times[k] = time.perf_counter() - t0
    ms = times * 1e3
    return Latency(runs, float(np.median(ms)), float(np.percentile(ms, 99)), float(ms.min()))


def zero_feeds(session: ort.InferenceSession) -> dict[str, np.ndarray]:
    """Zeros for every input (uint8 for tensor(uint8), else float32); static shapes only."""
    out = {}
    for arg in session.get_inputs():
        dtype = np.uint8 if arg.type == "tensor(uint8)" else np.float32
        out[arg.name] = np.zeros([int(d) for d in arg.shape], dtype)
    return out

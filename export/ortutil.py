"""onnxruntime on the export side: the exporter's session configuration, and a latency probe.

Sessions come from the runtime's one factory (``stlstm.runtime.session.build_session``). The
exporter's checks (parity, the streaming split, INT8) run the graphs on the CPU provider with
the edge's session options (all graph optimisations, sequential execution, ``threads`` intra-op
threads), except that the thread pools spin after each run, onnxruntime's default (the edge
turns spinning off). Zero feeds for a session: ``stlstm.runtime.session.zero_feeds``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort

from ..runtime.core.config import SessionConfig
from ..runtime.session import build_session


def export_session_config(threads: int = 2, **changes: Any) -> SessionConfig:
    """The exporter's ``SessionConfig``: the edge's, with spinning thread pools (``changes``:
    further fields, e.g. ``optimized_model_path``)."""
    return SessionConfig(intra_op_threads=threads, allow_spinning=True, **changes)


def make_session(
    model: onnx.ModelProto | bytes | str, threads: int = 2, **changes: Any
) -> ort.InferenceSession:
    """A CPU session for a ModelProto, its serialized bytes or a file path."""
    src = model.SerializeToString() if isinstance(model, onnx.ModelProto) else model
    return build_session(src, export_session_config(threads, **changes))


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

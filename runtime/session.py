"""Build the onnxruntime inference session in one place (threads, optimisation, warm-up).

Every ORT session of the project comes from :func:`build_session`, like openpilot's
``runners/ort_helpers.py``: the edge loop's graphs, replay, the HIL checks, the bench and its
profiler and roofline (``SessionConfig.profile_prefix``, ``graph_optimization``), and the
exporter's checks (``stlstm.export.ortutil``: in-memory models as bytes, and
``optimized_model_path`` to see the graph onnxruntime really runs).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
from onnxruntime.capi import onnxruntime_pybind11_state as _ort_state

from .core.config import SessionConfig
from .core.errors import StlstmError

_OPT_LEVELS = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}

_ORT_DTYPES = {
    "tensor(uint8)": np.uint8,
    "tensor(int8)": np.int8,
    "tensor(float)": np.float32,
    "tensor(float16)": np.float16,
    "tensor(double)": np.float64,
    "tensor(int64)": np.int64,
    "tensor(int32)": np.int32,
    "tensor(bool)": np.bool_,
}


# What onnxruntime raises (its pybind types share no public base but Exception).
ORT_ERRORS: tuple[type[BaseException], ...] = (
    *tuple(
        getattr(_ort_state, name)
        for name in (
            "Fail",
            "InvalidArgument",
            "InvalidGraph",
            "InvalidProtobuf",
            "NoSuchFile",
            "NotImplemented",
            "RuntimeException",
            "EngineError",
        )
        if hasattr(_ort_state, name)
    ),
    RuntimeError,
    ValueError,
)


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (ORT's run over many lines)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class ModelFileError(StlstmError, ValueError):
    """A model file that cannot be read or loaded (missing, truncated, not ONNX)."""


def session_options(config: SessionConfig) -> ort.SessionOptions:
    """The ``SessionOptions`` for ``config`` (threads, optimisation level, sequential, spinning,
    memory arena, and the profile / optimised-graph files when asked for)."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = config.intra_op_threads
    opts.inter_op_num_threads = config.inter_op_threads
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = _OPT_LEVELS[config.graph_optimization]
    opts.log_severity_level = 3  # errors only: warnings are not for the edge console
    opts.add_session_config_entry(
        "session.intra_op.allow_spinning", "1" if config.allow_spinning else "0"
    )
    opts.enable_cpu_mem_arena = config.mem_arena
    if config.profile_prefix is not None:
        opts.enable_profiling = True
        opts.profile_file_prefix = config.profile_prefix
    if config.optimized_model_path is not None:
        opts.optimized_model_filepath = config.optimized_model_path
    return opts


def build_session(
    model: str | Path | bytes, config: SessionConfig, source: str = "in-memory model"
) -> ort.InferenceSession:
    """An ORT session for the model file at ``model``, or for a serialized ``onnx.ModelProto``
    (bytes; ``source`` names it in errors). Raises ModelFileError naming the file.

    No warm-up here: call :func:`warm_up` once the graph has been checked.
    """
    if not isinstance(model, bytes):
        path = Path(model)
        if not path.is_file():
            raise ModelFileError(f"{path}: model file not found")
        model, source = str(path), str(path)
    try:
        return ort.InferenceSession(
            model, sess_options=session_options(config), providers=list(config.providers)
        )
    except ORT_ERRORS as exc:
        raise ModelFileError(f"{source}: onnxruntime cannot load it: {first_line(exc)}") from None


def zero_feeds(session: ort.InferenceSession) -> dict[str, np.ndarray]:
    """Zero arrays for every input of ``session`` (symbolic dimensions taken as 1)."""
    feeds: dict[str, np.ndarray] = {}
    for arg in session.get_inputs():
        shape = [d if isinstance(d, int) and d > 0 else 1 for d in arg.shape]
        feeds[arg.name] = np.zeros(shape, dtype=_ORT_DTYPES.get(arg.type, np.float32))
    return feeds


def random_feeds(session: ort.InferenceSession, seed: int) -> dict[str, np.ndarray]:
    """Seeded random arrays for every input of ``session``: uint8 codes over their whole range,
    other types standard normal (symbolic dimensions taken as 1)."""
    rng = np.random.default_rng(seed)
    feeds = zero_feeds(session)
    for name, value in feeds.items():
        if value.dtype == np.uint8:
            feeds[name] = rng.integers(0, 256, value.shape, dtype=np.uint8)
        else:
            feeds[name] = rng.standard_normal(value.shape).astype(value.dtype)
    return feeds


def warm_up(session: ort.InferenceSession, runs: int) -> None:
    """Run ``session`` ``runs`` times on zeros, so the first real frame pays no set-up cost."""
    feeds = zero_feeds(session)
    for _ in range(runs):
        session.run(None, feeds)

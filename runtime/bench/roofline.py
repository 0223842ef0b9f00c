"""The roofline: what this machine can do (GEMM rate, memory bandwidth, measured with numpy) and
what a model asks of it (FLOPs and weight bytes per call, counted from the ONNX graph).

A model call cannot take less than ``max(float_flops / fp32_gemm_rate + int_ops / int8_gemm_rate,
weight_bytes / bandwidth)``: the float arithmetic at the fp32 GEMM rate (numpy's BLAS), the
integer kernels' (QLinearConv, QGemm, QLinearAdd, ...) at the INT8 GEMM rate this CPU's integer
units give onnxruntime (``MatMulInteger`` u8 x s8, VNNI / AMX), the weights at the GEMV read
bandwidth. The bench divides that bound by the measured latency to say how close each way of
running the model gets.

Counting convention: a multiply-add is 2 FLOPs (Conv, Gemm, MatMul and their integer and fused
forms); every other arithmetic node costs 1 FLOP per output element; reshapes, casts,
(de)quantisation and copies cost 0. FLOPs of a node are computed from its tensor shapes alone
(no attributes), so the same function prices the nodes of onnxruntime's profile events; the
graph's shapes come from one profiled run with optimisations off. Weight bytes are the graph's
initializers, read with ``onnx`` when installed (imported lazily: the export side's package).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import StlstmError
from .flops import CONV_WEIGHT_INPUT, INTEGER_OPS, Shape, node_flops

_ONNX_DTYPE_BYTES = {
    1: 4,
    2: 1,
    3: 1,
    4: 2,
    5: 2,
    6: 4,
    7: 8,
    9: 1,
    10: 2,
    11: 8,
    12: 4,
    13: 8,
    16: 2,
}


class ModelCostError(StlstmError, RuntimeError):
    """The graph's cost cannot be counted (``onnx`` missing, unreadable file, unknown shapes)."""


@dataclass(frozen=True)
class GraphCost:
    """What one call of a graph costs: FLOPs (by category and op type) and weight bytes."""

    file: str
    flops: int
    mac_flops: int
    elementwise_flops: int
    integer_flops: int  # of ``flops``, those of integer kernels (INTEGER_OPS)
    weight_bytes: int
    weight_count: int  # number of weight elements (parameters after export)
    nodes: int
    flops_by_op: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def graph_cost(path: str | Path) -> GraphCost:
    """Count FLOPs and weight bytes of one call of the ONNX graph at ``path`` (batch 1).

    The shapes come from one profiled onnxruntime run of the graph with graph optimisations off
    (so every node of the file runs, with its real shapes; inputs are zeros, symbolic dimensions
    fixed to 1). Weight bytes are the file's initializers and Constant tensors when ``onnx`` is
    installed, else the profile's initializer bytes per node. Raises ModelCostError when the
    graph cannot be loaded or run.
    """
    import tempfile

    from ..core.config import SessionConfig
    from ..session import ORT_ERRORS, build_session, zero_feeds
    from . import ort_profile

    path = Path(path)
    with tempfile.TemporaryDirectory(prefix="stlstm-cost-") as tmp:
        config = SessionConfig(
            intra_op_threads=1, graph_optimization="disable", profile_prefix=str(Path(tmp) / "cost")
        )
        try:
            sess = build_session(path, config)
            sess.run(None, zero_feeds(sess))
            nodes = ort_profile.read_profile(sess.end_profiling()).nodes
        except (StlstmError, *ORT_ERRORS) as e:  # type: ignore[misc]  # a tuple, at run time
            raise ModelCostError(f"{path}: cannot run the graph to count its cost ({e})") from None
    conv_weights = conv_weight_shapes(path)
    flops = mac = elem = integer = 0
    by_op: dict[str, int] = {}
    for n in nodes:
        f, cat = node_flops(n.op_type, n.input_shapes, n.output_shapes, conv_weights.get(n.name))
        flops += f
        mac += f if cat == "mac" else 0
        elem += f if cat == "elementwise" else 0
        integer += f if n.op_type in INTEGER_OPS else 0
        if f:
            by_op[n.op_type] = by_op.get(n.op_type, 0) + f
    try:
        weight_bytes, weight_count = initializer_size(path)
    except ModelCostError:
        weight_bytes = sum(n.parameter_bytes for n in nodes)
        weight_count = -1  # unknown without onnx
    return GraphCost(
        str(path),
        flops,
        mac,
        elem,
        integer,
        weight_bytes,
        weight_count,
        len(nodes),
        dict(sorted(by_op.items(), key=lambda kv: -kv[1])),
    )


def conv_weight_shapes(path: str | Path) -> dict[str, Shape]:
    """Node name -> the dims of its convolution weight, for the conv-like nodes whose weight is
    an initializer: onnxruntime's profile leaves a prepacked weight out of a node's input shapes
    (QLinearConv always prepacks it). Needs ``onnx``; {} without it (such convolutions then
    count 0 FLOPs)."""
    try:
        import onnx  # lazy: the export side's dependency, not the runtime's
    except ImportError:
        return {}
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception:
        return {}
    dims = {t.name: tuple(int(d) for d in t.dims) for t in model.graph.initializer}
    out: dict[str, Shape] = {}
    for node in model.graph.node:
        i = CONV_WEIGHT_INPUT.get(node.op_type)
        if i is not None and i < len(node.input) and node.input[i] in dims:
            out[node.name] = dims[node.input[i]]
    return out


def initializer_size(path: str | Path) -> tuple[int, int]:
    """(bytes, elements) of the graph's initializers and large Constant tensors (needs ``onnx``)."""
    try:
        import onnx  # lazy: the export side's dependency, not the runtime's
    except ImportError:
        raise ModelCostError("counting weight bytes exactly needs the 'onnx' package") from None
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as e:
        raise ModelCostError(f"{path}: cannot read ONNX ({e})") from None
    n_bytes = n_elems = 0
    tensors = list(model.graph.initializer)
    for node in model.graph.node:
        if node.op_type == "Constant":
            tensors += [a.t for a in node.attribute if a.name == "value"]
    for t in tensors:
        count = int(np.prod(t.dims, dtype=np.int64)) if len(t.dims) else 1
        if count <= 16 and t.data_type == 7:  # int64 shape constants are not weights
            continue
        n_elems += count
        n_bytes += count * _ONNX_DTYPE_BYTES.get(t.data_type, 4)
    return n_bytes, n_elems


@dataclass(frozen=True)
class MachinePeak:
    """This machine's measured rates, on the cores the process is pinned to.

    Each rate is measured twice: with numpy's BLAS on all ``threads`` and on one thread
    (``threadpoolctl``). On a shared machine a multi-threaded BLAS collapses when one of its
    threads is descheduled, so the peak used for the roofline is the better of the all-core
    figure and the one-core figure (times ``threads`` for GEMM; bandwidth is not scaled).
    """

    gemm_gflops: float  # fp32 GEMM peak used for the roofline
    int8_gops: float  # INT8 GEMM peak (onnxruntime MatMulInteger u8 x s8) used for the roofline
    read_gb_s: float  # fp32 GEMV (what a dense layer does) read bandwidth used for the roofline
    copy_gb_s: float  # np.copyto of 256 MiB: bytes read + written per second (all threads)
    gemm_gflops_all: float  # measured on all threads
    gemm_gflops_1thread: float | None  # None: threadpoolctl missing
    read_gb_s_all: float
    read_gb_s_1thread: float | None
    int8_gops_all: float
    int8_gops_1thread: float
    read_bytes: int  # working set of the GEMV measurement
    gemm_n: int
    threads: int

    def to_dict(self) -> dict[str, float | int | None]:
        return asdict(self)


def _best_time_s(run: Callable[[], object], min_time_s: float) -> float:
    """Fastest of repeated calls of ``run`` (seconds): one warm-up call (thread pool start, page
    faults), then at least 3 timed calls and at least ``min_time_s`` of them."""
    run()
    best = float("inf")
    start = time.perf_counter()
    reps = 0
    while reps < 3 or time.perf_counter() - start < min_time_s:
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
        reps += 1
    return best


def measure_gemm_gflops(n: int = 1024, min_time_s: float = 0.3) -> float:
    """Best fp32 GEMM rate (GFLOP/s) of numpy's BLAS on an n x n x n product."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    c = np.empty((n, n), np.float32)
    return 2.0 * n**3 / _best_time_s(lambda: np.matmul(a, b, out=c), min_time_s) / 1e9


def measure_read_gb_s(n_bytes: int = 256 << 20, min_time_s: float = 0.3) -> float:
    """Best read bandwidth (GB/s) of an fp32 GEMV streaming an ``n_bytes`` matrix once per call."""
    cols = 1024
    rows = max(n_bytes // (4 * cols), 1)
    m = np.ones((rows, cols), np.float32)
    v = np.ones(cols, np.float32)
    out = np.empty(rows, np.float32)
    return m.nbytes / _best_time_s(lambda: np.matmul(m, v, out=out), min_time_s) / 1e9


def measure_copy_gb_s(n_bytes: int = 256 << 20, min_time_s: float = 0.3) -> float:
    """Best copy bandwidth (GB/s, read + write bytes) of ``np.copyto`` on ``n_bytes``."""
    src = np.ones(max(n_bytes // 4, 1), np.float32)
    dst = np.empty_like(src)
    return 2 * src.nbytes / _best_time_s(lambda: np.copyto(dst, src), min_time_s) / 1e9


def measure_int8_gemm_gops(threads: int, n: int = 1024, min_time_s: float = 0.3) -> float:
    """Best INT8 GEMM rate (GOP/s, 2 ops per multiply-add) of onnxruntime's ``MatMulInteger``
    on an n x n x n product, u8 activations x s8 constant weights (what QLinearConv and QGemm
    run on: AVX512-VNNI / AMX where the CPU has them), ``threads`` intra-op threads."""
    from ..core.config import SessionConfig
    from ..session import build_session

    rng = np.random.default_rng(0)
    b = rng.integers(-127, 128, (n, n), dtype=np.int8)
    session = build_session(
        int8_gemm_model(b), SessionConfig(intra_op_threads=threads), source="INT8 GEMM probe"
    )
    feeds = {"a": rng.integers(0, 256, (n, n), dtype=np.uint8)}
    return 2.0 * n**3 / _best_time_s(lambda: session.run(None, feeds), min_time_s) / 1e9


def int8_gemm_model(b: np.ndarray) -> bytes:
    """A serialized ONNX model (opset 17): Y (int32) = MatMulInteger(a (uint8, n x k), B), B an
    int8 (k x m) initializer. Written straight in protobuf's wire format: the runtime has no
    ``onnx`` package (tests check it against ``onnx.checker``)."""
    n = b.shape[0]

    def dims(*d: int) -> bytes:
        return _pb(2, b"".join(_pb(1, _pb_int(1, v)) for v in d))  # shape { dim { dim_value } }

    def value_info(name: str, elem_type: int, shape: tuple[int, ...]) -> bytes:
        tensor_type = _pb_int(1, elem_type) + dims(*shape)
        return _pb(1, name.encode()) + _pb(2, _pb(1, tensor_type))

    init = (
        b"".join(_pb_int(1, d) for d in b.shape)
        + _pb_int(2, 3)  # INT8
        + _pb(8, b"B")
        + _pb(9, np.ascontiguousarray(b).tobytes())
    )
    node = _pb(1, b"a") + _pb(1, b"B") + _pb(2, b"y") + _pb(4, b"MatMulInteger")
    graph = (
        _pb(1, node)
        + _pb(2, b"int8_gemm")
        + _pb(5, init)
        + _pb(11, value_info("a", 2, (n, b.shape[0])))  # UINT8
        + _pb(12, value_info("y", 6, (n, b.shape[1])))
    )  # INT32
    return _pb_int(1, 8) + _pb(8, _pb(1, b"") + _pb_int(2, 17)) + _pb(7, graph)


def _varint(v: int) -> bytes:
    out = bytearray()
    while True:
        byte, v = v & 0x7F, v >> 7
        out.append(byte | (0x80 if v else 0))
        if not v:
            return bytes(out)


def _pb(field_no: int, payload: bytes) -> bytes:
    """A length-delimited protobuf field."""
    return _varint(field_no << 3 | 2) + _varint(len(payload)) + payload


def _pb_int(field_no: int, v: int) -> bytes:
    """A varint protobuf field."""
    return _varint(field_no << 3) + _varint(v)


def measure_machine(
    threads: int, read_bytes: int = 256 << 20, gemm_n: int = 1024, min_time_s: float = 0.3
) -> MachinePeak:
    """GEMM rate and bandwidths (see ``MachinePeak``). ``read_bytes``: the GEMV working set (the
    bench passes the model's weight size, clamped to [4 MiB, 1 GiB], so the bound reflects where
    its weights live). ``threads``: the cores the process is pinned to (numpy's BLAS uses them).
    """
    read_bytes = int(min(max(read_bytes, 4 << 20), 1 << 30))
    gemm_all = measure_gemm_gflops(gemm_n, min_time_s)
    read_all = measure_read_gb_s(read_bytes, min_time_s)
    copy = measure_copy_gb_s(256 << 20, min_time_s)
    int8_all = measure_int8_gemm_gops(threads, gemm_n, min_time_s)
    int8_1 = measure_int8_gemm_gops(1, gemm_n, min_time_s)
    gemm_1 = read_1 = None
    limits = _one_blas_thread()
    if limits is not None:
        with limits:
            gemm_1 = measure_gemm_gflops(gemm_n, min_time_s)
            read_1 = measure_read_gb_s(read_bytes, min_time_s)
    return MachinePeak(
        gemm_gflops=max(gemm_all, (gemm_1 or 0.0) * threads),
        int8_gops=max(int8_all, int8_1 * threads),
        read_gb_s=max(read_all, read_1 or 0.0),
        copy_gb_s=copy,
        gemm_gflops_all=gemm_all,
        gemm_gflops_1thread=gemm_1,
        read_gb_s_all=read_all,
        read_gb_s_1thread=read_1,
        int8_gops_all=int8_all,
        int8_gops_1thread=int8_1,
        read_bytes=read_bytes,
        gemm_n=gemm_n,
        threads=threads,
    )


def _one_blas_thread() -> contextlib.AbstractContextManager[object] | None:
    """A context limiting numpy's BLAS to one thread, or None without ``threadpoolctl``."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return None
    return threadpool_limits(limits=1, user_api="blas")


@dataclass(frozen=True)
class RooflinePoint:
    """One way of running a model against the machine's roofline."""

    flops: int
    integer_flops: int  # of ``flops``, on the integer units
    weight_bytes: int
    latency_ms: float
    bound_ms: float  # max(compute time, weight-read time) at the machine's peaks
    bound_by: str  # "compute" | "memory"
    achieved_gflops: float
    achieved_gb_s: float
    fraction_of_roofline: float  # bound_ms / latency_ms (1.0 = at the roofline)
    fraction_of_compute: float  # compute time at the peaks / latency
    fraction_of_bandwidth: float  # achieved_gb_s / read_gb_s

    def to_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


def roofline_point(
    flops: int, weight_bytes: int, latency_ms: float, peak: MachinePeak, integer_flops: int = 0
) -> RooflinePoint:
    """Place a measured latency (ms per call) for a graph of ``flops`` (``integer_flops`` of
    them on the integer units, the rest at the fp32 GEMM rate) and ``weight_bytes``."""
    integer_flops = min(integer_flops, flops)
    compute_ms = (
        (flops - integer_flops) / (peak.gemm_gflops * 1e9) + integer_flops / (peak.int8_gops * 1e9)
    ) * 1e3
    memory_ms = weight_bytes / (peak.read_gb_s * 1e9) * 1e3
    bound_ms = max(compute_ms, memory_ms)
    latency_ms = max(latency_ms, 1e-9)
    seconds = latency_ms / 1e3
    gb_s = weight_bytes / seconds / 1e9
    return RooflinePoint(
        flops=int(flops),
        integer_flops=int(integer_flops),
        weight_bytes=int(weight_bytes),
        latency_ms=float(latency_ms),
        bound_ms=bound_ms,
        bound_by="compute" if compute_ms >= memory_ms else "memory",
        achieved_gflops=flops / seconds / 1e9,
        achieved_gb_s=gb_s,
        fraction_of_roofline=bound_ms / latency_ms,
        fraction_of_compute=compute_ms / latency_ms,
        fraction_of_bandwidth=gb_s / peak.read_gb_s,
    )

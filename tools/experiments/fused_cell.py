"""One ConvLSTM cell of the INT8 head at the paper preset's shape (160x320, 8 filters): the
chain of onnxruntime passes the INT8 graphs run (``stlstm.export.int8_split``: 15 QLinearAdd /
QLinearMul / QLinearSigmoid passes over uint8 (1, H*W*F) tensors) against ONE compiled pass
(numba, when installed: ``pip install numba``; not a dependency of the project), the question
being whether fusing the cell would bring the paper head near its 10 ms frame->CAN target
(docs/int8.md).

The fused pass reads what the INT8 head's cell reads (the convolution's uint8 gates (H*W, 4F),
the tail's uint8 R per gate and C, the float peephole map) and writes the uint8 H, three ways:

- ``pade``: sigmoid and tanh from a [7/6] Pade approximant (|error| < 1e-4), float32;
- ``lut``: sigmoid and tanh looked up in 1,024-entry tables (gathers);
- ``memory``: the same loads, conversions and store without any activation (the floor).

    .venv/bin/python tools/experiments/fused_cell.py [--threads 2] [--runs 50]

Prints the median milliseconds of each (run it on a quiet machine; compare within one run).
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType

import numpy as np
from onnx import helper


def _sibling(name: str) -> ModuleType:
    """tools/<name>.py (this folder is no package)."""
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_OPS = _sibling("int8_ops")  # the shapes, the case runner and the shared scale/zero point
HW, F = _OPS.HW, _OPS.F

MS = "com.microsoft"


def ort_chain() -> tuple[list, dict[str, np.ndarray], list[str], list]:
    """The INT8 head's cell with a state, as ``Int8Builder.step`` writes it: P = A + R per gate
    (4 adds), sigmoid i, f, o and tanh g, c (5 QLinearSigmoid), i*g, f*C, w_co*C, o*tanh(c)
    (4 muls), fC + ig and g_o + w_co*C (2 adds)."""
    x = np.zeros((1, HW * F), np.uint8)
    feeds = {
        n: x.copy()
        for n in ("a_i", "a_f", "a_c", "a_o", "r_i", "r_f", "r_c", "r_o", "c_prev", "w_co")
    }
    nodes = []

    def op(kind: str, ins: Sequence[str], out: str) -> str:
        args = [v for name in ins for v in (name, "s", "z")]
        nodes.append(helper.make_node(kind, [*args, "s", "z"], [out], domain=MS))
        return out

    p = {g: op("QLinearAdd", [f"a_{g}", f"r_{g}"], f"p_{g}") for g in "ifco"}
    ig = op(
        "QLinearMul",
        [op("QLinearSigmoid", [p["i"]], "si"), op("QLinearSigmoid", [p["c"]], "tg")],
        "ig",
    )
    fc = op("QLinearMul", [op("QLinearSigmoid", [p["f"]], "sf"), "c_prev"], "fc")
    c = op("QLinearAdd", [fc, ig], "c")
    po = op("QLinearAdd", [p["o"], op("QLinearMul", ["w_co", c], "pc")], "po")
    op("QLinearMul", [op("QLinearSigmoid", [po], "so"), op("QLinearSigmoid", [c], "tc")], "h")
    return nodes, feeds, ["h"], _OPS._qparams()


def numba_cells() -> dict[str, Callable[..., None]]:
    """The three fused passes, compiled (raises ImportError without numba)."""
    import numba

    # workqueue: the OpenMP layer's idle workers stalled whole passes (~8 ms instead of ~1)
    # in some runs here, next to onnxruntime's thread pool
    numba.config.THREADING_LAYER = "workqueue"
    f32 = np.float32
    inline = numba.njit(inline="always", fastmath=True)

    @inline
    def tanh_pade(x, sig, tnh):
        x = min(max(x, f32(-4.97)), f32(4.97))
        x2 = x * x
        p = x * (f32(135135.0) + x2 * (f32(17325.0) + x2 * (f32(378.0) + x2)))
        return p / (f32(135135.0) + x2 * (f32(62370.0) + x2 * (f32(3150.0) + x2 * f32(28.0))))

    @inline
    def sigmoid_pade(x, sig, tnh):
        return f32(0.5) + f32(0.5) * tanh_pade(f32(0.5) * x, sig, tnh)

    @inline
    def lookup(table, x):  # 1,024 entries over [-8, 8]
        top = f32(table.shape[0] - 1)
        return table[np.int32(min(max((x + f32(8.0)) * (top / f32(16.0)), f32(0)), top))]

    @inline
    def tanh_lut(x, sig, tnh):
        return lookup(tnh, x)

    @inline
    def sigmoid_lut(x, sig, tnh):
        return lookup(sig, x)

    @inline
    def none(x, sig, tnh):
        return x

    def make(sigmoid: Callable[..., float], tanh: Callable[..., float]) -> Callable[..., None]:
        @numba.njit(parallel=True, fastmath=True)
        def cell(a, r_i, r_f, r_c, r_o, c_prev, w_co, q, sig, tnh, h_out):
            n, nf = r_i.shape
            sa, za, sr, zr, sc, zc, inv_sh, zh = q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[7]
            for p in numba.prange(n):
                for f in range(nf):  # [pixel, filter] indexing: a flat index does not vectorise
                    gi = sa * (f32(a[p, f]) - za) + sr * (f32(r_i[p, f]) - zr)
                    gf = sa * (f32(a[p, nf + f]) - za) + sr * (f32(r_f[p, f]) - zr)
                    gc = sa * (f32(a[p, 2 * nf + f]) - za) + sr * (f32(r_c[p, f]) - zr)
                    go = sa * (f32(a[p, 3 * nf + f]) - za) + sr * (f32(r_o[p, f]) - zr)
                    c = sigmoid(gf, sig, tnh) * (sc * (f32(c_prev[p, f]) - zc)) + sigmoid(
                        gi, sig, tnh
                    ) * tanh(gc, sig, tnh)
                    h = sigmoid(go + w_co[p, f] * c, sig, tnh) * tanh(c, sig, tnh)
                    h_out[p, f] = np.uint8(min(max(h * inv_sh + zh, f32(0.0)), f32(255.0)))

        return cell

    return {
        "pade": make(sigmoid_pade, tanh_pade),
        "lut": make(sigmoid_lut, tanh_lut),
        "memory": make(none, none),
    }


def fused_ms(cell: Callable[..., None], threads: int, runs: int) -> float:
    import numba

    numba.set_num_threads(threads)
    rng = np.random.default_rng(0)

    def u8(*shape: int) -> np.ndarray:
        return rng.integers(0, 256, shape, dtype=np.uint8)

    grid = np.linspace(-8, 8, 1024).astype(np.float32)
    args = (
        u8(HW, 4 * F),
        *(u8(HW, F) for _ in range(5)),
        rng.random((HW, F), np.float32),
        np.array([0.05, 128, 0.05, 128, 0.02, 128, 128.0, 128.5], np.float32),
        (1 / (1 + np.exp(-grid))).astype(np.float32),
        np.tanh(grid).astype(np.float32),
        np.empty((HW, F), np.uint8),
    )
    for _ in range(5):  # the first call compiles
        cell(*args)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        cell(*args)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=50)
    a = p.parse_args(argv)
    print(
        f"one ConvLSTM cell, {HW} pixels x {F} filters, {a.threads} thread(s), median of "
        f"{a.runs} runs, ms"
    )
    print(
        "  onnxruntime, 15 QLinear passes      "
        f"{_OPS.median_ms(ort_chain(), a.threads, a.runs):8.3f}"
    )
    try:
        cells = numba_cells()
    except ImportError:
        print("  fused (numba): not installed (pip install numba)")
        return 0
    for kind, cell in cells.items():
        print(f"  fused, one numba pass ({kind:6s})     {fused_ms(cell, a.threads, a.runs):8.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

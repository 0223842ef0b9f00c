"""What the edge streaming split's time is made of on this CPU, three measurements in one run:

1. **threads**: the head and the tail, each at 1 and 2 intra-op threads, alternating run by run
   and paced (10 ms idle between runs, so the pool's threads sleep as they do in the loop);
2. **one elementwise op**: a session holding a chain of CHAIN Mul / Sigmoid / Tanh over the head's
   gate shape (1, 8, 48, 96) against one holding a single op; the difference / (CHAIN - 1) is one
   op inside a graph (the run's own overhead cancels), against numpy's same op on the same arrays;
3. **beyond inference**: the preprocessing of a synthetic 160x320 frame to 48x96 (the contract's
   INTER_AREA resize) at 1 and 2 OpenCV threads, and the DBC encodes of a command and a status.

    .venv/bin/python tools/experiments/edge_ops.py [--model runtime/assets/stlstm-edge.onnx]
                                                    [--runs 300]

The split's per-operator profile is ``stlstm-bench --ort-profile DIR``. Prints medians and
percentiles in ms / us; run it on a quiet machine and compare within one run.
"""

from __future__ import annotations

import argparse
import time
import timeit
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.config import DEFAULT_DBC_PATH, SessionConfig
from stlstm.runtime.core.preprocess import FrameGeometry, preprocess_frame
from stlstm.runtime.data.synthetic import SyntheticDrive
from stlstm.runtime.envelope import Command, Fault, State
from stlstm.runtime.session import build_session

GATE_SHAPE = [1, 8, 48, 96]  # the edge head's ConvLSTM gate (8 filters at 48x96)
CHAIN = 16


def _session(model: bytes | str, threads: int) -> ort.InferenceSession:
    """The runtime's own session, its options but the intra-op threads at their defaults."""
    return build_session(model, SessionConfig(intra_op_threads=threads))


def _feeds(session: ort.InferenceSession, rng: np.random.Generator) -> dict[str, np.ndarray]:
    feeds = {}
    for i in session.get_inputs():
        shape = [d if isinstance(d, int) else 1 for d in i.shape]
        if "uint8" in i.type:
            feeds[i.name] = rng.integers(0, 256, shape, dtype=np.uint8)
        else:
            feeds[i.name] = (rng.random(shape, dtype=np.float32) - 0.5) * 0.2
    return feeds


def threads_ab(model: Path, runs: int) -> None:
    rng = np.random.default_rng(0)
    for part in ("stream_head", "stream_tail"):
        path = str(model.with_suffix(f".{part}.onnx"))
        sessions = {t: _session(path, t) for t in (1, 2)}
        feeds = _feeds(sessions[1], rng)
        times_ms: dict[int, list[float]] = {1: [], 2: []}
        for r in range(runs + 20):
            for t in (1, 2) if r % 2 else (2, 1):
                t0 = time.perf_counter_ns()
                sessions[t].run(None, feeds)
                if r >= 20:  # warm-up left out
                    times_ms[t].append((time.perf_counter_ns() - t0) / 1e6)
                time.sleep(0.01)
        for t, values in times_ms.items():
            p50, p90, p99 = np.percentile(values, [50, 90, 99])
            print(f"{part} {t} thread(s): p50 {p50:.2f} p90 {p90:.2f} p99 {p99:.2f} ms")


def _chain(op: str, length: int) -> bytes:
    """``length`` ``op`` nodes one after the other (a Mul multiplies by the input ``y``)."""
    from onnx import TensorProto, helper  # the train / test extras' (an edge install has none)

    names = ["x", "y"] if op == "Mul" else ["x"]
    nodes, value = [], "x"
    for k in range(length):
        out = "z" if k == length - 1 else f"v{k}"
        nodes.append(helper.make_node(op, [value, "y"] if op == "Mul" else [value], [out]))
        value = out
    graph = helper.make_graph(
        nodes,
        op,
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, GATE_SHAPE) for n in names],
        [helper.make_tensor_value_info("z", TensorProto.FLOAT, GATE_SHAPE)],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()


def _run_us(session: ort.InferenceSession, feeds: dict[str, np.ndarray], number: int) -> float:
    return timeit.timeit(lambda: session.run(None, feeds), number=number) / number * 1e6


def one_op(number: int = 1000) -> None:
    rng = np.random.default_rng(0)
    a = rng.random(GATE_SHAPE, dtype=np.float32)
    b = rng.uniform(0.95, 1.05, GATE_SHAPE).astype(np.float32)  # a chain of 16 stays normal
    out = np.empty_like(a)

    def numpy_sigmoid() -> None:  # in place: one pass each, no temporaries
        np.negative(a, out=out)
        np.exp(out, out=out)
        np.add(out, 1.0, out=out)
        np.reciprocal(out, out=out)

    numpy_ops = {
        "Mul": lambda: np.multiply(a, b, out=out),
        "Sigmoid": numpy_sigmoid,
        "Tanh": lambda: np.tanh(a, out=out),
    }
    for op, numpy_op in numpy_ops.items():
        feeds = {"x": a, "y": b} if op == "Mul" else {"x": a}
        line = [f"{op} {GATE_SHAPE}"]
        for t in (1, 2):
            single, chain = _session(_chain(op, 1), t), _session(_chain(op, CHAIN), t)
            run_us = {
                name: _run_us(session, feeds, number)
                for name, session in (("single", single), ("chain", chain))
            }
            per_op = (run_us["chain"] - run_us["single"]) / (CHAIN - 1)
            line.append(
                f"onnxruntime {t} thread(s) {per_op:.1f} us a node "
                f"(a run of one: {run_us['single']:.1f} us)"
            )
        line.append(f"numpy {timeit.timeit(numpy_op, number=number) / number * 1e6:.1f} us")
        print(": ".join(line[:1]) + ": " + ", ".join(line[1:]))


def beyond_inference(number: int = 2000) -> None:
    frame = SyntheticDrive(n_frames=1, seed=0).read_frame(0)
    geometry, out = FrameGeometry(48, 96), np.empty((48, 96, 3), np.uint8)
    line = [f"preprocess {frame.shape[1]}x{frame.shape[0]} -> 96x48"]
    for t in (1, 2):
        cv2.setNumThreads(t)
        per_s = timeit.timeit(lambda: preprocess_frame(frame, geometry, out=out), number=number)
        line.append(f"{t} OpenCV thread(s) {per_s / number * 1e6:.0f} us")
    print(": ".join(line[:1]) + ": " + ", ".join(line[1:]))
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    command = Command(3.25, True, State.ACTIVE, Fault.NONE)
    cmd_s = timeit.timeit(lambda: dbc.encode_command(command, 3), number=number)
    status_s = timeit.timeit(
        lambda: dbc.encode_status(State.ACTIVE, Fault.NONE, 4.2, 0, 3), number=number
    )
    print(
        f"DBC encode (cantools, CRC included): command {cmd_s / number * 1e6:.0f} us, "
        f"status {status_s / number * 1e6:.0f} us"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Path("runtime/assets/stlstm-edge.onnx"))
    parser.add_argument("--runs", type=int, default=300)
    args = parser.parse_args()
    threads_ab(args.model, args.runs)
    one_op()
    beyond_inference()


if __name__ == "__main__":
    main()

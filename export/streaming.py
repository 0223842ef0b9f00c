"""The streaming split of the ST-LSTM (docs/design.md, "Streaming without waiting for 3 steps").

Window t is (x[t-2], x[t-1], x[t]), every window from the zero ConvLSTM state; its step-columns are
f1(x[t-2]), f2(x[t-2], x[t-1]), f3(...). Two graphs beside ``MODEL.onnx``:

``MODEL.stream_head.onnx`` (critical path): ``frame_u8`` (1, H, W, 3) uint8 + ``b_g{l}``, ``b_c{l}``
    (l = 1..4) and ``b_z`` -> ``steering_deg`` (1, 1). One ConvLSTM step per layer, of which only
    W_x * X is computed here, then the newest step's share of the Conv3D and the dense head.
``MODEL.stream_tail.onnx`` (after the command is sent): ``frame_u8`` + the column-1 state
    ``a_h{l}``, ``a_c{l}``, ``a_z`` -> ``next_a_*`` (one step from the zero state over the frame)
    and ``next_b_*`` (a second step from the a state, and what of the head depends on it only).

Everything of the head's work that depends on the cached state only is done by the tail:

- ``b_g{l}`` (1, 4F, H, W): column 2's share of step 3's gate pre-activations,
  W_h * H + bias + [w_ci o C; w_cf o C; 0; 0] (gate order i, f, c, o); ``b_c{l}`` (1, F, H, W)
  column 2's C (the forget gate multiplies it).
- The Conv3D over T = 3 ('valid', one output step) is a sum over the 3 steps of 2-D convs
  (``folding.FoldedSTLSTM.head_conv``, every step's BatchNorm folded in): ``a_z`` = step 1's
  share over column 1 (1, 3, H', W'), ``b_z`` = a_z (of the previous frame) + step 2's share
  + the bias. The head adds step 3's.
- ``a_h{l}``, ``a_c{l}`` (1, F, H, W): column 1's H and C, the state of column 2's step.

The protocol (generic: the runtime needs no model knowledge): keep a dict S of float32 arrays, all
zeros, shaped like the graphs' state inputs. For each new frame: run the head with the frame and
S -> steering; send it; run the tail with the frame and S, set S[name] = output ``next_<name>``.
The first clip_len - 1 = 2 outputs are not valid; from the 3rd frame on the head's output equals
the unrolled graph's on the last 3 frames (checked by ``check_split`` to 1e-4 degrees). The
protocol is driven by the runtime's own ``StreamingRunner``, the one that ships (the export side
may use the runtime; never the other way round).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
import onnxruntime as ort

from ..runtime.core.contract import ContractError
from ..runtime.core.errors import StlstmError
from ..runtime.runner import StreamingRunner
from ..runtime.stream_spec import STATE_OUTPUT_PREFIX
from .folding import FoldedSTLSTM
from .metadata import CLIP_INPUT, FRAME_INPUT, STEERING_OUTPUT
from .onnx_export import (
    ExportError,
    convlstm_column,
    convlstm_step_pre,
    dense_head,
    normalized_frame,
    recurrent_gates,
)
from .onnx_graph import FLOAT, UINT8, GraphBuilder

STREAM_CLIP_LEN = 3  # the split (two cached columns a, b) is defined for 3-step windows
HEAD_SUFFIX = ".stream_head.onnx"
TAIL_SUFFIX = ".stream_tail.onnx"


class StreamCheckError(StlstmError, ValueError):
    """The split does not reproduce the unrolled graph."""


def stream_file_names(model_file_name: str) -> tuple[str, str]:
    """``MODEL.onnx`` -> (``MODEL.stream_head.onnx``, ``MODEL.stream_tail.onnx``)."""
    stem = model_file_name.removesuffix(".onnx")
    return stem + HEAD_SUFFIX, stem + TAIL_SUFFIX


def head_state_names(layers: int) -> list[str]:
    names = [f"b_{kind}{li}" for li in range(1, layers + 1) for kind in ("g", "c")]
    return [*names, "b_z"]


def tail_state_names(layers: int) -> list[str]:
    names = [f"a_{kind}{li}" for li in range(1, layers + 1) for kind in ("h", "c")]
    return [*names, "a_z"]


def _check_config(folded: FoldedSTLSTM) -> None:
    if folded.config.clip_len != STREAM_CLIP_LEN:
        raise ExportError(
            f"streaming split needs clip_len {STREAM_CLIP_LEN}, found {folded.config.clip_len}"
        )


def state_shapes(folded: FoldedSTLSTM) -> dict[str, list[int]]:
    """Every state of the split, {name: shape}: H and C (1, F, H, W), the recurrent gate
    pre-activations ``b_g{l}`` (1, 4F, H, W) and the Conv3D partial sums (1, 3, H', W')."""
    c = folded.config
    hw = [c.height_px, c.width_px]
    w, _, stride = folded.head_conv((True,) * STREAM_CLIP_LEN)
    k = w.shape[-1]
    z_shape = [1, w.shape[0], (hw[0] - k) // stride + 1, (hw[1] - k) // stride + 1]
    shapes: dict[str, list[int]] = {}
    for li in range(1, c.layers + 1):
        shapes[f"a_h{li}"] = shapes[f"a_c{li}"] = shapes[f"b_c{li}"] = [1, c.filters, *hw]
        shapes[f"b_g{li}"] = [1, 4 * c.filters, *hw]
    shapes["a_z"] = shapes["b_z"] = z_shape
    return shapes


def _conv3d_part(
    g: GraphBuilder,
    folded: FoldedSTLSTM,
    h: str,
    step: int,
    tag: str,
    with_bias: bool,
    out: str | None = None,
) -> str:
    """Step ``step``'s (0-based) share of the Conv3D (+ pool): its 2-D conv over the raw H of
    the last layer (that step's BatchNorm folded in), (1, 3, H', W'); the bias once."""
    w, b, stride = folded.head_conv((True,) * STREAM_CLIP_LEN)
    nf = folded.config.filters
    part = np.ascontiguousarray(w[:, step * nf : (step + 1) * nf])
    inputs = [h, g.const(part, f"conv3d.w{step}")] + ([g.const(b, "conv3d.b")] if with_bias else [])
    return g.op(
        "Conv",
        inputs,
        tag,
        kernel_shape=list(w.shape[2:]),
        strides=[stride, stride],
        pads=[0, 0, 0, 0],
        out=out,
    )


def build_stream_head(folded: FoldedSTLSTM) -> onnx.ModelProto:
    """frame + b_* -> steering_deg: the last step of every layer from the precomputed recurrent
    gates, the newest step's share of the Conv3D plus the cached ``b_z``, the dense head."""
    _check_config(folded)
    c = folded.config
    g = GraphBuilder(f"stlstm_{c.preset}_stream_head")
    frame = g.input(FRAME_INPUT, UINT8, [1, c.height_px, c.width_px, 3])
    shapes = state_shapes(folded)
    s = {name: g.input(name, FLOAT, shapes[name]) for name in head_state_names(c.layers)}
    x = normalized_frame(g, frame)
    for li, cell in enumerate(folded.cells, start=1):
        x, _ = convlstm_step_pre(g, cell, x, s[f"b_g{li}"], s[f"b_c{li}"], f"t3.l{li}", f"l{li}")
    z = g.op("Add", [_conv3d_part(g, folded, x, 2, "conv3d_t3", False), s["b_z"]], "conv3d")
    dense_head(g, folded, z)
    g.output(STEERING_OUTPUT, FLOAT, [1, 1])
    return g.build(f"ST-LSTM {c.preset}, streaming head (see stlstm.export.streaming)")


def build_stream_tail(folded: FoldedSTLSTM) -> onnx.ModelProto:
    """frame + a_* -> next_a_* (column 1 over the frame), next_b_* (column 2 from a, and what
    of the head's step 3 depends on it only)."""
    _check_config(folded)
    c = folded.config
    g = GraphBuilder(f"stlstm_{c.preset}_stream_tail")
    frame = g.input(FRAME_INPUT, UINT8, [1, c.height_px, c.width_px, 3])
    shapes = state_shapes(folded)
    s = {name: g.input(name, FLOAT, shapes[name]) for name in tail_state_names(c.layers)}
    x = normalized_frame(g, frame)
    n = STATE_OUTPUT_PREFIX
    layers = range(1, c.layers + 1)
    col_a = convlstm_column(
        g, folded, x, [None] * c.layers, "a1", [(f"{n}a_h{li}", f"{n}a_c{li}") for li in layers]
    )
    _conv3d_part(g, folded, col_a[-1][0], 0, "conv3d_a1", False, out=f"{n}a_z")
    states = [(s[f"a_h{li}"], s[f"a_c{li}"]) for li in layers]
    col_b = convlstm_column(
        g, folded, x, states, "b2", [(f"b2.h{li}", f"{n}b_c{li}") for li in layers]
    )
    for li, (cell, (h, c_b)) in enumerate(zip(folded.cells, col_b, strict=False), start=1):
        recurrent_gates(g, cell, h, c_b, f"b3.l{li}", f"l{li}", out=f"{n}b_g{li}")
    z2 = _conv3d_part(g, folded, col_b[-1][0], 1, "conv3d_b2", True)
    g.op("Add", [s["a_z"], z2], "b_z", out=f"{n}b_z")
    out_names = [f"a_{k}{li}" for li in layers for k in ("h", "c")] + ["a_z"]
    out_names += [f"b_{k}{li}" for li in layers for k in ("g", "c")] + ["b_z"]
    for name in out_names:
        g.output(f"{n}{name}", FLOAT, shapes[name])
    return g.build(f"ST-LSTM {c.preset}, streaming tail (see stlstm.export.streaming)")


def build_split(folded: FoldedSTLSTM) -> tuple[onnx.ModelProto, onnx.ModelProto]:
    """(head, tail), both checked by onnx.checker (no contract yet)."""
    head, tail = build_stream_head(folded), build_stream_tail(folded)
    for m in (head, tail):
        onnx.checker.check_model(m)
    return head, tail


@dataclass(frozen=True)
class SplitCheck:
    """Result of ``check_split``: frames compared and the largest |head - unrolled| in degrees."""

    frames: int
    compared: int
    max_abs_diff_deg: float


def split_runner(
    head: ort.InferenceSession, tail: ort.InferenceSession, clip_len: int = STREAM_CLIP_LEN
) -> StreamingRunner:
    """The runtime's streaming runner over the exporter's two sessions; raises
    StreamCheckError when they do not follow the state protocol."""
    try:
        return StreamingRunner.from_sessions(head, tail, clip_len, FRAME_INPUT, STEERING_OUTPUT)
    except ContractError as e:
        raise StreamCheckError(str(e)) from None


def check_split(
    unrolled: ort.InferenceSession,
    head: ort.InferenceSession,
    tail: ort.InferenceSession,
    frames: np.ndarray,
    clip_len: int = STREAM_CLIP_LEN,
) -> SplitCheck:
    """Drive the split over ``frames`` (N, H, W, 3) uint8 in order with the runtime's
    ``StreamingRunner``; compare every valid output with the unrolled graph on the same
    window. Raises StreamCheckError on a bad graph pair, InferenceError when one fails."""
    runner = split_runner(head, tail, clip_len)
    worst, compared = 0.0, 0
    for t in range(frames.shape[0]):
        got = runner.step(frames[t])
        if not got.valid:
            continue
        window = frames[t - clip_len + 1 : t + 1][None]
        ref = float(unrolled.run([STEERING_OUTPUT], {CLIP_INPUT: window})[0].reshape(-1)[0])
        diff = abs(got.angle_deg - ref)
        worst = max(worst, diff) if np.isfinite(diff) else float("inf")
        compared += 1
    return SplitCheck(frames=int(frames.shape[0]), compared=compared, max_abs_diff_deg=worst)

"""torch → ONNX: one static-shape graph per model.

Every graph (opset ``OPSET`` = 17, batch 1):

    clip_u8   (1, clip_len, H, W, 3) uint8, RGB, layout NTHWC  (ST-LSTM clip_len 3, others 1)
      -> normalisation inside the graph (x / 127.5 - 1, PilotNet: and its RGB -> YUV)
    steering_deg (1, 1) float32, degrees

The plain CNNs (Hotz, PilotNet) go through ``torch.onnx.export`` (:func:`export_plain_cnn`):
nothing in them needs more than the exporter's own graph, and the parity check holds (max
|torch - onnxruntime| ~3e-8 deg, the same as the hand-built graphs they replaced).

The ST-LSTM is written op by op with :class:`~stlstm.export.onnx_graph.GraphBuilder`, because
the graph the runtime needs is not the module's forward: its BatchNorms are folded into the
next layer's weights (``folding``), the peephole and forget terms of the zero state are dropped
at step 1, the Conv3D + average pool become one strided conv, and the same step functions
build the streaming split (``stlstm.export.streaming``), whose recurrent state is an explicit
input and output with precomputed state-only terms; none of this is what tracing gives.
The ST-LSTM's ConvLSTM is unrolled over exactly ``clip_len`` steps into plain ops (Conv, Concat,
Split, Sigmoid, Tanh, Mul, Add; no Loop or Scan), every BatchNorm folded (see ``folding``). Per
step with a non-zero state one Conv over Concat(X, H) computes all four gates' W_x*X + W_h*H; at
step 1 (zero state) the W_h conv, the forget gate and the peephole terms on C_{t-1} are dropped.
Dropout is the identity (eval). The same step functions build the streaming split
(``stlstm.export.streaming``).
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from collections.abc import Iterator, Sequence

import numpy as np
import onnx
import torch
from numpy.typing import DTypeLike
from onnx import version_converter
from torch import nn

from ..models.hotz import HotzCNN
from ..models.pilotnet import PilotNet
from ..models.stlstm import STLSTM
from ..runtime.core.errors import StlstmError
from .folding import FoldedCell, FoldedSTLSTM, fold_stlstm
from .metadata import CLIP_INPUT, STEERING_OUTPUT
from .onnx_graph import FLOAT, IR_VERSION, OPSET, UINT8, GraphBuilder

__all__ = ["OPSET", "ExportError", "build_graph", "build_stlstm_unrolled", "export_plain_cnn"]

# The dynamo exporter's own opset (torch 2.13): asked for OPSET directly it converts with less
# success (it left the Hotz CNN at 18); onnx's converter takes the result to OPSET instead.
TORCH_EXPORT_OPSET = 18


class ExportError(StlstmError, ValueError):
    """A model this exporter cannot write (unknown class, unsupported configuration)."""


# ---------------------------------------------------------------- shared pieces


def normalized_frames(g: GraphBuilder, clip: str, steps: int, h: int, w: int) -> list[str]:
    """clip (1, T, H, W, 3) uint8 -> T tensors (1, 3, H, W) float32 in [-1, 1]."""
    x = g.op("Transpose", [clip], "clip_nchw_u8", perm=[0, 1, 4, 2, 3])  # (1, T, 3, H, W)
    x = g.op("Cast", [x], "clip_f", to=FLOAT)
    x = g.op("Reshape", [x, g.const([steps, 3, h, w], "shape_t3hw", np.int64)], "clip_t3hw")
    x = g.op("Div", [x, g.const(127.5, "c127_5")], "clip_div")
    x = g.op("Sub", [x, g.const(1.0, "c1")], "clip_norm")
    if steps == 1:
        return [x]
    return g.ops("Split", [x], "frame", steps, axis=0)


def normalized_frame(g: GraphBuilder, frame: str) -> str:
    """frame (1, H, W, 3) uint8 -> (1, 3, H, W) float32 in [-1, 1]."""
    x = g.op("Transpose", [frame], "frame_nchw_u8", perm=[0, 3, 1, 2])
    x = g.op("Cast", [x], "frame_f", to=FLOAT)
    x = g.op("Div", [x, g.const(127.5, "c127_5")], "frame_div")
    return g.op("Sub", [x, g.const(1.0, "c1")], "frame_norm")


def _const(
    g: GraphBuilder,
    value: np.ndarray | Sequence[float] | float,
    name: str,
    dtype: DTypeLike = np.float32,
) -> str:
    """A named initializer shared by every step of the graph."""
    return g.cached(name, lambda: g.const(value, name, dtype))


def _gates_to_state(
    g: GraphBuilder,
    cell: FoldedCell,
    gates: str,
    c_prev: str | None,
    tag: str,
    layer: str,
    out: tuple[str, str] | None,
    peephole_done: bool = False,
) -> tuple[str, str]:
    """Pre-activations (1, 4F, H, W), gate order i, f, c, o -> (H, C). ``c_prev`` None is the
    zero state (no forget gate, no i/f peepholes); ``peephole_done``: the i/f peephole terms on
    C_{t-1} are already in ``gates`` (the streaming head's precomputed recurrent part)."""
    shape4 = _const(g, [4, cell.filters, *cell.w_co.shape[2:]], f"{layer}.shape4", np.int64)
    gates = g.op("Reshape", [gates, shape4], f"{tag}.gates4")  # (4, F, H, W): i, f, c, o
    h_name, c_name = out if out is not None else (None, None)
    if c_prev is None or peephole_done:
        # C_{t-1} = 0: C = i o tanh(g_c); the forget gate and the i/f peepholes vanish.
        sizes = _const(g, [1, 1, 1, 1], "split_1_1_1_1", np.int64)
        g_i, g_f, g_c, g_o = g.ops("Split", [gates, sizes], f"{tag}.g", 4, axis=0)
        i = g.op("Sigmoid", [g_i], f"{tag}.i")
        write = g.op(
            "Mul",
            [i, g.op("Tanh", [g_c], f"{tag}.tanh_gc")],
            f"{tag}.i_g",
            out=c_name if c_prev is None else None,
        )
        if c_prev is None:
            c = write
        else:
            keep = g.op("Mul", [g.op("Sigmoid", [g_f], f"{tag}.f"), c_prev], f"{tag}.f_c")
            c = g.op("Add", [keep, write], f"{tag}.c", out=c_name)
    else:
        sizes = _const(g, [2, 1, 1], "split_2_1_1", np.int64)
        g_if, g_c, g_o = g.ops("Split", [gates, sizes], f"{tag}.g", 3, axis=0)
        if not peephole_done:
            w_cif = _const(g, cell.w_cif, f"{layer}.w_cif")
            peep = g.op("Mul", [w_cif, c_prev], f"{tag}.peep_if")  # (2,F,H,W) o (1,F,H,W)
            g_if = g.op("Add", [g_if, peep], f"{tag}.pre_if")
        a_if = g.op("Sigmoid", [g_if], f"{tag}.if")
        i, f = g.ops("Split", [a_if], f"{tag}.i_f", 2, axis=0)
        keep = g.op("Mul", [f, c_prev], f"{tag}.f_c")
        write = g.op("Mul", [i, g.op("Tanh", [g_c], f"{tag}.tanh_gc")], f"{tag}.i_g")
        c = g.op("Add", [keep, write], f"{tag}.c", out=c_name)
    w_co = _const(g, cell.w_co, f"{layer}.w_co")
    o_pre = g.op("Add", [g_o, g.op("Mul", [w_co, c], f"{tag}.peep_o")], f"{tag}.pre_o")
    o = g.op("Sigmoid", [o_pre], f"{tag}.o")
    h = g.op("Mul", [o, g.op("Tanh", [c], f"{tag}.tanh_c")], f"{tag}.h", out=h_name)
    return h, c


def _input_gates(
    g: GraphBuilder,
    cell: FoldedCell,
    x: str,
    tag: str,
    layer: str,
    h_prev: str | None,
    with_bias: bool,
) -> str:
    """W_x * X [+ W_h * H_{t-1}] [+ bias]: one Conv (over Concat(X, H) when ``h_prev`` is set)."""
    pad = cell.kernel // 2
    if cell.in_shift is not None:  # the BatchNorm below, as h + b / s (its scale is in w_x)
        x = g.op("Add", [x, _const(g, cell.in_shift, f"{layer}.in_shift")], f"{tag}.x_bn")
    if h_prev is None:
        conv_in = [x, _const(g, cell.w_x, f"{layer}.w_x")]
    else:
        xh = g.op("Concat", [x, h_prev], f"{tag}.xh", axis=1)
        conv_in = [xh, _const(g, cell.w_xh, f"{layer}.w_xh")]
    if with_bias and cell.bias_map is None:
        conv_in.append(_const(g, cell.bias, f"{layer}.bias"))
    gates = g.op("Conv", conv_in, f"{tag}.gates", kernel_shape=[cell.kernel] * 2, pads=[pad] * 4)
    if with_bias and cell.bias_map is not None:
        gates = g.op(
            "Add", [gates, _const(g, cell.bias_map, f"{layer}.bias_map")], f"{tag}.gates_b"
        )
    return gates


def convlstm_step(
    g: GraphBuilder,
    cell: FoldedCell,
    x: str,
    state: tuple[str, str] | None,
    tag: str,
    layer: str,
    out: tuple[str, str] | None = None,
) -> tuple[str, str]:
    """One ConvLSTM step (equations 1-5); ``state`` None is the zero state. Returns (H, C).

    x: (1, C_in, H, W) raw input (the previous layer's H: its BatchNorm is folded in here).
    ``out`` names the (H, C) tensors exactly (graph outputs of the streaming tail).
    At the zero state the W_h conv, the forget gate and the peephole terms on C_{t-1} are dropped.
    """
    if state is None:
        gates = _input_gates(g, cell, x, tag, layer, None, True)
        return _gates_to_state(g, cell, gates, None, tag, layer, out)
    h_prev, c_prev = state
    gates = _input_gates(g, cell, x, tag, layer, h_prev, True)
    return _gates_to_state(g, cell, gates, c_prev, tag, layer, out)


def recurrent_gates(
    g: GraphBuilder,
    cell: FoldedCell,
    h_prev: str,
    c_prev: str,
    tag: str,
    layer: str,
    out: str | None = None,
) -> str:
    """The part of a step's pre-activations that depends on the state only:
    W_h * H_{t-1} + bias + [w_ci o C_{t-1}; w_cf o C_{t-1}; 0; 0], (1, 4F, H, W)."""
    pad = cell.kernel // 2
    w_h = np.ascontiguousarray(cell.w_xh[:, cell.w_x.shape[1] :])
    conv_in = [h_prev, _const(g, w_h, f"{layer}.w_h")]
    if cell.bias_map is None:
        conv_in.append(_const(g, cell.bias, f"{layer}.bias"))
    gates = g.op("Conv", conv_in, f"{tag}.rec", kernel_shape=[cell.kernel] * 2, pads=[pad] * 4)
    if cell.bias_map is not None:
        gates = g.op("Add", [gates, _const(g, cell.bias_map, f"{layer}.bias_map")], f"{tag}.rec_b")
    shape4 = _const(g, [4, cell.filters, *cell.w_co.shape[2:]], f"{layer}.shape4", np.int64)
    gates = g.op("Reshape", [gates, shape4], f"{tag}.rec4")  # (4, F, H, W)

    def make_w_cif4() -> str:  # [w_ci; w_cf; 0; 0] from constants: onnxruntime folds it at load
        pads = g.const([0, 0, 0, 0, 2, 0, 0, 0], "pads_if_to_4", np.int64)
        return g.op("Pad", [_const(g, cell.w_cif, f"{layer}.w_cif"), pads], f"{layer}.w_cif4")

    w_cif4 = g.cached(f"{layer}.w_cif4", make_w_cif4)
    pre = g.op("Add", [gates, g.op("Mul", [w_cif4, c_prev], f"{tag}.rec_peep")], f"{tag}.rec_pre")
    shape = _const(g, [1, 4 * cell.filters, *cell.w_co.shape[2:]], f"{layer}.shape1", np.int64)
    return g.op("Reshape", [pre, shape], f"{tag}.rec_flat", out=out)


def convlstm_step_pre(
    g: GraphBuilder, cell: FoldedCell, x: str, rec: str, c_prev: str, tag: str, layer: str
) -> tuple[str, str]:
    """One step from a precomputed ``recurrent_gates`` ``rec``: W_x * X + rec -> (H, C)."""
    gates = g.op("Add", [_input_gates(g, cell, x, tag, layer, None, False), rec], f"{tag}.pre")
    return _gates_to_state(g, cell, gates, c_prev, tag, layer, None, peephole_done=True)


def convlstm_column(
    g: GraphBuilder,
    folded: FoldedSTLSTM,
    frame: str,
    states: Sequence[tuple[str, str] | None],
    tag: str,
    out_names: list[tuple[str, str]] | None = None,
) -> list[tuple[str, str]]:
    """One time step through every layer: returns each layer's (H, C) (H raw, before its BN)."""
    out: list[tuple[str, str]] = []
    x = frame
    for li, (cell, state) in enumerate(zip(folded.cells, states, strict=False), start=1):
        names = out_names[li - 1] if out_names is not None else None
        h, c = convlstm_step(g, cell, x, state, f"{tag}.l{li}", f"l{li}", names)
        out.append((h, c))
        x = h
    return out


def stlstm_head(g: GraphBuilder, folded: FoldedSTLSTM, ys: list[tuple[str, bool]]) -> str:
    """Conv3D (+ pool) + dense head over the last layer's outputs -> steering_deg.

    ``ys``: [(tensor, is_raw_H)] per step.
    """
    w, b, stride = folded.head_conv(tuple(raw for _, raw in ys))
    stack = g.op("Concat", [y for y, _ in ys], "y_stack", axis=1)  # (1, T*F, H, W)
    z = g.op(
        "Conv",
        [stack, g.const(w, "conv3d.w"), g.const(b, "conv3d.b")],
        "conv3d",
        kernel_shape=list(w.shape[2:]),
        strides=[stride, stride],
        pads=[0, 0, 0, 0],
    )  # (1, 3, (H-2)//pool, (W-2)//pool): the average pool is folded in
    return dense_head(g, folded, z)


def dense_head(g: GraphBuilder, folded: FoldedSTLSTM, z: str) -> str:
    """The Conv3D's (pooled) output (1, 3, H', W') -> Flatten, Dense, LeakyReLU, Dense.

    Returns the name of the steering_deg output.
    """
    c = folded.config
    z = g.op("Flatten", [z], "flat", axis=1)
    z = g.op(
        "Gemm",
        [z, g.const(folded.dense_w, "dense.w"), g.const(folded.dense_b, "dense.b")],
        "dense",
        transB=1,
    )
    z = g.op("LeakyRelu", [z], "dense_act", alpha=float(c.leaky_slope))
    return g.op(
        "Gemm",
        [z, g.const(folded.out_w, "out.w"), g.const(folded.out_b, "out.b")],
        "out",
        transB=1,
        out=STEERING_OUTPUT,
    )


# ---------------------------------------------------------------- the three models


def build_stlstm_unrolled(folded: FoldedSTLSTM) -> onnx.ModelProto:
    """The reference graph: clip_len steps from the zero state, then the head."""
    c = folded.config
    g = GraphBuilder(f"stlstm_{c.preset}_unrolled")
    clip = g.input(CLIP_INPUT, UINT8, [1, c.clip_len, c.height_px, c.width_px, 3])
    frames = normalized_frames(g, clip, c.clip_len, c.height_px, c.width_px)
    states: list[tuple[str, str] | None] = [None] * c.layers
    last_h: list[str] = []
    for t, frame in enumerate(frames, start=1):
        col = convlstm_column(g, folded, frame, states, f"t{t}")
        states = list(col)
        last_h.append(col[-1][0])
    stlstm_head(g, folded, [(h, True) for h in last_h])
    g.output(STEERING_OUTPUT, FLOAT, [1, 1])
    return g.build(f"ST-LSTM {c.preset}, unrolled over {c.clip_len} steps, BatchNorm folded")


def export_plain_cnn(net: HotzCNN | PilotNet) -> onnx.ModelProto:
    """A plain CNN (Hotz, PilotNet) through ``torch.onnx.export``: the exporter's own graph.

    The dynamo exporter (``torch.export`` + onnxscript) writes it at ``TORCH_EXPORT_OPSET``, its
    native opset; onnx's version converter takes it to the project's ``OPSET``. Same contract
    as the hand-built graphs: input ``clip_u8`` (1, clip_len, H, W, 3) uint8, output
    ``steering_deg`` (1, 1) float32, the normalisation (PilotNet: and its RGB -> YUV) inside.
    Raises ExportError when torch cannot export the module.
    """
    cfg = net.config
    if isinstance(net, PilotNet) and cfg.clip_len != 1:
        raise ExportError(f"PilotNet export supports clip_len 1 only, found {cfg.clip_len}")
    clip = torch.zeros((1, cfg.clip_len, cfg.height_px, cfg.width_px, 3), dtype=torch.uint8)
    try:
        with warnings.catch_warnings(), _quiet_torch_onnx():
            warnings.simplefilter("ignore")  # torch.export's deprecation chatter, not ours
            program = torch.onnx.export(
                net,
                (clip,),
                input_names=[CLIP_INPUT],
                output_names=[STEERING_OUTPUT],
                opset_version=TORCH_EXPORT_OPSET,
                dynamo=True,
                external_data=False,
                optimize=True,
                verbose=False,
            )
    except Exception as e:
        raise ExportError(f"torch.onnx.export of {type(net).__name__}: {e}") from None
    if program is None:
        raise ExportError(f"torch.onnx.export of {type(net).__name__} returned no program")
    model = version_converter.convert_version(program.model_proto, OPSET)
    model.ir_version = IR_VERSION
    model.producer_name = "stlstm-export (torch.onnx.export)"
    model.doc_string = f"{type(net).__name__} {cfg.preset}"
    model.graph.name = f"{type(net).__name__.lower()}_{cfg.preset}"
    del model.metadata_props[:]  # the contract is the only metadata (write_contract)
    return model


@contextlib.contextmanager
def _quiet_torch_onnx() -> Iterator[None]:
    """torch.onnx's progress lines and its loggers' warnings off for the duration."""
    loggers = [logging.getLogger(name) for name in ("torch.onnx", "torch.export", "torch._export")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        for lg, level in zip(loggers, levels, strict=False):
            lg.setLevel(level)


def build_graph(net: nn.Module) -> onnx.ModelProto:
    """The unrolled inference graph of any project model (no contract yet); checked."""
    net = net.eval()
    with torch.no_grad():
        if isinstance(net, STLSTM):
            model = build_stlstm_unrolled(fold_stlstm(net))
        elif isinstance(net, (HotzCNN, PilotNet)):
            model = export_plain_cnn(net)
        else:
            raise ExportError(f"no ONNX exporter for {type(net).__name__}")
    onnx.checker.check_model(model)
    return model

"""The INT8 ST-LSTM: its unrolled graph and its streaming split on onnxruntime's integer kernels.

Statically calibrated (``calibrate``: per-tensor ranges of the float model on clips), int8
weights with one scale per output channel (symmetric), uint8 activations with a per-tensor
scale and zero point. The graphs are written with the integer operators themselves, so what
onnxruntime runs is what is written (no Quantize/Dequantize pair around any node; the only
float tensors are the dense layer's 512 outputs and the steering value):

- ``QLinearConv`` (ONNX) for every convolution, written NCHW between Transposes that
  onnxruntime's layout optimiser cancels (it runs QLinearConv channels-last): every activation
  is NHWC; ``QGemm`` (com.microsoft) for the Dense 150,732 -> 512 (float output);
- ``QLinearAdd``, ``QLinearMul``, ``QLinearSigmoid`` (com.microsoft) for the gate arithmetic,
  one pass each over uint8 tensors (a quarter of the bytes of a float pass).

One ConvLSTM step, per layer (``Int8Builder.step``): ONE QLinearConv for the four gates (the
bias in it), one Transpose to gate-major and a flat Split (each gate one contiguous tensor
(1, H*W*F) in NHWC order), + R per gate (the state-only part: W_h * H + [w_ci o C; w_cf o C;
0; 0] + the border map, precomputed by the tail for the head, the peepholes only on the gates
that have them), sigmoid (i, f, o) and tanh (g and C) as QLinearSigmoid, and the cell
equations. The frame is widened to 4 channels with a Concat (Pad is ~4x slower on uint8 NHWC)
and the Conv3D shares run on 16 output channels and are sliced to 3 (QLinearConv with 3 output
channels is slower than with 16 plus the Slice, ~1.7x; ``tools/experiments/int8_ops.py``).

Exact algebra (no approximation beyond the 8-bit rounding itself):

- The frame feeds layer 1 as the raw uint8 image (scale 1/127.5, zero point 0): x/127.5 - 1 with
  zero padding is conv(W, pad0(q/127.5)) - conv(W, pad0(1)); every BatchNorm's shift likewise
  (``folding``): conv(W, pad0(s h + b)) = conv(W s, pad0(h)) + conv(W, pad0(b)). The constant
  map conv(W, pad0(.)) + bias is its interior value (the conv's int32 bias) plus a border map
  (zero inside; added with R, or alone at the zero state).
- tanh(x) = 2 sigmoid(2x) - 1: QLinearSigmoid reading x at twice its scale, output (1/256, 0),
  which read as (1/128, 128) is tanh(x). sigmoid and tanh outputs have fixed ranges.
- The dense weights' columns are permuted to the NHWC order of the Conv3D output.

The split computes the same quantized tensors as the unrolled graph, with the same scales (step
t of the unrolled graph is column t of the split), so the two agree to the last bit: the
exporter checks it over >= 100 frames like the float split. States are uint8.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import onnx
import torch
import torch.nn.functional as F

from ..runtime.stream_spec import STATE_OUTPUT_PREFIX
from .folding import FoldedSTLSTM, shift_bias_map
from .metadata import CLIP_INPUT, FRAME_INPUT, STEERING_OUTPUT
from .onnx_export import ExportError
from .onnx_graph import FLOAT, UINT8, GraphBuilder

MS_DOMAIN = "com.microsoft"
CLIP_LEN = 3
FRAME_CHANNELS = 4  # the RGB frame padded to 4 channels: QLinearConv is ~2x faster than on 3


@dataclass(frozen=True)
class QParams:
    """uint8 quantisation: value = scale * (q - zero_point)."""

    scale: float
    zero_point: int

    @staticmethod
    def from_range(lo: float, hi: float) -> QParams:
        """The uint8 parameters covering [lo, hi] (widened to hold 0 exactly)."""
        lo, hi = min(float(lo), 0.0), max(float(hi), 0.0)
        scale = max((hi - lo) / 255.0, 1e-8)
        return QParams(scale, int(np.clip(round(-lo / scale), 0, 255)))

    def scaled(self, factor: float) -> QParams:
        """The same bytes read as ``factor`` times the value."""
        return QParams(self.scale * factor, self.zero_point)

    def quantize(self, x: np.ndarray) -> np.ndarray:
        return np.clip(np.round(x / self.scale) + self.zero_point, 0, 255).astype(np.uint8)


FRAME_Q = QParams(1 / 127.5, 0)  # the raw frame: q / 127.5 (the "- 1" is in the bias)
SIGMOID_Q = QParams(1 / 256, 0)  # [0, 1)
TANH_Q = QParams(1 / 128, 128)  # [-1, 1): SIGMOID_Q's bytes after sigmoid(2x)


# ---------------------------------------------------------------- the float reference


@dataclass
class Int8Cell:
    """One layer's constants as the integer graph uses them (float; quantised when written).

    ``w_x`` acts on the raw input (the frame / 127.5, or the raw H below), ``bias`` is the
    interior value of the constant map, ``border`` (4F, H, W) the rest of it (zero inside).
    """

    filters: int
    kernel: int
    w_x: np.ndarray
    w_h: np.ndarray
    bias: np.ndarray
    border: np.ndarray
    w_cif: np.ndarray  # (2, F, H, W)
    w_co: np.ndarray  # (1, F, H, W)


def int8_cells(folded: FoldedSTLSTM) -> list[Int8Cell]:
    """The layers' constants in the integer graph's form (see the module docstring)."""
    c = folded.config
    out = []
    for li, cell in enumerate(folded.cells):
        w_x = cell.w_x.astype(np.float64)
        cin = w_x.shape[1]
        if li == 0:  # raw frame q / 127.5: x / 127.5 - 1 = that - 1
            full = cell.bias[:, None, None] - shift_bias_map(
                w_x, np.ones(cin), c.height_px, c.width_px
            )
        elif cell.bias_map is not None:
            full = cell.bias_map[0].astype(np.float64)
        else:
            shift = np.zeros(cin) if cell.in_shift is None else cell.in_shift.reshape(-1)
            full = cell.bias[:, None, None] + shift_bias_map(
                w_x, shift.astype(np.float64), c.height_px, c.width_px
            )
        bias = full[:, c.height_px // 2, c.width_px // 2]
        out.append(
            Int8Cell(
                filters=cell.filters,
                kernel=cell.kernel,
                w_x=cell.w_x,
                w_h=np.ascontiguousarray(cell.w_xh[:, cin:]),
                bias=bias.astype(np.float32),
                border=(full - bias[:, None, None]).astype(np.float32),
                w_cif=cell.w_cif,
                w_co=cell.w_co,
            )
        )
    return out


def _conv(
    x: torch.Tensor,
    w: np.ndarray,
    b: np.ndarray | None = None,
    stride: int = 1,
    pad: int | None = None,
) -> torch.Tensor:
    k = w.shape[-1]
    return F.conv2d(
        x,
        torch.from_numpy(w),
        None if b is None else torch.from_numpy(b),
        stride=stride,
        padding=k // 2 if pad is None else pad,
    )


def reference_tensors(
    folded: FoldedSTLSTM, cells: list[Int8Cell], clip: np.ndarray
) -> dict[str, torch.Tensor]:
    """Every tensor the integer graph quantises, in float (NCHW), for one clip (T, H, W, 3)
    uint8: names ``t{step}.l{layer}.{A,R1,peep,Q,R,P,ig,fc,c,pc,po,h}`` and ``z1, z2, bz, z3,
    z`` (the Conv3D shares and sums). Used to calibrate the ranges."""
    out: dict[str, torch.Tensor] = {}
    frames = torch.from_numpy(clip.astype(np.float32) / 127.5).permute(0, 3, 1, 2)
    nf = folded.config.filters
    state: list[tuple[torch.Tensor, torch.Tensor] | None] = [None] * len(cells)
    last_h = []
    for t in range(1, CLIP_LEN + 1):
        x = frames[t - 1 : t]
        for li, cell in enumerate(cells, start=1):
            k = f"t{t}.l{li}."
            border = torch.from_numpy(cell.border)[None]
            a = out[k + "A"] = _conv(x, cell.w_x, cell.bias)
            prev = state[li - 1]
            if prev is None:
                p = a + border
            else:
                h_prev, c_prev = prev
                r1 = out[k + "R1"] = _conv(h_prev, cell.w_h)
                wcif = torch.from_numpy(cell.w_cif)
                peep = torch.cat(
                    [
                        wcif[0:1] * c_prev,
                        wcif[1:2] * c_prev,
                        torch.zeros_like(c_prev),
                        torch.zeros_like(c_prev),
                    ],
                    dim=1,
                )
                out[k + "peep"] = peep
                q = out[k + "Q"] = peep + border
                r = out[k + "R"] = r1 + q
                p = a + r
            out[k + "P"] = p
            g_i, g_f, g_c, g_o = torch.split(p, nf, dim=1)
            ig = out[k + "ig"] = torch.sigmoid(g_i) * torch.tanh(g_c)
            if prev is None:
                c = ig
            else:
                fc = out[k + "fc"] = torch.sigmoid(g_f) * prev[1]
                c = fc + ig
            out[k + "c"] = c
            pc = out[k + "pc"] = torch.from_numpy(cell.w_co) * c
            po = out[k + "po"] = g_o + pc
            h = out[k + "h"] = torch.sigmoid(po) * torch.tanh(c)
            state[li - 1] = (h, c)
            x = h
        last_h.append(x)
    w3, b3, stride = folded.head_conv((True,) * CLIP_LEN)
    parts = [np.ascontiguousarray(w3[:, s * nf : (s + 1) * nf]) for s in range(CLIP_LEN)]
    z1 = out["z1"] = _conv(last_h[0], parts[0], None, stride, 0)
    z2 = out["z2"] = _conv(last_h[1], parts[1], b3, stride, 0)
    bz = out["bz"] = z1 + z2
    z3 = out["z3"] = _conv(last_h[2], parts[2], None, stride, 0)
    out["z"] = bz + z3
    return out


@dataclass
class Calibration:
    """Per-tensor float ranges (min, max) and how many calibration clips they come from.

    A range is the mean over the clips of each clip's min and max (onnxruntime's MinMax
    calibrator with ``moving_average``), not the extremes over all clips: one outlier clip
    would otherwise set the scale for every frame. On the trained edge checkpoint (200
    calibration, 200 validation clips of synthetic:3000:0) the INT8 RMSE increase went from
    +10.8 % with the extremes to +5.3 % with the means.
    """

    ranges: dict[str, tuple[float, float]] = field(default_factory=dict)
    clips: int = 0

    def qparams(self, *names: str) -> QParams:
        """The uint8 parameters of one tensor, or of one tensor that holds all of ``names``."""
        missing = [n for n in names if n not in self.ranges]
        if missing or not names:
            raise KeyError(f"no calibration range for tensor(s) {missing or names}")
        return QParams.from_range(
            min(self.ranges[n][0] for n in names), max(self.ranges[n][1] for n in names)
        )


def calibrate(folded: FoldedSTLSTM, clips: Iterable[np.ndarray]) -> Calibration:
    """Every quantised tensor's range over ``clips`` (each (T, H, W, 3) uint8, RGB): the mean of
    the per-clip minima and maxima (see ``Calibration``)."""
    cells = int8_cells(folded)
    sums: dict[str, list[float]] = {}
    n = 0
    with torch.no_grad():
        for clip in clips:
            for name, value in reference_tensors(folded, cells, clip).items():
                acc = sums.setdefault(name, [0.0, 0.0])
                acc[0] += float(value.min())
                acc[1] += float(value.max())
            n += 1
    if n == 0:
        raise ExportError("INT8 calibration needs at least one clip")
    return Calibration({k: (lo / n, hi / n) for k, (lo, hi) in sums.items()}, n)


# ---------------------------------------------------------------- the integer graph


@dataclass(frozen=True)
class QT:
    """A uint8 tensor of the graph and its quantisation."""

    name: str
    q: QParams


WEIGHT_BITS = (7, 8)
# 7-bit weights (|q| <= 63): no pair of u8 x s8 products reaches int16's limit (255 x 63 x 2 =
# 32,130), so onnxruntime's vpmaddubsw kernels (x86 AVX2 without VNNI) are exact too; 8-bit
# weights (|q| <= 127) are exact only where the CPU adds the products in int32 (VNNI, AMX, ARM).
DEFAULT_WEIGHT_BITS = 7


def weight_qmax(bits: int) -> int:
    """The largest |int8 code| of ``bits``-bit symmetric weights."""
    if bits not in WEIGHT_BITS:
        raise ExportError(f"weight_bits must be one of {WEIGHT_BITS}, found {bits}")
    return 2 ** (bits - 1) - 1


def quantize_weights(w: np.ndarray, qmax: int) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric int8 codes of ``w`` with one scale per output (first axis), |code| <= qmax."""
    scale = np.maximum(np.abs(w).reshape(w.shape[0], -1).max(axis=1), 1e-12) / float(qmax)
    shape = (-1,) + (1,) * (w.ndim - 1)
    return np.clip(np.round(w / scale.reshape(shape)), -qmax, qmax).astype(np.int8), scale


class QGraph:
    """GraphBuilder with the integer ops; scales and zero points as shared initializers."""

    def __init__(self, name: str, weight_bits: int = DEFAULT_WEIGHT_BITS):
        self.g = GraphBuilder(name)
        self.weight_qmax = weight_qmax(weight_bits)

    def _scale(self, v: float) -> str:
        v32 = np.float32(v)
        return self.g.cached(f"s:{v32!r}", lambda: self.g.const(v32, "scale"))

    def _zp(self, v: int) -> str:
        return self.g.cached(f"zp:{v}", lambda: self.g.const(np.uint8(v), "zp", np.uint8))

    def _q(self, t: QT) -> list[str]:
        return [t.name, self._scale(t.q.scale), self._zp(t.q.zero_point)]

    def const(self, value: np.ndarray, q: QParams, hint: str) -> QT:
        return QT(self.g.const(q.quantize(value), hint, np.uint8), q)

    def conv(
        self,
        x: QT,
        w: np.ndarray,
        b: np.ndarray | None,
        y: QParams,
        hint: str,
        stride: int = 1,
        pad: int | None = None,
    ) -> QT:
        """NHWC x (1, H, W, C) -> NHWC y: QLinearConv (per-output-channel int8 weights, int32
        bias) between the Transposes onnxruntime cancels."""
        k = w.shape[-1]
        pad = k // 2 if pad is None else pad
        w_q, w_scale = quantize_weights(w, self.weight_qmax)
        g = self.g
        inputs = [
            g.op("Transpose", [x.name], f"{hint}.nchw", perm=[0, 3, 1, 2]),
            self._scale(x.q.scale),
            self._zp(x.q.zero_point),
            g.const(w_q, f"{hint}.w", np.int8),
            g.const(w_scale.astype(np.float32), f"{hint}.w_scale"),
            g.const(np.zeros(w.shape[0], np.int8), f"{hint}.w_zp", np.int8),
            self._scale(y.scale),
            self._zp(y.zero_point),
        ]
        if b is not None:
            inputs.append(
                g.const(np.round(b / (x.q.scale * w_scale)).astype(np.int32), f"{hint}.b", np.int32)
            )
        out = g.op(
            "QLinearConv",
            inputs,
            hint,
            kernel_shape=[k, k],
            pads=[pad] * 4,
            strides=[stride, stride],
        )
        return QT(g.op("Transpose", [out], f"{hint}.nhwc", perm=[0, 2, 3, 1]), y)

    def binary(self, op: str, a: QT, b: QT, y: QParams, hint: str, out: str | None = None) -> QT:
        """QLinearAdd / QLinearMul (numpy broadcasting)."""
        name = self.g.op(
            op,
            [*self._q(a), *self._q(b), self._scale(y.scale), self._zp(y.zero_point)],
            hint,
            domain=MS_DOMAIN,
            out=out,
        )
        return QT(name, y)

    def add(self, a: QT, b: QT, y: QParams, hint: str, out: str | None = None) -> QT:
        return self.binary("QLinearAdd", a, b, y, hint, out)

    def mul(self, a: QT, b: QT, y: QParams, hint: str, out: str | None = None) -> QT:
        return self.binary("QLinearMul", a, b, y, hint, out)

    def sigmoid(self, a: QT, hint: str) -> QT:
        name = self.g.op(
            "QLinearSigmoid",
            [*self._q(a), self._scale(SIGMOID_Q.scale), self._zp(SIGMOID_Q.zero_point)],
            hint,
            domain=MS_DOMAIN,
        )
        return QT(name, SIGMOID_Q)

    def tanh(self, a: QT, hint: str) -> QT:
        """tanh(a) = 2 sigmoid(2a) - 1: the sigmoid of ``a`` read at twice its scale, its
        output bytes read as TANH_Q."""
        return QT(self.sigmoid(QT(a.name, a.q.scaled(2.0)), hint).name, TANH_Q)

    def reshape(self, t: QT, shape: list[int], hint: str, out: str | None = None) -> QT:
        shape_c = self.g.cached(f"shape:{shape}", lambda: self.g.const(shape, "shape", np.int64))
        return QT(self.g.op("Reshape", [t.name, shape_c], hint, out=out), t.q)


GATE_NAMES = ("i", "f", "c", "o")
DENSE_BITS = (8, 4)
DENSE4_BLOCK = 32  # inputs per 4-bit weight scale (MatMulNBits' block_size)


def pack_4bit(w: np.ndarray, block: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, K) float weights -> MatMulNBits' B (N, ceil(K / block), block / 2) uint8 (two codes
    per byte, the lower K index in the low nibble; code - 8 is the value) and its scales
    (N * ceil(K / block),): symmetric, one scale per block, K zero-padded."""
    n, k = w.shape
    blocks = -(-k // block)
    wp = np.zeros((n, blocks * block), np.float64)
    wp[:, :k] = w
    wb = wp.reshape(n, blocks, block)
    scale = np.maximum(np.abs(wb).max(axis=2), 1e-12) / 7.0
    codes = (np.clip(np.round(wb / scale[:, :, None]), -8, 7) + 8).astype(np.uint8)
    packed = codes[:, :, 0::2] | (codes[:, :, 1::2] << 4)
    return np.ascontiguousarray(packed), scale.reshape(-1).astype(np.float32)


def unpack_4bit(packed: np.ndarray, scales: np.ndarray, k: int) -> np.ndarray:
    """The float (N, K) weights MatMulNBits reads from ``pack_4bit``'s output."""
    n, blocks, half = packed.shape
    codes = np.empty((n, blocks, 2 * half), np.float64)
    codes[:, :, 0::2] = packed & 0x0F
    codes[:, :, 1::2] = packed >> 4
    w = (codes - 8) * scales.reshape(n, blocks, 1)
    return w.reshape(n, -1)[:, :k]


CONV3D_CHANNELS = 16  # the Conv3D shares computed on 16 output channels (3 used): QLinearConv
#                       runs 3 output channels slower than 16 + a Slice (experiments/int8_ops.py)


def _gates(x: np.ndarray) -> list[np.ndarray]:
    """(4F, H, W) -> four (1, H*W*F): gate k's channels as one NHWC block."""
    four_f, h, w = x.shape
    gm = x.reshape(4, four_f // 4, h, w).transpose(0, 2, 3, 1).reshape(4, 1, h * w * four_f // 4)
    return [np.ascontiguousarray(g) for g in gm]


def _nhwc_flat(x: np.ndarray) -> np.ndarray:
    """(F, H, W) -> (1, H*W*F), NHWC order."""
    f, h, w = x.shape
    return np.ascontiguousarray(x.transpose(1, 2, 0).reshape(1, h * w * f))


def _returning(value: np.ndarray) -> Callable[[], np.ndarray]:
    return lambda: value


Gates = list[QT]  # the four gate tensors (1, H*W*F) (NHWC order), order i, f, c, o


class Int8Builder:
    """Writes the steps, the recurrent precompute and the head of the integer graphs.

    Every gate is its own tensor (1, H*W*F) from the convolution on (one Transpose and one
    Split per convolution output), so the state-only pre-activations R are four states and the
    peepholes touch only the gates that have them (i, f).

    Convolutions are shared where their input is: the frame's layer-1 convolution is the same
    for every step of a frame (one scale for all three), and the H of layer l at step t feeds
    both layer l+1's W_x at step t and layer l's W_h at step t+1, so ONE QLinearConv computes
    both (``fused``: their 8F output channels share one scale).
    """

    def __init__(
        self,
        folded: FoldedSTLSTM,
        cal: Calibration,
        name: str,
        dense_bits: int = 8,
        weight_bits: int = DEFAULT_WEIGHT_BITS,
    ):
        if dense_bits not in DENSE_BITS:
            raise ExportError(f"dense_bits must be one of {DENSE_BITS}, found {dense_bits}")
        self.folded, self.cal, self.dense_bits = folded, cal, dense_bits
        self.c = folded.config
        self.cells = int8_cells(folded)
        self.qg = QGraph(name, weight_bits)
        self.hw = self.c.height_px * self.c.width_px
        self._consts: dict[str, QT] = {}

    # -- constants, once per graph, quantised over their own range
    def _const(self, key: str, make: Callable[[], np.ndarray]) -> QT:
        if key not in self._consts:
            value = make()
            q = QParams.from_range(float(value.min()), float(value.max()))
            self._consts[key] = self.qg.const(value, q, key)
        return self._consts[key]

    def border(self, li: int) -> Gates:
        key = f"l{li}.border_"
        if key + GATE_NAMES[0] not in self._consts:
            for g, value in zip(GATE_NAMES, _gates(self.cells[li - 1].border), strict=True):
                self._const(key + g, _returning(value))
        return [self._consts[key + g] for g in GATE_NAMES]

    def w_peep(self, li: int, gate: int) -> QT:
        """w_ci (gate 0), w_cf (gate 1) or w_co (gate 3) of layer li, (1, H*W*F)."""
        cell = self.cells[li - 1]
        return self._const(
            f"l{li}.w_c{GATE_NAMES[gate]}",
            lambda: _nhwc_flat(cell.w_co[0] if gate == 3 else cell.w_cif[gate]),
        )

    def q(self, *names: str) -> QParams:
        return self.cal.qparams(*names)

    def _int64(self, hint: str, value: int) -> str:
        """A one-element int64 initializer (Slice's starts, ends, axes), once per graph."""
        g = self.qg.g
        return g.cached(f"{hint}:{value}", lambda: g.const([value], hint, np.int64))

    # -- layouts
    def nhwc(self, h: QT, hint: str) -> QT:
        """(1, H*W*F) -> (1, H, W, F) (a free reshape) for a convolution."""
        return self.qg.reshape(h, [1, self.c.height_px, self.c.width_px, self.c.filters], hint)

    def gate_major(self, a: QT, parts: int, hint: str) -> list[Gates]:
        """NHWC (1, H, W, parts*4F) -> ``parts`` lists of four gate tensors (1, H*W*F): one
        Transpose to gate-major, then a flat Split (onnxruntime would push the Transpose
        through a Split on (4, H*W, F) and split pixel-major instead, 2-3x slower)."""
        f, g = self.c.filters, self.qg.g
        x = self.qg.reshape(a, [self.hw, 4 * parts, f], hint + ".pix")
        gm = g.op("Transpose", [x.name], hint + ".gm", perm=[1, 0, 2])
        flat = self.qg.reshape(QT(gm, a.q), [4 * parts, self.hw * f], hint + ".flat")
        names = g.ops("Split", [flat.name], hint + ".gate", 4 * parts, axis=0)
        return [[QT(n, a.q) for n in names[4 * p : 4 * p + 4]] for p in range(parts)]

    # -- convolutions
    def frame_conv(self, frame: str, hint: str) -> Gates:
        """Layer 1's W_x * frame + bias, per gate: the frame padded to 4 channels (zero)."""
        g, c = self.qg.g, self.c
        zeros = g.cached(
            "frame_zeros",
            lambda: g.const(
                np.zeros((1, c.height_px, c.width_px, FRAME_CHANNELS - 3), np.uint8),
                "frame_zeros",
                np.uint8,
            ),
        )
        x = QT(g.op("Concat", [frame, zeros], hint + ".frame4", axis=3), FRAME_Q)  # Pad: ~4x slower
        cell = self.cells[0]
        w = np.concatenate(
            [
                cell.w_x,
                np.zeros((cell.w_x.shape[0], FRAME_CHANNELS - 3, *cell.w_x.shape[2:]), np.float32),
            ],
            axis=1,
        )
        a = self.qg.conv(
            x, w, cell.bias, self.q(*(f"t{t}.l1.A" for t in range(1, CLIP_LEN + 1))), hint
        )
        return self.gate_major(a, 1, hint)[0]

    def fused(self, t: int, li: int, h: QT) -> tuple[Gates | None, Gates | None]:
        """The one convolution of step t's H of layer li: (layer li+1's W_x * H + bias for
        step t, layer li's W_h * H for step t+1), each per gate or None where there is none
        (no layer above; no step after)."""
        above, later = li < self.c.layers, t < CLIP_LEN
        ws, bs, names = [], [], []
        if above:
            nxt = self.cells[li]
            ws.append(nxt.w_x)
            bs.append(nxt.bias)
            names.append(f"t{t}.l{li + 1}.A")
        if later:
            cell = self.cells[li - 1]
            ws.append(cell.w_h)
            bs.append(np.zeros(cell.w_h.shape[0], np.float32))
            names.append(f"t{t + 1}.l{li}.R1")
        k = f"t{t}.l{li}.X"
        y = self.qg.conv(
            self.nhwc(h, k + ".in"), np.concatenate(ws), np.concatenate(bs), self.q(*names), k
        )
        parts = self.gate_major(y, len(ws), k)
        return (parts[0] if above else None), (parts[-1] if later else None)

    def recurrent(
        self, t: int, li: int, r1: Gates, c: QT, out: Sequence[str] | None = None
    ) -> Gates:
        """Step t's state-only pre-activations R of layer li, per gate, from W_h * H and C of
        step t-1: W_h * H + [w_ci o C; w_cf o C; 0; 0] + border (the peepholes on i, f only)."""
        k, qg = f"t{t}.l{li}.", self.qg
        border = self.border(li)
        rs = []
        for gi, gate in enumerate(GATE_NAMES):
            hint, dst = f"{k}R_{gate}", None if out is None else out[gi]
            if gi < 2:
                peep = qg.mul(self.w_peep(li, gi), c, self.q(k + "peep"), f"{k}peep_{gate}")
                q = qg.add(peep, border[gi], self.q(k + "Q"), f"{k}Q_{gate}")
                rs.append(qg.add(r1[gi], q, self.q(k + "R"), hint, out=dst))
            else:
                rs.append(qg.add(r1[gi], border[gi], self.q(k + "R"), hint, out=dst))
        return rs

    def step(
        self,
        t: int,
        li: int,
        a: Gates,
        rec: Gates | None,
        c_prev: QT | None,
        out_c: str | None = None,
    ) -> tuple[QT, QT]:
        """The cell of layer li at step t from its per-gate W_x * X + bias ``a``: (H, C), each
        (1, H*W*F). ``rec`` is R per gate and ``c_prev`` C_{t-1}, None at the zero state (where
        the border map is added instead)."""
        k, qg = f"t{t}.l{li}.", self.qg
        extra = self.border(li) if rec is None else rec

        def pre(gi: int) -> QT:  # the gate's pre-activation P = W_x * X + bias + R (or border)
            return qg.add(a[gi], extra[gi], self.q(k + "P"), f"{k}P_{GATE_NAMES[gi]}")

        g_i, g_c, g_o = pre(0), pre(2), pre(3)
        ig = qg.mul(
            qg.sigmoid(g_i, k + "i"),
            qg.tanh(g_c, k + "tanh_g"),
            self.q(k + "ig"),
            k + "ig",
            out=None if c_prev is not None else out_c,
        )
        if c_prev is None:  # the zero state: no forget term, its gate is not computed
            c = ig
        else:
            fc = qg.mul(qg.sigmoid(pre(1), k + "f"), c_prev, self.q(k + "fc"), k + "fc")
            c = qg.add(fc, ig, self.q(k + "c"), k + "c", out=out_c)
        pc = qg.mul(self.w_peep(li, 3), c, self.q(k + "pc"), k + "pc")
        o = qg.sigmoid(qg.add(g_o, pc, self.q(k + "po"), k + "po"), k + "o")
        h = qg.mul(o, qg.tanh(c, k + "tanh_c"), self.q(k + "h"), k + "h")
        return h, c

    def conv3d_part(self, step: int, h: QT, name: str, out: str | None = None) -> QT:
        """Step ``step``'s (1-based) share of the Conv3D (+ pool) over the last layer's H
        (1, H', W', 3); the bias with step 2's. Computed on CONV3D_CHANNELS output channels
        (the rest zero weights), then sliced."""
        w, b, stride = self.folded.head_conv((True,) * CLIP_LEN)
        nf, g = self.c.filters, self.qg.g
        part = np.ascontiguousarray(w[:, (step - 1) * nf : step * nf])
        o = part.shape[0]
        wide = max(o, CONV3D_CHANNELS)
        part = np.concatenate([part, np.zeros((wide - o, *part.shape[1:]), part.dtype)])
        bias = None if step != 2 else np.concatenate([b, np.zeros(wide - o, b.dtype)])
        z = self.qg.conv(
            self.nhwc(h, f"{name}.in"),
            part,
            bias,
            self.q(name),
            name + ".wide",
            stride=stride,
            pad=0,
        )
        if wide == o:
            name_out = g.op("Identity", [z.name], name, out=out) if out is not None else z.name
            return QT(name_out, z.q)
        consts = [
            self._int64(f"z_slice.{k}", v) for k, v in (("start", 0), ("end", o), ("axis", 3))
        ]
        return QT(g.op("Slice", [z.name, *consts], name, out=out), z.q)

    def dense(self, z: QT) -> str:
        """The Conv3D output (1, H', W', 3) -> Dense (float out) -> LeakyReLU -> Dense ->
        steering_deg. The Dense is QGemm on int8 weights (one scale per output), or with
        ``dense_bits`` 4 MatMulNBits on 4-bit weights (one scale per DENSE4_BLOCK inputs of
        an output; int8 arithmetic, accuracy_level 4) over the dequantised Conv3D output: half
        the weight bytes of the layer that reads the most memory per frame."""
        g, f = self.qg.g, self.folded
        flat = self.qg.reshape(z, [1, -1], "flat")
        w = f.dense_w  # (units, 3 * H' * W'), NCHW flatten order -> NHWC order
        units = w.shape[0]
        _, _, hp, wp = z_shape(self.folded)
        w = w.reshape(units, -1, hp, wp).transpose(0, 2, 3, 1).reshape(units, -1)
        if self.dense_bits == 4:
            x = g.op("DequantizeLinear", self.qg._q(flat), "flat_f")
            packed, scales = pack_4bit(w, DENSE4_BLOCK)
            d = g.op(
                "MatMulNBits",
                [
                    x,
                    g.const(packed, "dense.w4", np.uint8),
                    g.const(scales, "dense.w4_scale"),
                    "",
                    "",
                    g.const(f.dense_b.astype(np.float32), "dense.b"),
                ],
                "dense",
                domain=MS_DOMAIN,
                K=w.shape[1],
                N=units,
                bits=4,
                block_size=DENSE4_BLOCK,
                accuracy_level=4,
            )
        else:
            w_q, w_scale = quantize_weights(w, self.qg.weight_qmax)
            bias = np.round(f.dense_b / (z.q.scale * w_scale)).astype(np.int32)
            d = g.op(
                "QGemm",
                [
                    *self.qg._q(flat),
                    g.const(w_q, "dense.w", np.int8),
                    g.const(w_scale.astype(np.float32), "dense.w_scale"),
                    g.const(np.zeros(units, np.int8), "dense.w_zp", np.int8),
                    g.const(bias, "dense.b", np.int32),
                ],
                "dense",
                domain=MS_DOMAIN,
                transB=1,
            )
        d = g.op("LeakyRelu", [d], "dense_act", alpha=float(self.c.leaky_slope))
        return g.op(
            "Gemm",
            [d, g.const(f.out_w, "out.w"), g.const(f.out_b, "out.b")],
            "out",
            transB=1,
            out=STEERING_OUTPUT,
        )

    def build(self, doc: str) -> onnx.ModelProto:
        m = self.qg.g.build(doc)
        m.opset_import.append(onnx.helper.make_opsetid(MS_DOMAIN, 1))
        return m


# ---------------------------------------------------------------- the three graphs


def z_shape(folded: FoldedSTLSTM) -> list[int]:
    """The Conv3D (+ pool) output, NCHW: (1, 3, H', W')."""
    w, _, stride = folded.head_conv((True,) * CLIP_LEN)
    k, c = w.shape[-1], folded.config
    return [1, w.shape[0], (c.height_px - k) // stride + 1, (c.width_px - k) // stride + 1]


def _check(folded: FoldedSTLSTM) -> None:
    if folded.config.clip_len != CLIP_LEN:
        raise ExportError(
            f"the INT8 ST-LSTM needs clip_len {CLIP_LEN}, found {folded.config.clip_len}"
        )


def _r_names(prefix: str, li: int) -> list[str]:
    return [f"{prefix}_r{li}{g}" for g in GATE_NAMES]


def int8_state_shapes(folded: FoldedSTLSTM) -> dict[str, list[int]]:
    """The INT8 split's uint8 states (NHWC order, flat): C (1, H*W*F), R per gate
    ``a_r{l}{g}``/``b_r{l}{g}`` (1, H*W*F) (the state-only pre-activations of the next
    column-2 step / of the head's step), the Conv3D partial sums (1, H', W', 3)."""
    c = folded.config
    hw, nf = c.height_px * c.width_px, c.filters
    shapes: dict[str, list[int]] = {}
    for li in range(1, c.layers + 1):
        shapes[f"a_c{li}"] = shapes[f"b_c{li}"] = [1, hw * nf]
        for name in _r_names("a", li) + _r_names("b", li):
            shapes[name] = [1, hw * nf]
    _, o, hp, wp = z_shape(folded)
    shapes["a_z"] = shapes["b_z"] = [1, hp, wp, o]
    return shapes


def int8_head_state_names(layers: int) -> list[str]:
    return [n for li in range(1, layers + 1) for n in (*_r_names("b", li), f"b_c{li}")] + ["b_z"]


def int8_tail_state_names(layers: int) -> list[str]:
    return [n for li in range(1, layers + 1) for n in (*_r_names("a", li), f"a_c{li}")] + ["a_z"]


def _column(
    b: Int8Builder,
    t: int,
    frame_a: Gates,
    recs: Sequence[Gates | None],
    c_prevs: Sequence[QT | None],
    c_out: Sequence[str | None],
) -> tuple[list[tuple[QT, Gates | None]], QT]:
    """Step t through every layer from layer 1's ``frame_a``: per layer (C, W_h * H for step
    t+1 or None), and the last layer's H."""
    out: list[tuple[QT, Gates | None]] = []
    a = frame_a
    h = frame_a[0]
    for li in range(1, b.c.layers + 1):
        h, c = b.step(t, li, a, recs[li - 1], c_prevs[li - 1], c_out[li - 1])
        a_above, r1 = b.fused(t, li, h) if (li < b.c.layers or t < CLIP_LEN) else (None, None)
        out.append((c, r1))
        a = a_above if a_above is not None else a
    return out, h


def _r1(col: list[tuple[QT, Gates | None]], li: int) -> tuple[Gates, QT]:
    """(W_h * H per gate, C) of layer li from a column that has a next step."""
    c, r1 = col[li - 1]
    if r1 is None:
        raise ExportError(f"layer {li}: no W_h * H computed for a next step")
    return r1, c


def build_int8_unrolled(
    folded: FoldedSTLSTM,
    cal: Calibration,
    dense_bits: int = 8,
    weight_bits: int = DEFAULT_WEIGHT_BITS,
) -> onnx.ModelProto:
    """clip_u8 (1, 3, H, W, 3) -> steering_deg: three steps from the zero state, the head."""
    _check(folded)
    c = folded.config
    b = Int8Builder(folded, cal, f"stlstm_{c.preset}_int8_unrolled", dense_bits, weight_bits)
    g = b.qg.g
    clip = g.input(CLIP_INPUT, UINT8, [1, CLIP_LEN, c.height_px, c.width_px, 3])
    frames = g.ops("Split", [clip], "frame", CLIP_LEN, axis=1)
    recs: list[Gates | None] = [None] * c.layers
    c_prevs: list[QT | None] = [None] * c.layers
    last_h = []
    for t, frame in enumerate(frames, start=1):
        f = b.qg.reshape(QT(frame, FRAME_Q), [1, c.height_px, c.width_px, 3], f"t{t}.frame")
        col, h = _column(b, t, b.frame_conv(f.name, f"t{t}.l1.A"), recs, c_prevs, [None] * c.layers)
        if t < CLIP_LEN:
            recs = [b.recurrent(t + 1, li, *_r1(col, li)) for li in range(1, c.layers + 1)]
            c_prevs = [cc for cc, _ in col]
        last_h.append(h)
    bz = b.qg.add(
        b.conv3d_part(1, last_h[0], "z1"), b.conv3d_part(2, last_h[1], "z2"), b.q("bz"), "bz"
    )
    z = b.qg.add(bz, b.conv3d_part(3, last_h[2], "z3"), b.q("z"), "z")
    b.dense(z)
    g.output(STEERING_OUTPUT, FLOAT, [1, 1])
    return b.build(f"ST-LSTM {c.preset}, INT8 (integer kernels), unrolled over 3 steps")


def build_int8_head(
    folded: FoldedSTLSTM,
    cal: Calibration,
    dense_bits: int = 8,
    weight_bits: int = DEFAULT_WEIGHT_BITS,
) -> onnx.ModelProto:
    """frame_u8 + b_r{l}{g}, b_c{l}, b_z -> steering_deg: step 3 of every layer, its Conv3D
    share plus b_z, the dense head."""
    _check(folded)
    c = folded.config
    b = Int8Builder(folded, cal, f"stlstm_{c.preset}_int8_stream_head", dense_bits, weight_bits)
    g = b.qg.g
    shapes = int8_state_shapes(folded)
    frame = g.input(FRAME_INPUT, UINT8, [1, c.height_px, c.width_px, 3])
    recs: list[Gates | None] = []
    c_prevs: list[QT | None] = []
    for li in range(1, c.layers + 1):
        q_r = b.q(f"t3.l{li}.R")
        recs.append([QT(g.input(n, UINT8, shapes[n]), q_r) for n in _r_names("b", li)])
        c_in = g.input(f"b_c{li}", UINT8, shapes[f"b_c{li}"])
        c_prevs.append(QT(c_in, b.q(f"t2.l{li}.c")))
    bz = QT(g.input("b_z", UINT8, shapes["b_z"]), b.q("bz"))
    _, h = _column(b, 3, b.frame_conv(frame, "t3.l1.A"), recs, c_prevs, [None] * c.layers)
    z = b.qg.add(bz, b.conv3d_part(3, h, "z3"), b.q("z"), "z")
    b.dense(z)
    g.output(STEERING_OUTPUT, FLOAT, [1, 1])
    return b.build(f"ST-LSTM {c.preset}, INT8 streaming head (see stlstm.export.int8_split)")


def build_int8_tail(
    folded: FoldedSTLSTM, cal: Calibration, weight_bits: int = DEFAULT_WEIGHT_BITS
) -> onnx.ModelProto:
    """frame_u8 + a_r{l}{g}, a_c{l}, a_z -> next_a_* (column 1 over the frame, and R of the
    next frame's column-2 step), next_b_* (column 2, R of the head's step 3, and b_z)."""
    _check(folded)
    c = folded.config
    b = Int8Builder(folded, cal, f"stlstm_{c.preset}_int8_stream_tail", weight_bits=weight_bits)
    g = b.qg.g
    n = STATE_OUTPUT_PREFIX
    shapes = int8_state_shapes(folded)
    layers = range(1, c.layers + 1)
    frame = g.input(FRAME_INPUT, UINT8, [1, c.height_px, c.width_px, 3])
    a_r: list[Gates | None] = [
        [QT(g.input(name, UINT8, shapes[name]), b.q(f"t2.l{li}.R")) for name in _r_names("a", li)]
        for li in layers
    ]
    a_c = [QT(g.input(f"a_c{li}", UINT8, shapes[f"a_c{li}"]), b.q(f"t1.l{li}.c")) for li in layers]
    a_z = QT(g.input("a_z", UINT8, shapes["a_z"]), b.q("z1"))
    a1 = b.frame_conv(frame, "l1.A")  # the same for both columns
    col_a, h_a = _column(
        b, 1, a1, [None] * c.layers, [None] * c.layers, [f"{n}a_c{li}" for li in layers]
    )
    col_b, h_b = _column(b, 2, a1, a_r, a_c, [f"{n}b_c{li}" for li in layers])
    for li in layers:
        b.recurrent(2, li, *_r1(col_a, li), out=[n + r for r in _r_names("a", li)])
        b.recurrent(3, li, *_r1(col_b, li), out=[n + r for r in _r_names("b", li)])
    b.conv3d_part(1, h_a, "z1", out=f"{n}a_z")
    b.qg.add(a_z, b.conv3d_part(2, h_b, "z2"), b.q("bz"), "bz", out=f"{n}b_z")
    for name in int8_tail_state_names(c.layers) + int8_head_state_names(c.layers):
        g.output(f"{n}{name}", UINT8, shapes[name])
    return b.build(f"ST-LSTM {c.preset}, INT8 streaming tail (see stlstm.export.int8_split)")


def build_int8(
    folded: FoldedSTLSTM,
    cal: Calibration,
    dense_bits: int = 8,
    weight_bits: int = DEFAULT_WEIGHT_BITS,
) -> tuple[onnx.ModelProto, onnx.ModelProto, onnx.ModelProto]:
    """(unrolled, head, tail), each checked by onnx.checker (no contract yet); ``dense_bits``
    8 or 4 (see ``Int8Builder.dense``); ``weight_bits`` 7 (exact on every CPU) or 8 (exact only
    where the CPU adds u8 x s8 products in int32: see ``WEIGHT_BITS``)."""
    graphs = (
        build_int8_unrolled(folded, cal, dense_bits, weight_bits),
        build_int8_head(folded, cal, dense_bits, weight_bits),
        build_int8_tail(folded, cal, weight_bits),
    )
    for m in graphs:
        onnx.checker.check_model(m)
    return graphs

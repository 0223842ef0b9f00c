"""The model contract: what an exported ONNX model says about itself in ``metadata_props``.

The exporter (``stlstm.export``) writes it; the runtime reads it and refuses a model without it,
or whose contract contradicts the graph. Everything the preprocessor and the loop need to know
about a model (input size, colour order, layout, clip length, frame rate, units) comes from here,
never from a constant that could drift from the file.

Plain data only (numpy-free, torch-free): both sides import it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version

from .angle import AngleConvention, AngleError
from .config import Range
from .errors import StlstmError

CONTRACT_VERSION = "1"
KEY_PREFIX = "stlstm."

INPUT_LAYOUT_CLIP = "NTHWC"  # (batch=1, time=clip_len, height, width, channels=3), uint8
INPUT_LAYOUT_FRAME = "NHWC"  # streaming graphs: one frame (1, H, W, 3), uint8
COLOR_ORDER = "RGB"
RESIZE_INTERPS = ("area", "linear", "nearest")  # preprocess.py maps each to OpenCV's flag
# The model's frame rate is the command rate on the bus: a deadline every period.
FRAME_RATE_HZ = Range(0.1, 200, unit="Hz")

# Graph kinds: the single unrolled reference graph, and the two halves of the streaming split
# (docs/design.md, "Streaming without waiting for three steps").
GRAPH_UNROLLED = "unrolled"
GRAPH_STREAM_HEAD = "stream_head"  # critical path: last ConvLSTM step + Conv3D + dense head
GRAPH_STREAM_TAIL = "stream_tail"  # after the command is sent: the columns the next windows need


class ContractError(StlstmError, ValueError):
    """A model file whose contract is missing, malformed or contradicts its graph."""


def package_version() -> str:
    """The installed stlstm distribution's version."""
    try:
        return version("stlstm")
    except PackageNotFoundError:
        return "0.0.0+unknown"


@dataclass(frozen=True)
class ModelContract:
    """Everything the runtime needs to feed a model and interpret its output.

    Image geometry: a source frame (any size) is cropped by ``crop_top_frac`` /
    ``crop_bottom_frac`` of its height, then resized to ``input_width_px`` x ``input_height_px``
    with ``resize_interp`` (an OpenCV name: "area", "linear"), in ``color_order`` channel order.

    The output's meaning (``core.angle``): ``steering_quantity`` (the steering-wheel or
    the road-wheel angle: what the training labels were), ``steering_units`` ("deg"),
    ``steering_sign`` ("positive_left", ISO 8855). The runtime puts only the DBC's quantity on
    the bus: a model of another quantity needs an explicit steering ratio, or is refused.
    """

    model: str  # "stlstm" | "hotz" | "pilotnet"
    preset: str
    input_name: str
    input_layout: str
    input_height_px: int
    input_width_px: int
    color_order: str
    clip_len: int
    frame_rate_hz: float
    output_name: str
    steering_units: str  # always "deg"
    steering_quantity: str  # "steering_wheel_angle" | "road_wheel_angle"
    steering_sign: str  # always "positive_left"
    steering_min_deg: float
    steering_max_deg: float
    graph_kind: str = GRAPH_UNROLLED
    crop_top_frac: float = 0.0
    crop_bottom_frac: float = 0.0
    resize_interp: str = "area"
    train_data: str = ""
    val_rmse_deg: float = float("nan")
    val_mae_deg: float = float("nan")
    checkpoint_sha256: str = ""
    # sha256 of the file's serialized graph (ModelProto field 7: the weights and the ops),
    # which is what a file's own metadata can carry about itself; the runtime refuses a model
    # without it, or whose graph does not hash to it (runtime/model_file.py).
    graph_sha256: str = ""
    package_version: str = ""
    opset: int = 0
    quantization: str = "fp32"  # "fp32" | "int8-qdq" | "int8-qlinear"
    # INT8 weight codes: 7 (|q| <= 64: exact on every CPU) or 8 (exact only where the CPU adds
    # u8 x s8 products in int32: VNNI, AMX, ARM dot product; see runtime/core/cpu.py). 0: not
    # stated (fp32, or an INT8 file from before this field: 8-bit weights).
    int8_weight_bits: int = 0
    # The start-up numeric self-test (runtime/selftest.py): ``selftest_clips`` clips generated
    # from ``selftest_seed`` (portable integer arithmetic, no RNG library), the fp32 graph's
    # outputs on them (comma-separated degrees), and the largest deviation allowed on any CPU.
    # Carried by the unrolled file only; 0 clips: no self-test (an older export).
    selftest_seed: int = 0
    selftest_clips: int = 0
    selftest_ref_deg: str = ""
    selftest_tol_deg: float = 0.0
    # Streaming split: file names (relative to the unrolled model) of its two halves, if exported.
    stream_head_file: str = ""
    stream_tail_file: str = ""
    contract_version: str = CONTRACT_VERSION
    extra: dict[str, str] = field(default_factory=dict)

    def to_metadata(self) -> dict[str, str]:
        """The ``metadata_props`` key/value strings, keys prefixed with ``stlstm.``."""
        out: dict[str, str] = {}
        for f in dataclasses.fields(self):
            if f.name == "extra" or (f.name == "graph_sha256" and not self.graph_sha256):
                continue  # no hash yet: written by export/metadata.write_contract
            out[KEY_PREFIX + f.name] = str(getattr(self, f.name))
        for k, v in self.extra.items():
            out[KEY_PREFIX + "extra." + k] = str(v)
        return out

    @classmethod
    def from_metadata(cls, props: dict[str, str], source: str = "model") -> ModelContract:
        """Parse ``metadata_props``; raises ContractError naming the missing or bad key."""
        if not any(k.startswith(KEY_PREFIX) for k in props):
            raise ContractError(
                f"{source}: no stlstm contract in its ONNX metadata_props "
                f"(expected keys '{KEY_PREFIX}*'; export it with stlstm-export)"
            )
        kwargs: dict[str, object] = {}
        extra: dict[str, str] = {}
        types = {f.name: f for f in dataclasses.fields(cls)}
        for key, raw in props.items():
            if not key.startswith(KEY_PREFIX):
                continue
            name = key[len(KEY_PREFIX) :]
            if name.startswith("extra."):
                extra[name[len("extra.") :]] = raw
                continue
            if name not in types:
                continue  # a newer writer's key: ignore rather than refuse
            kwargs[name] = _parse_field(types[name], raw, key, source)
        missing = [
            f.name
            for f in dataclasses.fields(cls)
            if f.name not in kwargs
            and f.default is dataclasses.MISSING
            and f.default_factory is dataclasses.MISSING
        ]
        if missing:
            why = (
                " (the model does not say what angle it predicts: exported before the angle "
                "convention; re-export it from a checkpoint that states its quantity)"
                if "steering_quantity" in missing
                else ""
            )
            raise ContractError(
                f"{source}: contract incomplete, missing "
                + ", ".join(KEY_PREFIX + m for m in missing)
                + why
            )
        # The values are parsed per field type above (_parse_field); mypy sees them as object.
        contract = cls(**kwargs, extra=extra)  # type: ignore[arg-type]
        contract.validate(source)
        return contract

    def validate(self, source: str = "model") -> None:
        """Check the values are ones this runtime understands; raises ContractError."""
        if self.contract_version != CONTRACT_VERSION:
            raise ContractError(
                f"{source}: contract version {self.contract_version!r}, "
                f"this runtime reads {CONTRACT_VERSION!r}"
            )
        if self.color_order not in ("RGB", "BGR"):
            raise ContractError(
                f"{source}: color_order must be RGB or BGR, found {self.color_order!r}"
            )
        if self.input_layout not in (INPUT_LAYOUT_CLIP, INPUT_LAYOUT_FRAME):
            raise ContractError(f"{source}: unknown input_layout {self.input_layout!r}")
        try:
            self.steering_convention.check(f"{source}: contract")
        except AngleError as exc:
            raise ContractError(str(exc)) from None
        if self.input_height_px <= 0 or self.input_width_px <= 0 or self.clip_len <= 0:
            raise ContractError(f"{source}: non-positive input size or clip length")
        if not FRAME_RATE_HZ.contains(self.frame_rate_hz):
            raise ContractError(
                f"{source}: {KEY_PREFIX}frame_rate_hz {self.frame_rate_hz!r}: "
                f"allowed {FRAME_RATE_HZ} (the command rate on the bus)"
            )
        for name in ("steering_min_deg", "steering_max_deg"):
            if not math.isfinite(getattr(self, name)):
                raise ContractError(
                    f"{source}: {KEY_PREFIX}{name} must be finite, found {getattr(self, name)!r}"
                )
        if not 0.0 <= self.crop_top_frac + self.crop_bottom_frac < 1.0:
            raise ContractError(f"{source}: crop fractions must leave part of the frame")
        if self.resize_interp not in RESIZE_INTERPS:
            raise ContractError(
                f"{source}: resize_interp must be one of {', '.join(RESIZE_INTERPS)}, "
                f"found {self.resize_interp!r}"
            )
        if self.graph_kind not in (GRAPH_UNROLLED, GRAPH_STREAM_HEAD, GRAPH_STREAM_TAIL):
            raise ContractError(f"{source}: unknown graph_kind {self.graph_kind!r}")

    @property
    def steering_convention(self) -> AngleConvention:
        """What the model's output means: quantity, unit, sign."""
        return AngleConvention(self.steering_quantity, self.steering_units, self.steering_sign)


# What one ONNX file of a model says about itself. Every other field describes the model (its
# preprocessing, output, origin) and must be the same in the unrolled graph and its streaming
# halves: the one list the runtime's loader and the exporter's verification both check. A new
# field that differs per file goes here ("graph_sha256": each file's own hash).
PER_GRAPH_FIELDS = frozenset(
    {
        "graph_kind",
        "input_name",
        "input_layout",
        "quantization",
        "stream_head_file",
        "stream_tail_file",
        "extra",
        "graph_sha256",
        "selftest_seed",
        "selftest_clips",
        "selftest_ref_deg",
        "selftest_tol_deg",
    }
)
SPLIT_SHARED_FIELDS = tuple(
    f.name for f in dataclasses.fields(ModelContract) if f.name not in PER_GRAPH_FIELDS
)


def check_same_model(unrolled: ModelContract, part: ModelContract, source: str) -> None:
    """A streaming half's contract (read from ``source``) must agree with its unrolled model's
    on every field of ``SPLIT_SHARED_FIELDS``; raises ContractError naming the first that
    does not."""
    for name in SPLIT_SHARED_FIELDS:
        mine, theirs = getattr(unrolled, name), getattr(part, name)
        both_nan = (
            isinstance(mine, float)
            and isinstance(theirs, float)
            and math.isnan(mine)
            and math.isnan(theirs)
        )  # e.g. no validation metric in either
        if mine != theirs and not both_nan:
            raise ContractError(
                f"{source}: contract {name}={theirs!r} contradicts the unrolled model's {mine!r}"
            )


def _parse_field(f: dataclasses.Field, raw: str, key: str, source: str) -> object:
    kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    try:
        if kind == "int":
            return int(raw)
        if kind == "float":
            return float(raw)
        return raw
    except ValueError:
        raise ContractError(f"{source}: metadata {key}={raw!r} is not a valid {kind}") from None

"""One meaning of the steering angle (docs/design.md, "One meaning of the angle").

The bus carries the quantity ``steering.dbc`` defines for ``STEERING_CMD.STEER_ANGLE_CMD``: the
**steering-wheel angle in degrees, positive = left** (counter-clockwise, ISO 8855; openpilot's
``steeringAngleDeg``). The DBC states it once, in the signal's unit and its attributes
``SteeringQuantity`` and ``SteeringSign``; :func:`dbc_convention` reads them.

Every data loader converts its labels to degrees, positive = left, and says which quantity they
are (``Drive.steering_quantity``): the steering-wheel angle (comma.ai, Udacity CH2, the synthetic
drive) or the road-wheel angle (the Udacity simulator). A checkpoint, its ``metrics.json`` and the
ONNX contract carry quantity, unit and sign (:class:`AngleConvention`). Conversions are explicit,
never implied: between the two quantities only with a stated steering ratio
(steering-wheel angle = ratio x road-wheel angle, :func:`conversion_factor`), else refused.

Plain data, no numpy / torch / cantools: every side imports it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import EXIT_FAILURE, EXIT_USAGE, StlstmError

STEERING_WHEEL = "steering_wheel_angle"
ROAD_WHEEL = "road_wheel_angle"
QUANTITIES = (STEERING_WHEEL, ROAD_WHEEL)
UNIT_DEG = "deg"
SIGN_LEFT = "positive_left"  # counter-clockwise seen from above, ISO 8855

# The DBC attributes of STEER_ANGLE_CMD that state its quantity and sign.
DBC_QUANTITY_ATTRIBUTE = "SteeringQuantity"
DBC_SIGN_ATTRIBUTE = "SteeringSign"

_WORDS = {STEERING_WHEEL: "steering-wheel angle", ROAD_WHEEL: "road-wheel angle"}


class AngleError(StlstmError, ValueError):
    """Angles that mean different things, or a convention this project does not know.

    Raised where the flags (``--steering-ratio``, ``--max-angle-deg``) do not fit the model and
    the DBC: a usage error (exit status 2); :class:`DbcAngleError` is the DBC's own (1)."""

    exit_status = EXIT_USAGE


@dataclass(frozen=True)
class AngleConvention:
    """What a steering value means: quantity, unit, sign."""

    quantity: str
    unit: str = UNIT_DEG
    sign: str = SIGN_LEFT

    def check(self, source: str) -> AngleConvention:
        """``self`` when quantity, unit and sign are ones this project uses; else AngleError."""
        if self.quantity not in QUANTITIES:
            found = repr(self.quantity) if self.quantity else "none"
            raise AngleError(
                f"{source}: steering quantity must be one of {', '.join(QUANTITIES)}, found {found}"
            )
        if self.unit != UNIT_DEG:
            raise AngleError(f"{source}: steering unit must be {UNIT_DEG!r}, found {self.unit!r}")
        if self.sign != SIGN_LEFT:
            raise AngleError(
                f"{source}: steering sign must be {SIGN_LEFT!r} (ISO 8855), found {self.sign!r}"
            )
        return self

    def describe(self) -> str:
        """E.g. "steering-wheel angle (deg, positive = left)"."""
        sign = "positive = left" if self.sign == SIGN_LEFT else self.sign
        return (
            f"{_WORDS.get(self.quantity, self.quantity or 'unstated quantity')} "
            f"({self.unit}, {sign})"
        )

    def as_dict(self) -> dict[str, str]:
        """The three fields under the keys metrics.json and stlstm-data use."""
        return {"quantity": self.quantity, "unit": self.unit, "sign": self.sign}


def check_steering_ratio(ratio: float | None, source: str = "steering ratio") -> float | None:
    """``ratio`` when None or a finite number > 0; else AngleError."""
    if ratio is not None and not (
        isinstance(ratio, (int, float)) and math.isfinite(ratio) and ratio > 0
    ):
        raise AngleError(
            f"{source}: expected a steering ratio > 0 (steering-wheel angle / "
            f"road-wheel angle, e.g. 15), found {ratio!r}"
        )
    return ratio


def conversion_factor(
    src: AngleConvention,
    dst: AngleConvention,
    steering_ratio: float | None,
    src_name: str,
    dst_name: str,
    ratio_hint: str = "--steering-ratio R",
) -> float:
    """The factor that turns ``src`` values into ``dst`` values (``dst = factor * src``).

    Same quantity: 1. Road-wheel to steering-wheel: the ratio; the other way: 1 / ratio.
    Without a ratio where one is needed, AngleError naming both sides and ``ratio_hint``.
    """
    src.check(src_name)
    dst.check(dst_name)
    check_steering_ratio(steering_ratio, ratio_hint)
    if src.quantity == dst.quantity:
        return 1.0
    if steering_ratio is None:
        raise AngleError(
            f"{src_name} gives the {src.describe()}, {dst_name} the {dst.describe()}: they mean "
            f"different things; pass {ratio_hint} (steering-wheel angle = R x road-wheel angle) "
            f"to convert"
        )
    return steering_ratio if src.quantity == ROAD_WHEEL else 1.0 / steering_ratio


class DbcAngleError(AngleError):
    """The DBC itself does not state this runtime's angle (no quantity or sign attribute, a unit
    or sign other than deg / positive_left): the DBC is not usable, whatever the flags say (a
    command that cannot start: exit 1, where other AngleErrors are usage, exit 2)."""

    exit_status = EXIT_FAILURE


def dbc_convention(signal: object, source: str) -> AngleConvention:
    """The convention a cantools signal states: its unit and its ``SteeringQuantity`` /
    ``SteeringSign`` attributes. DbcAngleError when the DBC does not state them, or states
    another convention."""
    attributes = getattr(getattr(signal, "dbc", None), "attributes", None) or {}
    name = getattr(signal, "name", "signal")

    def attribute(key: str) -> str:
        if key not in attributes:
            raise DbcAngleError(
                f"{source}: signal {name} states no {key} attribute (expected "
                f'BA_ "{key}" SG_ ... {name} "...";): the DBC must say what '
                f"angle the bus carries"
            )
        return str(attributes[key].value)

    convention = AngleConvention(
        attribute(DBC_QUANTITY_ATTRIBUTE),
        str(getattr(signal, "unit", "") or ""),
        attribute(DBC_SIGN_ATTRIBUTE),
    )
    try:
        return convention.check(f"{source}: {name}")
    except DbcAngleError:
        raise
    except AngleError as exc:
        raise DbcAngleError(str(exc)) from None


@dataclass(frozen=True)
class BusConversion:
    """How a model's output becomes the bus quantity: ``bus = factor * model``."""

    model: AngleConvention
    bus: AngleConvention
    factor: float
    steering_ratio: float | None = None

    def to_bus(self, angle_deg: float) -> float:
        return angle_deg * self.factor

    def describe(self) -> str:
        if self.factor == 1.0:
            return f"model output = bus angle: {self.bus.describe()}"
        return (
            f"model {self.model.describe()} x {self.factor:g} (steering ratio "
            f"{self.steering_ratio:g}) = bus {self.bus.describe()}"
        )


def bus_conversion(
    model: AngleConvention,
    bus: AngleConvention,
    steering_ratio: float | None,
    model_name: str,
    bus_name: str,
) -> BusConversion:
    """The model -> bus conversion, or AngleError (a road-wheel model without a ratio)."""
    factor = conversion_factor(model, bus, steering_ratio, model_name, bus_name)
    return BusConversion(model, bus, factor, steering_ratio if factor != 1.0 else None)


def bus_conversion_for_signal(
    model: AngleConvention,
    signal: object,
    steering_ratio: float | None,
    model_name: str,
    dbc_name: str,
    max_angle_deg: float | None = None,
) -> BusConversion:
    """The model -> bus conversion for the DBC's angle ``signal`` (a cantools signal).

    Raises AngleError when the DBC does not state its quantity, when a road-wheel model has no
    steering ratio, or when ``max_angle_deg`` (the envelope's clamp) is beyond what the signal
    can carry (the bus would saturate instead of the envelope clamping).
    """
    name = getattr(signal, "name", "signal")
    bus = dbc_convention(signal, dbc_name)
    conversion = bus_conversion(
        model, bus, steering_ratio, model_name, f"the bus ({dbc_name} {name})"
    )
    lo, hi = getattr(signal, "minimum", None), getattr(signal, "maximum", None)
    if max_angle_deg is not None and lo is not None and hi is not None:
        carried = min(abs(float(lo)), abs(float(hi)))
        if max_angle_deg > carried:
            raise AngleError(
                f"max angle {max_angle_deg:g} deg: beyond what {dbc_name} {name} "
                f"carries (+-{carried:g} {bus.unit}); choose at most {carried:g}"
            )
    return conversion

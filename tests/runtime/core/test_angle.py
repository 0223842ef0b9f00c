"""One meaning of the angle (runtime/core/angle.py): the DBC states it, conversions are explicit."""

from __future__ import annotations

from pathlib import Path

import cantools
import pytest

from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.angle import (
    ROAD_WHEEL,
    SIGN_LEFT,
    STEERING_WHEEL,
    AngleConvention,
    AngleError,
    bus_conversion,
    bus_conversion_for_signal,
    check_steering_ratio,
    conversion_factor,
    dbc_convention,
)
from stlstm.runtime.core.config import DEFAULT_DBC_PATH

WHEEL, ROAD = AngleConvention(STEERING_WHEEL), AngleConvention(ROAD_WHEEL)


def test_the_dbc_states_the_steering_wheel_angle_positive_left():
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    assert dbc_convention(dbc.angle_signal, "dbc") == AngleConvention(
        STEERING_WHEEL, "deg", SIGN_LEFT
    )
    comment = dbc.angle_signal.comment
    assert comment is not None
    assert "steering-wheel angle in degrees, positive = left" in comment and "ISO 8855" in comment


def test_a_dbc_that_states_no_quantity_is_refused(tmp_path: Path):
    text = DEFAULT_DBC_PATH.read_text()
    stripped = "\n".join(line for line in text.splitlines() if '"SteeringQuantity"' not in line)
    path = tmp_path / "old.dbc"
    path.write_text(stripped + "\n")
    db = cantools.database.load_file(str(path))
    assert isinstance(db, cantools.database.can.Database)
    signal = db.get_message_by_name("STEERING_CMD").get_signal_by_name("STEER_ANGLE_CMD")
    with pytest.raises(AngleError, match="states no SteeringQuantity attribute"):
        dbc_convention(signal, str(path))


def test_conversion_factors():
    assert conversion_factor(WHEEL, WHEEL, None, "a", "b") == 1.0
    assert conversion_factor(ROAD, ROAD, 15.0, "a", "b") == 1.0  # a ratio is not needed here
    assert conversion_factor(ROAD, WHEEL, 15.0, "a", "b") == 15.0
    assert conversion_factor(WHEEL, ROAD, 15.0, "a", "b") == pytest.approx(1 / 15)
    with pytest.raises(
        AngleError,
        match=r"a gives the road-wheel angle .* b the steering-wheel "
        "angle .* pass --steering-ratio R",
    ):
        conversion_factor(ROAD, WHEEL, None, "a", "b")


@pytest.mark.parametrize("bad", [0.0, -2.0, float("nan"), float("inf")])
def test_steering_ratio_must_be_positive(bad):
    with pytest.raises(AngleError, match="expected a steering ratio > 0"):
        check_steering_ratio(bad)
    assert check_steering_ratio(None) is None and check_steering_ratio(14.8) == 14.8


@pytest.mark.parametrize(
    ("convention", "match"),
    [
        (AngleConvention(""), "steering quantity must be one of .* found none"),
        (AngleConvention("yaw_rate"), "found 'yaw_rate'"),
        (AngleConvention(STEERING_WHEEL, "rad"), "steering unit must be 'deg', found 'rad'"),
        (AngleConvention(STEERING_WHEEL, sign="positive_right"), "steering sign must be"),
    ],
)
def test_unknown_conventions_are_refused(convention, match):
    with pytest.raises(AngleError, match=match):
        convention.check("x")


def test_bus_conversion_scales_and_says_so():
    conv = bus_conversion(ROAD, WHEEL, 12.5, "model", "bus")
    assert conv.to_bus(2.0) == 25.0 and "steering ratio 12.5" in conv.describe()
    same = bus_conversion(WHEEL, WHEEL, 12.5, "model", "bus")
    assert same.to_bus(2.0) == 2.0 and same.steering_ratio is None


def test_max_angle_must_fit_the_signal():
    signal = SteeringDbc(DEFAULT_DBC_PATH).angle_signal
    assert bus_conversion_for_signal(WHEEL, signal, None, "m", "d", 327.0).factor == 1.0
    with pytest.raises(
        AngleError,
        match=r"max angle 400 deg: beyond what d STEER_ANGLE_CMD "
        r"carries \(\+-327.67 deg\)",
    ):
        bus_conversion_for_signal(WHEEL, signal, None, "m", "d", 400.0)

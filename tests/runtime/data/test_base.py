"""The Drive record itself: the checks every loader's drives go through."""

from __future__ import annotations

import numpy as np
import pytest

from stlstm.runtime.core.angle import STEERING_WHEEL
from stlstm.runtime.data.base import DataError, Drive


def _drive(n: int, rate_hz: float) -> Drive:
    return Drive(
        "d",
        np.arange(n, dtype=np.int64),
        np.zeros(n, np.float32),
        4,
        4,
        rate_hz,
        lambda i: np.zeros((4, 4, 3), np.uint8),
        STEERING_WHEEL,
        source="d.csv rows 1-2",
    )


@pytest.mark.parametrize("rate_hz", [0.02, 0.0, 2e4])
def test_a_rate_the_runtime_cannot_run_at_is_refused(rate_hz: float) -> None:
    with pytest.raises(DataError, match=r"d\.csv rows 1-2: frame rate .* Hz from its timestamps"):
        _drive(5, rate_hz)


def test_a_lone_frame_has_no_rate_and_is_not_refused() -> None:
    # a one-frame segment (a gap before a recording's last row): the CH2 loader gives it 0 Hz,
    # and it makes no clip; refusing it refused the whole data set
    assert len(_drive(1, 0.0)) == 1 and len(_drive(2, 20.0)) == 2

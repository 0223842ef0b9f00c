"""Steering metrics (``models/metrics.py``): the figures against hand-computed ones, and the
refusals of inputs that cannot be compared."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stlstm.models.metrics import MetricsError, steering_metrics, zero_predictor_metrics


def test_figures_match_their_definitions():
    m = steering_metrics(np.array([1.0, -1.0, 3.0, 0.0]), np.array([0.0, 0.0, 0.0, 0.0]))
    assert m.rmse_deg == pytest.approx(math.sqrt((1 + 1 + 9 + 0) / 4))
    assert m.mae_deg == pytest.approx(5 / 4)
    assert m.bias_deg == pytest.approx(3 / 4)
    assert m.error_std_deg == pytest.approx(float(np.std([1.0, -1.0, 3.0, 0.0])))
    assert m.max_abs_error_deg == 3.0 and m.count == 4


def test_the_zero_predictor_scores_the_targets_own_size():
    true = np.array([2.0, -2.0, 2.0, -2.0])
    zero = zero_predictor_metrics(true)
    assert zero.rmse_deg == pytest.approx(2.0) and zero.bias_deg == pytest.approx(0.0)
    assert steering_metrics(true, true).rmse_deg == 0.0


@pytest.mark.parametrize(
    ("pred", "true", "message"),
    [
        ([1.0, 2.0], [1.0], "2 predictions for 1 targets"),
        ([], [], "no samples"),
        ([1.0, 2.0], [1.0, math.nan], "target row 1 is not finite"),
        ([math.inf, 2.0], [1.0, 1.0], "prediction 0 is not finite"),
    ],
)
def test_inputs_that_cannot_be_compared_are_refused_naming_why(pred, true, message):
    with pytest.raises(MetricsError, match=message):
        steering_metrics(np.array(pred), np.array(true))

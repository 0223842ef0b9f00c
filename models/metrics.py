"""Steering error metrics, in degrees: RMSE, MAE, error standard deviation, the zero predictor.

Plain numpy on 1-D arrays of predictions and targets, so training, evaluation and the tests
compute the figures the same way. The paper's Fig. 8 compares "average evaluation performance"
and "variation": here RMSE/MAE and the standard deviation of the error.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..runtime.core.errors import StlstmError


class MetricsError(StlstmError, ValueError):
    """Predictions and targets that cannot be compared (empty, mismatched, not finite)."""


@dataclass(frozen=True)
class SteeringMetrics:
    """Error figures of one predictor over one set of targets (all in degrees)."""

    rmse_deg: float
    mae_deg: float
    error_std_deg: float  # standard deviation of (prediction - target)
    bias_deg: float  # mean of (prediction - target)
    max_abs_error_deg: float
    count: int

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def steering_metrics(pred_deg: np.ndarray, true_deg: np.ndarray) -> SteeringMetrics:
    """Metrics of ``pred_deg`` against ``true_deg`` (same length, degrees).

    Raises MetricsError for empty or mismatched arrays, or non-finite values.
    """
    pred = np.asarray(pred_deg, dtype=np.float64).reshape(-1)
    true = np.asarray(true_deg, dtype=np.float64).reshape(-1)
    if pred.shape != true.shape:
        raise MetricsError(f"metrics: {pred.size} predictions for {true.size} targets")
    if pred.size == 0:
        raise MetricsError("metrics: no samples (empty split)")
    if not np.all(np.isfinite(true)):
        raise MetricsError(f"metrics: target row {int(np.argmin(np.isfinite(true)))} is not finite")
    if not np.all(np.isfinite(pred)):
        bad = int(np.argmin(np.isfinite(pred)))
        raise MetricsError(f"metrics: prediction {bad} is not finite ({pred[bad]})")
    err = pred - true
    return SteeringMetrics(
        rmse_deg=float(np.sqrt(np.mean(err**2))),
        mae_deg=float(np.mean(np.abs(err))),
        error_std_deg=float(np.std(err)),
        bias_deg=float(np.mean(err)),
        max_abs_error_deg=float(np.max(np.abs(err))),
        count=int(err.size),
    )


def zero_predictor_metrics(true_deg: np.ndarray) -> SteeringMetrics:
    """The baseline every model must beat: always steer 0 degrees."""
    true = np.asarray(true_deg, dtype=np.float64).reshape(-1)
    return steering_metrics(np.zeros_like(true), true)

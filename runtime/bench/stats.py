"""Latency statistics for the bench: percentiles, mean, max, and the frame rate they allow.

numpy only. Percentiles use numpy's default (linear) interpolation, so ``p50 <= p90 <= p99 <=
max`` always holds. Times are milliseconds unless a name says otherwise.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass

import numpy as np

from ..core.errors import StlstmError

PERCENTILES = (50.0, 90.0, 99.0)


class StatsError(StlstmError, ValueError):
    """Samples that cannot be summarised (none, or not finite)."""


@dataclass(frozen=True)
class LatencyStats:
    """A latency distribution in milliseconds."""

    count: int
    mean_ms: float
    p50_ms: float
    p90_ms: float
    p99_ms: float
    max_ms: float
    min_ms: float

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)

    def max_rate_hz(self) -> float:
        """The frame rate at which 99 % of frames finish before the next arrives (1 / p99)."""
        return 1000.0 / self.p99_ms if self.p99_ms > 0 else float("inf")


def summarize_ms(samples_ms: Iterable[float], name: str = "samples") -> LatencyStats:
    """Summarise latencies in ms; raises StatsError naming ``name`` if empty or not finite."""
    a = np.asarray(
        list(samples_ms) if not isinstance(samples_ms, np.ndarray) else samples_ms, dtype=np.float64
    ).ravel()
    if a.size == 0:
        raise StatsError(f"{name}: no samples to summarise")
    if not np.all(np.isfinite(a)):
        bad = int(np.flatnonzero(~np.isfinite(a))[0])
        raise StatsError(f"{name}: sample {bad} is not finite ({a[bad]})")
    p50, p90, p99 = (float(v) for v in np.percentile(a, PERCENTILES))
    return LatencyStats(
        count=int(a.size),
        mean_ms=float(a.mean()),
        p50_ms=p50,
        p90_ms=p90,
        p99_ms=p99,
        max_ms=float(a.max()),
        min_ms=float(a.min()),
    )


def summarize_ns(samples_ns: Iterable[int], name: str = "samples") -> LatencyStats:
    """Same as ``summarize_ms`` for integer nanosecond durations."""
    a = np.asarray(
        list(samples_ns) if not isinstance(samples_ns, np.ndarray) else samples_ns, dtype=np.float64
    )
    return summarize_ms(a / 1e6, name)


def ratio(numerator: float | None, denominator: float | None) -> float | None:
    """``numerator / denominator``, or None when either is missing or the denominator is 0."""
    if numerator is None or denominator is None or denominator == 0:
        return None
    return float(numerator) / float(denominator)

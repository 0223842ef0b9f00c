"""Plots of predicted against true steering (the paper's Fig. 7 and Fig. 8), matplotlib Agg.

The Agg backend is selected on a private figure (``matplotlib.figure.Figure``), never through
pyplot's global state, so plotting works headless and from tests.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..runtime.data.base import ClipRef

MAX_STRETCH = 600  # samples shown: a readable stretch of a drive, not the whole split


def stretch_indices(refs: Sequence[ClipRef], max_len: int = MAX_STRETCH) -> np.ndarray:
    """Indices of a plotted stretch of ``refs``: the first drive's first ``max_len`` clips.

    ``refs`` are in drive and time order (as ``split_train_val`` returns them), so the stretch
    is one continuous piece of one drive.
    """
    if not refs:
        return np.zeros(0, np.int64)
    first = refs[0].drive
    idx = [k for k, r in enumerate(refs) if r.drive == first]
    return np.asarray(idx[:max_len], dtype=np.int64)


def _time_axis(n: int, rate_hz: float) -> tuple[np.ndarray, str]:
    if rate_hz > 0:
        return np.arange(n) / rate_hz, "time (s)"
    return np.arange(n, dtype=np.float64), "sample"


def plot_prediction(
    path: str | os.PathLike,
    true_deg: np.ndarray,
    pred_deg: np.ndarray,
    rate_hz: float,
    title: str,
) -> Path:
    """Fig. 7: one model's prediction over a stretch against the truth; writes PNG."""
    return plot_comparison(path, true_deg, {"prediction": pred_deg}, rate_hz, title)


def plot_comparison(
    path: str | os.PathLike,
    true_deg: np.ndarray,
    preds_deg: dict[str, np.ndarray],
    rate_hz: float,
    title: str,
) -> Path:
    """Fig. 8: several models' predictions overlaid on the truth (same targets); writes PNG.

    ``preds_deg`` maps a label (e.g. "stlstm/edge") to predictions aligned with ``true_deg``,
    consecutive samples of one drive at ``rate_hz`` (see ``stretch_indices``); at most
    ``MAX_STRETCH`` samples are drawn.
    """
    true = np.asarray(true_deg, dtype=np.float64).reshape(-1)
    window = slice(0, min(true.size, MAX_STRETCH))
    t, xlabel = _time_axis(true[window].size, rate_hz)
    fig = Figure(figsize=(10, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(t, true[window], color="tab:blue", linewidth=1.6, label="true")
    colors = ["tab:green", "tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:olive"]
    for k, (label, pred) in enumerate(preds_deg.items()):
        p = np.asarray(pred, dtype=np.float64).reshape(-1)[window]
        ax.plot(t, p, color=colors[k % len(colors)], linewidth=1.0, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("steering angle (deg)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png")
    return out


CURVES = "curves.png"


def plot_training_curves(
    metrics_path: str | os.PathLike | None, history: Sequence[Any], best_epoch: int
) -> Path | None:
    """``curves.png`` beside ``metrics_path`` (``metrics.json``): the train loss (deg^2) and
    the validation RMSE (deg) per epoch, the best epoch marked. ``history``: the run's
    ``EpochRecord`` s (``epoch``, ``train_loss``, ``val_rmse_deg``, ``cut_short``). Nothing on
    a rank without metrics (None) or with no epoch."""
    if metrics_path is None or not history:
        return None
    epochs = [h.epoch for h in history]
    fig = Figure(figsize=(8, 5.5), dpi=100)
    FigureCanvasAgg(fig)
    loss_ax, rmse_ax = fig.subplots(2, 1, sharex=True)
    loss_ax.plot(epochs, [h.train_loss for h in history], "o-", ms=3, color="tab:blue")
    loss_ax.set_ylabel("train loss, MSE (deg$^2$)")
    loss_ax.set_yscale("log" if min(h.train_loss for h in history) > 0 else "linear")
    rmse = [h.val_rmse_deg for h in history]
    rmse_ax.plot(epochs, rmse, "o-", ms=3, color="tab:orange", label="validation RMSE")
    best = [h for h in history if h.epoch == best_epoch]
    for ax in (loss_ax, rmse_ax):
        ax.grid(True, alpha=0.3)
        if best:
            ax.axvline(best_epoch, color="tab:green", ls="--", lw=1)
    if best:
        rmse_ax.plot(
            [best_epoch],
            [best[0].val_rmse_deg],
            "*",
            ms=14,
            color="tab:green",
            label=f"best: epoch {best_epoch}, {best[0].val_rmse_deg:.3f} deg",
        )
    cut = [h for h in history if getattr(h, "cut_short", False)]
    if cut:
        rmse_ax.plot(
            [h.epoch for h in cut],
            [h.val_rmse_deg for h in cut],
            "x",
            ms=8,
            color="tab:red",
            label="epoch cut short (time budget)",
        )
    rmse_ax.set_ylabel("validation RMSE (deg)")
    rmse_ax.set_xlabel("epoch")
    rmse_ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"training: {len(history)} epochs", fontsize=11)
    fig.tight_layout()
    out = Path(metrics_path).with_name(CURVES)
    fig.savefig(out, format="png")
    return out

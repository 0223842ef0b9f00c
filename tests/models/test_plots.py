"""The training curves picture (curves.png beside metrics.json), read back as pixels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.image import imread

from stlstm.models.plots import CURVES, plot_training_curves


@dataclass
class Epoch:
    epoch: int
    train_loss: float
    val_rmse_deg: float
    cut_short: bool = False


def _has(png: np.ndarray, rgb: tuple[int, int, int]) -> bool:
    want = np.array(rgb) / 255.0
    return bool((np.abs(png[..., :3] - want).max(axis=-1) < 0.02).sum() > 20)


GREEN, RED = (0x2C, 0xA0, 0x2C), (0xD6, 0x27, 0x28)  # tab:green (best), tab:red (cut short)


def test_curves_beside_metrics_with_the_best_epoch_marked(tmp_path):
    metrics = tmp_path / "metrics.json"
    metrics.write_text("{}")
    history = [Epoch(1, 40.0, 6.0), Epoch(2, 20.0, 4.5), Epoch(3, 12.0, 5.0)]
    out = plot_training_curves(metrics, history, best_epoch=2)
    assert out is not None and out == tmp_path / CURVES
    png = imread(out)
    assert png.shape[:2] == (550, 800)
    assert _has(png, GREEN) and not _has(png, RED)
    cut = plot_training_curves(metrics, [*history, Epoch(4, 10.0, 4.8, cut_short=True)], 2)
    assert cut is not None and _has(imread(cut), RED)


def test_nothing_on_a_rank_without_metrics_or_without_epochs(tmp_path):
    assert plot_training_curves(None, [Epoch(1, 1.0, 1.0)], 1) is None
    assert plot_training_curves(tmp_path / "metrics.json", [], 0) is None
    assert not (tmp_path / CURVES).exists()

"""Checkpoints for the export tests: real models with random weights and non-trivial BatchNorm
running statistics and peephole weights (so BN folding and the peephole terms are really tested).
"""

from __future__ import annotations

from pathlib import Path

import torch

from stlstm.models.checkpoint import CheckpointMeta, save_checkpoint
from stlstm.models.registry import build_model, model_spec
from stlstm.models.stlstm import STLSTM
from stlstm.runtime.core.angle import SIGN_LEFT, STEERING_WHEEL


def randomized_model(model: str, preset: str, seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    net = build_model(model, preset)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                assert m.running_mean is not None and m.running_var is not None
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.3, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.4, 0.4)
        for name, p in net.named_parameters():
            if ".w_c" in name:  # peephole weights start at zero: make them matter
                p.uniform_(-0.5, 0.5)
    return net.eval()


def randomized_stlstm(preset: str, seed: int = 0) -> STLSTM:
    """``randomized_model("stlstm", preset, seed)``, typed as the ST-LSTM it is."""
    net = randomized_model("stlstm", preset, seed)
    assert isinstance(net, STLSTM)
    return net


def make_checkpoint(
    path: Path, model: str = "stlstm", preset: str = "tiny", seed: int = 0, **meta_fields
) -> Path:
    """Write a checkpoint of a randomized (model, preset) to ``path``; returns ``path``."""
    spec = model_spec(model, preset)
    meta = CheckpointMeta(
        model=model,
        preset=spec.preset,
        height_px=spec.height_px,
        width_px=spec.width_px,
        clip_len=spec.clip_len,
        data_spec=meta_fields.pop("data_spec", "synthetic:300:0"),
        seed=seed,
        metrics=meta_fields.pop("metrics", {"val_rmse_deg": 3.5, "val_mae_deg": 2.5}),
        steering_quantity=meta_fields.pop("steering_quantity", STEERING_WHEEL),
        steering_sign=meta_fields.pop("steering_sign", SIGN_LEFT),
        **meta_fields,
    )
    save_checkpoint(path, randomized_model(model, preset, seed), meta)
    return path

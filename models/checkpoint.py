"""Checkpoints: weights plus a JSON header saying what they are, loaded without unpickling code.

A checkpoint is a ``torch.save`` dict of tensors and plain values read back with
``torch.load(weights_only=True)`` (no arbitrary objects are unpickled). Its ``meta`` (a JSON string)
names the model, preset and input size, so a wrong pairing is a clear error, not a shape crash.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..runtime.core.angle import AngleConvention, AngleError
from ..runtime.core.contract import RESIZE_INTERPS
from ..runtime.core.errors import StlstmError
from ..runtime.core.preprocess import FrameGeometry
from .registry import UnknownModelError, build_model, model_spec

FORMAT = "stlstm-checkpoint/1"
DEFAULT_VAL_FRACTION = 0.2  # stlstm-train's, also for a checkpoint that does not record its own


class CheckpointError(StlstmError, ValueError):
    """A file that is not a checkpoint of this project, or not the one expected."""


@dataclass
class CheckpointMeta:
    """The header of a checkpoint (all plain values; written as JSON)."""

    model: str
    preset: str
    height_px: int
    width_px: int
    clip_len: int
    data_spec: str = ""
    epoch: int = 0  # epochs completed
    epochs: int = 0  # epochs asked for
    seed: int = 0
    frame_rate_hz: float = 20.0
    steering_min_deg: float = -25.0
    steering_max_deg: float = 25.0
    crop_top_frac: float = 0.0
    crop_bottom_frac: float = 0.0
    resize_interp: str = "area"
    metrics: dict[str, float] = field(default_factory=dict)
    package_version: str = ""
    train_seconds: float = 0.0
    # What the labels (and so the outputs) mean, stlstm.runtime.core.angle: "" = not stated (a
    # checkpoint from before the angle convention), which export and stlstm-eval refuse.
    steering_quantity: str = ""
    steering_unit: str = "deg"
    steering_sign: str = ""

    @property
    def steering_convention(self) -> AngleConvention:
        return AngleConvention(self.steering_quantity, self.steering_unit, self.steering_sign)


def geometry_of(meta: CheckpointMeta) -> FrameGeometry:
    """How a native frame becomes the model input of the checkpoint ``meta`` describes (the
    geometry it was trained with)."""
    return FrameGeometry(
        height_px=meta.height_px,
        width_px=meta.width_px,
        crop_top_frac=meta.crop_top_frac,
        crop_bottom_frac=meta.crop_bottom_frac,
        resize_interp=meta.resize_interp,
    )


def convention_of(meta: CheckpointMeta, source: str) -> AngleConvention:
    """What the checkpoint's outputs mean; CheckpointError when it does not say (or says
    something this project does not use)."""
    try:
        return meta.steering_convention.check(source)
    except AngleError as exc:
        hint = (
            " (trained before the angle convention: retrain it with stlstm-train)"
            if not meta.steering_quantity
            else ""
        )
        raise CheckpointError(f"{exc}{hint}") from None


def val_fraction_of(meta: CheckpointMeta) -> float:
    """The validation fraction the checkpoint was trained with (``metrics["val_fraction"]``,
    written by stlstm-train; the default when it is not recorded)."""
    return float(meta.metrics.get("val_fraction", DEFAULT_VAL_FRACTION))


def test_fraction_of(meta: CheckpointMeta) -> float:
    """The test block's fraction the checkpoint was trained with (``metrics["test_fraction"]``;
    0, no test block, for a checkpoint that does not record one)."""
    return float(meta.metrics.get("test_fraction", 0.0))


def save_checkpoint(
    path: str | os.PathLike,
    model: nn.Module,
    meta: CheckpointMeta,
    optimizer_state: dict | None = None,
    train_state: dict | None = None,
) -> None:
    """Write atomically (a temporary file renamed), so a killed run never leaves half a file.

    ``optimizer_state`` (payload key ``optimizer``): the optimizer's ``state_dict()``;
    ``train_state`` (key ``train_state``): what else a run needs to resume (RNG states, best
    epoch, history: plain values and tensors, readable with ``weights_only=True``).
    """
    path = Path(path)
    payload: dict[str, Any] = {
        "format": FORMAT,
        "meta": json.dumps(asdict(meta), sort_keys=True),
        "model": model.state_dict(),
    }
    if optimizer_state is not None:
        payload["optimizer"] = optimizer_state
    if train_state is not None:
        payload["train_state"] = train_state
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str | os.PathLike) -> tuple[CheckpointMeta, dict[str, Any]]:
    """(meta, raw payload); raises CheckpointError for anything that is not our checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path}: not a stlstm checkpoint (not a torch.save zip archive)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, zipfile.BadZipFile, RuntimeError, EOFError, ValueError) as e:
        first = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: not a stlstm checkpoint ({first})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(
            f"{path}: not a stlstm checkpoint (format {found!r}, expected {FORMAT!r})"
        )
    try:
        raw = json.loads(payload["meta"])
        meta = CheckpointMeta(**raw)
    except (KeyError, TypeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: checkpoint header unreadable ({e})") from None
    if meta.resize_interp not in RESIZE_INTERPS:  # preprocessing would fail on it, later
        raise CheckpointError(
            f"{path}: header resize_interp {meta.resize_interp!r}, expected "
            f"one of {', '.join(RESIZE_INTERPS)}"
        )
    return meta, payload


def load_checkpoint(
    path: str | os.PathLike, model: str | None = None, preset: str | None = None
) -> tuple[nn.Module, CheckpointMeta, dict[str, Any]]:
    """The model with its weights, its meta and the raw payload (``optimizer``, ``train_state``).

    ``model``/``preset``, when given, must match the checkpoint's; the input size stored in the
    checkpoint must match the code's preset. Raises CheckpointError otherwise.
    """
    meta, payload = read_checkpoint(path)
    if model is not None and model != meta.model:
        raise CheckpointError(f"{path}: checkpoint of model {meta.model!r}, expected {model!r}")
    if preset is not None and preset != meta.preset:
        raise CheckpointError(f"{path}: checkpoint of preset {meta.preset!r}, expected {preset!r}")
    try:
        spec = model_spec(meta.model, meta.preset)
    except UnknownModelError as e:
        raise CheckpointError(f"{path}: {e}") from None
    stored = (meta.height_px, meta.width_px, meta.clip_len)
    code = (spec.height_px, spec.width_px, spec.clip_len)
    if stored != code:
        raise CheckpointError(
            f"{path}: {meta.model}/{meta.preset} input (H, W, T) is {stored} in the checkpoint "
            f"but {code} in this code's preset"
        )
    net = build_model(meta.model, meta.preset)
    try:
        net.load_state_dict(payload["model"])
    except (KeyError, RuntimeError) as e:
        # torch's first line is only "Error(s) in loading state_dict for X:"; the details
        # (missing / unexpected keys, shape mismatches) follow: the first of them names a key
        lines = [line.strip() for line in str(e).strip().splitlines() if line.strip()]
        detail = "; ".join(lines[:2]) if len(lines) > 1 else (lines[0] if lines else repr(e))
        if len(detail) > 300:
            detail = detail[:300] + "..."
        raise CheckpointError(
            f"{path}: weights do not fit {meta.model}/{meta.preset} ({detail})"
        ) from None
    bad = [
        name
        for name, t in net.state_dict().items()
        if t.is_floating_point() and not bool(torch.isfinite(t).all())
    ]
    if bad:
        raise CheckpointError(
            f"{path}: weights not finite (NaN or inf) in {len(bad)} "
            f"tensor(s), first {bad[0]!r}: a diverged training?"
        )
    return net, meta, payload


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()

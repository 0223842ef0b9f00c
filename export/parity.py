"""Parity: the exported graph must give the torch model's steering, clip for clip.

Clips come from two places: ``synthetic_clips`` (generated here, no data needed: noise, smooth
moving patterns, saturated frames, and frames of the project's synthetic drive) and, when the
user names a data spec, real clips of that data (``data_clips``), preprocessed to the model's
input exactly as training and the runtime do (``stlstm.runtime.core.preprocess``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnxruntime as ort
import torch
from torch import nn

from ..models.checkpoint import (
    CheckpointMeta,
    geometry_of,
    test_fraction_of,
    val_fraction_of,
)
from ..models.clips import clip_targets, read_clip, split_train_val
from ..runtime.core.preprocess import FrameGeometry, preprocess_frame
from ..runtime.data.base import Drive
from ..runtime.data.spec import load_drives
from ..runtime.data.synthetic import synthetic_drives
from .metadata import CLIP_INPUT, STEERING_OUTPUT

MIN_PARITY_CLIPS = 50
PARITY_SEED = 1234  # synthetic drive seed for the checks (not a training seed)


def pattern_frames(n: int, h: int, w: int, seed: int) -> np.ndarray:
    """(n, h, w, 3) uint8 frames in time order: a drifting smooth pattern plus noise, with a
    few saturated (all 0 / all 255) and pure-noise frames mixed in."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    freq = rng.uniform(0.05, 0.4, size=(3, 2))
    phase = rng.uniform(0, 2 * np.pi, size=3)
    out = np.empty((n, h, w, 3), np.uint8)
    for t in range(n):
        for ch in range(3):
            v = np.sin(freq[ch, 0] * (xx + 1.5 * t) + freq[ch, 1] * yy + phase[ch])
            out[t, :, :, ch] = np.clip(127.5 + 110 * v + rng.normal(0, 12, (h, w)), 0, 255)
        if t % 17 == 5:
            out[t] = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        elif t % 23 == 7:
            out[t] = 0 if (t // 23) % 2 else 255
    return out


def drive_frames(drive: Drive, geometry: FrameGeometry, start: int, count: int) -> np.ndarray:
    """Frames ``start .. start+count-1`` of a drive, preprocessed: (count, h, w, 3) uint8."""
    count = min(count, len(drive) - start)
    out = np.empty((count, geometry.height_px, geometry.width_px, 3), np.uint8)
    for k in range(count):
        preprocess_frame(drive.read_frame(start + k), geometry, out=out[k])
    return out


def synthetic_clips(
    count: int, clip_len: int, geometry: FrameGeometry, seed: int = PARITY_SEED
) -> np.ndarray:
    """``count`` clips (count, clip_len, h, w, 3) uint8: half patterns, half synthetic drive."""
    h, w = geometry.height_px, geometry.width_px
    n_pat = count // 2
    pats = pattern_frames(n_pat + clip_len - 1, h, w, seed)
    clips = [pats[i : i + clip_len] for i in range(n_pat)]
    n_drive = count - n_pat
    drive = synthetic_drives(n_frames=max(3 * n_drive + clip_len, 60), seed=seed)[0]
    frames = drive_frames(drive, geometry, 0, 3 * n_drive + clip_len)
    clips += [frames[3 * i : 3 * i + clip_len] for i in range(n_drive)]
    return np.stack(clips)


@dataclass
class LabelledClips:
    """Clips (N, T, h, w, 3) uint8 with their targets (N,) in degrees, and where they came from."""

    clips: np.ndarray
    targets_deg: np.ndarray
    source: str


def data_clips(
    spec: str,
    meta: CheckpointMeta,
    count: int,
    split: str = "val",
    seed: int = 0,
    drives: list[Drive] | None = None,
) -> LabelledClips:
    """Up to ``count`` clips of ``split`` ("train" | "val", the training side's time split, with
    the checkpoint's ``val_fraction`` and ``test_fraction``: never its test block), spread evenly
    over it. Raises DataError for bad data."""
    drives = load_drives(spec) if drives is None else drives
    train, val = split_train_val(
        drives, meta.clip_len, val_fraction_of(meta), test_fraction_of(meta)
    )
    refs = val if split == "val" else train
    if len(refs) > count:
        idx = np.linspace(0, len(refs) - 1, count).round().astype(int)
        refs = [refs[i] for i in idx]
    geometry = geometry_of(meta)
    out = np.empty((len(refs), meta.clip_len, geometry.height_px, geometry.width_px, 3), np.uint8)
    for k, ref in enumerate(refs):
        clip = read_clip(drives, ref, meta.clip_len)
        for t in range(meta.clip_len):
            preprocess_frame(clip[t], geometry, out=out[k, t])
    return LabelledClips(out, clip_targets(drives, refs), f"{spec} ({split})")


def torch_predict(net: nn.Module, clips: np.ndarray, batch: int = 16) -> np.ndarray:
    """(N,) float64 degrees from the torch model in eval mode."""
    net = net.eval()
    outs = []
    with torch.no_grad():
        for i in range(0, len(clips), batch):
            outs.append(net(torch.from_numpy(clips[i : i + batch])).double().numpy().reshape(-1))
    return np.concatenate(outs) if outs else np.zeros(0)


def ort_predict(session: ort.InferenceSession, clips: np.ndarray) -> np.ndarray:
    """(N,) float64 degrees from an unrolled graph (static batch 1: one run per clip)."""
    out = np.empty(len(clips))
    for k in range(len(clips)):
        out[k] = session.run([STEERING_OUTPUT], {CLIP_INPUT: clips[k : k + 1]})[0].reshape(-1)[0]
    return out


@dataclass(frozen=True)
class ParityResult:
    clips: int
    max_abs_diff_deg: float
    tol_deg: float

    @property
    def ok(self) -> bool:
        return bool(self.max_abs_diff_deg <= self.tol_deg)


def check_parity(
    net: nn.Module, session: ort.InferenceSession, clips: np.ndarray, tol_deg: float = 1e-3
) -> ParityResult:
    """Largest |torch - onnxruntime| over ``clips``; a non-finite output counts as infinite."""
    if len(clips) < MIN_PARITY_CLIPS:
        raise ValueError(f"parity needs at least {MIN_PARITY_CLIPS} clips, got {len(clips)}")
    diff = np.abs(torch_predict(net, clips) - ort_predict(session, clips))
    worst = float(np.max(np.where(np.isfinite(diff), diff, np.inf)))
    return ParityResult(len(clips), worst, tol_deg)

"""``stlstm-train``: train a model (ST-LSTM, Hotz CNN, PilotNet) on a data spec, as in the paper.

MSE loss on the steering angle in degrees, Adam, batch 20. Clips come from ``split_train_val``
with 3-frame clips for every model (a 1-frame model sees each clip's last frame), so all models
of a data spec share the same validation targets. After each epoch: validation RMSE/MAE in
degrees, ``DIR/last.ckpt`` (weights, optimizer, RNG, history: what ``--resume`` continues from),
``DIR/best.ckpt`` (lowest validation RMSE), ``DIR/metrics.json``; ``DIR/val_plot.png`` shows the
best model over a validation stretch (the paper's Fig. 7).

Setup (data, datasets, model, optimizer, resume) and one epoch's step are separate functions;
``train(config)`` wires them and is what the tests call.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from stlstm.models.augment import AugmentConfig, augment_batch, smoothed_targets
from stlstm.models.checkpoint import (
    DEFAULT_VAL_FRACTION,
    CheckpointError,
    CheckpointMeta,
    load_checkpoint,
    save_checkpoint,
)
from stlstm.models.dataset import TARGET_CLIP_LEN, ClipDataset
from stlstm.models.evaluate import predict
from stlstm.models.metrics import steering_metrics, zero_predictor_metrics
from stlstm.models.plots import plot_prediction, stretch_indices
from stlstm.models.registry import build_model, model_spec
from stlstm.runtime.contract import package_version
from stlstm.runtime.data.base import Drive, label_convention
from stlstm.runtime.data.clips import split_train_val
from stlstm.runtime.data.spec import load_drives, parse_data_spec
from stlstm.runtime.errors import StlstmError, exit_with
from stlstm.runtime.preprocess import FrameGeometry

LAST = "last.ckpt"
BEST = "best.ckpt"
METRICS = "metrics.json"
VAL_PLOT = "val_plot.png"


class TrainError(StlstmError, ValueError):
    """A training request that contradicts its output folder (one line, for the CLI)."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run. ``epochs`` is the total to reach (also when resuming)."""

    model: str
    data_spec: str
    epochs: int
    out_dir: Path
    preset: str | None = None  # None: the model's default preset
    seed: int = 0
    lr: float = 1e-3
    batch_size: int = 20  # the paper's
    val_fraction: float = DEFAULT_VAL_FRACTION
    max_train_clips: int | None = None  # a seeded random subset of the training clips
    max_minutes: float | None = None  # training wall-clock budget (preparation excluded)
    resume: bool = False
    threads: int | None = None  # None: every core
    crop_top_frac: float = 0.0
    crop_bottom_frac: float = 0.0
    progress: bool = True
    augment: AugmentConfig = field(default_factory=AugmentConfig)  # training batches only
    label_smooth_frames: int = 1  # training targets averaged over this many frames (1: raw)
    patience: int | None = None  # stop after this many epochs without a better val RMSE


@dataclass
class EpochRecord:
    epoch: int
    train_loss: float  # mean MSE over the epoch's batches, deg^2
    val_rmse_deg: float
    val_mae_deg: float
    val_error_std_deg: float
    seconds: float
    batches: int


@dataclass
class TrainState:
    """Everything a run carries between epochs (and through a checkpoint)."""

    config: TrainConfig
    drives: list[Drive]
    train_ds: ClipDataset
    val_ds: ClipDataset
    net: nn.Module
    optimizer: torch.optim.Optimizer
    sampler: torch.Generator
    meta: CheckpointMeta
    augmenter: torch.Generator
    zero_rmse_deg: float
    zero_mae_deg: float
    epoch: int = 0
    best_rmse_deg: float = float("inf")
    best_epoch: int = 0
    history: list[EpochRecord] = field(default_factory=list)
    train_seconds: float = 0.0
    prepare_seconds: float = 0.0
    stopped_by: str = ""


Log = Callable[[str], None]


def _quiet(_msg: str) -> None:
    pass


# --- setup -----------------------------------------------------------------------------------
def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _subset(refs: list, max_clips: int | None, seed: int) -> list:
    if max_clips is None or max_clips >= len(refs):
        return refs
    if max_clips < 1:
        raise TrainError(f"--max-train-clips: expected >= 1, found {max_clips}")
    pick = np.sort(np.random.default_rng(seed).choice(len(refs), max_clips, replace=False))
    return [refs[k] for k in pick]


def build_datasets(config: TrainConfig) -> tuple[list[Drive], ClipDataset, ClipDataset, str]:
    """(drives, train, val, canonical spec). Raises DataError (bad spec, files, empty split)."""
    spec = model_spec(config.model, config.preset)
    data_spec = str(parse_data_spec(config.data_spec))
    drives = load_drives(data_spec)
    train_refs, val_refs = split_train_val(drives, TARGET_CLIP_LEN, config.val_fraction)
    train_refs = _subset(train_refs, config.max_train_clips, config.seed)
    geometry = FrameGeometry(spec.height_px, spec.width_px, config.crop_top_frac,
                             config.crop_bottom_frac, "area")
    train_ds = ClipDataset(drives, train_refs, geometry, spec.clip_len)
    if config.label_smooth_frames > 1:  # validation keeps the labels as they are
        train_ds.targets_deg = smoothed_targets(drives, train_refs, config.label_smooth_frames)
    val_ds = ClipDataset(drives, val_refs, geometry, spec.clip_len)
    return drives, train_ds, val_ds, data_spec


def initial_meta(config: TrainConfig, drives: list[Drive], train_ds: ClipDataset,
                 data_spec: str) -> CheckpointMeta:
    spec = model_spec(config.model, config.preset)
    used = sorted({r.drive for r in train_ds.refs})
    rate_hz = float(np.median([drives[k].rate_hz for k in used]))
    labels = label_convention(drives)
    return CheckpointMeta(
        model=spec.model, preset=spec.preset, height_px=spec.height_px, width_px=spec.width_px,
        clip_len=spec.clip_len, data_spec=data_spec, epochs=config.epochs, seed=config.seed,
        frame_rate_hz=rate_hz,
        steering_min_deg=float(train_ds.targets_deg.min()),
        steering_max_deg=float(train_ds.targets_deg.max()),
        crop_top_frac=config.crop_top_frac, crop_bottom_frac=config.crop_bottom_frac,
        resize_interp="area", package_version=package_version(),
        steering_quantity=labels.quantity, steering_unit=labels.unit, steering_sign=labels.sign,
    )


def setup(config: TrainConfig, log: Log = _quiet) -> TrainState:
    """Data, model, optimizer; from DIR/last.ckpt with ``resume``. Raises DataError,
    CheckpointError, UnknownModelError, TrainError."""
    if config.epochs < 1:
        raise TrainError(f"--epochs: expected >= 1, found {config.epochs}")
    spec = model_spec(config.model, config.preset)  # UnknownModelError first, before any data
    config = replace(config, preset=spec.preset, out_dir=Path(config.out_dir))
    last = config.out_dir / LAST
    if last.exists() and not config.resume:
        raise TrainError(f"{last} exists: pass --resume to continue it, or choose another --out")
    if config.resume and not last.exists():
        raise CheckpointError(f"{last}: no such checkpoint file to resume from")
    torch.set_num_threads(config.threads or os.cpu_count() or 1)
    seed_everything(config.seed)
    t0 = time.perf_counter()
    drives, train_ds, val_ds, data_spec = build_datasets(config)
    net = build_model(spec.model, spec.preset)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    sampler = torch.Generator().manual_seed(config.seed + 1)
    augmenter = torch.Generator().manual_seed(config.seed + 2)
    meta = initial_meta(config, drives, train_ds, data_spec)
    zero = zero_predictor_metrics(val_ds.targets_deg)
    state = TrainState(config, drives, train_ds, val_ds, net, optimizer, sampler, meta,
                       augmenter, zero.rmse_deg, zero.mae_deg)
    if config.resume:
        _restore(state, last)
        log(f"resuming {last} after epoch {state.epoch}")
    _warm(state, log)
    state.prepare_seconds = time.perf_counter() - t0
    log(f"{spec.model}/{spec.preset}: {len(train_ds)} training clips, {len(val_ds)} validation "
        f"clips of {data_spec}; zero-predictor val RMSE {zero.rmse_deg:.3f} deg; "
        f"data ready in {state.prepare_seconds:.1f} s")
    return state


def _warm(state: TrainState, log: Log) -> None:
    """Read and preprocess every frame once, up front (so epoch times measure training)."""
    total = len(state.train_ds) + len(state.val_ds)
    with tqdm(total=total, desc="reading frames", unit="clip", disable=not state.config.progress,
              mininterval=_interval(), file=sys.stderr) as bar:
        state.train_ds.warm(bar.update)
        state.val_ds.warm(bar.update)


def _restore(state: TrainState, path: Path) -> None:
    """Model, optimizer, epoch, RNG and history from a checkpoint of the same model/preset."""
    c = state.config
    net, meta, payload = load_checkpoint(path, model=c.model, preset=c.preset)
    if meta.data_spec != state.meta.data_spec:
        raise TrainError(f"{path}: trained on {meta.data_spec!r}, --data is {state.meta.data_spec!r}")
    run, adam = payload.get("train_state"), payload.get("optimizer")
    if not isinstance(run, dict) or not isinstance(adam, dict):
        raise CheckpointError(f"{path}: no training state to resume (not a {LAST} of stlstm-train)")
    state.net.load_state_dict(net.state_dict())
    state.optimizer.load_state_dict(adam)
    torch.set_rng_state(run["torch_rng"])
    state.sampler.set_state(run["sampler_rng"])
    if "augment_rng" in run:
        state.augmenter.set_state(run["augment_rng"])
    state.epoch = meta.epoch
    state.best_rmse_deg = float(run["best_rmse_deg"])
    state.best_epoch = int(run["best_epoch"])
    state.history = [EpochRecord(**h) for h in json.loads(run["history"])]
    state.train_seconds = meta.train_seconds
    state.meta = replace(state.meta, epochs=c.epochs)


# --- one epoch -------------------------------------------------------------------------------
def _interval() -> float:
    return 0.5 if sys.stderr.isatty() else 30.0


def _budget_left_s(state: TrainState, epoch_start: float) -> float:
    if state.config.max_minutes is None:
        return float("inf")
    spent = state.train_seconds + (time.perf_counter() - epoch_start)
    return state.config.max_minutes * 60.0 - spent


def train_epoch(state: TrainState) -> tuple[float, int, float]:
    """One pass over the (shuffled) training clips: (mean loss deg^2, batches, seconds).

    Stops early, setting ``state.stopped_by``, when the ``max_minutes`` budget runs out.
    """
    c = state.config
    net, opt = state.net, state.optimizer
    net.train()
    loss_fn = nn.MSELoss()
    order = torch.randperm(len(state.train_ds), generator=state.sampler).numpy()
    n_batches = -(-len(order) // c.batch_size)
    t0 = time.perf_counter()
    total, batches = 0.0, 0
    desc = f"epoch {state.epoch + 1}/{c.epochs}"
    with tqdm(total=n_batches, desc=desc, unit="batch", disable=not c.progress,
              mininterval=_interval(), file=sys.stderr) as bar:
        for b in range(n_batches):
            clips, target = state.train_ds.batch(order[b * c.batch_size : (b + 1) * c.batch_size])
            clips, target = augment_batch(clips, target, c.augment, state.augmenter)
            loss = loss_fn(net(clips), target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach())
            batches += 1
            bar.update(1)
            bar.set_postfix(loss=f"{total / batches:.3f}", refresh=False)
            if _budget_left_s(state, t0) <= 0:
                state.stopped_by = "max_minutes"
                break
    if not np.isfinite(total):
        raise TrainError(f"training diverged in epoch {state.epoch + 1} (loss {total}); "
                         "try a smaller --lr")
    return total / max(batches, 1), batches, time.perf_counter() - t0


def validate(state: TrainState) -> tuple[np.ndarray, dict[str, float]]:
    pred = predict(state.net, state.val_ds)
    m = steering_metrics(pred, state.val_ds.targets_deg)
    return pred, {"val_rmse_deg": m.rmse_deg, "val_mae_deg": m.mae_deg,
                  "val_error_std_deg": m.error_std_deg}


# --- outputs ---------------------------------------------------------------------------------
def _checkpoint_meta(state: TrainState, record: EpochRecord) -> CheckpointMeta:
    return replace(
        state.meta, epoch=record.epoch, train_seconds=state.train_seconds,
        metrics={
            "val_rmse_deg": record.val_rmse_deg, "val_mae_deg": record.val_mae_deg,
            "val_error_std_deg": record.val_error_std_deg, "train_loss": record.train_loss,
            "zero_rmse_deg": state.zero_rmse_deg, "val_fraction": state.config.val_fraction,
            "train_clips": float(len(state.train_ds)), "val_clips": float(len(state.val_ds)),
        },
    )


def save_epoch(state: TrainState, record: EpochRecord, pred: np.ndarray) -> None:
    """last.ckpt (with the training state), best.ckpt and the plot if the RMSE improved."""
    out = state.config.out_dir
    out.mkdir(parents=True, exist_ok=True)
    meta = _checkpoint_meta(state, record)
    improved = record.val_rmse_deg < state.best_rmse_deg
    if improved:
        state.best_rmse_deg, state.best_epoch = record.val_rmse_deg, record.epoch
        save_checkpoint(out / BEST, state.net, meta)
        idx = stretch_indices(state.val_ds.refs)
        drive = state.drives[state.val_ds.refs[0].drive]
        plot_prediction(out / VAL_PLOT, state.val_ds.targets_deg[idx], pred[idx], drive.rate_hz,
                        f"{meta.model}/{meta.preset}, epoch {record.epoch}: validation stretch "
                        f"({drive.name}), RMSE {record.val_rmse_deg:.2f} deg")
    run = {
        "torch_rng": torch.get_rng_state(),
        "sampler_rng": state.sampler.get_state(),
        "augment_rng": state.augmenter.get_state(),
        "best_rmse_deg": state.best_rmse_deg,
        "best_epoch": state.best_epoch,
        "history": json.dumps([asdict(h) for h in state.history]),
    }
    save_checkpoint(out / LAST, state.net, meta, optimizer_state=state.optimizer.state_dict(),
                    train_state=run)
    write_metrics(state)


def metrics_summary(state: TrainState) -> dict:
    c, meta = state.config, state.meta
    best = next((h for h in state.history if h.epoch == state.best_epoch), None)
    last = state.history[-1] if state.history else None
    return {
        "model": meta.model, "preset": meta.preset,
        "input_height_px": meta.height_px, "input_width_px": meta.width_px,
        "clip_len": meta.clip_len, "data_spec": meta.data_spec,
        # What every *_deg figure here is (stlstm.runtime.angle):
        "steering_quantity": meta.steering_quantity, "steering_unit": meta.steering_unit,
        "steering_sign": meta.steering_sign,
        "epochs": state.epoch, "epochs_requested": c.epochs, "seconds": state.train_seconds,
        "prepare_seconds": state.prepare_seconds, "stopped_by": state.stopped_by or None,
        # The best epoch's (= best.ckpt's) validation figures:
        "val_rmse_deg": best.val_rmse_deg if best else None,
        "val_mae_deg": best.val_mae_deg if best else None,
        "val_error_std_deg": best.val_error_std_deg if best else None,
        "best_epoch": state.best_epoch,
        "last_val_rmse_deg": last.val_rmse_deg if last else None,
        "last_val_mae_deg": last.val_mae_deg if last else None,
        "zero_rmse_deg": state.zero_rmse_deg, "zero_mae_deg": state.zero_mae_deg,
        "train_clips": len(state.train_ds), "val_clips": len(state.val_ds),
        "val_fraction": c.val_fraction, "max_train_clips": c.max_train_clips,
        "max_minutes": c.max_minutes,
        "frame_rate_hz": meta.frame_rate_hz,
        "steering_min_deg": meta.steering_min_deg, "steering_max_deg": meta.steering_max_deg,
        "seed": c.seed, "lr": c.lr, "batch_size": c.batch_size,
        "crop_top_frac": c.crop_top_frac, "crop_bottom_frac": c.crop_bottom_frac,
        "augment": asdict(c.augment), "label_smooth_frames": c.label_smooth_frames,
        "patience": c.patience,
        "threads": torch.get_num_threads(),
        "params": sum(p.numel() for p in state.net.parameters()),
        "package_version": meta.package_version, "torch_version": torch.__version__,
        "history": [asdict(h) for h in state.history],
    }


def write_metrics(state: TrainState) -> Path:
    path = state.config.out_dir / METRICS
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(metrics_summary(state), indent=2) + "\n")
    os.replace(tmp, path)
    return path


# --- the run ---------------------------------------------------------------------------------
def run_epochs(state: TrainState, log: Log = _quiet) -> TrainState:
    """Epochs until ``config.epochs`` (or the time budget); checkpoints after each."""
    while state.epoch < state.config.epochs and not state.stopped_by:
        loss, batches, seconds = train_epoch(state)
        state.train_seconds += seconds
        state.epoch += 1
        pred, val = validate(state)
        record = EpochRecord(state.epoch, loss, val["val_rmse_deg"], val["val_mae_deg"],
                             val["val_error_std_deg"], seconds, batches)
        state.history.append(record)
        save_epoch(state, record, pred)
        patience = state.config.patience
        if patience is not None and state.epoch - state.best_epoch >= patience:
            state.stopped_by = "patience"
        log(f"epoch {record.epoch}/{state.config.epochs}: train loss {loss:.3f} deg^2, "
            f"val RMSE {record.val_rmse_deg:.3f} deg, MAE {record.val_mae_deg:.3f} deg "
            f"(zero {state.zero_rmse_deg:.3f}), {seconds:.1f} s"
            + {"max_minutes": " [time budget reached]",
               "patience": f" [no better val RMSE for {patience} epochs: stopped]"}.get(
                   state.stopped_by, ""))
    write_metrics(state)
    return state


def train(config: TrainConfig, log: Log = _quiet) -> dict:
    """Train per ``config``; returns the metrics.json content. Raises DataError, CheckpointError,
    UnknownModelError, TrainError, MetricsError."""
    state = setup(config, log)
    run_epochs(state, log)
    return metrics_summary(state)


def parse_args(argv: list[str] | None) -> TrainConfig:
    p = argparse.ArgumentParser(
        prog="stlstm-train",
        description="Train a steering model (MSE, Adam) on a data spec; checkpoints, metrics.json "
        "and val_plot.png land in --out.",
    )
    p.add_argument("--model", required=True, help="stlstm, hotz or pilotnet")
    p.add_argument("--preset", help="model preset (default: stlstm edge, hotz/pilotnet paper)")
    p.add_argument("--data", required=True, metavar="SPEC",
                   help="synthetic[:N[:SEED]], udacity:PATH, udacity-ch2:PATH or comma:PATH")
    p.add_argument("--epochs", type=int, required=True, help="total epochs (also with --resume)")
    p.add_argument("--out", required=True, type=Path, metavar="DIR")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--batch-size", type=int, default=20)
    p.add_argument("--val-fraction", type=float, default=DEFAULT_VAL_FRACTION)
    p.add_argument("--max-train-clips", type=int, help="train on a seeded subset of this many")
    p.add_argument("--max-minutes", type=float, help="stop training after this wall-clock time")
    p.add_argument("--resume", action="store_true", help="continue DIR/last.ckpt")
    p.add_argument("--threads", type=int, help="torch threads (default: every core)")
    p.add_argument("--crop-top-frac", type=float, default=0.0)
    p.add_argument("--crop-bottom-frac", type=float, default=0.0)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    aug = p.add_argument_group("training-time augmentation and targets (models/augment.py)")
    aug.add_argument("--augment-brightness", type=float, default=0.0, metavar="A",
                     help="per-clip gain in [1-A, 1+A]")
    aug.add_argument("--augment-contrast", type=float, default=0.0, metavar="A")
    aug.add_argument("--augment-saturation", type=float, default=0.0, metavar="A")
    aug.add_argument("--augment-shift-px", type=int, default=0, metavar="N",
                     help="random horizontal shift of up to N model-input pixels")
    aug.add_argument("--augment-shift-deg-per-px", type=float, default=0.0, metavar="D",
                     help="label change per pixel of shift (steering correction)")
    aug.add_argument("--augment-flip", action="store_true",
                     help="mirror half the clips left-right, label negated")
    aug.add_argument("--label-smooth-frames", type=int, default=1, metavar="K",
                     help="training targets averaged over K frames (centred; 1: as recorded)")
    p.add_argument("--patience", type=int, metavar="N",
                   help="early stopping: stop after N epochs without a better validation RMSE")
    a = p.parse_args(argv)
    return TrainConfig(
        model=a.model, preset=a.preset, data_spec=a.data, epochs=a.epochs, out_dir=a.out,
        seed=a.seed, lr=a.lr, batch_size=a.batch_size, val_fraction=a.val_fraction,
        max_train_clips=a.max_train_clips, max_minutes=a.max_minutes, resume=a.resume,
        threads=a.threads, crop_top_frac=a.crop_top_frac, crop_bottom_frac=a.crop_bottom_frac,
        progress=not a.no_progress,
        augment=AugmentConfig(a.augment_brightness, a.augment_contrast, a.augment_saturation,
                              a.augment_shift_px, a.augment_shift_deg_per_px, a.augment_flip),
        label_smooth_frames=a.label_smooth_frames, patience=a.patience,
    )


def main(argv: list[str] | None = None) -> int:
    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    try:
        summary = train(parse_args(argv), log)  # a bad config value: one line too
    except StlstmError as e:
        return exit_with("stlstm-train", e)
    print(json.dumps({k: summary[k] for k in ("model", "preset", "epochs", "val_rmse_deg",
                                              "val_mae_deg", "zero_rmse_deg", "seconds")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``stlstm-train``: train a model (ST-LSTM, Hotz CNN, PilotNet) on a data spec, as in the paper.

MSE loss on the steering angle in degrees, Adam, batch 20. Clips come from ``split_blocks``
with 3-frame clips for every model (a 1-frame model sees each clip's last frame), so all models
of a data spec share the same validation targets. Per drive, three contiguous blocks in time:
training, validation (``--val-fraction``: the best epoch, early stopping) and, with
``--test-fraction``, a test block last, scored once after training with best.ckpt's weights and
reported in metrics.json, never used to choose anything. After each epoch: validation RMSE/MAE in
degrees, ``DIR/last.ckpt`` (weights, optimizer, history: what ``--resume`` continues from),
``DIR/best.ckpt`` (lowest validation RMSE), ``DIR/metrics.json``; ``DIR/val_plot.png`` shows the
best model over a validation stretch (the paper's Fig. 7).

The same command runs on one process or under ``torchrun`` (``stlstm.models.distributed``): one
process per rank, DistributedDataParallel (gradients averaged over the ranks), ``--batch-size``
the global batch split evenly over the ranks, a DistributedSampler giving each rank its share of
every epoch's shuffled clips (the order a function of seed and epoch only, so the same for any
number of ranks and after a resume), BatchNorm over the global batch (``--no-sync-bn``: per
rank), validation predictions gathered so every rank computes the same figures, and rank 0 alone
logging, drawing the progress bar and writing files. Frames are cached in memory (``--workers
0``, small sets) or streamed from the files by DataLoader workers (``--workers N``).

Setup (data, datasets, model, optimizer, resume) and one epoch's step are separate functions;
``train(config)`` wires them and is what the tests call.
"""

from __future__ import annotations

import gc
import json
import os
import random
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from ..runtime.core.cliargs import (
    OneLineParser,
    OutputPathError,
    add_version,
    check_writable_dir,
    entry_point,
    path_arg,
    ranged,
)
from ..runtime.core.config import SEED, Range
from ..runtime.core.contract import package_version
from ..runtime.core.errors import StlstmError, exit_with
from ..runtime.core.preprocess import FrameGeometry
from ..runtime.data.base import DataError, Drive, label_convention
from ..runtime.data.spec import load_drives, resolved_spec
from .augment import AugmentConfig, augment_batch, smoothed_targets
from .checkpoint import (
    DEFAULT_VAL_FRACTION,
    CheckpointError,
    CheckpointMeta,
    load_checkpoint,
    save_checkpoint,
)
from .clips import fraction_flags_error, split_blocks
from .dataset import (
    TARGET_CLIP_LEN,
    ClipDataset,
    available_memory_bytes,
    check_cache_fits,
)
from .distributed import (
    DEVICES,
    PRECISIONS,
    DistContext,
    all_sum,
    any_rank,
    broadcast_object,
    cpu_has_fast_bf16,
    epoch_seed,
    gather_rows,
    prepare_for_precision,
    settled,
    start,
    stop,
    sync_batchnorm,
)
from .evaluate import EVAL_BATCH, predict_batches
from .loader import (
    DEFAULT_PREFETCH_BATCHES,
    check_loader_settings,
    clip_loader,
)
from .metrics import steering_metrics, zero_predictor_metrics
from .plots import plot_prediction, plot_training_curves, stretch_indices
from .registry import build_model, model_spec
from .step import train_step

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
    batch_size: int = 20  # the paper's; the global batch, split evenly over the ranks
    val_fraction: float = DEFAULT_VAL_FRACTION
    test_fraction: float = 0.0  # the last share of each drive, scored after training only
    max_train_clips: int | None = None  # a seeded random subset of the training clips
    max_minutes: float | None = None  # training wall-clock budget (preparation excluded)
    resume: bool = False
    threads: int | None = None  # None: the cores shared out over this machine's ranks
    crop_top_frac: float = 0.0
    crop_bottom_frac: float = 0.0
    progress: bool = True
    augment: AugmentConfig = field(default_factory=AugmentConfig)  # training batches only
    label_smooth_frames: int = 1  # training targets averaged over this many frames (1: raw)
    patience: int | None = None  # stop after this many epochs without a better val RMSE
    device: str = "auto"  # cpu, cuda, auto (CUDA when torch sees a GPU)
    precision: str = "fp32"  # fp32, bf16 (autocast), fp16 (CUDA, gradient scaler)
    workers: int = 0  # DataLoader workers per rank: 0 = frames cached in memory, N = streamed
    prefetch_batches: int = DEFAULT_PREFETCH_BATCHES  # ready batches per worker
    sync_bn: bool = True  # BatchNorm statistics over the global batch when several ranks


@dataclass
class EpochRecord:
    epoch: int
    train_loss: float  # mean MSE over the epoch's batches (and ranks), deg^2
    val_rmse_deg: float
    val_mae_deg: float
    val_error_std_deg: float
    seconds: float
    batches: int  # optimizer steps
    data_wait_seconds: float = 0.0  # rank 0's time waiting for the loader's next batch
    # --max-minutes ended it before its last batch: it counts as done (a --resume goes on with
    # the next epoch), and metrics.json lists it in cut_short_epochs
    cut_short: bool = False


@dataclass
class TrainState:
    """Everything a run carries between epochs (and through a checkpoint)."""

    config: TrainConfig
    ctx: DistContext
    drives: list[Drive]
    train_ds: ClipDataset
    val_ds: ClipDataset
    net: nn.Module  # the model itself (what checkpoints hold)
    model: nn.Module  # what the step calls: ``net``, or DDP around it
    optimizer: torch.optim.Optimizer
    scaler: torch.amp.GradScaler | None
    train_sampler: DistributedSampler[int]
    train_loader: DataLoader
    val_loader: DataLoader
    loader_rng: torch.Generator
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
    test_ds: ClipDataset | None = None  # the test block (--test-fraction), or none
    test_figures: dict[str, Any] = field(default_factory=dict)  # best.ckpt on it, at the end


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
    """(drives, train, val, canonical spec); cached in memory without loader workers, streamed
    with. Raises DataError (bad spec, files, empty split)."""
    drives, train_ds, val_ds, _, data_spec = build_blocks(config)
    return drives, train_ds, val_ds, data_spec


def build_blocks(
    config: TrainConfig,
) -> tuple[list[Drive], ClipDataset, ClipDataset, ClipDataset | None, str]:
    """(drives, train, val, test or None without --test-fraction, canonical spec): the three
    blocks in time of ``split_blocks``. Raises DataError (bad spec, files, empty block)."""
    spec = model_spec(config.model, config.preset)
    data_spec = str(resolved_spec(config.data_spec))  # absolute: resume and export find it
    drives = load_drives(data_spec)
    blocks = split_blocks(drives, TARGET_CLIP_LEN, config.val_fraction, config.test_fraction)
    train_refs, val_refs = blocks.train, blocks.val
    train_refs = _subset(train_refs, config.max_train_clips, config.seed)
    geometry = FrameGeometry(
        spec.height_px, spec.width_px, config.crop_top_frac, config.crop_bottom_frac, "area"
    )
    cache = config.workers == 0
    train_ds = ClipDataset(drives, train_refs, geometry, spec.clip_len, cache=cache)
    if config.label_smooth_frames > 1:  # validation keeps the labels as they are
        train_ds.targets_deg = smoothed_targets(drives, train_refs, config.label_smooth_frames)
    val_ds = ClipDataset(drives, val_refs, geometry, spec.clip_len, cache=cache)
    # read once, after training: never cached up front, nor counted in the cache's budget
    test_ds = (
        ClipDataset(drives, blocks.test, geometry, spec.clip_len, cache=False)
        if blocks.test
        else None
    )
    return drives, train_ds, val_ds, test_ds, data_spec


def initial_meta(
    config: TrainConfig, drives: list[Drive], train_ds: ClipDataset, data_spec: str
) -> CheckpointMeta:
    spec = model_spec(config.model, config.preset)
    used = sorted({r.drive for r in train_ds.refs})
    rate_hz = float(np.median([drives[k].rate_hz for k in used]))
    labels = label_convention(drives)
    return CheckpointMeta(
        model=spec.model,
        preset=spec.preset,
        height_px=spec.height_px,
        width_px=spec.width_px,
        clip_len=spec.clip_len,
        data_spec=data_spec,
        epochs=config.epochs,
        seed=config.seed,
        frame_rate_hz=rate_hz,
        steering_min_deg=float(train_ds.targets_deg.min()),
        steering_max_deg=float(train_ds.targets_deg.max()),
        crop_top_frac=config.crop_top_frac,
        crop_bottom_frac=config.crop_bottom_frac,
        resize_interp="area",
        package_version=package_version(),
        steering_quantity=labels.quantity,
        steering_unit=labels.unit,
        steering_sign=labels.sign,
    )


def check_config(config: TrainConfig, world_size: int) -> None:
    """Raises TrainError / LoaderError for settings that cannot work together."""
    if config.epochs < 1:
        raise TrainError(f"--epochs: expected >= 1, found {config.epochs}")
    if config.batch_size < 1:
        raise TrainError(f"--batch-size: expected >= 1, found {config.batch_size}")
    if config.batch_size % world_size:
        raise TrainError(
            f"--batch-size {config.batch_size} (the global batch) does not split "
            f"evenly over {world_size} ranks: pass a multiple of {world_size}"
        )
    check_loader_settings(config.workers, config.prefetch_batches)


def _check_out_dir(config: TrainConfig) -> None:
    """On rank 0: the output folder is new (or resumed) and writable."""
    last = config.out_dir / LAST
    if last.exists() and not config.resume:
        raise TrainError(f"{last} exists: pass --resume to continue it, or choose another --out")
    if config.resume and not last.exists():
        raise CheckpointError(f"{last}: no such checkpoint file to resume from")
    try:
        config.out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TrainError(
            f"--out {config.out_dir}: cannot create the folder ({e.strerror})"
        ) from None
    if not os.access(config.out_dir, os.W_OK):
        raise TrainError(f"--out {config.out_dir}: folder not writable")


def _default_threads(ctx: DistContext) -> int:
    return max(1, (os.cpu_count() or 1) // ctx.ranks.local_world_size)


def _build_net(config: TrainConfig, ctx: DistContext) -> nn.Module:
    net = build_model(config.model, config.preset).to(ctx.device)
    prepare_for_precision(net, ctx.device, config.precision)
    if ctx.distributed and config.sync_bn:
        net = sync_batchnorm(net, ctx.device)
    return net


def _wrap(net: nn.Module, ctx: DistContext) -> nn.Module:
    """DDP around the model when several ranks (its constructor broadcasts rank 0's weights)."""
    if not ctx.distributed:
        return net
    ids = [ctx.device.index] if ctx.device.type == "cuda" else None
    return DistributedDataParallel(net, device_ids=ids)


def _loaders(
    config: TrainConfig,
    ctx: DistContext,
    train_ds: ClipDataset,
    val_ds: ClipDataset,
) -> tuple[DistributedSampler[int], DataLoader, DataLoader, torch.Generator]:
    """The training loader (this rank's share of a shuffled epoch, the per-rank batch) and the
    validation loader (this rank's contiguous-free share, in order)."""
    w, r = ctx.world_size, ctx.rank
    train_sampler: DistributedSampler[int] = DistributedSampler(
        train_ds, num_replicas=w, rank=r, shuffle=True, seed=config.seed, drop_last=False
    )
    val_sampler: DistributedSampler[int] = DistributedSampler(
        val_ds, num_replicas=w, rank=r, shuffle=False, drop_last=False
    )
    rng = torch.Generator()
    pin = ctx.device.type == "cuda"
    train_loader = clip_loader(
        train_ds,
        config.batch_size // w,
        train_sampler,
        config.workers,
        config.prefetch_batches,
        pin,
        rng,
    )
    val_loader = clip_loader(
        val_ds, EVAL_BATCH, val_sampler, config.workers, config.prefetch_batches, pin, rng
    )
    return train_sampler, train_loader, val_loader, rng


def setup(config: TrainConfig, ctx: DistContext | None = None, log: Log = _quiet) -> TrainState:
    """Data, model, optimizer, loaders; from DIR/last.ckpt with ``resume``. Raises DataError,
    CheckpointError, UnknownModelError, TrainError, LoaderError, DistError."""
    ctx = ctx or DistContext()
    check_config(config, ctx.world_size)
    spec = model_spec(config.model, config.preset)  # UnknownModelError first, before any data
    config = replace(config, preset=spec.preset, out_dir=Path(config.out_dir))
    with settled(ctx):
        if ctx.is_main:
            _check_out_dir(config)
    torch.set_num_threads(config.threads or _default_threads(ctx))
    seed_everything(config.seed)
    t0 = time.perf_counter()
    with settled(ctx):
        drives, train_ds, val_ds, test_ds, data_spec = build_blocks(config)
        if train_ds.cache:
            check_cache_fits(
                [train_ds, val_ds], ctx.ranks.local_world_size, available_memory_bytes()
            )
    net = _build_net(config, ctx)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    augmenter = torch.Generator()  # reseeded each epoch, per rank (train_epoch)
    meta = initial_meta(config, drives, train_ds, data_spec)
    zero = zero_predictor_metrics(val_ds.targets_deg)
    sampler, train_loader, val_loader, rng = _loaders(config, ctx, train_ds, val_ds)
    state = TrainState(
        config,
        ctx,
        drives,
        train_ds,
        val_ds,
        net,
        net,
        optimizer,
        ctx.grad_scaler(),
        sampler,
        train_loader,
        val_loader,
        rng,
        meta,
        augmenter,
        zero.rmse_deg,
        zero.mae_deg,
        test_ds=test_ds,
    )
    if config.resume:
        _restore(state, config.out_dir / LAST, log)
    state.model = _wrap(net, ctx)
    with settled(ctx):
        _warm(state)
    state.prepare_seconds = time.perf_counter() - t0
    how = (
        "frames cached in memory"
        if train_ds.cache
        else f"streamed by {config.workers} loader worker(s) per rank"
    )
    test = f", {len(test_ds)} test clips (scored after training only)" if test_ds else ""
    log(
        f"{spec.model}/{spec.preset}: {len(train_ds)} training clips, {len(val_ds)} validation "
        f"clips{test} of {data_spec} ({how}); zero-predictor val RMSE {zero.rmse_deg:.3f} deg; "
        f"data ready in {state.prepare_seconds:.1f} s"
    )
    log(
        f"{ctx.world_size} rank(s) on {ctx.device.type}"
        + (f" ({ctx.backend})" if ctx.backend else "")
        + f", {config.precision}, batch {config.batch_size} ({config.batch_size // ctx.world_size}"
        f" per rank), {torch.get_num_threads()} torch thread(s) per rank"
    )
    if ctx.device.type == "cpu" and config.precision == "bf16" and not cpu_has_fast_bf16():
        log("warning: this CPU has no native bf16 (AVX-512-BF16 / AMX): bf16 is emulated, slower")
    return state


def _warm(state: TrainState) -> None:
    """With the memory cache: read and preprocess every frame once, up front (so epoch times
    measure training): all training clips (each epoch gives a rank other ones) and this rank's
    share of the validation clips."""
    if not state.train_ds.cache:
        return
    val_share = list(state.val_loader.sampler)
    total = len(state.train_ds) + len(val_share)
    with tqdm(
        total=total,
        desc="reading frames",
        unit="clip",
        file=sys.stderr,
        disable=not (state.config.progress and state.ctx.is_main),
        mininterval=_interval(),
    ) as bar:
        state.train_ds.warm(bar.update)
        state.val_ds.warm(bar.update, val_share)


def _read_resume(state: TrainState, path: Path) -> dict:
    """On rank 0: what a run continues from (weights, optimizer, history) out of a checkpoint
    of the same model/preset and data."""
    c = state.config
    net, meta, payload = load_checkpoint(path, model=c.model, preset=c.preset)
    try:  # a relative PATH of an older checkpoint: taken from the current folder, as before
        trained_on = str(resolved_spec(meta.data_spec))
    except DataError:
        trained_on = meta.data_spec
    if trained_on != state.meta.data_spec:
        raise TrainError(f"{path}: trained on {trained_on!r}, --data is {state.meta.data_spec!r}")
    run, adam = payload.get("train_state"), payload.get("optimizer")
    if not isinstance(run, dict) or not isinstance(adam, dict):
        raise CheckpointError(f"{path}: no training state to resume (not a {LAST} of stlstm-train)")
    logged = run.get(
        "settings",
        {
            "seed": meta.seed,
            "crop_top_frac": meta.crop_top_frac,
            "crop_bottom_frac": meta.crop_bottom_frac,
        },
    )
    for name, value in resume_settings(c).items():
        if name in logged and logged[name] != value:
            raise TrainError(
                f"{path}: trained with {RESUME_FLAGS[name]} {logged[name]!r}, "
                f"now {value!r}: --resume continues a run as it was; start a new "
                f"--out to train with other settings"
            )
    return {
        "model": net.state_dict(),
        "optimizer": adam,
        "run": run,
        "epoch": meta.epoch,
        "train_seconds": meta.train_seconds,
    }


# What a resumed run must keep: each changes the data, the split, the targets or the
# optimisation of the epochs already run (the rest, e.g. --epochs, --max-minutes, --threads,
# --workers, --device, the number of ranks and so --no-sync-bn, may change). Setting -> the
# flag that sets it.
RESUME_FLAGS = {
    "seed": "--seed",
    "lr": "--lr",
    "batch_size": "--batch-size",
    "val_fraction": "--val-fraction",
    "test_fraction": "--test-fraction",
    "max_train_clips": "--max-train-clips",
    "crop_top_frac": "--crop-top-frac",
    "crop_bottom_frac": "--crop-bottom-frac",
    "label_smooth_frames": "--label-smooth-frames",
    "augment.brightness": "--augment-brightness",
    "augment.contrast": "--augment-contrast",
    "augment.saturation": "--augment-saturation",
    "augment.shift_px": "--augment-shift-px",
    "augment.shift_deg_per_px": "--augment-shift-deg-per-px",
    "augment.flip": "--augment-flip",
}


def resume_settings(config: TrainConfig) -> dict[str, Any]:
    """The settings of RESUME_FLAGS, as plain values (stored in last.ckpt's train_state)."""
    out: dict[str, Any] = {}
    for name in RESUME_FLAGS:
        obj: Any = config
        for part in name.split("."):
            obj = getattr(obj, part)
        out[name] = obj
    return out


def _restore(state: TrainState, path: Path, log: Log) -> None:
    """Rank 0 reads the checkpoint (only it needs to see the folder), every rank gets it."""
    resume = None
    with settled(state.ctx):
        if state.ctx.is_main:
            resume = _read_resume(state, path)
    resume = broadcast_object(state.ctx, resume)
    state.net.load_state_dict(resume["model"])
    state.optimizer.load_state_dict(resume["optimizer"])
    run = resume["run"]
    state.epoch = int(resume["epoch"])
    state.best_rmse_deg = float(run["best_rmse_deg"])
    state.best_epoch = int(run["best_epoch"])
    state.history = [EpochRecord(**h) for h in json.loads(run["history"])]
    state.train_seconds = float(resume["train_seconds"])
    state.meta = replace(state.meta, epochs=state.config.epochs)
    before = int(run.get("world_size", 1))
    log(
        f"resuming {path} after epoch {state.epoch}"
        + (
            f" (trained on {before} rank(s) so far, now {state.ctx.world_size})"
            if before != state.ctx.world_size
            else ""
        )
    )
    cut = [h for h in state.history if h.cut_short]
    if cut:
        log(
            f"warning: epoch(s) {', '.join(str(h.epoch) for h in cut)} ended early by "
            f"--max-minutes ({', '.join(f'{h.batches} batches' for h in cut)}) and count as "
            f"done: this run continues with epoch {state.epoch + 1}"
        )


# --- one epoch -------------------------------------------------------------------------------
def _interval() -> float:
    return 0.5 if sys.stderr.isatty() else 30.0


def _budget_left_s(state: TrainState, epoch_start: float) -> float:
    if state.config.max_minutes is None:
        return float("inf")
    spent = state.train_seconds + (time.perf_counter() - epoch_start)
    return state.config.max_minutes * 60.0 - spent


def _shared_error(ctx: DistContext, error: StlstmError) -> StlstmError:
    """An error every rank raises at the same point: printed by rank 0 only."""
    if not ctx.is_main:
        error.reported_elsewhere = True  # type: ignore[attr-defined]
    return error


def train_epoch(state: TrainState) -> tuple[float, int, float, float]:
    """One pass over this rank's share of the shuffled training clips: (mean loss deg^2 over
    every rank's batches, batches, seconds, seconds waiting for data).

    Stops early on every rank, setting ``state.stopped_by``, when the ``max_minutes`` budget
    runs out on any.
    """
    c, ctx = state.config, state.ctx
    state.model.train()
    state.train_sampler.set_epoch(state.epoch)
    seed = epoch_seed(c.seed, state.epoch, ctx.rank)
    torch.manual_seed(seed)  # dropout
    state.loader_rng.manual_seed(seed)  # the loader workers' seeds
    state.augmenter.manual_seed(epoch_seed(c.seed + 2, state.epoch, ctx.rank))  # augment_batch
    t0 = time.perf_counter()
    total, batches, wait = 0.0, 0, 0.0
    desc = f"epoch {state.epoch + 1}/{c.epochs}"
    with tqdm(
        total=len(state.train_loader),
        desc=desc,
        unit="batch",
        file=sys.stderr,
        disable=not (c.progress and ctx.is_main),
        mininterval=_interval(),
    ) as bar:
        batches_iter = iter(state.train_loader)
        while True:
            t_wait = time.perf_counter()
            item = next(batches_iter, None)
            wait += time.perf_counter() - t_wait
            if item is None:
                break
            clips, target, _ = item
            clips, target = augment_batch(clips, target, c.augment, state.augmenter)
            clips = clips.to(ctx.device, non_blocking=True)
            target = target.to(ctx.device, non_blocking=True)
            loss = train_step(state.model, state.optimizer, clips, target, ctx, state.scaler)
            total += float(loss)
            batches += 1
            bar.update(1)
            bar.set_postfix(loss=f"{total / batches:.3f}", refresh=False)
            if any_rank(ctx, _budget_left_s(state, t0) <= 0):
                state.stopped_by = "max_minutes"
                break
        del batches_iter  # stops the epoch's workers
    loss_sum, count = all_sum(ctx, [total, float(batches)])
    if not np.isfinite(loss_sum):
        raise _shared_error(
            ctx,
            TrainError(
                f"training diverged in epoch {state.epoch + 1} "
                f"(loss {loss_sum}); try a smaller --lr"
            ),
        )
    return loss_sum / max(count, 1.0), batches, time.perf_counter() - t0, wait


def predict_all(state: TrainState) -> np.ndarray:
    """Validation predictions (deg) in dataset order, the same on every rank: each rank predicts
    its share, then all are gathered."""
    idx, pred = predict_batches(state.net, state.val_loader, state.ctx.device)
    rows = gather_rows(state.ctx, np.stack([idx.astype(np.float64), pred.astype(np.float64)], 1))
    out = np.full(len(state.val_ds), np.nan, np.float32)
    out[rows[:, 0].astype(np.int64)] = rows[:, 1]
    return out


def validate(state: TrainState) -> tuple[np.ndarray, dict[str, float]]:
    pred = predict_all(state)
    m = steering_metrics(pred, state.val_ds.targets_deg)
    return pred, {
        "val_rmse_deg": m.rmse_deg,
        "val_mae_deg": m.mae_deg,
        "val_error_std_deg": m.error_std_deg,
    }


# --- outputs ---------------------------------------------------------------------------------
def _checkpoint_meta(state: TrainState, record: EpochRecord) -> CheckpointMeta:
    return replace(
        state.meta,
        epoch=record.epoch,
        train_seconds=state.train_seconds,
        metrics={
            "val_rmse_deg": record.val_rmse_deg,
            "val_mae_deg": record.val_mae_deg,
            "val_error_std_deg": record.val_error_std_deg,
            "train_loss": record.train_loss,
            "zero_rmse_deg": state.zero_rmse_deg,
            "val_fraction": state.config.val_fraction,
            "test_fraction": state.config.test_fraction,
            "train_clips": float(len(state.train_ds)),
            "val_clips": float(len(state.val_ds)),
        },
    )


def save_epoch(state: TrainState, record: EpochRecord, pred: np.ndarray) -> None:
    """Best epoch so far (every rank), and on rank 0: last.ckpt (with the training state),
    best.ckpt and the plot if the RMSE improved, metrics.json."""
    improved = record.val_rmse_deg < state.best_rmse_deg
    if improved:
        state.best_rmse_deg, state.best_epoch = record.val_rmse_deg, record.epoch
    if not state.ctx.is_main:
        return
    out = state.config.out_dir
    out.mkdir(parents=True, exist_ok=True)
    meta = _checkpoint_meta(state, record)
    if improved:
        save_checkpoint(out / BEST, state.net, meta)
        idx = stretch_indices(state.val_ds.refs)
        drive = state.drives[state.val_ds.refs[0].drive]
        plot_prediction(
            out / VAL_PLOT,
            state.val_ds.targets_deg[idx],
            pred[idx],
            drive.rate_hz,
            f"{meta.model}/{meta.preset}, epoch {record.epoch}: validation stretch "
            f"({drive.name}), RMSE {record.val_rmse_deg:.2f} deg",
        )
    run = {
        "world_size": state.ctx.world_size,
        "best_rmse_deg": state.best_rmse_deg,
        "best_epoch": state.best_epoch,
        "history": json.dumps([asdict(h) for h in state.history]),
        "settings": resume_settings(state.config),
    }
    save_checkpoint(
        out / LAST, state.net, meta, optimizer_state=state.optimizer.state_dict(), train_state=run
    )
    write_metrics(state)


def metrics_summary(state: TrainState) -> dict:
    c, meta = state.config, state.meta
    best = next((h for h in state.history if h.epoch == state.best_epoch), None)
    last = state.history[-1] if state.history else None
    return {
        "model": meta.model,
        "preset": meta.preset,
        "input_height_px": meta.height_px,
        "input_width_px": meta.width_px,
        "clip_len": meta.clip_len,
        "data_spec": meta.data_spec,
        # What every *_deg figure here is (stlstm.runtime.core.angle):
        "steering_quantity": meta.steering_quantity,
        "steering_unit": meta.steering_unit,
        "steering_sign": meta.steering_sign,
        "epochs": state.epoch,
        "epochs_requested": c.epochs,
        "seconds": state.train_seconds,
        "prepare_seconds": state.prepare_seconds,
        "stopped_by": state.stopped_by or None,
        "cut_short_epochs": [h.epoch for h in state.history if h.cut_short],
        # The best epoch's (= best.ckpt's) validation figures:
        "val_rmse_deg": best.val_rmse_deg if best else None,
        "val_mae_deg": best.val_mae_deg if best else None,
        "val_error_std_deg": best.val_error_std_deg if best else None,
        "best_epoch": state.best_epoch,
        "last_val_rmse_deg": last.val_rmse_deg if last else None,
        "last_val_mae_deg": last.val_mae_deg if last else None,
        "zero_rmse_deg": state.zero_rmse_deg,
        "zero_mae_deg": state.zero_mae_deg,
        "train_clips": len(state.train_ds),
        "val_clips": len(state.val_ds),
        "val_fraction": c.val_fraction,
        "max_train_clips": c.max_train_clips,
        # The test block (--test-fraction): best.ckpt scored on it once training ended (null
        # before then, and without a test block); it chose nothing
        "test_fraction": c.test_fraction,
        "test_clips": len(state.test_ds) if state.test_ds is not None else 0,
        **{k: state.test_figures.get(k) for k in TEST_KEYS},
        "max_minutes": c.max_minutes,
        "frame_rate_hz": meta.frame_rate_hz,
        "steering_min_deg": meta.steering_min_deg,
        "steering_max_deg": meta.steering_max_deg,
        "seed": c.seed,
        "lr": c.lr,
        "batch_size": c.batch_size,
        "crop_top_frac": c.crop_top_frac,
        "crop_bottom_frac": c.crop_bottom_frac,
        "augment": asdict(c.augment),
        "label_smooth_frames": c.label_smooth_frames,
        "patience": c.patience,
        "per_rank_batch_size": c.batch_size // state.ctx.world_size,
        "world_size": state.ctx.world_size,
        "device": state.ctx.device.type,
        "backend": state.ctx.backend,
        "precision": c.precision,
        "sync_bn": bool(c.sync_bn and state.ctx.distributed),
        "workers": c.workers,
        "prefetch_batches": c.prefetch_batches,
        "threads": torch.get_num_threads(),
        "params": sum(p.numel() for p in state.net.parameters()),
        "package_version": meta.package_version,
        "torch_version": torch.__version__,
        "history": [asdict(h) for h in state.history],
    }


TEST_KEYS = (
    "test_rmse_deg",
    "test_mae_deg",
    "test_error_std_deg",
    "test_zero_rmse_deg",
    "test_zero_mae_deg",
    "test_of_epoch",
)


def score_test_block(state: TrainState) -> None:
    """On rank 0: best.ckpt's weights (the epoch the validation block chose) on the test block,
    into ``state.test_figures``; nothing without a test block or a best epoch."""
    if state.test_ds is None or not state.ctx.is_main or state.best_epoch < 1:
        return
    net, _, _ = load_checkpoint(
        state.config.out_dir / BEST, model=state.config.model, preset=state.config.preset
    )
    device = state.ctx.device
    idx, scored = predict_batches(net.to(device), clip_loader(state.test_ds, EVAL_BATCH), device)
    pred = np.empty(len(state.test_ds), np.float32)
    pred[idx] = scored
    m = steering_metrics(pred, state.test_ds.targets_deg)
    z = zero_predictor_metrics(state.test_ds.targets_deg)
    state.test_figures = {
        "test_rmse_deg": m.rmse_deg,
        "test_mae_deg": m.mae_deg,
        "test_error_std_deg": m.error_std_deg,
        "test_zero_rmse_deg": z.rmse_deg,
        "test_zero_mae_deg": z.mae_deg,
        "test_of_epoch": state.best_epoch,
    }


def write_metrics(state: TrainState) -> Path | None:
    """metrics.json, on rank 0 (None elsewhere)."""
    if not state.ctx.is_main:
        return None
    path = state.config.out_dir / METRICS
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(metrics_summary(state), indent=2) + "\n")
    os.replace(tmp, path)
    return path


# --- the run ---------------------------------------------------------------------------------
def _out_of_time(state: TrainState) -> bool:
    """Whether the time budget ended the epoch just trained (train_epoch sets stopped_by)."""
    return state.stopped_by == "max_minutes"


def run_epochs(state: TrainState, log: Log = _quiet) -> TrainState:
    """Epochs until ``config.epochs`` (or the time budget); checkpoints after each."""
    while state.epoch < state.config.epochs and not state.stopped_by:
        loss, batches, seconds, wait = train_epoch(state)
        state.train_seconds += seconds
        state.epoch += 1
        pred, val = validate(state)
        record = EpochRecord(
            state.epoch,
            loss,
            val["val_rmse_deg"],
            val["val_mae_deg"],
            val["val_error_std_deg"],
            seconds,
            batches,
            wait,
            cut_short=_out_of_time(state) and batches < len(state.train_loader),
        )
        state.history.append(record)
        save_epoch(state, record, pred)
        patience = state.config.patience
        if patience is not None and state.epoch - state.best_epoch >= patience:
            state.stopped_by = "patience"
        log(
            f"epoch {record.epoch}/{state.config.epochs}: train loss {loss:.3f} deg^2, "
            f"val RMSE {record.val_rmse_deg:.3f} deg, MAE {record.val_mae_deg:.3f} deg "
            f"(zero {state.zero_rmse_deg:.3f}), {seconds:.1f} s ({wait:.1f} s waiting for data)"
            + {
                "max_minutes": " [time budget reached]",
                "patience": f" [no better val RMSE for {patience} epochs: stopped]",
            }.get(state.stopped_by, "")
        )
    score_test_block(state)
    if state.test_figures:
        log(
            f"test block (best epoch {state.best_epoch}, chose nothing): RMSE "
            f"{state.test_figures['test_rmse_deg']:.3f} deg (zero "
            f"{state.test_figures['test_zero_rmse_deg']:.3f})"
        )
    plot_training_curves(write_metrics(state), state.history, state.best_epoch)
    return state


def train(config: TrainConfig, log: Log = _quiet) -> dict:
    """Train per ``config``, on this process or as one rank of a torchrun launch; returns the
    metrics.json content (every rank). Raises DataError, CheckpointError, UnknownModelError,
    TrainError, MetricsError, LoaderError, DistError."""
    ctx = start(config.device, config.precision)
    state = None
    try:
        state = setup(config, ctx, log if ctx.is_main else _quiet)
        run_epochs(state, log if ctx.is_main else _quiet)
        summary = metrics_summary(state)
        all_sum(ctx, [0.0])  # every rank is done communicating before any of them tears down
        return summary
    finally:
        # The DDP wrapper's reducer holds the process group: freed after destroy_process_group
        # (when this frame went), its gloo destructor could wait forever on a thread still
        # blocked on a rank that had already exited (seen in test_train_distributed). So the
        # model goes first, while the group is whole, then the group.
        del state
        gc.collect()
        stop(ctx)


EPOCHS = Range(1, 1_000_000, integer=True)
LR = Range(0, 10, lo_open=True)
BATCH_SIZE = Range(1, 100_000, integer=True)
VAL_FRACTION = Range(0, 1, hi_open=True)
TEST_FRACTION = Range(0, 1, hi_open=True)
CLIPS = Range(1, 10**12, integer=True)
MINUTES = Range(0, 10**7, lo_open=True, unit="min")
TORCH_THREADS = Range(1, 1024, integer=True)
CROP_FRAC = Range(0, 1, hi_open=True)
WORKERS = Range(0, 256, integer=True)
PREFETCH = Range(1, 1024, integer=True)
AUGMENT_GAIN = Range(0, 1, hi_open=True)  # photometric gain in [1 - A, 1 + A]
SHIFT_PX = Range(0, 1024, integer=True, unit="px")
SHIFT_DEG_PER_PX = Range(-90, 90, unit="deg/px")
SMOOTH_FRAMES = Range(1, 1001, integer=True, unit="frames")
PATIENCE = Range(1, 1_000_000, integer=True, unit="epochs")


def parse_args(argv: list[str] | None) -> TrainConfig:
    """The flags, each number checked against its range (one line, exit 2, before any work)."""
    p = OneLineParser(
        prog="stlstm-train",
        description="Train a steering model (MSE, Adam) on a data spec; checkpoints, metrics.json "
        "and val_plot.png land in --out. Runs as it is under torchrun (one process per rank).",
    )
    add_version(p)
    p.add_argument("--model", required=True, help="stlstm, hotz or pilotnet")
    p.add_argument("--preset", help="model preset (default: stlstm edge, hotz/pilotnet paper)")
    p.add_argument(
        "--data",
        required=True,
        metavar="SPEC",
        help="synthetic[:N[:SEED]], udacity:PATH, udacity-ch2:PATH or comma:PATH",
    )
    p.add_argument(
        "--epochs", type=ranged(EPOCHS), required=True, help="total epochs (also with --resume)"
    )
    p.add_argument("--out", required=True, type=path_arg, metavar="DIR")
    p.add_argument("--seed", type=ranged(SEED), default=0)
    p.add_argument("--lr", type=ranged(LR), default=1e-3)
    p.add_argument(
        "--batch-size",
        type=ranged(BATCH_SIZE),
        default=20,
        help="the global batch (default 20, the paper's), split evenly over the ranks",
    )
    p.add_argument(
        "--val-fraction",
        type=ranged(VAL_FRACTION),
        default=DEFAULT_VAL_FRACTION,
        help="share of each drive, before the test block, that picks the best epoch "
        "and stops early (default 0.2)",
    )
    p.add_argument(
        "--test-fraction",
        type=ranged(TEST_FRACTION),
        default=0.0,
        help="share of each drive, last in time, kept as a test block: best.ckpt is "
        "scored on it after training, it chooses nothing (default 0: none; e.g. 0.2)",
    )
    p.add_argument(
        "--max-train-clips", type=ranged(CLIPS), help="train on a seeded subset of this many"
    )
    p.add_argument(
        "--max-minutes", type=ranged(MINUTES), help="stop training after this wall-clock time"
    )
    p.add_argument("--resume", action="store_true", help="continue DIR/last.ckpt")
    p.add_argument(
        "--threads",
        type=ranged(TORCH_THREADS),
        help="torch threads per rank (default: the cores over this machine's ranks)",
    )
    p.add_argument("--crop-top-frac", type=ranged(CROP_FRAC), default=0.0)
    p.add_argument("--crop-bottom-frac", type=ranged(CROP_FRAC), default=0.0)
    p.add_argument(
        "--device",
        choices=DEVICES,
        default="auto",
        help="cpu, cuda, or auto (default: CUDA when torch sees a GPU)",
    )
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="fp32",
        help="fp32 (default), bf16 (autocast; CPU AMX/AVX-512-BF16 or GPU), fp16 (CUDA)",
    )
    p.add_argument(
        "--workers",
        type=ranged(WORKERS),
        default=0,
        help="DataLoader workers per rank streaming clips from the files (default 0: "
        "every frame read once into memory)",
    )
    p.add_argument(
        "--prefetch",
        type=ranged(PREFETCH),
        default=DEFAULT_PREFETCH_BATCHES,
        help="batches each worker may have ready (default 2)",
    )
    p.add_argument(
        "--no-sync-bn",
        action="store_true",
        help="with several ranks, BatchNorm statistics per rank, not over the global batch",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    aug = p.add_argument_group("training-time augmentation and targets (models/augment.py)")
    aug.add_argument(
        "--augment-brightness",
        type=ranged(AUGMENT_GAIN),
        default=0.0,
        metavar="A",
        help="per-clip gain in [1-A, 1+A]",
    )
    aug.add_argument("--augment-contrast", type=ranged(AUGMENT_GAIN), default=0.0, metavar="A")
    aug.add_argument("--augment-saturation", type=ranged(AUGMENT_GAIN), default=0.0, metavar="A")
    aug.add_argument(
        "--augment-shift-px",
        type=ranged(SHIFT_PX),
        default=0,
        metavar="N",
        help="random horizontal shift of up to N model-input pixels",
    )
    aug.add_argument(
        "--augment-shift-deg-per-px",
        type=ranged(SHIFT_DEG_PER_PX),
        default=0.0,
        metavar="D",
        help="label change per pixel of shift (steering correction)",
    )
    aug.add_argument(
        "--augment-flip",
        action="store_true",
        help="mirror half the clips left-right, label negated",
    )
    aug.add_argument(
        "--label-smooth-frames",
        type=ranged(SMOOTH_FRAMES),
        default=1,
        metavar="K",
        help="training targets averaged over K frames (centred; 1: as recorded)",
    )
    p.add_argument(
        "--patience",
        type=ranged(PATIENCE),
        metavar="N",
        help="early stopping: stop after N epochs without a better validation RMSE",
    )
    a = p.parse_args(argv)
    if (why := fraction_flags_error(a.val_fraction, a.test_fraction)) is not None:
        p.error(why)
    if a.crop_top_frac + a.crop_bottom_frac >= 1.0:
        p.error(
            f"--crop-top-frac {a.crop_top_frac:g} + --crop-bottom-frac "
            f"{a.crop_bottom_frac:g} = {a.crop_top_frac + a.crop_bottom_frac:g}: the two "
            f"must sum to less than 1 (part of the frame must remain)"
        )
    return TrainConfig(
        model=a.model,
        preset=a.preset,
        data_spec=a.data,
        epochs=a.epochs,
        out_dir=a.out,
        seed=a.seed,
        lr=a.lr,
        batch_size=a.batch_size,
        val_fraction=a.val_fraction,
        test_fraction=a.test_fraction,
        max_train_clips=a.max_train_clips,
        max_minutes=a.max_minutes,
        resume=a.resume,
        threads=a.threads,
        crop_top_frac=a.crop_top_frac,
        crop_bottom_frac=a.crop_bottom_frac,
        progress=not a.no_progress,
        device=a.device,
        precision=a.precision,
        workers=a.workers,
        prefetch_batches=a.prefetch,
        sync_bn=not a.no_sync_bn,
        augment=AugmentConfig(
            a.augment_brightness,
            a.augment_contrast,
            a.augment_saturation,
            a.augment_shift_px,
            a.augment_shift_deg_per_px,
            a.augment_flip,
        ),
        label_smooth_frames=a.label_smooth_frames,
        patience=a.patience,
    )


def _with_rank(error: StlstmError) -> StlstmError:
    """Under torchrun, the error with its rank in front (``rank 1/2: ...``), same exit status."""
    world, rank = os.environ.get("WORLD_SIZE", "1"), os.environ.get("RANK", "0")
    if world in ("", "1"):
        return error
    labelled = StlstmError(f"rank {rank}/{world}: {error}")
    labelled.exit_status = error.exit_status
    return labelled


@entry_point("stlstm-train")
def main(argv: list[str] | None = None) -> int:
    try:
        config = parse_args(argv)
    except SystemExit as exc:  # a bad flag (one line said) or --help
        return int(exc.code or 0)
    except StlstmError as e:  # a bad config value: one line too
        return exit_with("stlstm-train", e)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    try:
        if os.environ.get("WORLD_SIZE", "1") in ("", "1"):  # under torchrun only rank 0 writes
            check_writable_dir(config.out_dir, "--out folder")  # before any work
        summary = train(config, log)
    except StlstmError as e:
        if getattr(e, "reported_elsewhere", False):  # the same error, printed by rank 0
            return e.exit_status
        return exit_with("stlstm-train", _with_rank(e))
    except OSError as e:  # the disk filled up or went away while writing --out
        return exit_with(
            "stlstm-train",
            _with_rank(OutputPathError(f"{e.filename or config.out_dir}: {e.strerror or e}")),
        )
    if os.environ.get("RANK", "0") in ("", "0"):
        print(
            json.dumps(
                {
                    k: summary[k]
                    for k in (
                        "model",
                        "preset",
                        "epochs",
                        "val_rmse_deg",
                        "val_mae_deg",
                        "zero_rmse_deg",
                        "test_rmse_deg",
                        "test_zero_rmse_deg",
                        "seconds",
                    )
                }
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

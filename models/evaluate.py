"""``stlstm-eval``: compare checkpoints on the same clips (the paper's Fig. 8 and its claim).

Every model is evaluated on the same targets: the clips of ``TARGET_CLIP_LEN`` (3) frames of the
split (the validation block of ``split_blocks``, as training cut it, or every clip with ``--split
all``); with a test block (the checkpoints' ``--test-fraction``, or this command's), the table
gains its columns: the same models on the test block, which chose nothing; a 1-frame
model (Hotz, PilotNet) sees each clip's last frame. Each checkpoint's frames are preprocessed
to its own input size, from its own header (crop, interpolation). The table gives RMSE, MAE and
the error's standard deviation (the paper's "variation") in degrees, next to the zero predictor.

Only angles that mean the same thing are compared (``stlstm.runtime.core.angle``): every checkpoint
must predict the quantity the data labels (steering-wheel or road-wheel angle). Checkpoints of
different quantities, or of another quantity than the data's, are refused with one line naming
both, unless ``--steering-ratio R`` is given: then each prediction is converted to the data's
quantity explicitly (steering-wheel angle = R x road-wheel angle), and the table says so.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..runtime.core.angle import AngleConvention, AngleError, conversion_factor
from ..runtime.core.cliargs import (
    OneLineParser,
    OutputPathError,
    add_version,
    check_writable_file,
    entry_point,
    ranged,
)
from ..runtime.core.config import STEERING_RATIO, Range
from ..runtime.core.errors import StlstmError, exit_with
from ..runtime.core.preprocess import FrameGeometry
from ..runtime.data.base import ClipRef, DataError, Drive, label_convention
from ..runtime.data.spec import load_drives, parse_data_spec
from .checkpoint import (
    CheckpointMeta,
    convention_of,
    geometry_of,
    load_checkpoint,
    test_fraction_of,
    val_fraction_of,
)
from .clips import clip_refs, split_blocks
from .dataset import TARGET_CLIP_LEN, ClipDataset
from .loader import Batch, clip_loader
from .metrics import (
    SteeringMetrics,
    steering_metrics,
    zero_predictor_metrics,
)
from .plots import plot_comparison, stretch_indices

EVAL_BATCH = 64


class EvalError(StlstmError, ValueError):
    """Arguments that contradict each other or the checkpoints (one line, for the CLI)."""


@dataclass(frozen=True)
class EvalConfig:
    data_spec: str
    checkpoints: tuple[str, ...]
    split: str = "val"  # "val" | "all"
    val_fraction: float | None = None  # None: the checkpoints' own (as trained)
    batch_size: int = EVAL_BATCH
    threads: int | None = None
    steering_ratio: float | None = None  # converts between road- and steering-wheel angles
    test_fraction: float | None = None  # None: the checkpoints' own (0: no test block)


@dataclass
class ModelResult:
    checkpoint: str
    model: str
    preset: str
    params: int
    metrics: SteeringMetrics
    pred_deg: np.ndarray  # in the data's quantity (converted when ``factor`` != 1)
    quantity: str = ""  # what the checkpoint predicts
    factor: float = 1.0  # prediction x factor = the data's quantity


@dataclass
class EvalResult:
    data_spec: str
    split: str
    val_fraction: float
    refs: list[ClipRef]
    true_deg: np.ndarray
    zero: SteeringMetrics
    models: list[ModelResult]
    rate_hz: float
    labels: AngleConvention = field(default_factory=lambda: AngleConvention(""))
    steering_ratio: float | None = None
    test_fraction: float = 0.0
    test: TestBlock | None = None  # every model on the test block (split "val" with one)


@dataclass
class TestBlock:
    """The models of an EvalResult, in its order, scored on the test block."""

    refs: list[ClipRef]
    true_deg: np.ndarray
    zero: SteeringMetrics
    metrics: list[SteeringMetrics]


def predict_batches(
    net: nn.Module, batches: Iterable[Batch], device: torch.device | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(indices int64, predictions float32 deg) over a clip loader's batches (``clips, targets,
    indices``), model in eval mode, fp32, on ``device`` (default CPU)."""
    net.eval()
    device = device or torch.device("cpu")
    idx: list[np.ndarray] = [np.zeros(0, np.int64)]
    out: list[np.ndarray] = [np.zeros(0, np.float32)]
    with torch.no_grad():
        for clips, _, k in batches:
            y = net(clips.to(device, non_blocking=True))
            out.append(y.float().reshape(-1).cpu().numpy())
            idx.append(k.numpy())
    return np.concatenate(idx), np.concatenate(out)


def predict(net: nn.Module, dataset: ClipDataset, batch_size: int = EVAL_BATCH) -> np.ndarray:
    """(len(dataset),) float32 predictions in degrees, model in eval mode, in dataset order."""
    idx, pred = predict_batches(net, clip_loader(dataset, batch_size))
    out = np.empty(len(dataset), np.float32)
    out[idx] = pred
    return out


def _fraction(
    given: float | None,
    of: Callable[[CheckpointMeta], float],
    name: str,
    metas: Sequence[tuple[str, CheckpointMeta]],
) -> float:
    if given is not None:
        return given
    fractions = {p: of(m) for p, m in metas}
    if len(set(fractions.values())) > 1:
        found = ", ".join(f"{p}: {f}" for p, f in fractions.items())
        raise EvalError(
            f"checkpoints were trained with different {name} fractions ({found}); "
            f"pass --{name}-fraction"
        )
    return next(iter(fractions.values()))


def _val_fraction(config: EvalConfig, metas: Sequence[tuple[str, CheckpointMeta]]) -> float:
    return _fraction(config.val_fraction, val_fraction_of, "val", metas)


def eval_refs(
    drives: list[Drive], split: str, val_fraction: float, test_fraction: float = 0.0
) -> list[ClipRef]:
    """The clips every model is scored on. Raises DataError for an empty split."""
    if split == "all":
        refs = clip_refs(drives, TARGET_CLIP_LEN)
        if not refs:
            raise DataError(
                f"{drives[0].source if drives else 'data'}: no clips of {TARGET_CLIP_LEN} frames"
            )
        return refs
    if split != "val":
        raise EvalError(f"--split: expected 'val' or 'all', found {split!r}")
    return split_blocks(drives, TARGET_CLIP_LEN, val_fraction, test_fraction).val


def evaluate(config: EvalConfig) -> EvalResult:
    """Score every checkpoint on the same clips. Raises DataError, CheckpointError, EvalError."""
    if config.threads:
        torch.set_num_threads(config.threads)
    if not config.checkpoints:
        raise EvalError("no checkpoint given")
    loaded = [(p, *load_checkpoint(p)[:2]) for p in config.checkpoints]
    metas = [(p, m) for p, _, m in loaded]
    val_fraction = _val_fraction(config, metas)
    test_fraction = _fraction(config.test_fraction, test_fraction_of, "test", metas)
    spec = str(parse_data_spec(config.data_spec))
    drives = load_drives(spec)
    labels = label_convention(drives)
    factors = _conversion_factors(loaded, spec, labels, config.steering_ratio)
    refs = eval_refs(drives, config.split, val_fraction, test_fraction)
    results, true = _score(loaded, drives, refs, factors, config.batch_size)
    test = None
    if config.split == "val" and test_fraction > 0:
        test_refs = split_blocks(drives, TARGET_CLIP_LEN, val_fraction, test_fraction).test
        scored, test_true = _score(loaded, drives, test_refs, factors, config.batch_size)
        test = TestBlock(
            test_refs, test_true, zero_predictor_metrics(test_true), [m.metrics for m in scored]
        )
    rate = float(drives[refs[0].drive].rate_hz)
    return EvalResult(
        spec,
        config.split,
        val_fraction,
        refs,
        true,
        zero_predictor_metrics(true),
        results,
        rate,
        labels,
        config.steering_ratio,
        test_fraction,
        test,
    )


def _score(
    loaded: Sequence[tuple],
    drives: list[Drive],
    refs: list[ClipRef],
    factors: dict[str, float],
    batch_size: int,
) -> tuple[list[ModelResult], np.ndarray]:
    """Every checkpoint on ``refs``: its results, in order, and the targets (deg)."""
    datasets: dict[tuple[FrameGeometry, int], ClipDataset] = {}
    results = []
    for path, net, meta in loaded:
        key = (geometry_of(meta), meta.clip_len)
        if key not in datasets:  # checkpoints of the same input share the preprocessed frames
            datasets[key] = ClipDataset(drives, refs, key[0], meta.clip_len)
        pred = predict(net, datasets[key], batch_size) * np.float32(factors[path])
        metrics = steering_metrics(pred, datasets[key].targets_deg)
        params = sum(p.numel() for p in net.parameters())
        results.append(
            ModelResult(
                str(path),
                meta.model,
                meta.preset,
                params,
                metrics,
                pred,
                meta.steering_quantity,
                factors[path],
            )
        )
    return results, next(iter(datasets.values())).targets_deg


def _conversion_factors(
    loaded: Sequence[tuple], spec: str, labels: AngleConvention, steering_ratio: float | None
) -> dict[str, float]:
    """Per checkpoint, the factor that turns its predictions into the data's quantity.

    Raises EvalError naming both sides when two checkpoints, or a checkpoint and the data, mean
    different angles and no ``--steering-ratio`` converts them.
    """
    conventions = [(str(p), convention_of(m, str(p))) for p, _, m in loaded]
    try:
        if steering_ratio is None:
            first_path, first = conventions[0]
            for path, conv in conventions[1:]:
                conversion_factor(
                    conv, first, None, f"checkpoint {path}", f"checkpoint {first_path}"
                )
        return {
            path: conversion_factor(
                conv, labels, steering_ratio, f"checkpoint {path}", f"data {spec}"
            )
            for path, conv in conventions
        }
    except AngleError as exc:
        raise EvalError(str(exc)) from None


def _labels(result: EvalResult) -> list[str]:
    names = [f"{m.model}/{m.preset}" for m in result.models]
    return [
        f"{n} ({Path(m.checkpoint).parent.name}/{Path(m.checkpoint).name})"
        if names.count(n) > 1
        else n
        for n, m in zip(names, result.models, strict=False)
    ]


def markdown_table(result: EvalResult) -> str:
    """The comparison table, one row per checkpoint plus the zero predictor."""
    test = result.test
    head = "| model | preset | RMSE (deg) | MAE (deg) | error std (deg) |"
    rule = "|---|---|---:|---:|---:|"
    if test is not None:  # the validation block's columns are named, then the test block's
        head = (
            "| model | preset | val RMSE (deg) | val MAE (deg) | val error std (deg) "
            "| test RMSE (deg) | test MAE (deg) | test error std (deg) |"
        )
        rule += "---:|---:|---:|"
    rows = [head + " parameters |", rule + "---:|"]

    def cells(x: SteeringMetrics) -> str:
        return f" {x.rmse_deg:.3f} | {x.mae_deg:.3f} | {x.error_std_deg:.3f} |"

    for k, (label, m) in enumerate(zip(_labels(result), result.models, strict=False)):
        name = label.split("/", 1)[0]
        preset = label.split("/", 1)[1]
        if m.factor != 1.0:
            preset += (
                f" (road-wheel x {m.factor:g})"
                if m.factor > 1
                else f" (steering-wheel / {1 / m.factor:g})"
            )
        tested = cells(test.metrics[k]) if test is not None else ""
        rows.append(f"| {name} | {preset} |{cells(m.metrics)}{tested} {m.params:,} |")
    tested = cells(test.zero) if test is not None else ""
    rows.append(f"| zero predictor | – |{cells(result.zero)}{tested} 0 |")
    return "\n".join(rows)


def result_json(result: EvalResult) -> dict:
    return {
        "data_spec": result.data_spec,
        "split": result.split,
        "val_fraction": result.val_fraction,
        "clips": len(result.refs),
        "clip_len": TARGET_CLIP_LEN,
        **{f"steering_{k}": v for k, v in result.labels.as_dict().items()},
        "steering_ratio": result.steering_ratio,
        "models": [
            {
                "checkpoint": m.checkpoint,
                "model": m.model,
                "preset": m.preset,
                "params": m.params,
                "steering_quantity": m.quantity,
                "conversion_factor": m.factor,
                **m.metrics.to_dict(),
            }
            for m in result.models
        ],
        "zero_predictor": result.zero.to_dict(),
        # the test block (the checkpoints' --test-fraction): the same models, in order
        "test_fraction": result.test_fraction,
        "test_clips": len(result.test.refs) if result.test else 0,
        "test_models": [x.to_dict() for x in result.test.metrics] if result.test else None,
        "test_zero_predictor": result.test.zero.to_dict() if result.test else None,
    }


def write_plot(result: EvalResult, path: str | os.PathLike) -> Path:
    """Fig. 8: every model's prediction over one stretch of the split, on the truth."""
    idx = stretch_indices(result.refs)
    preds = {
        label: m.pred_deg[idx] for label, m in zip(_labels(result), result.models, strict=False)
    }
    title = f"{result.data_spec} ({result.split} split): predicted vs true steering"
    return plot_comparison(path, result.true_deg[idx], preds, result.rate_hz, title)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = OneLineParser(
        prog="stlstm-eval",
        description="Compare checkpoints on the same clips of a data spec: RMSE, MAE and error "
        "standard deviation in degrees, with the zero predictor as baseline.",
    )
    add_version(p)
    p.add_argument("checkpoints", nargs="+", metavar="CKPT")
    p.add_argument(
        "--data",
        required=True,
        metavar="SPEC",
        help="synthetic[:N[:SEED]], udacity:PATH, udacity-ch2:PATH or comma:PATH",
    )
    p.add_argument(
        "--steering-ratio",
        type=ranged(STEERING_RATIO),
        metavar="R",
        help="convert predictions of the road-wheel angle to the steering-wheel angle "
        "(x R) or back, to the data's quantity (default: refuse to mix them)",
    )
    p.add_argument("--split", choices=("val", "all"), default="val")
    p.add_argument(
        "--val-fraction",
        type=ranged(Range(0, 1, hi_open=True)),
        default=None,
        help="default: the fraction the checkpoints were trained with",
    )
    p.add_argument(
        "--test-fraction",
        type=ranged(Range(0, 1, hi_open=True)),
        default=None,
        help="the test block, last in each drive: the table gains its columns "
        "(default: the fraction the checkpoints were trained with; 0: none)",
    )
    p.add_argument("--batch-size", type=ranged(Range(1, 100_000, integer=True)), default=EVAL_BATCH)
    p.add_argument("--threads", type=ranged(Range(1, 1024, integer=True)), default=os.cpu_count())
    p.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    p.add_argument("--plot", metavar="FILE", help="PNG of every prediction against the truth")
    return p.parse_args(argv)


@entry_point("stlstm-eval")
def main(argv: list[str] | None = None) -> int:
    try:
        args = parse_args(argv)
    except SystemExit as exc:  # a bad flag (one line said) or --help
        return int(exc.code or 0)
    config = EvalConfig(
        args.data,
        tuple(args.checkpoints),
        args.split,
        args.val_fraction,
        args.batch_size,
        args.threads,
        args.steering_ratio,
        args.test_fraction,
    )
    try:
        for path, what in ((args.json, "--json file"), (args.plot, "--plot file")):
            if path:
                check_writable_file(path, what)  # before the work, not after
        result = evaluate(config)
        print(markdown_table(result))
        print(
            f"\n{len(result.refs)} clips of {TARGET_CLIP_LEN} frames, {result.split} split "
            f"(val_fraction {result.val_fraction}) of {result.data_spec}; angles: the "
            f"{result.labels.describe()}"
        )
        if result.test is not None:
            print(
                f"test block: {len(result.test.refs)} clips, the last {result.test_fraction:g} "
                f"of each drive (never used to choose a model or an epoch)"
            )
        if args.json:
            with open(args.json, "w") as f:
                json.dump(result_json(result), f, indent=2)
        if args.plot:
            write_plot(result, args.plot)
    except StlstmError as e:
        return exit_with("stlstm-eval", e)
    except OSError as e:  # the disk filled up while writing --json / --plot
        return exit_with(
            "stlstm-eval",
            OutputPathError(f"{e.filename or args.json or args.plot}: {e.strerror or e}"),
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

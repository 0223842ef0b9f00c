"""Clip loaders: a torch DataLoader over a ClipDataset, and ``stlstm-loader-bench``, its speed.

``clip_loader`` is the one place batches are made, for training and validation alike. Each
batch is built by one call of ``ClipDataset.__getitems__`` (a whole batch at once), so it is
``(clips uint8 (B, T, H, W, 3), targets float32 (B, 1) deg, indices int64 (B,))``. With
``workers`` > 0, that many worker processes per rank read and preprocess batches in parallel
(fork: each worker inherits the drive index and opens its own file handles; nothing is cached,
pass a ``cache=False`` dataset), and at most ``workers * prefetch_batches`` batches wait ready
(the bounded prefetch: memory stays fixed however large the set). The sampler (e.g. a
``DistributedSampler``) decides which clips this rank sees, and the DataLoader hands each
worker whole batches of them in turn, so every clip of an epoch is read once, by one worker.

``stlstm-loader-bench`` reads batches as training would, for a few worker counts, and prints
clips per second in all and per worker; with ``--step`` also the model's training step on the
device, so the slower of the two (disk and decoding, or the model) is plain to see.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from ..runtime.core.cliargs import OneLineParser, add_version, entry_point
from ..runtime.core.errors import StlstmError, UsageError, exit_with
from .dataset import TARGET_CLIP_LEN, ClipDataset

DEFAULT_PREFETCH_BATCHES = 2
Batch = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


class LoaderError(UsageError):
    """Loader settings that cannot work (one line, for the CLI): flags, so exit status 2."""


def keep_batch(batch: Any) -> Any:
    """The DataLoader's collate function: ``__getitems__`` already made the batch (typed as a
    DataLoader's collate, which is given a list of items)."""
    return batch


def init_worker(worker_id: int) -> None:
    """In each worker: numpy's and random's seeds from torch's (which the DataLoader seeds per
    worker and epoch), and one OpenCV thread (the workers are the parallelism)."""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)
    cv2.setNumThreads(1)


def check_loader_settings(workers: int, prefetch_batches: int) -> None:
    """Raises LoaderError for a negative worker count or a prefetch below 1."""
    if workers < 0:
        raise LoaderError(f"--workers: expected >= 0, found {workers}")
    if prefetch_batches < 1:
        raise LoaderError(f"--prefetch: expected >= 1 batch per worker, found {prefetch_batches}")


def clip_loader(
    dataset: ClipDataset,
    batch_size: int,
    sampler: Sampler[int] | Sequence[int] | None = None,
    workers: int = 0,
    prefetch_batches: int = DEFAULT_PREFETCH_BATCHES,
    pin_memory: bool = False,
    generator: torch.Generator | None = None,
) -> DataLoader:
    """Batches of ``dataset`` in ``sampler``'s order (default: dataset order). Workers are
    started afresh each epoch (each pass over the loader), so their random streams follow from
    the main process's ``generator``: a resumed run draws what an uninterrupted one did."""
    check_loader_settings(workers, prefetch_batches)
    if workers > 0 and dataset.cache:
        raise LoaderError(
            "loader workers need a dataset built with cache=False (a worker's "
            "cache would be filled, and lost, in every worker)"
        )
    if workers > 0:
        # The workers are forked: a child forked while OpenCV's thread pool runs in this process
        # hangs in its first call that reconfigures the pool (init_worker's setNumThreads). One
        # thread here stops the pool before any fork; the workers are the parallelism.
        cv2.setNumThreads(1)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        shuffle=False,
        drop_last=False,
        num_workers=workers,
        prefetch_factor=prefetch_batches if workers > 0 else None,
        persistent_workers=False,
        pin_memory=pin_memory,
        collate_fn=keep_batch,
        worker_init_fn=init_worker if workers > 0 else None,
        generator=generator,
    )


# --- stlstm-loader-bench -------------------------------------------------------------------------
@dataclass
class LoaderRate:
    workers: int
    batches: int
    clips: int
    seconds: float  # after the first batch (worker start-up excluded)
    first_batch_s: float
    clips_per_s: float
    clips_per_s_per_worker: float  # for workers=0: the main process alone


def measure_loader(
    dataset: ClipDataset,
    batch_size: int,
    workers: int,
    batches: int,
    prefetch_batches: int = DEFAULT_PREFETCH_BATCHES,
    seed: int = 0,
) -> LoaderRate:
    """Read ``batches`` shuffled batches (as an epoch would) with ``workers`` workers."""
    if batches < 2:
        raise LoaderError(f"--batches: expected >= 2 (the first one is start-up), found {batches}")
    order = np.random.default_rng(seed).permutation(len(dataset))[: batches * batch_size]
    loader = clip_loader(dataset, batch_size, order.tolist(), workers, prefetch_batches)
    t0 = time.perf_counter()
    it = iter(loader)
    first = next(it)
    t1 = time.perf_counter()
    clips = 0
    for clips_t, _, _ in it:
        clips += int(clips_t.shape[0])
    seconds = time.perf_counter() - t1
    del first, it
    rate = clips / seconds if seconds > 0 else float("inf")
    return LoaderRate(
        workers, -(-len(order) // batch_size), clips, seconds, t1 - t0, rate, rate / max(workers, 1)
    )


def _worker_counts(text: str) -> list[int]:
    try:
        counts = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise LoaderError(
            f"--workers: expected a comma-separated list of integers, found {text!r}"
        ) from None
    if not counts or min(counts) < 0:
        raise LoaderError(f"--workers: expected integers >= 0, found {text!r}")
    return counts


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = OneLineParser(
        prog="stlstm-loader-bench",
        description="Clips per second of the training loader (read + preprocess, streamed from "
        "the files, nothing cached) for a few worker counts; with --step, the model's training "
        "step next to it.",
    )
    add_version(p)
    p.add_argument(
        "--data",
        required=True,
        metavar="SPEC",
        help="synthetic[:N[:SEED]], udacity:PATH or comma:PATH",
    )
    p.add_argument("--model", default="stlstm")
    p.add_argument("--preset", help="the input size to preprocess to (default: the model's)")
    p.add_argument("--workers", default="0,1,2", help="worker counts to measure (default 0,1,2)")
    p.add_argument("--batch-size", type=int, default=20)
    p.add_argument("--batches", type=int, default=20, help="batches per measurement")
    p.add_argument(
        "--prefetch",
        type=int,
        default=DEFAULT_PREFETCH_BATCHES,
        help="batches each worker may have ready",
    )
    p.add_argument("--step", action="store_true", help="also time the model's training step")
    p.add_argument("--device", default="auto", help="for --step: cpu, cuda or auto")
    p.add_argument("--precision", default="fp32", help="for --step: fp32, bf16 or fp16")
    p.add_argument("--threads", type=int, help="torch threads for --step")
    p.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    return p.parse_args(argv)


def _dataset(args: argparse.Namespace) -> ClipDataset:
    from ..runtime.core.preprocess import FrameGeometry
    from ..runtime.data.spec import load_drives
    from .clips import clip_refs
    from .registry import model_spec

    spec = model_spec(args.model, args.preset)
    drives = load_drives(args.data)
    refs = clip_refs(drives, TARGET_CLIP_LEN)
    need = args.batches * args.batch_size
    if len(refs) < need:
        raise LoaderError(
            f"{args.data}: {len(refs)} clips, fewer than --batches x --batch-size = {need}"
        )
    return ClipDataset(
        drives, refs, FrameGeometry(spec.height_px, spec.width_px), spec.clip_len, cache=False
    )


@entry_point("stlstm-loader-bench")
def main(argv: list[str] | None = None) -> int:
    from .registry import model_spec
    from .step import step_timing

    args = parse_args(argv)
    try:
        counts = _worker_counts(args.workers)
        ds = _dataset(args)
        rows = [measure_loader(ds, args.batch_size, w, args.batches, args.prefetch) for w in counts]
        step = None
        if args.step:
            spec = model_spec(args.model, args.preset)
            step = step_timing(
                spec.model,
                spec.preset,
                args.batch_size,
                args.device,
                args.precision,
                threads=args.threads,
            )
    except StlstmError as e:
        return exit_with("stlstm-loader-bench", e)
    g = ds.geometry
    print(
        f"{args.data}: {len(ds)} clips of {ds.clip_len} frames at {g.height_px}x{g.width_px}, "
        f"batch {args.batch_size}, {args.batches} batches, prefetch {args.prefetch}"
    )
    print("| workers | clips/s | clips/s per worker | first batch (s) |")
    print("|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r.workers} | {r.clips_per_s:.1f} | {r.clips_per_s_per_worker:.1f} "
            f"| {r.first_batch_s:.2f} |"
        )
    if step is not None:
        print(
            f"training step ({step.model}/{step.preset}, {step.device}, {step.precision}, "
            f"batch {step.batch_size}): {1.0 / step.seconds_per_clip:.1f} clips/s "
            f"({step.seconds_per_clip * 1e3:.1f} ms per clip)"
        )
        best = max(rows, key=lambda r: r.clips_per_s)
        slower = "the loader" if best.clips_per_s < 1.0 / step.seconds_per_clip else "the model"
        print(f"bottleneck with {best.workers} workers: {slower}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "data_spec": args.data,
                    "batch_size": args.batch_size,
                    "loader": [asdict(r) for r in rows],
                    "step": asdict(step) if step else None,
                },
                f,
                indent=2,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())

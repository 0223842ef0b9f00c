"""ST-LSTM training throughput: batches per second of stlstm-train's step on real data, per lever.

Each lever is one way to run the same training step (``stlstm.models.step.train_step``: forward,
MSE, backward, Adam) on batches of training clips of a data spec (default the Udacity CH2 drive),
read as stlstm-train reads them (``ClipDataset`` + ``clip_loader``). All levers are built in one
process and timed in alternating rounds (lever A's batches, then B's, ..., then A's again), so
that the machine's load, which changes by the minute on a shared host, weighs on all of them
alike; the figures are each lever's median seconds per batch (loader wait + step) over every
timed batch, and its speed-up over ``baseline`` as the median of the per-round ratios.

Levers (``--levers``, comma-separated; ``baseline`` is always timed):

  baseline       today's stlstm-train before these measurements: frames decoded and
                 preprocessed once into the uint8 memory cache, separate W_x*X and W_h*H
                 convolutions, NCHW weights, fp32, no compile, no loader workers
  decode         no frame cache: every batch decodes its JPEGs and resizes them in the process
  workers2       no frame cache, 2 DataLoader workers decoding ahead (stlstm-train --workers 2)
  fused          the gates as one convolution over [X, H] (ConvLSTMCell.fused_gates)
  manual         equations (1)-(5) as one autograd Function with a hand-written backward
                 (ConvLSTMCell.manual_gates: tanh through sigmoid, no split/cat)
  channels_last  weights (and so activations) in channels_last memory format
  fused_cl       fused + channels_last
  contiguous     each step's input as contiguous NCHW (STLSTM.contiguous_input), not the NTHWC
                 clip's strided view: one memory layout for the gate arithmetic and peepholes
  bf16           forward under CPU bf16 autocast (--precision bf16)
  compile        torch.compile of the model (inductor; compiling takes minutes on 2 cores)

The frame cache is filled before the first round (it is a one-time cost per run: stlstm-train
fills it before the first epoch, "reading frames"). Prints a markdown table and the load.

Usage: nice .venv/bin/python tools/train_throughput.py
       [--data udacity-ch2:../shared/data/udacity-ch2]
       [--preset edge] [--batch 20] [--threads 2] [--rounds 5] [--batches 3]
       [--levers decode,workers2,fused,channels_last,fused_cl,contiguous,bf16] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from stlstm.models.clips import split_blocks
from stlstm.models.convlstm import ConvLSTMCell
from stlstm.models.dataset import TARGET_CLIP_LEN, ClipDataset
from stlstm.models.distributed import DistContext, cpu_has_fast_bf16, prepare_for_precision, start
from stlstm.models.loader import clip_loader
from stlstm.models.registry import build_model, model_spec
from stlstm.models.step import train_step
from stlstm.models.stlstm import STLSTM
from stlstm.runtime.core.preprocess import FrameGeometry
from stlstm.runtime.data.spec import load_drives

ALL_LEVERS = (
    "decode",
    "workers2",
    "fused",
    "manual",
    "channels_last",
    "fused_cl",
    "contiguous",
    "bf16",
    "compile",
)
DEFAULT_LEVERS = tuple(n for n in ALL_LEVERS if n != "compile")  # compiling takes minutes


@dataclass
class Lever:
    name: str
    cache: bool = True
    workers: int = 0
    fused: bool = False
    manual: bool = False
    channels_last: bool = False
    precision: str = "fp32"
    compile: bool = False
    contiguous: bool = False


LEVERS = {
    "baseline": Lever("baseline"),
    "decode": Lever("decode", cache=False),
    "workers2": Lever("workers2", cache=False, workers=2),
    "fused": Lever("fused", fused=True),
    "manual": Lever("manual", manual=True),
    "channels_last": Lever("channels_last", channels_last=True),
    "fused_cl": Lever("fused_cl", fused=True, channels_last=True),
    "contiguous": Lever("contiguous", contiguous=True),
    "bf16": Lever("bf16", precision="bf16"),
    "compile": Lever("compile", compile=True),
}


@dataclass
class Run:
    """One lever's model, optimizer, context and batches, and its timings."""

    lever: Lever
    ctx: DistContext
    net: nn.Module
    model: nn.Module
    optimizer: torch.optim.Optimizer
    dataset: ClipDataset
    batch_seconds: list[float] = field(default_factory=list)
    round_medians: list[float] = field(default_factory=list)
    first_step_seconds: float = 0.0


def _build(lever: Lever, preset: str, dataset: ClipDataset, seed: int) -> Run:
    ctx = start("cpu", lever.precision, env={})
    torch.manual_seed(seed)
    net = build_model("stlstm", preset).train()
    for m in net.modules():
        if isinstance(m, ConvLSTMCell):
            m.fused_gates = lever.fused
            m.manual_gates = lever.manual
    if isinstance(net, STLSTM):
        net.contiguous_input = lever.contiguous
    prepare_for_precision(net, ctx.device, lever.precision)
    if lever.channels_last:  # the 4-D weights: the Conv2d's (the peepholes are 3-D)
        for m in net.modules():
            if isinstance(m, nn.Conv2d):
                m.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    model: nn.Module = torch.compile(net) if lever.compile else net  # type: ignore[assignment]
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    return Run(lever, ctx, net, model, optimizer, dataset)


def _batches(run: Run, order: list[int], batch: int) -> Iterator:
    sampler = order  # a fixed, shuffled list of clip indices: the same batches for every lever
    return iter(clip_loader(run.dataset, batch, sampler, run.lever.workers))


def _time_round(run: Run, order: list[int], batch: int, n_batches: int) -> None:
    """One untimed batch (the workers' start, a lever's first-call cost), then ``n_batches``."""
    it = _batches(run, order, batch)
    times = []
    for k in range(n_batches + 1):
        t = time.perf_counter()
        clips, target, _ = next(it)
        loss = train_step(run.model, run.optimizer, clips, target, run.ctx)
        float(loss)
        if k:
            times.append(time.perf_counter() - t)
    del it
    if times:
        run.batch_seconds += times
        run.round_medians.append(float(np.median(times)))


def _cpu() -> tuple[str, list[str]]:
    name = platform.processor() or "unknown CPU"
    flags: list[str] = []
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                elif line.startswith("flags") and not flags:
                    flags = line.split(":", 1)[1].split()
    except OSError:
        pass
    wanted = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "avx_vnni", "avx512_vnni")
    return name, [f for f in wanted if f in flags]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="udacity-ch2:../shared/data/udacity-ch2")
    p.add_argument("--preset", default="edge")
    p.add_argument("--batch", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--batches", type=int, default=3, help="timed batches per lever per round")
    p.add_argument(
        "--levers",
        default=",".join(DEFAULT_LEVERS),
        help=f"comma-separated, of {', '.join(ALL_LEVERS)}",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", metavar="FILE")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    names = ["baseline"] + [n for n in a.levers.split(",") if n and n != "baseline"]
    unknown = [n for n in names if n not in LEVERS]
    if unknown:
        print(
            f"train_throughput: unknown lever(s) {', '.join(unknown)}; expected "
            f"{', '.join(ALL_LEVERS)}",
            file=sys.stderr,
        )
        return 2
    torch.set_num_threads(a.threads)
    spec = model_spec("stlstm", a.preset)
    drives = load_drives(a.data)
    refs = split_blocks(drives, TARGET_CLIP_LEN, 0.2, 0.2).train
    geometry = FrameGeometry(spec.height_px, spec.width_px)
    rng = np.random.default_rng(a.seed)
    order = rng.choice(len(refs), (a.batches + 1) * a.batch, replace=False).tolist()
    cached = ClipDataset(drives, refs, geometry, spec.clip_len, cache=True)
    t0 = time.perf_counter()
    cached.warm(indices=order)
    warm_s = time.perf_counter() - t0
    streamed = ClipDataset(drives, refs, geometry, spec.clip_len, cache=False)
    runs = [
        _build(LEVERS[n], spec.preset, cached if LEVERS[n].cache else streamed, a.seed)
        for n in names
    ]
    for run in runs:  # first calls (oneDNN primitives, compile) outside the rounds
        t = time.perf_counter()
        _time_round(run, order, a.batch, 0)
        run.first_step_seconds = time.perf_counter() - t
    load_before = os.getloadavg()
    for _ in range(a.rounds):
        for run in runs:
            _time_round(run, order, a.batch, a.batches)
    load_after = os.getloadavg()
    base = runs[0]
    cpu, flags = _cpu()
    rows = []
    for run in runs:
        med = float(np.median(run.batch_seconds))
        ratios = [b / r for b, r in zip(base.round_medians, run.round_medians, strict=False)]
        rows.append(
            {
                "lever": run.lever.name,
                "batches_per_s": 1.0 / med,
                "median_batch_s": med,
                "p90_batch_s": float(np.percentile(run.batch_seconds, 90)),
                "speedup_vs_baseline": float(np.median(ratios)),
                "speedup_min": float(min(ratios)),
                "speedup_max": float(max(ratios)),
                "first_batch_s": run.first_step_seconds,
                "timed_batches": len(run.batch_seconds),
            }
        )
    print(
        f"stlstm/{spec.preset} ({spec.height_px}x{spec.width_px}), batch {a.batch}, "
        f"{a.threads} torch threads, {a.data}: {a.rounds} alternating rounds x {a.batches} "
        f"batches per lever; frame cache filled in {warm_s:.1f} s for {len(order)} clips"
    )
    print(
        "| lever | batches/s | median s/batch | p90 s/batch | speed-up vs baseline (median, "
        "min-max over rounds) | first batch (s) |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['lever']} | {r['batches_per_s']:.3f} | {r['median_batch_s']:.3f} "
            f"| {r['p90_batch_s']:.3f} | {r['speedup_vs_baseline']:.2f}x "
            f"({r['speedup_min']:.2f}-{r['speedup_max']:.2f}) | {r['first_batch_s']:.1f} |"
        )
    print(
        f"CPU: {cpu}, {os.cpu_count()} cores, flags {' '.join(flags) or 'none of interest'}; "
        f"oneDNN native bf16: {cpu_has_fast_bf16()}; load average (1 min) "
        f"{load_before[0]:.2f} before the rounds, {load_after[0]:.2f} after; torch "
        f"{torch.__version__}"
    )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(
                {
                    "preset": spec.preset,
                    "batch": a.batch,
                    "threads": a.threads,
                    "data": a.data,
                    "rounds": a.rounds,
                    "cpu": cpu,
                    "cpu_flags": flags,
                    "load_before": load_before,
                    "load_after": load_after,
                    "levers": rows,
                },
                f,
                indent=2,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""One training step (forward under autocast, MSE in fp32, backward, Adam) and its timing.

``train_step`` is the step ``stlstm-train`` takes on every batch; ``step_timing`` times that same
step on random clips of a preset (what ``tools/paper_step.py`` and ``stlstm-loader-bench
--step`` report): seconds per clip, and peak memory (CUDA: the allocator's peak; CPU: the
process's peak resident set, so run one timing per process to compare configurations).
"""

from __future__ import annotations

import resource
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .distributed import DistContext, prepare_for_precision, start
from .registry import build_model, model_spec


def train_step(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    clips: torch.Tensor,
    target_deg: torch.Tensor,
    ctx: DistContext,
    scaler: torch.amp.GradScaler | None = None,
) -> torch.Tensor:
    """One step on a batch; returns the batch's MSE (deg^2, detached, fp32).

    The forward runs under ``ctx.autocast()``; the loss and the backward's accumulation are
    fp32 (the parameters are), and with ``scaler`` (fp16) the loss is scaled for the backward.
    """
    with ctx.autocast():
        out = model(clips)
    loss = F.mse_loss(out.float(), target_deg)
    optimizer.zero_grad(set_to_none=True)
    if scaler is None:
        loss.backward()
        optimizer.step()
    else:
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
    return loss.detach()


@dataclass
class StepTiming:
    model: str
    preset: str
    batch_size: int
    device: str
    precision: str
    threads: int
    seconds_per_clip: float  # median over the timed steps (the first, warm-up, excluded)
    step_seconds: list[float] = field(default_factory=list)  # every step, warm-up first
    peak_memory_bytes: int = 0
    peak_memory_kind: str = ""
    loss: float = 0.0  # the last step's


def _peak_memory(device: torch.device) -> tuple[int, str]:
    if device.type == "cuda":
        return int(torch.cuda.max_memory_allocated(device)), "cuda max_memory_allocated"
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(rss if sys.platform == "darwin" else rss * 1024), "process peak RSS"


def step_timing(
    model: str,
    preset: str | None,
    batch_size: int,
    device: str = "auto",
    precision: str = "fp32",
    steps: int = 4,
    threads: int | None = None,
    seed: int = 0,
) -> StepTiming:
    """Time ``steps`` training steps of (model, preset) on random uint8 clips in this process.
    Raises DistError (device, precision), UnknownModelError."""
    spec = model_spec(model, preset)
    ctx = start(device, precision, env={})
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    net = build_model(spec.model, spec.preset).to(ctx.device).train()
    prepare_for_precision(net, ctx.device, precision)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    scaler = ctx.grad_scaler()
    shape = (batch_size, spec.clip_len, spec.height_px, spec.width_px, 3)
    clips = torch.randint(0, 256, shape, dtype=torch.uint8).to(ctx.device)
    target = (torch.randn(batch_size, 1) * 5.0).to(ctx.device)
    if ctx.device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(ctx.device)
    times, loss = [], 0.0
    for _ in range(max(steps, 2)):
        t = time.perf_counter()
        loss = float(train_step(net, optimizer, clips, target, ctx, scaler))  # float(): synchronise
        times.append(time.perf_counter() - t)
    peak, kind = _peak_memory(ctx.device)
    return StepTiming(
        spec.model,
        spec.preset,
        batch_size,
        ctx.device.type,
        precision,
        torch.get_num_threads(),
        float(np.median(times[1:])) / batch_size,
        times,
        peak,
        kind,
        loss,
    )

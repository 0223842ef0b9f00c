"""Where bf16's time goes on this CPU: docs/distributed.md, "bf16 does not pay on this CPU".

1. One ConvLSTM-sized Conv2d (40 -> 64 channels, 3x3, 160x320, batch 4), forward + backward,
   in fp32 and under bf16 autocast (median of 3 after a warm-up).
2. torch's profiler over one paper-preset training step (``stlstm.models.step.train_step``,
   batch 4) in fp32 and in bf16, each in its own process: the operators' self CPU time, top rows.

Usage: .venv/bin/python tools/experiments/bf16_profile.py [--preset paper] [--batch 4]
       [--threads 1] [--rows 8]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time


def _conv(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    conv = torch.nn.Conv2d(40, 64, 3, padding=1)
    x = torch.randn(4, 40, 160, 320, requires_grad=True)
    for name, dtype in (("fp32", None), ("bf16", torch.bfloat16)):
        times = []
        for _ in range(4):
            t = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype is not None):
                y = conv(x)
            y.float().sum().backward()
            times.append(time.perf_counter() - t)
        print(
            f"Conv2d 40->64 3x3 at 160x320, batch 4, forward+backward, {name}: "
            f"{statistics.median(times[1:]):.3f} s"
        )


def _profile(preset: str, precision: str, batch: int, threads: int, rows: int) -> None:
    import torch
    from torch.profiler import ProfilerActivity, profile

    from stlstm.models.distributed import prepare_for_precision, start
    from stlstm.models.registry import build_model, model_spec
    from stlstm.models.step import train_step

    torch.set_num_threads(threads)
    ctx = start("cpu", precision, env={})
    torch.manual_seed(0)
    net = prepare_for_precision(build_model("stlstm", preset), ctx.device, precision)
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    spec = model_spec("stlstm", preset)
    x = torch.randint(
        0, 255, (batch, spec.clip_len, spec.height_px, spec.width_px, 3), dtype=torch.uint8
    )
    y = torch.randn(batch, 1)
    train_step(net, opt, x, y, ctx)  # warm-up
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        train_step(net, opt, x, y, ctx)
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total_us = sum(e.self_cpu_time_total for e in events)
    print(f"{preset} {precision}: one step {total_us / 1e6:.2f} s of self CPU time; top operators:")
    for e in events[:rows]:
        print(f"  {e.key:32s} {e.self_cpu_time_total / 1e6:6.3f} s  ({e.count} calls)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="paper")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rows", type=int, default=8)
    p.add_argument("--one", nargs=2, metavar=("WHAT", "PRECISION"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        what, precision = args.one
        if what == "conv":
            _conv(args.threads)
        else:
            _profile(args.preset, precision, args.batch, args.threads, args.rows)
        return
    print(f"load average {os.getloadavg()[0]:.1f} before", flush=True)
    base = [
        sys.executable,
        __file__,
        "--preset",
        args.preset,
        "--batch",
        str(args.batch),
        "--threads",
        str(args.threads),
        "--rows",
        str(args.rows),
        "--one",
    ]
    for one in (["conv", "-"], ["step", "fp32"], ["step", "bf16"]):
        subprocess.run(base + one, check=True)
    print(f"load average {os.getloadavg()[0]:.1f} after")


if __name__ == "__main__":
    main()

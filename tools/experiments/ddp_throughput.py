"""Training throughput of stlstm-train under torchrun for 1, 2, ... ranks (docs/distributed.md).

Each world size is a real launch, ``python -m torch.distributed.run --standalone
--nproc_per_node=N -m stlstm.models.train ...`` (gloo on CPU, nccl on CUDA: whatever
``--device`` resolves to), with the same global batch, seed, data and torch threads per rank, so
the runs differ only in how many processes share the work. From each run's ``metrics.json`` it
takes the epochs' training seconds (validation excluded) and reports clips per second of the
fastest epoch after the first (the first pays for start-up), the time rank 0 waited for data,
and the speed-up over the first world size, measured in the same invocation, with the machine's
load average before and after.

Usage: .venv/bin/python tools/experiments/ddp_throughput.py [--world-sizes 1,2] [--preset edge]
       [--data synthetic:300] [--epochs 3] [--batch 20] [--threads 1] [--device cpu]
       [--precision fp32] [--workers 0] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path


def _run(world: int, args: argparse.Namespace, out: Path) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        f"--nproc_per_node={world}",
        "-m",
        "stlstm.models.train",
        "--model",
        args.model,
        "--preset",
        args.preset,
        "--data",
        args.data,
        "--epochs",
        str(args.epochs),
        "--batch-size",
        str(args.batch),
        "--threads",
        str(args.threads),
        "--device",
        args.device,
        "--precision",
        args.precision,
        "--workers",
        str(args.workers),
        "--seed",
        "0",
        "--no-progress",
        "--out",
        str(out),
    ]
    if args.max_train_clips:
        cmd += ["--max-train-clips", str(args.max_train_clips)]
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-5:]
        sys.exit(
            f"ddp_throughput: {world} rank(s) failed (exit {proc.returncode}): " + " | ".join(tail)
        )
    metrics = json.loads((out / "metrics.json").read_text())
    epochs = metrics["history"]
    timed = epochs[1:] if len(epochs) > 1 else epochs
    best = min(timed, key=lambda h: h["seconds"])
    clips = metrics["train_clips"]
    return {
        "world_size": metrics["world_size"],
        "device": metrics["device"],
        "backend": metrics["backend"],
        "precision": metrics["precision"],
        "threads_per_rank": metrics["threads"],
        "train_clips": clips,
        "epoch_seconds": [h["seconds"] for h in epochs],
        "data_wait_seconds": [h["data_wait_seconds"] for h in epochs],
        "best_epoch_seconds": best["seconds"],
        "clips_per_s": clips / best["seconds"],
        "val_rmse_deg": metrics["val_rmse_deg"],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world-sizes", default="1,2")
    p.add_argument("--model", default="stlstm")
    p.add_argument("--preset", default="edge")
    p.add_argument("--data", default="synthetic:300")
    p.add_argument("--max-train-clips", type=int)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--batch", type=int, default=20, help="the global batch")
    p.add_argument("--threads", type=int, default=1, help="torch threads per rank")
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", default="fp32")
    p.add_argument("--workers", type=int, default=0, help="loader workers per rank")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args()
    if args.epochs < 2:
        sys.exit("ddp_throughput: --epochs: expected >= 2 (the first epoch is start-up)")
    worlds = [int(w) for w in args.world_sizes.split(",")]
    load_before = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory(prefix="ddp-throughput-") as tmp:
        for world in worlds:
            rows.append(_run(world, args, Path(tmp) / f"w{world}"))
            r = rows[-1]
            print(
                f"{world} rank(s): {r['clips_per_s']:.1f} clips/s (epochs "
                f"{[round(s, 1) for s in r['epoch_seconds']]} s)",
                file=sys.stderr,
            )
    load_after = os.getloadavg()
    base = rows[0]["clips_per_s"]
    r0 = rows[0]
    print(
        f"{args.model}/{args.preset} on {args.data} ({r0['train_clips']} training clips), "
        f"global batch {args.batch}, {r0['device']} {r0['precision']}, {args.threads} torch "
        f"thread(s) per rank, {args.workers} loader worker(s) per rank, {os.cpu_count()} cores; "
        f"fastest of epochs 2-{args.epochs}; load average {load_before[0]:.1f} before, "
        f"{load_after[0]:.1f} after"
    )
    print(
        "| ranks | backend | clips / s | epoch (s) | rank 0 waiting for data (s) "
        "| speed-up | val RMSE (deg) |"
    )
    print("|---:|---|---:|---:|---:|---:|---:|")
    for r in rows:
        k = r["epoch_seconds"].index(r["best_epoch_seconds"])
        print(
            f"| {r['world_size']} | {r['backend'] or '-'} | {r['clips_per_s']:.1f} "
            f"| {r['best_epoch_seconds']:.2f} | {r['data_wait_seconds'][k]:.2f} "
            f"| {r['clips_per_s'] / base:.2f}x | {r['val_rmse_deg']:.3f} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"load_before": load_before, "load_after": load_after, "rows": rows}, f, indent=2
            )


if __name__ == "__main__":
    main()

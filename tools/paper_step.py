"""Training-step time and peak memory of ST-LSTM presets in fp32 and bf16: the README's table.

Each (preset, precision) is timed in a process of its own (``--one``), so that its peak memory
(the process's peak resident set on CPU) is its own. The step is stlstm-train's
(``stlstm.models.step.train_step``): forward under autocast, MSE, backward, Adam, on random
uint8 clips. Prints a markdown table (median seconds per clip over the steps after the first,
peak memory, bf16's speed-up over fp32 measured in the same run) and the machine's load.

Usage: .venv/bin/python tools/paper_step.py [--presets edge,paper] [--precisions fp32,bf16]
       [--batch 4] [--steps 4] [--threads 1] [--device cpu] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from dataclasses import asdict


def _one(args: argparse.Namespace) -> None:
    from stlstm.models.step import step_timing

    preset, precision = args.one
    t = step_timing("stlstm", preset, args.batch, args.device, precision, args.steps, args.threads)
    print(json.dumps(asdict(t)))


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", default="edge,paper")
    p.add_argument("--precisions", default="fp32,bf16")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--one", nargs=2, metavar=("PRESET", "PRECISION"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        _one(args)
        return
    load_before = os.getloadavg()
    rows = []
    for preset in args.presets.split(","):
        for precision in args.precisions.split(","):
            cmd = [
                sys.executable,
                __file__,
                "--one",
                preset,
                precision,
                "--batch",
                str(args.batch),
                "--steps",
                str(args.steps),
                "--threads",
                str(args.threads),
                "--device",
                args.device,
            ]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            rows.append(json.loads(out.strip().splitlines()[-1]))
            print(
                f"{preset} {precision}: {rows[-1]['seconds_per_clip']:.3f} s/clip "
                f"(steps {[round(s, 2) for s in rows[-1]['step_seconds']]})",
                file=sys.stderr,
            )
    load_after = os.getloadavg()
    base = {r["preset"]: r["seconds_per_clip"] for r in rows if r["precision"] == "fp32"}
    print(
        f"{_cpu_name()}, {os.cpu_count()} cores; device {rows[0]['device']}, "
        f"{args.threads} thread(s), batch {args.batch}, median of {args.steps - 1} steps; "
        f"load average {load_before[0]:.1f} before, {load_after[0]:.1f} after"
    )
    print("| preset | precision | s / clip | clips / s | peak memory | speed-up over fp32 |")
    print("|---|---|---:|---:|---:|---:|")
    for r in rows:
        speedup = base.get(r["preset"], 0.0) / r["seconds_per_clip"]
        print(
            f"| {r['preset']} | {r['precision']} | {r['seconds_per_clip']:.3f} "
            f"| {1.0 / r['seconds_per_clip']:.1f} | {r['peak_memory_bytes'] / 1e9:.2f} GB "
            f"| {speedup:.2f}x |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"load_before": load_before, "load_after": load_after, "rows": rows}, f, indent=2
            )


if __name__ == "__main__":
    main()

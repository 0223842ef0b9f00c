"""Edge-latency variants A/B in one run: the same frames through the runtime's loop, the variants
alternating in short paced passes (shuffled in each round), so a neighbour's load hits them all
alike. Per variant, the pooled frames' inference, frame -> CAN and its stages, and the drops.

    .venv/bin/python tools/experiments/latency_ab.py [--rounds 6] [--frames 80] [--variants a,b]

Variants (the fp32 streaming split of ``--model``, MCAP with JPEG frames on, 20 Hz, 2 cores):
threads per session (head+tail), the graph optimisation level (``extended``: no NCHWc layout),
SCHED_FIFO for the loop's threads, the bus owner's process in the path, the tail's frame-only
part on a thread of its own (`--tail-thread`). Prints a Markdown table
with the CPU class and the load average at the start and the end.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import random
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stlstm.runtime.bench.ways import (
    WAY_STREAMING,
    OrtTweaks,
    Way,
    cpu_class,
    load_way,
    pin_cores,
    queue_ns,
    render_frames,
    run_pass,
    sub_drive,
)
from stlstm.runtime.core.config import DEFAULT_MODEL_PATH
from stlstm.runtime.model_file import LoadedModel


@dataclass(frozen=True)
class Variant:
    name: str
    head_threads: int = 2
    tail_threads: int = 2
    opt_level: str = "all"
    rt_priority: int | None = None
    bus_owner: bool = False
    tail_thread: bool = False  # the tail's frame-only part on its own thread (--tail-thread)


VARIANTS = {
    v.name: v
    for v in (
        Variant("default"),
        Variant("1+1 threads", 1, 1),
        Variant("head 2 tail 1", 2, 1),
        Variant("opt extended", opt_level="extended"),
        Variant("SCHED_FIFO", rt_priority=10),
        Variant("1+1 SCHED_FIFO", 1, 1, rt_priority=10),
        Variant("bus owner", bus_owner=True),
        Variant("tail thread", tail_thread=True),
        Variant("tail thread 1+1", 1, 1, tail_thread=True),
    )
}


def build(v: Variant, model_path: str) -> LoadedModel:
    way = Way(WAY_STREAMING, model_path, True)
    tweaks = OrtTweaks(tail_thread=True if v.tail_thread else None)
    head = load_way(way, v.head_threads, v.opt_level, tweaks)
    if v.tail_threads == v.head_threads:
        return head
    tail = load_way(way, v.tail_threads, v.opt_level, tweaks)
    return dataclasses.replace(head, tail=tail.tail, tail_parts=tail.tail_parts)


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(DEFAULT_MODEL_PATH))
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--frames", type=int, default=80, help="frames per pass")
    p.add_argument("--rate", type=float, default=20.0)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    chosen = [VARIANTS[n.strip()] for n in args.variants.split(",")]
    cores = pin_cores(None)
    load0 = os.getloadavg()
    drive, _ = render_frames(args.frames + 10, args.seed)
    warm, measure = sub_drive(drive, 0, 10), sub_drive(drive, 10, 10 + args.frames)
    models = {v.name: build(v, args.model) for v in chosen}
    rows: dict[str, dict[str, list[float]]] = {v.name: {} for v in chosen}
    dropped = dict.fromkeys(models, 0)
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        for model in models.values():
            run_pass(model, warm, 0.0, True, None, f"ab-{os.getpid()}")
        for r in range(args.rounds):
            order = list(chosen)
            rng.shuffle(order)
            for v in order:
                res = run_pass(
                    models[v.name],
                    measure,
                    args.rate,
                    True,
                    Path(tmp) / f"{r}.mcap",
                    f"ab-{os.getpid()}",
                    bus_owner=v.bus_owner,
                    rt_priority=v.rt_priority,
                )
                dropped[v.name] += res.summary.dropped
                cols = rows[v.name]
                for t in res.summary.timings[2:]:  # the first two windows not yet full
                    for key, ns in (
                        ("infer", t.infer_ns),
                        ("e2e", t.latency_ns),
                        ("beyond", t.latency_ns - t.infer_ns),
                        ("pre", t.preprocess_ns),
                        ("handoff", t.handoff_ns),
                        ("can", t.can_ns),
                        ("queue", queue_ns(t)),
                        ("tail", t.post_ns),
                    ):
                        cols.setdefault(key, []).append(ns / 1e6)
            print(
                f"round {r + 1}/{args.rounds} done, load {os.getloadavg()[0]:.1f}", file=sys.stderr
            )
    load1 = os.getloadavg()
    print(
        f"{cpu_class()}, cores {','.join(map(str, cores))}, {args.rounds} rounds x "
        f"{args.frames} frames at {args.rate:g} Hz per variant, MCAP with images; load average "
        f"{load0[0]:.1f} at the start, {load1[0]:.1f} at the end"
    )
    print(
        "| variant | inference p50 / p99 | frame→CAN p50 / p90 / p99 | beyond inference p50 | "
        "queue / preprocess / hand-off / CAN p50 | tail p50 | dropped |"
    )
    print("|---|---|---|---|---|---|---|")
    for v in chosen:
        c = rows[v.name]
        print(
            f"| {v.name} | {pct(c['infer'], 50):.2f} / {pct(c['infer'], 99):.2f} | "
            f"{pct(c['e2e'], 50):.2f} / {pct(c['e2e'], 90):.2f} / {pct(c['e2e'], 99):.2f} | "
            f"{pct(c['beyond'], 50):.2f} | {pct(c['queue'], 50):.2f} / {pct(c['pre'], 50):.2f}"
            f" / {pct(c['handoff'], 50):.2f} / {pct(c['can'], 50):.2f} | "
            f"{pct(c['tail'], 50):.2f} | {dropped[v.name]} of {args.rounds * args.frames} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

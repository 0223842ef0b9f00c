"""``stlstm-bench``: latency profile of the real edge pipeline, and of the model every way it runs.

    stlstm-bench --model runtime/assets/stlstm-edge.onnx --frames 300 --json b.json --plot b.png
    stlstm-bench --model m.onnx --checkpoint m.pt --int8 m.int8.onnx --cores 0,1 --ort-profile prof

In order: pin the process to ``--cores`` (every thread, ``os.sched_setaffinity``; onnxruntime and
torch get one thread per core); measure the machine's GEMM rate and memory bandwidth and count
the graphs' FLOPs and weight bytes (``roofline``); render the synthetic frames into memory once,
so every way sees the same frames and the renderer costs nothing while timing; then for each way
of running the model (onnxruntime on the unrolled graph, on the streaming split, INT8) load it
through the runtime (``model_file.load_model``), warm up, and run the runtime's own loop
(``loop.run_loop``: source -> preprocess -> inference -> envelope -> CAN on python-can's
``virtual`` bus -> MCAP) twice:

- paced at the model's frame rate: per-stage and end-to-end latency (frame handed over by the
  source -> CAN command sent), dropped frames, CPU use;
- free-running, no frame dropped: the sustained frame rate, and the outputs (read back from its
  MCAP) compared across ways.

torch eager (with ``--checkpoint``, the checkpoint the ONNX model was exported from, and torch
installed) runs the same windows, inference only (torch is not part of the edge loop). Every
way's inference time is also given as a speed-up over torch eager, and placed on the roofline.
``--ort-profile DIR`` adds one profiled pass per onnxruntime way and prints the costliest
operators. The same figures go to ``--json`` and a latency histogram to ``--plot``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import os
import shlex
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TextIO

import can
import numpy as np

from ..core.cliargs import OneLineParser, add_session_args, add_version, entry_point, ranged
from ..core.config import DEFAULT_MODEL_PATH, RT_PRIORITY
from ..core.contract import GRAPH_UNROLLED, ModelContract
from ..core.cpu import read_cpu
from ..core.errors import UsageError
from ..model_file import read_graph_file
from . import ort_profile, roofline
from . import report as bench_report
from . import torch_eager as bench_torch
from .stats import ratio
from .ways import (
    DEFAULT_FRAMES,
    DEFAULT_WARMUP_FRAMES,
    PROG,
    WAY_STREAMING,
    WAY_TORCH,
    WAY_UNROLLED,
    BenchConfig,
    BenchError,
    Frames,
    OrtTweaks,
    Way,
    bench_torch_way,
    bench_way,
    load_way,
    machine_info,
    max_abs_diff,
    parse_cores,
    peak_rss_mb,
    pin_cores,
    plan_ways,
    render_frames,
    reset_peak_rss,
    run_pass,
    sessions_of,
    stage_stats,
    sub_drive,
)

REPORT_VERSION = 1
PROFILE_FRAMES = 50  # frames of the profiled pass per way
# The latency targets (docs/latency.md): p99 frame -> CAN (ms) per CPU class and preset, the
# sustained rate, MCAP on, the inference speed-up over torch eager (p50). The p99 targets were set
# per class: AVX-512 x86 (VNNI, AMX) and AVX2-only x86; other CPUs are held to the AVX2 ones.
P99_TARGET_MS = {
    "x86-avx512": {"paper": 10.0, "edge": 1.5},
    "x86-avx2": {"paper": 50.0, "edge": 3.0},
}
AVX512_KERNELS = ("x86-amx", "x86-avx512-vnni", "x86-avx512bw")
SUSTAINED_TARGET_FPS = 40.0
TORCH_SPEEDUP_TARGET = 7.0

# ----------------------------------------------------------------------------- roofline


def graph_files(way: Way) -> dict[str, str]:
    """Part -> file of a way: {"unrolled": ...} or {"head": ..., "tail": ...}."""
    contract = read_graph_file(way.model_path, GRAPH_UNROLLED).contract
    if not way.stream:
        return {"unrolled": way.model_path}
    base = Path(way.model_path).parent
    return {
        "head": str(base / contract.stream_head_file),
        "tail": str(base / contract.stream_tail_file),
    }


def count_costs(ways: list[Way]) -> tuple[dict[str, roofline.GraphCost], dict[str, str]]:
    """Every graph file's cost, and the errors of those that could not be counted."""
    costs: dict[str, roofline.GraphCost] = {}
    errors: dict[str, str] = {}
    for way in ways:
        for path in graph_files(way).values():
            if path in costs or path in errors:
                continue
            try:
                costs[path] = roofline.graph_cost(path)
            except roofline.ModelCostError as exc:
                errors[path] = str(exc)
    return costs, errors


def way_roofline(
    way: Way,
    report: dict[str, Any],
    costs: dict[str, roofline.GraphCost],
    peak: roofline.MachinePeak,
) -> dict[str, Any] | None:
    """The way on the roofline: its critical path (inference stage) and its whole frame."""
    files = graph_files(way)
    if any(p not in costs for p in files.values()):
        return None
    stages = report["stages"]
    if way.stream:
        head, tail = costs[files["head"]], costs[files["tail"]]
        critical = roofline.roofline_point(
            head.flops, head.weight_bytes, stages["infer"]["p50_ms"], peak, head.integer_flops
        )
        frame_ms = stages["infer"]["p50_ms"] + stages["after_send"]["p50_ms"]
        whole = roofline.roofline_point(
            head.flops + tail.flops,
            head.weight_bytes + tail.weight_bytes,
            frame_ms,
            peak,
            head.integer_flops + tail.integer_flops,
        )
    else:
        g = costs[files["unrolled"]]
        critical = roofline.roofline_point(
            g.flops, g.weight_bytes, stages["infer"]["p50_ms"], peak, g.integer_flops
        )
        whole = critical
    return {"critical_path": critical.to_dict(), "per_frame": whole.to_dict()}


# ----------------------------------------------------------------------------- profile, sweep


def profile_way(
    way: Way,
    config: BenchConfig,
    frames: Frames,
    threads: int,
    out_dir: Path,
    costs: dict[str, roofline.GraphCost],
) -> dict[str, Any]:
    """One profiled free-running pass: the profile files, the costliest operators, the time
    per category of node and the FLOP rate of the Conv/Gemm nodes (FLOPs counted statically:
    the optimised graph's profile hides prepacked weights)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    tweaks = dataclasses.replace(config.tweaks, profile_prefix=str(out_dir) + os.sep)
    model = load_way(way, threads, config.opt_level, tweaks)
    n = min(PROFILE_FRAMES, len(frames.measure))
    run_pass(
        model,
        sub_drive(frames.measure, 0, n),
        0.0,
        config.log_images,
        None,
        f"{PROG}-{os.getpid()}-profile-{way.name}",
    )
    result: dict[str, Any] = {}
    files = graph_files(way)
    for part, session in sessions_of(model).items():
        prof = ort_profile.read_profile(session.end_profiling())
        by_cat = ort_profile.time_by_category(prof.nodes, prof.runs)
        cost = costs.get(files.get(part, ""))
        result[part] = {
            "file": prof.path,
            "runs": prof.runs,
            "node_us_per_run": sum(by_cat.values()),
            "time_by_category_us": by_cat,
            "mac_gflops": (
                cost.mac_flops / (by_cat["mac"] * 1e-6) / 1e9
                if cost is not None and by_cat["mac"] > 0
                else None
            ),
            "by_op_type": [s.to_dict() for s in ort_profile.summarize(prof.nodes, prof.runs)[:12]],
            "by_node": [
                s.to_dict() for s in ort_profile.summarize(prof.nodes, prof.runs, "name")[:12]
            ],
        }
    del model
    gc.collect()
    return result


SWEEP_VARIANTS: tuple[tuple[str, int | None, str | None, OrtTweaks], ...] = (
    # (label, threads (None: one per core), optimisation level (None: the bench's), tweaks)
    ("runtime defaults", None, None, OrtTweaks()),
    ("spinning", None, None, OrtTweaks(allow_spinning=True)),
    ("1 thread", 1, None, OrtTweaks()),
    ("1 thread, spinning", 1, None, OrtTweaks(allow_spinning=True)),
    ("no memory arena", None, None, OrtTweaks(mem_arena=False)),
    ("optimisation basic", None, "basic", OrtTweaks()),
    ("optimisation extended", None, "extended", OrtTweaks()),
)


def sweep_way(
    way: Way, config: BenchConfig, frames: Frames, threads: int, rate_hz: float
) -> list[dict[str, Any]]:
    """The way under each of ``SWEEP_VARIANTS``: paced latency, CPU use, sustained rate."""
    rows = []
    for label, n_threads, level, tweaks in SWEEP_VARIANTS:
        model = load_way(way, n_threads or threads, level or config.opt_level, tweaks)
        skip = model.contract.clip_len - 1
        channel = f"{PROG}-{os.getpid()}-sweep"
        run_pass(model, frames.warmup, 0.0, config.log_images, None, channel)
        paced = run_pass(model, frames.measure, rate_hz, config.log_images, None, channel)
        free = run_pass(model, frames.measure, 0.0, config.log_images, None, channel)
        stages, _, e2e = stage_stats(paced.summary, skip)
        rows.append(
            {
                "variant": label,
                "threads": n_threads or threads,
                "opt_level": level or config.opt_level,
                "tweaks": dataclasses.asdict(tweaks),
                "infer": stages["infer"].to_dict(),
                "end_to_end": e2e.to_dict(),
                "cpu_use_paced": paced.cpu_s / paced.wall_s if paced.wall_s else None,
                "sustained_fps": free.summary.frames / free.wall_s if free.wall_s else None,
                "dropped_paced": paced.summary.dropped,
            }
        )
        del model
        gc.collect()
    return rows


# ----------------------------------------------------------------------------- the bench


def run_bench(
    config: BenchConfig, progress: Callable[[str], None] = lambda _m: None
) -> dict[str, Any]:
    """Everything ``stlstm-bench`` measures, as the JSON-ready report.

    Raises BenchError, the runtime's typed errors (ContractError, ModelFileError, ...) and
    bench_torch.TorchBenchError (a --checkpoint that cannot be used).
    """
    if config.frames < 5:
        raise UsageError(f"--frames: at least 5 needed, found {config.frames}")
    if config.warmup_frames < 1:
        raise UsageError(f"--warmup: at least 1 needed, found {config.warmup_frames}")
    if config.checkpoint is not None and not bench_torch.torch_available():
        raise BenchError("--checkpoint given but torch is not installed")
    cores = pin_cores(config.cores)
    if config.threads is not None and config.threads < 1:
        raise UsageError(f"--threads: at least 1 needed, found {config.threads}")
    threads = config.threads or len(cores)
    contract = read_graph_file(config.model_path, GRAPH_UNROLLED).contract
    rate_hz = config.rate_hz if config.rate_hz is not None else contract.frame_rate_hz
    if config.checkpoint is not None:
        bench_torch.check_checkpoint(
            config.checkpoint, contract.model, contract.preset, contract.checkpoint_sha256
        )
    ways, missing = plan_ways(config.model_path, config.int8_path)
    progress(f"counting FLOPs and weight bytes of {len(ways)} way(s)")
    costs, cost_errors = count_costs(ways)
    read_bytes = max((c.weight_bytes for c in costs.values()), default=64 << 20)
    progress(f"measuring this machine on core(s) {','.join(map(str, cores))}")
    peak = roofline.measure_machine(len(cores), read_bytes, min_time_s=config.measure_s)
    progress(f"rendering {config.warmup_frames + config.frames} synthetic frames")
    drive, images = render_frames(config.warmup_frames + config.frames, config.seed)
    n0 = config.warmup_frames
    frames = Frames(sub_drive(drive, 0, n0), sub_drive(drive, n0, n0 + config.frames), images[n0:])
    results: dict[str, dict[str, Any]] = {}
    outputs: dict[str, dict[int, float]] = {}
    samples: dict[str, np.ndarray] = {}
    owner_way = primary_way(ways)
    with _workdir(config.mcap_dir) as workdir:
        for way in ways:
            progress(
                f"{way.name}: {config.frames} frames paced at {rate_hz:g} Hz, then free-running"
                + (", then paced through the bus owner" if way is owner_way else "")
            )
            results[way.name], outputs[way.name], samples[way.name] = bench_way(
                way, config, frames, threads, rate_hz, workdir, owner_pass=way is owner_way
            )
    results.update({name: {"available": False, "reason": why} for name, why in missing.items()})
    torch_samples = _torch(config, contract, frames, threads, results, outputs, progress)
    if torch_samples is not None:
        samples[WAY_TORCH] = torch_samples
    _compare(results, outputs)
    for way in ways:
        results[way.name]["roofline"] = way_roofline(way, results[way.name], costs, peak)
    if results[WAY_TORCH].get("available") and (WAY_UNROLLED in results):
        ref = results[WAY_UNROLLED]["roofline"]
        if ref is not None:
            g = ref["critical_path"]
            point = roofline.roofline_point(
                g["flops"], g["weight_bytes"], results[WAY_TORCH]["stages"]["infer"]["p50_ms"], peak
            )
            results[WAY_TORCH]["roofline"] = {
                "critical_path": point.to_dict(),
                "per_frame": point.to_dict(),
            }
    report: dict[str, Any] = {
        "report_version": REPORT_VERSION,
        "command": "",
        "machine": {**machine_info(cores), "peak": peak.to_dict()},
        "config": _config_dict(config, rate_hz, threads),
        "model": _model_dict(config.model_path, contract),
        "graphs": {p: c.to_dict() for p, c in costs.items()},
        "graph_errors": cost_errors,
        "ways": results,
        "targets": targets(contract.preset, results, rate_hz),
        "ort_profile": None,
        "sweep": None,
        "plot": None,
    }
    if config.ort_profile_dir is not None:
        report["ort_profile"] = {}
        for way in ways:
            progress(f"{way.name}: onnxruntime profile")
            report["ort_profile"][way.name] = profile_way(
                way, config, frames, threads, Path(config.ort_profile_dir), costs
            )
    if config.sweep:
        way = owner_way
        progress(f"{way.name}: session-option sweep ({len(SWEEP_VARIANTS)} variants)")
        report["sweep"] = {
            "way": way.name,
            "rows": sweep_way(way, config, frames, threads, rate_hz),
        }
    report["machine"]["loadavg_at_end"] = list(os.getloadavg())
    report["samples_for_plot"] = {k: v.tolist() for k, v in samples.items()}
    return report


def primary_way(ways: list[Way]) -> Way:
    """The way the runtime runs by default (the fp32 streaming split, else the unrolled graph):
    the one swept and the one timed through the bus owner."""
    return next((w for w in ways if w.name == WAY_STREAMING), ways[0])


@contextlib.contextmanager
def _workdir(keep: str | None) -> Iterator[Path]:
    if keep is not None:
        Path(keep).mkdir(parents=True, exist_ok=True)
        yield Path(keep)
        return
    with tempfile.TemporaryDirectory(prefix=f"{PROG}-") as tmp:
        yield Path(tmp)


def _torch(
    config: BenchConfig,
    contract: ModelContract,
    frames: Frames,
    threads: int,
    results: dict[str, dict[str, Any]],
    outputs: dict[str, dict[int, float]],
    progress: Callable[[str], None],
) -> np.ndarray | None:
    """Fill ``results[WAY_TORCH]`` (run, or why not); returns its latency samples."""
    if config.checkpoint is None:
        why = (
            "torch is not installed"
            if not bench_torch.torch_available()
            else "no --checkpoint (the checkpoint the ONNX model was exported from)"
        )
        results[WAY_TORCH] = {"available": False, "reason": why}
        return None
    progress(f"{WAY_TORCH}: {len(frames.images)} frames, inference only")
    reset = reset_peak_rss()
    report, out, ms = bench_torch_way(config, contract, frames.images, threads)
    report["peak_rss_mb"] = peak_rss_mb(reset)
    report["peak_rss_scope"] = "way" if reset else "process"
    results[WAY_TORCH], outputs[WAY_TORCH] = report, out
    return ms


def _compare(results: dict[str, dict[str, Any]], outputs: dict[str, dict[int, float]]) -> None:
    """Outputs vs the unrolled fp32 graph's, and inference speed-ups over torch eager."""
    ref = outputs.get(WAY_UNROLLED, {})
    torch_infer = results.get(WAY_TORCH, {}).get("stages", {}).get("infer")
    for name, res in results.items():
        if not res.get("available"):
            continue
        diff, n = max_abs_diff(outputs.get(name, {}), ref)
        res["vs_unrolled"] = {"max_abs_diff_deg": diff, "frames_compared": n}
        infer = res["stages"]["infer"]
        res["vs_torch"] = {
            "infer_p50_speedup": ratio(torch_infer["p50_ms"], infer["p50_ms"])
            if torch_infer
            else None,
            "infer_p99_speedup": ratio(torch_infer["p99_ms"], infer["p99_ms"])
            if torch_infer
            else None,
        }


def p99_target_class(int8_kernel: str) -> str:
    """The class of p99 targets a CPU is held to, by onnxruntime's integer kernel family."""
    return "x86-avx512" if int8_kernel in AVX512_KERNELS else "x86-avx2"


def targets(preset: str, results: dict[str, dict[str, Any]], rate_hz: float) -> dict[str, Any]:
    """The latency targets of this CPU's class, and which way meets them."""
    cpu = read_cpu()
    target_class = p99_target_class(cpu.int8_kernel)
    p99_target = P99_TARGET_MS[target_class].get(preset)
    per_way = {}
    for name, res in results.items():
        if not res.get("available") or "end_to_end" not in res:
            continue
        p99 = res["end_to_end"]["p99_ms"]
        fps = res["sustained_fps"]
        speedup = (res.get("vs_torch") or {}).get("infer_p50_speedup")
        per_way[name] = {
            "p99_ms": p99,
            "p99_ok": None if p99_target is None else p99 <= p99_target,
            "sustained_fps_ok": fps is not None and fps >= SUSTAINED_TARGET_FPS,
            "no_drops_paced": res["paced"]["dropped"] == 0,
            "torch_speedup_ok": None if speedup is None else speedup >= TORCH_SPEEDUP_TARGET,
        }
    return {
        "cpu_class": cpu.cpu_class,
        "preset": preset,
        "p99_target_class": target_class,
        "p99_ms": p99_target,
        "sustained_fps": SUSTAINED_TARGET_FPS,
        "torch_speedup": TORCH_SPEEDUP_TARGET,
        "paced_rate_hz": rate_hz,
        "ways": per_way,
    }


def _config_dict(config: BenchConfig, rate_hz: float, threads: int) -> dict[str, Any]:
    return {**dataclasses.asdict(config), "rate_hz": rate_hz, "threads": threads}


def _model_dict(path: str, contract: ModelContract) -> dict[str, Any]:
    return {
        "path": path,
        "model": contract.model,
        "preset": contract.preset,
        "input_hw": [contract.input_height_px, contract.input_width_px],
        "clip_len": contract.clip_len,
        "frame_rate_hz": contract.frame_rate_hz,
        "quantization": contract.quantization,
        "checkpoint_sha256": contract.checkpoint_sha256,
        "stream_head_file": contract.stream_head_file,
        "stream_tail_file": contract.stream_tail_file,
    }


# ----------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0])
    add_version(p)
    p.add_argument(
        "--model",
        default=str(DEFAULT_MODEL_PATH),
        help=f"the unrolled ONNX model (default: {DEFAULT_MODEL_PATH})",
    )
    p.add_argument(
        "--frames",
        type=int,
        default=DEFAULT_FRAMES,
        help=f"measured frames per pass (default {DEFAULT_FRAMES})",
    )
    p.add_argument(
        "--warmup",
        type=int,
        default=DEFAULT_WARMUP_FRAMES,
        help=f"warm-up frames per way (default {DEFAULT_WARMUP_FRAMES})",
    )
    p.add_argument(
        "--cores",
        default=None,
        help="cores to pin to, e.g. 0,1 or 0-3 (default: the first two allowed)",
    )
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        metavar="HZ",
        help="paced pass rate (default: the model's frame rate)",
    )
    p.add_argument(
        "--checkpoint",
        help="the checkpoint the model was exported from: adds torch eager on the same weights",
    )
    p.add_argument(
        "--int8",
        dest="int8_path",
        help="the INT8 model (default: MODEL.int8.onnx beside --model, if there)",
    )
    p.add_argument("--seed", type=int, default=0, help="synthetic drive seed")
    p.add_argument(
        "--spinning",
        action="store_true",
        help="let onnxruntime's threads spin-wait (the runtime's default: off)",
    )
    add_session_args(
        p,
        threads_default=None,
        threads_help="onnxruntime / torch intra-op threads (default: one per core)",
        tail_thread=True,
    )
    p.add_argument(
        "--rt-priority",
        type=ranged(RT_PRIORITY),
        default=None,
        metavar="N",
        help="run the loop's threads under SCHED_FIFO, as stlstm-run --rt-priority N does "
        "(default: the normal scheduler)",
    )
    p.add_argument("--no-arena", action="store_true", help="enable_cpu_mem_arena = False")
    p.add_argument("--no-images", action="store_true", help="no JPEG frames in the MCAP")
    p.add_argument("--mcap-dir", help="keep the passes' MCAP logs here")
    p.add_argument(
        "--ort-profile",
        dest="ort_profile_dir",
        metavar="DIR",
        help="write onnxruntime per-operator profiles here, print the costliest",
    )
    p.add_argument(
        "--sweep",
        action="store_true",
        help="also try onnxruntime session options (threads, spinning, arena, optimisation level)",
    )
    p.add_argument(
        "--measure-s",
        type=float,
        default=0.3,
        help="seconds per machine measurement (GEMM, GEMV, copy)",
    )
    p.add_argument("--json", dest="json_path", metavar="OUT", help="write the report as JSON")
    p.add_argument("--plot", dest="plot_path", metavar="OUT", help="latency histogram PNG")
    return p


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    return BenchConfig(
        model_path=args.model,
        frames=args.frames,
        warmup_frames=args.warmup,
        cores=None if args.cores is None else parse_cores(args.cores),
        rate_hz=args.rate,
        checkpoint=args.checkpoint,
        int8_path=args.int8_path,
        seed=args.seed,
        opt_level=args.opt_level,
        threads=args.threads,
        tweaks=OrtTweaks(
            allow_spinning=True if args.spinning else None,
            mem_arena=False if args.no_arena else None,
            tail_thread=True if args.tail_thread else None,
        ),
        log_images=not args.no_images,
        mcap_dir=args.mcap_dir,
        ort_profile_dir=args.ort_profile_dir,
        sweep=args.sweep,
        measure_s=args.measure_s,
        rt_priority=args.rt_priority,
        json_path=args.json_path,
        plot_path=args.plot_path,
    )


@entry_point(PROG, failures=(can.CanError,))
def main(argv: list[str] | None = None, out: TextIO = sys.stdout) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    config = config_from_args(args)
    if not Path(config.model_path).is_file():
        raise BenchError(
            f"--model {config.model_path}: no such file (export one with "
            f"stlstm-export, or pass --model)"
        )
    report = run_bench(config, lambda m: print(f"{PROG}: {m}", file=sys.stderr))
    report["command"] = shlex.join([PROG, *argv])
    if config.plot_path is not None:
        report["plot"] = bench_report.write_plot(report, config.plot_path)
    print(bench_report.format_report(report), file=out)
    if config.json_path is not None:
        bench_report.write_json(report, config.json_path)
        print(f"{PROG}: report: {config.json_path}", file=out)
    return 0


if __name__ == "__main__":
    sys.exit(main())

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
import platform
import shlex
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, TextIO

import can
import numpy as np
import onnxruntime as ort
from stlstm.runtime import bench_report, bench_torch, ort_profile, roofline
from stlstm.runtime.can_tx import CanSender, CanSetupError, SteeringDbc
from stlstm.runtime.config import (
    DEFAULT_DBC_PATH,
    DEFAULT_MODEL_PATH,
    GRAPH_OPT_LEVELS,
    CanConfig,
    ConfigError,
    LogConfig,
    LoopConfig,
    SessionConfig,
)
from stlstm.runtime.contract import GRAPH_UNROLLED, ContractError, ModelContract
from stlstm.runtime.data.base import DataError, Drive
from stlstm.runtime.data.synthetic import SyntheticDrive
from stlstm.runtime.loop import RunSummary, run_loop
from stlstm.runtime.mcap_log import METADATA_MODEL, TOPIC_MODEL_OUTPUT, McapLogger, read_log
from stlstm.runtime.model_file import LoadedModel, load_model, read_graph_file
from stlstm.runtime.preprocess import FrameGeometry
from stlstm.runtime.session import ModelFileError, session_options, warm_up
from stlstm.runtime.sources import DriveSource, SourceError
from stlstm.runtime.stats import LatencyStats, StatsError, ratio, summarize_ms, summarize_ns
from stlstm.runtime.window import FrameWindow

PROG = "stlstm-bench"
REPORT_VERSION = 1
DEFAULT_FRAMES = 200
DEFAULT_WARMUP_FRAMES = 10
PROFILE_FRAMES = 50
# The targets (p99 frame -> CAN, ms) per preset; the sustained rate; the camera's rate.
P99_TARGET_MS = {"paper": 10.0, "edge": 3.0}
SUSTAINED_TARGET_FPS = 40.0
STAGES = ("preprocess", "infer", "envelope", "can", "after_send", "log")
_STAGE_FIELDS = {"preprocess": "preprocess_ns", "infer": "infer_ns", "envelope": "envelope_ns",
                 "can": "can_ns", "after_send": "post_ns", "log": "log_ns"}

WAY_UNROLLED = "ort_unrolled"
WAY_STREAMING = "ort_streaming"
WAY_INT8_UNROLLED = "ort_int8_unrolled"
WAY_INT8_STREAMING = "ort_int8_streaming"
WAY_TORCH = "torch_eager"


class BenchError(ValueError):
    """A bench argument or input that cannot be used (the message names it)."""


@dataclass(frozen=True)
class OrtTweaks:
    """Session options beyond the runtime's ``SessionConfig`` (None: the runtime's choice)."""

    allow_spinning: bool | None = None  # SessionConfig.allow_spinning (the runtime: off)
    mem_arena: bool | None = None  # enable_cpu_mem_arena (not in SessionConfig)
    profile_prefix: str | None = None  # enable_profiling into this prefix

    @property
    def rebuild(self) -> bool:
        """True when the sessions need options ``SessionConfig`` cannot express."""
        return self.mem_arena is not None or self.profile_prefix is not None


@dataclass(frozen=True)
class BenchConfig:
    """What ``stlstm-bench`` runs; ``cores`` None: the first two the process may use."""

    model_path: str
    frames: int = DEFAULT_FRAMES
    warmup_frames: int = DEFAULT_WARMUP_FRAMES
    cores: tuple[int, ...] | None = None
    rate_hz: float | None = None  # paced pass; None: the model's frame rate
    checkpoint: str | None = None
    int8_path: str | None = None  # None: a sibling MODEL.int8.onnx when there is one
    seed: int = 0
    opt_level: str = "all"
    threads: int | None = None  # onnxruntime / torch intra-op threads; None: one per core
    tweaks: OrtTweaks = field(default_factory=OrtTweaks)
    log_images: bool = True
    mcap_dir: str | None = None  # keep the MCAP logs here (default: a temporary folder)
    ort_profile_dir: str | None = None
    sweep: bool = False  # also try ORT session options on the streaming (else unrolled) way
    measure_s: float = 0.3  # time per machine measurement (GEMM, GEMV, copy; each twice)
    json_path: str | None = None
    plot_path: str | None = None


# ----------------------------------------------------------------------------- set-up


def pin_cores(cores: tuple[int, ...] | None) -> tuple[int, ...]:
    """Pin every thread of this process to ``cores`` (default: the first two allowed).

    Raises BenchError for a core the process may not use.
    """
    allowed = sorted(os.sched_getaffinity(0))
    chosen = tuple(allowed[:2]) if cores is None else tuple(cores)
    bad = [c for c in chosen if c not in allowed]
    if not chosen or bad:
        raise BenchError(f"--cores: {','.join(map(str, bad)) or '(none)'} not usable; this "
                         f"process may use cores {','.join(map(str, allowed))}")
    for tid in _thread_ids():
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            os.sched_setaffinity(tid, chosen)
    os.sched_setaffinity(0, chosen)
    return chosen


def _thread_ids() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def parse_cores(text: str) -> tuple[int, ...]:
    """"0,1" or "0-3" or "2" -> core numbers; raises BenchError."""
    cores: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                lo, hi = part.split("-", 1)
                cores.extend(range(int(lo), int(hi) + 1))
            elif part.strip():
                cores.append(int(part))
    except ValueError:
        raise BenchError(f"--cores: expected a list like 0,1 or 0-3, found {text!r}") from None
    return tuple(dict.fromkeys(cores))


def machine_info(cores: tuple[int, ...]) -> dict[str, Any]:
    """The CPU model, cores and library versions the numbers were measured with."""
    model = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return {
        "cpu_model": model or platform.processor(),
        "cpus_online": os.cpu_count(),
        "cores_used": list(cores),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "onnxruntime": _version("onnxruntime"),
        "numpy": _version("numpy"),
        "torch": _version("torch"),
        "stlstm": _version("stlstm"),
        "loadavg_1_5_15": list(os.getloadavg()),  # > cores: others were running, noisy numbers
    }


def _version(dist: str) -> str | None:
    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def render_frames(n_frames: int, seed: int) -> tuple[Drive, list[np.ndarray]]:
    """``n_frames`` synthetic frames rendered into memory, as a ``Drive`` that serves them."""
    synth = SyntheticDrive(n_frames=n_frames, seed=seed)
    frames = [synth.read_frame(i) for i in range(n_frames)]
    drive = synth.as_drive()
    return dataclasses.replace(drive, read_frame=frames.__getitem__,
                               source=f"{drive.source} (in memory)"), frames


def _sub_drive(drive: Drive, start: int, stop: int) -> Drive:
    """Frames ``start:stop`` of an in-memory drive, timestamps from 0."""
    ts = drive.timestamps_ns[start:stop]
    return dataclasses.replace(
        drive, timestamps_ns=ts - ts[0], steering_deg=drive.steering_deg[start:stop],
        read_frame=lambda i, _f=drive.read_frame: _f(start + i))


# ----------------------------------------------------------------------------- ways


@dataclass(frozen=True)
class Way:
    """One way of running the model through the runtime."""

    name: str
    model_path: str
    stream: bool


def plan_ways(model_path: str, int8_path: str | None) -> tuple[list[Way], dict[str, str]]:
    """The onnxruntime ways to bench, and why any is missing (way -> reason)."""
    main = read_graph_file(model_path, GRAPH_UNROLLED).contract
    ways = [Way(WAY_UNROLLED, model_path, False)]
    missing: dict[str, str] = {}
    if main.stream_head_file and main.stream_tail_file:
        ways.append(Way(WAY_STREAMING, model_path, True))
    else:
        missing[WAY_STREAMING] = "the model names no streaming split (export with --stream)"
    int8 = int8_path or _int8_sibling(model_path)
    if int8 is None:
        missing[WAY_INT8_UNROLLED] = missing[WAY_INT8_STREAMING] = (
            "no INT8 model (export with --int8, or pass --int8 PATH)")
        return ways, missing
    c8 = read_graph_file(int8, GRAPH_UNROLLED).contract
    if (c8.model, c8.preset) != (main.model, main.preset):
        raise BenchError(f"--int8 {int8}: a {c8.model}/{c8.preset} model, but --model is "
                         f"{main.model}/{main.preset}")
    ways.append(Way(WAY_INT8_UNROLLED, int8, False))
    if c8.stream_head_file and c8.stream_tail_file:
        ways.append(Way(WAY_INT8_STREAMING, int8, True))
    else:
        missing[WAY_INT8_STREAMING] = "the INT8 model names no streaming split"
    return ways, missing


def _int8_sibling(model_path: str) -> str | None:
    p = Path(model_path)
    stem = p.name.removesuffix(".onnx")
    for name in (f"{stem}.int8.onnx", f"{stem}-int8.onnx", f"{stem}_int8.onnx"):
        if (p.parent / name).is_file():
            return str(p.parent / name)
    return None


def load_way(way: Way, threads: int, opt_level: str, tweaks: OrtTweaks,
             warmup_runs: int = 2) -> LoadedModel:
    """The runtime's ``LoadedModel`` for ``way`` (sessions rebuilt when ``tweaks`` are set)."""
    spin = {} if tweaks.allow_spinning is None else {"allow_spinning": tweaks.allow_spinning}
    config = SessionConfig(intra_op_threads=threads, graph_optimization=opt_level,
                           warmup_runs=warmup_runs, **spin)
    model = load_model(way.model_path, config, stream=way.stream)
    if not tweaks.rebuild:
        return model
    return _with_tweaks(model, config, tweaks, way.name)


def _with_tweaks(model: LoadedModel, config: SessionConfig, tweaks: OrtTweaks,
                 tag: str) -> LoadedModel:
    """``model`` with its sessions rebuilt from the runtime's options plus ``tweaks``.

    Works around ``SessionConfig`` having no field for the memory arena and profiling: the files
    were verified by ``load_model`` already, only the sessions' options change.
    """
    def rebuild(graph, part: str):
        if graph is None or graph.session is None:
            return graph
        opts = session_options(config)
        if tweaks.mem_arena is not None:
            opts.enable_cpu_mem_arena = tweaks.mem_arena
        if tweaks.profile_prefix is not None:
            opts.enable_profiling = True
            opts.profile_file_prefix = f"{tweaks.profile_prefix}{tag}.{part}"
        session = ort.InferenceSession(str(graph.path), sess_options=opts,
                                       providers=list(config.providers))
        warm_up(session, config.warmup_runs)
        return dataclasses.replace(graph, session=session)

    return dataclasses.replace(model, unrolled=rebuild(model.unrolled, "unrolled"),
                               head=rebuild(model.head, "head"), tail=rebuild(model.tail, "tail"))


def _sessions(model: LoadedModel) -> dict[str, Any]:
    parts = {"unrolled": model.unrolled, "head": model.head, "tail": model.tail}
    return {k: g.session for k, g in parts.items() if g is not None and g.session is not None}


# ----------------------------------------------------------------------------- one pass


@dataclass
class PassResult:
    """One run of the loop over the bench's frames."""

    summary: RunSummary
    wall_s: float
    cpu_s: float
    can_commands_received: int
    outputs: dict[int, float]  # frame index -> raw model output (deg), valid outputs only
    mcap_path: str | None
    mcap_messages: int


@contextlib.contextmanager
def _virtual_can(channel: str) -> Iterator[tuple[Any, Any, Any]]:
    """A CanSender on python-can's virtual bus ``channel``, a listener bus, and the DBC."""
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    config = CanConfig(interface="virtual", channel=channel)
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        with CanSender(dbc, lambda: can.Bus(interface="virtual", channel=channel),
                       config) as sender:
            yield sender, listener, dbc
    finally:
        listener.shutdown()


def _drain(listener, frame_id: int) -> int:
    n = 0
    while (msg := listener.recv(timeout=0)) is not None:
        n += msg.arbitration_id == frame_id
    return n


def run_pass(model: LoadedModel, drive: Drive, rate_hz: float, log_images: bool, mcap_path: Path | None,
             channel: str) -> PassResult:
    """The runtime's loop over every frame of ``drive`` at ``rate_hz`` (0: free-running)."""
    loop_config = LoopConfig(stream=model.streaming, max_frames=len(drive),
                             log_images=log_images)
    with contextlib.ExitStack() as stack:
        sender, listener, dbc = stack.enter_context(_virtual_can(channel))
        logger = None
        if mcap_path is not None:
            logger = stack.enter_context(McapLogger(mcap_path, LogConfig(path=str(mcap_path))))
            logger.add_metadata(METADATA_MODEL, model.metadata_record())
        source = stack.enter_context(DriveSource([drive], rate_hz=rate_hz, name=drive.name))
        _drain(listener, dbc.command.frame_id)
        cpu0, t0 = _cpu_s(), time.perf_counter()
        summary = run_loop(loop_config, source, model, sender, logger)
        wall_s, cpu_s = time.perf_counter() - t0, _cpu_s() - cpu0
        received = _drain(listener, dbc.command.frame_id)
        messages = logger.messages if logger is not None else 0
    if summary.error is not None:
        raise BenchError(f"{model.unrolled.path}: the loop stopped: {summary.error}")
    outputs: dict[int, float] = {}
    if mcap_path is not None:
        for msg in read_log(mcap_path).topic(TOPIC_MODEL_OUTPUT):
            if msg["valid"] and msg["steering_deg"] is not None:
                outputs[int(msg["frame_index"])] = float(msg["steering_deg"])
    return PassResult(summary, wall_s, cpu_s, received, outputs,
                      str(mcap_path) if mcap_path else None, messages)


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def stage_stats(summary: RunSummary, skip: int) -> tuple[dict[str, LatencyStats], LatencyStats,
                                             LatencyStats]:
    """(per-stage stats, service-time stats, end-to-end stats), the first ``skip`` frames out."""
    timings = summary.timings[skip:]
    if not timings:
        raise BenchError(f"no timed frames left after the first {skip}: raise --frames")
    stages = {s: summarize_ns([getattr(t, _STAGE_FIELDS[s]) for t in timings], s)
              for s in STAGES}
    service = summarize_ns([sum(getattr(t, f) for f in _STAGE_FIELDS.values()) for t in timings],
                           "service")
    e2e = summarize_ns([t.latency_ns for t in timings], "end_to_end")
    return stages, service, e2e


# ----------------------------------------------------------------------------- memory


def reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark of this process (Linux clear_refs 5); False if refused."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def peak_rss_mb(since_reset: bool) -> float:
    """VmHWM (since the last reset) when it can be reset, else the process's ru_maxrss."""
    if since_reset:
        with contextlib.suppress(OSError, ValueError, IndexError):
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ----------------------------------------------------------------------------- the ways


@dataclass
class Frames:
    """The bench's frames: warm-up frames, then the measured ones (same for every way)."""

    warmup: Drive
    measure: Drive
    images: list[np.ndarray]  # the measured frames, native size


def bench_way(way: Way, config: BenchConfig, frames: Frames, threads: int, rate_hz: float,
              workdir: Path) -> tuple[dict[str, Any], dict[int, float], np.ndarray]:
    """One onnxruntime way through the loop: (its report, its outputs, end-to-end ms samples)."""
    reset = reset_peak_rss()
    model = load_way(way, threads, config.opt_level, config.tweaks)
    skip = model.contract.clip_len - 1
    channel = f"{PROG}-{os.getpid()}-{way.name}"
    run_pass(model, frames.warmup, 0.0, config.log_images, None, channel)
    paced = run_pass(model, frames.measure, rate_hz, config.log_images,
                     workdir / f"{way.name}.paced.mcap", channel)
    free = run_pass(model, frames.measure, 0.0, config.log_images,
                    workdir / f"{way.name}.free.mcap", channel)
    stages, service, e2e = stage_stats(paced.summary, skip)
    free_stages, free_service, _ = stage_stats(free.summary, skip)
    e2e_ms = np.array([t.latency_ns for t in paced.summary.timings[skip:]], np.float64) / 1e6
    report = {
        "available": True,
        "model_path": way.model_path,
        "runner": paced.summary.runner,
        "quantization": model.contract.quantization,
        "stages": {s: v.to_dict() for s, v in stages.items()},
        "service": service.to_dict(),
        "end_to_end": e2e.to_dict(),
        "end_to_end_samples_ms": [round(float(v), 4) for v in e2e_ms],
        "paced": _pass_dict(paced, rate_hz),
        "free_run": {**_pass_dict(free, 0.0), "infer": free_stages["infer"].to_dict(),
                     "service": free_service.to_dict()},
        "sustained_fps": free.summary.frames / free.wall_s if free.wall_s > 0 else None,
        "max_rate_hz": {"mean": 1000.0 / service.mean_ms, "p99": service.max_rate_hz()},
        "peak_rss_mb": peak_rss_mb(reset),
        "peak_rss_scope": "way" if reset else "process",
    }
    del model
    gc.collect()
    return report, free.outputs, e2e_ms


def _pass_dict(p: PassResult, rate_hz: float) -> dict[str, Any]:
    s = p.summary
    return {
        "rate_hz": rate_hz,
        "frames": s.frames,
        "dropped": s.dropped,
        "commands": s.commands,
        "can_commands_received": p.can_commands_received,
        "can_errors": s.can_errors,
        "wall_s": p.wall_s,
        "cpu_s": p.cpu_s,
        "cpu_use": p.cpu_s / p.wall_s if p.wall_s > 0 else None,  # cores busy on average
        "mcap_path": p.mcap_path,
        "mcap_messages": p.mcap_messages,
    }


def model_windows(images: list[np.ndarray], contract: ModelContract) -> list[tuple[int, np.ndarray]]:
    """(frame index, clip copy) for every full window over ``images``, preprocessed like the
    loop does (``FrameWindow``), so torch sees exactly the onnxruntime ways' inputs."""
    window = FrameWindow(contract.clip_len, FrameGeometry.from_contract(contract))
    out = []
    for i, image in enumerate(images):
        window.push(image)
        if window.full:
            out.append((i, window.clip.copy()))
    return out


def bench_torch_way(config: BenchConfig, contract: ModelContract, images: list[np.ndarray],
                    threads: int) -> tuple[dict[str, Any], dict[int, float], np.ndarray]:
    """torch eager on the bench's windows, inference only; raises TorchBenchError."""
    windows = model_windows(images, contract)
    timing = bench_torch.time_eager(
        config.checkpoint, contract.model, contract.preset, [c for _, c in windows], threads,
        warmup=min(config.warmup_frames, len(windows)),
        expected_sha256=contract.checkpoint_sha256)
    infer = summarize_ms(timing.latencies_ms, "torch infer")
    report = {
        "available": True,
        "checkpoint": timing.checkpoint,
        "checkpoint_sha256": timing.checkpoint_sha256,
        "threads": timing.threads,
        "torch": timing.torch_version,
        "stages": {"infer": infer.to_dict()},
        "infer_samples_ms": [round(v, 4) for v in timing.latencies_ms],
        "note": "inference only (torch is not part of the edge loop)",
    }
    outputs = {i: y for (i, _), y in zip(windows, timing.outputs_deg)}
    return report, outputs, np.asarray(timing.latencies_ms)


def max_abs_diff(a: dict[int, float], b: dict[int, float]) -> tuple[float | None, int]:
    """Largest |a - b| over the frames both have, and how many they share."""
    common = sorted(set(a) & set(b))
    if not common:
        return None, 0
    return float(max(abs(a[i] - b[i]) for i in common)), len(common)


# ----------------------------------------------------------------------------- roofline


def graph_files(way: Way) -> dict[str, str]:
    """Part -> file of a way: {"unrolled": ...} or {"head": ..., "tail": ...}."""
    contract = read_graph_file(way.model_path, GRAPH_UNROLLED).contract
    if not way.stream:
        return {"unrolled": way.model_path}
    base = Path(way.model_path).parent
    return {"head": str(base / contract.stream_head_file),
            "tail": str(base / contract.stream_tail_file)}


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


def way_roofline(way: Way, report: dict[str, Any], costs: dict[str, roofline.GraphCost],
                 peak: roofline.MachinePeak) -> dict[str, Any] | None:
    """The way on the roofline: its critical path (inference stage) and its whole frame."""
    files = graph_files(way)
    if any(p not in costs for p in files.values()):
        return None
    stages = report["stages"]
    if way.stream:
        head, tail = costs[files["head"]], costs[files["tail"]]
        critical = roofline.roofline_point(head.flops, head.weight_bytes,
                                           stages["infer"]["p50_ms"], peak)
        frame_ms = stages["infer"]["p50_ms"] + stages["after_send"]["p50_ms"]
        whole = roofline.roofline_point(head.flops + tail.flops,
                                        head.weight_bytes + tail.weight_bytes, frame_ms, peak)
    else:
        g = costs[files["unrolled"]]
        critical = roofline.roofline_point(g.flops, g.weight_bytes, stages["infer"]["p50_ms"],
                                           peak)
        whole = critical
    return {"critical_path": critical.to_dict(), "per_frame": whole.to_dict()}


# ----------------------------------------------------------------------------- profile, sweep


def profile_way(way: Way, config: BenchConfig, frames: Frames, threads: int, out_dir: Path,
                costs: dict[str, roofline.GraphCost]) -> dict[str, Any]:
    """One profiled free-running pass: the profile files, the costliest operators, the time
    per category of node and the FLOP rate of the Conv/Gemm nodes (FLOPs counted statically:
    the optimised graph's profile hides prepacked weights)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    tweaks = dataclasses.replace(config.tweaks, profile_prefix=str(out_dir) + os.sep)
    model = load_way(way, threads, config.opt_level, tweaks)
    n = min(PROFILE_FRAMES, len(frames.measure))
    run_pass(model, _sub_drive(frames.measure, 0, n), 0.0, config.log_images, None,
             f"{PROG}-{os.getpid()}-profile-{way.name}")
    result: dict[str, Any] = {}
    files = graph_files(way)
    for part, session in _sessions(model).items():
        prof = ort_profile.read_profile(session.end_profiling())
        by_cat = ort_profile.time_by_category(prof.nodes, prof.runs)
        cost = costs.get(files.get(part, ""))
        result[part] = {
            "file": prof.path,
            "runs": prof.runs,
            "node_us_per_run": sum(by_cat.values()),
            "time_by_category_us": by_cat,
            "mac_gflops": (cost.mac_flops / (by_cat["mac"] * 1e-6) / 1e9
                           if cost is not None and by_cat["mac"] > 0 else None),
            "by_op_type": [s.to_dict() for s in ort_profile.summarize(prof.nodes, prof.runs)[:12]],
            "by_node": [s.to_dict()
                        for s in ort_profile.summarize(prof.nodes, prof.runs, "name")[:12]],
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


def sweep_way(way: Way, config: BenchConfig, frames: Frames, threads: int,
              rate_hz: float) -> list[dict[str, Any]]:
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
        rows.append({
            "variant": label, "threads": n_threads or threads,
            "opt_level": level or config.opt_level, "tweaks": dataclasses.asdict(tweaks),
            "infer": stages["infer"].to_dict(), "end_to_end": e2e.to_dict(),
            "cpu_use_paced": paced.cpu_s / paced.wall_s if paced.wall_s else None,
            "sustained_fps": free.summary.frames / free.wall_s if free.wall_s else None,
            "dropped_paced": paced.summary.dropped,
        })
        del model
        gc.collect()
    return rows


# ----------------------------------------------------------------------------- the bench


def run_bench(config: BenchConfig, progress: Callable[[str], None] = lambda _m: None
              ) -> dict[str, Any]:
    """Everything ``stlstm-bench`` measures, as the JSON-ready report.

    Raises BenchError, the runtime's typed errors (ContractError, ModelFileError, ...) and
    bench_torch.TorchBenchError (a --checkpoint that cannot be used).
    """
    if config.frames < 5:
        raise BenchError(f"--frames: at least 5 needed, found {config.frames}")
    if config.warmup_frames < 1:
        raise BenchError(f"--warmup: at least 1 needed, found {config.warmup_frames}")
    if config.checkpoint is not None and not bench_torch.torch_available():
        raise BenchError("--checkpoint given but torch is not installed")
    cores = pin_cores(config.cores)
    if config.threads is not None and config.threads < 1:
        raise BenchError(f"--threads: at least 1 needed, found {config.threads}")
    threads = config.threads or len(cores)
    contract = read_graph_file(config.model_path, GRAPH_UNROLLED).contract
    rate_hz = config.rate_hz if config.rate_hz is not None else contract.frame_rate_hz
    if config.checkpoint is not None:
        bench_torch.check_checkpoint(config.checkpoint, contract.model, contract.preset,
                                     contract.checkpoint_sha256)
    ways, missing = plan_ways(config.model_path, config.int8_path)
    progress(f"counting FLOPs and weight bytes of {len(ways)} way(s)")
    costs, cost_errors = count_costs(ways)
    read_bytes = max((c.weight_bytes for c in costs.values()), default=64 << 20)
    progress(f"measuring this machine on core(s) {','.join(map(str, cores))}")
    peak = roofline.measure_machine(len(cores), read_bytes, min_time_s=config.measure_s)
    progress(f"rendering {config.warmup_frames + config.frames} synthetic frames")
    drive, images = render_frames(config.warmup_frames + config.frames, config.seed)
    n0 = config.warmup_frames
    frames = Frames(_sub_drive(drive, 0, n0), _sub_drive(drive, n0, n0 + config.frames),
                    images[n0:])
    results: dict[str, dict[str, Any]] = {}
    outputs: dict[str, dict[int, float]] = {}
    samples: dict[str, np.ndarray] = {}
    with _workdir(config.mcap_dir) as workdir:
        for way in ways:
            progress(f"{way.name}: {config.frames} frames paced at {rate_hz:g} Hz, "
                     f"then free-running")
            results[way.name], outputs[way.name], samples[way.name] = bench_way(
                way, config, frames, threads, rate_hz, workdir)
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
            point = roofline.roofline_point(g["flops"], g["weight_bytes"],
                                            results[WAY_TORCH]["stages"]["infer"]["p50_ms"], peak)
            results[WAY_TORCH]["roofline"] = {"critical_path": point.to_dict(),
                                              "per_frame": point.to_dict()}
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
                way, config, frames, threads, Path(config.ort_profile_dir), costs)
    if config.sweep:
        way = next((w for w in ways if w.name == WAY_STREAMING), ways[0])
        progress(f"{way.name}: session-option sweep ({len(SWEEP_VARIANTS)} variants)")
        report["sweep"] = {"way": way.name, "rows": sweep_way(way, config, frames, threads,
                                                                rate_hz)}
    report["machine"]["loadavg_at_end"] = list(os.getloadavg())
    report["samples_for_plot"] = {k: v.tolist() for k, v in samples.items()}
    return report


@contextlib.contextmanager
def _workdir(keep: str | None) -> Iterator[Path]:
    if keep is not None:
        Path(keep).mkdir(parents=True, exist_ok=True)
        yield Path(keep)
        return
    with tempfile.TemporaryDirectory(prefix=f"{PROG}-") as tmp:
        yield Path(tmp)


def _torch(config: BenchConfig, contract: ModelContract, frames: Frames, threads: int,
           results: dict[str, dict[str, Any]], outputs: dict[str, dict[int, float]],
           progress: Callable[[str], None]) -> np.ndarray | None:
    """Fill ``results[WAY_TORCH]`` (run, or why not); returns its latency samples."""
    if config.checkpoint is None:
        why = ("torch is not installed" if not bench_torch.torch_available()
               else "no --checkpoint (the checkpoint the ONNX model was exported from)")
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
            if torch_infer else None,
            "infer_p99_speedup": ratio(torch_infer["p99_ms"], infer["p99_ms"])
            if torch_infer else None,
        }


def targets(preset: str, results: dict[str, dict[str, Any]], rate_hz: float) -> dict[str, Any]:
    """The issue's targets, and which way meets them."""
    p99_target = P99_TARGET_MS.get(preset)
    per_way = {}
    for name, res in results.items():
        if not res.get("available") or "end_to_end" not in res:
            continue
        p99 = res["end_to_end"]["p99_ms"]
        fps = res["sustained_fps"]
        per_way[name] = {
            "p99_ms": p99,
            "p99_ok": None if p99_target is None else p99 <= p99_target,
            "sustained_fps_ok": fps is not None and fps >= SUSTAINED_TARGET_FPS,
            "no_drops_paced": res["paced"]["dropped"] == 0,
        }
    return {"preset": preset, "p99_ms": p99_target, "sustained_fps": SUSTAINED_TARGET_FPS,
            "paced_rate_hz": rate_hz, "ways": per_way}


def _config_dict(config: BenchConfig, rate_hz: float, threads: int) -> dict[str, Any]:
    return {**dataclasses.asdict(config), "rate_hz": rate_hz, "threads": threads}


def _model_dict(path: str, contract: ModelContract) -> dict[str, Any]:
    return {"path": path, "model": contract.model, "preset": contract.preset,
            "input_hw": [contract.input_height_px, contract.input_width_px],
            "clip_len": contract.clip_len, "frame_rate_hz": contract.frame_rate_hz,
            "quantization": contract.quantization,
            "checkpoint_sha256": contract.checkpoint_sha256,
            "stream_head_file": contract.stream_head_file,
            "stream_tail_file": contract.stream_tail_file}


# ----------------------------------------------------------------------------- CLI

ERRORS = (BenchError, ContractError, ModelFileError, SourceError, CanSetupError, DataError,
          ConfigError, StatsError, bench_torch.TorchBenchError, ort_profile.ProfileError,
          can.CanError)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(DEFAULT_MODEL_PATH),
                   help=f"the unrolled ONNX model (default: {DEFAULT_MODEL_PATH})")
    p.add_argument("--frames", type=int, default=DEFAULT_FRAMES,
                   help=f"measured frames per pass (default {DEFAULT_FRAMES})")
    p.add_argument("--warmup", type=int, default=DEFAULT_WARMUP_FRAMES,
                   help=f"warm-up frames per way (default {DEFAULT_WARMUP_FRAMES})")
    p.add_argument("--cores", default=None,
                   help="cores to pin to, e.g. 0,1 or 0-3 (default: the first two allowed)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="paced pass rate (default: the model's frame rate)")
    p.add_argument("--checkpoint", help="the checkpoint the model was exported from: adds "
                   "torch eager on the same weights")
    p.add_argument("--int8", dest="int8_path",
                   help="the INT8 model (default: MODEL.int8.onnx beside --model, if there)")
    p.add_argument("--seed", type=int, default=0, help="synthetic drive seed")
    p.add_argument("--opt-level", choices=GRAPH_OPT_LEVELS, default="all")
    p.add_argument("--spinning", action="store_true",
                   help="let onnxruntime's threads spin-wait (the runtime's default: off)")
    p.add_argument("--threads", type=int, default=None,
                   help="onnxruntime / torch intra-op threads (default: one per core)")
    p.add_argument("--no-arena", action="store_true", help="enable_cpu_mem_arena = False")
    p.add_argument("--no-images", action="store_true", help="no JPEG frames in the MCAP")
    p.add_argument("--mcap-dir", help="keep the passes' MCAP logs here")
    p.add_argument("--ort-profile", dest="ort_profile_dir", metavar="DIR",
                   help="write onnxruntime per-operator profiles here, print the costliest")
    p.add_argument("--sweep", action="store_true",
                   help="also try onnxruntime session options (threads, spinning, arena, "
                   "optimisation level)")
    p.add_argument("--measure-s", type=float, default=0.3,
                   help="seconds per machine measurement (GEMM, GEMV, copy)")
    p.add_argument("--json", dest="json_path", metavar="OUT", help="write the report as JSON")
    p.add_argument("--plot", dest="plot_path", metavar="OUT", help="latency histogram PNG")
    return p


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    return BenchConfig(
        model_path=args.model, frames=args.frames, warmup_frames=args.warmup,
        cores=None if args.cores is None else parse_cores(args.cores),
        rate_hz=args.rate, checkpoint=args.checkpoint, int8_path=args.int8_path,
        seed=args.seed, opt_level=args.opt_level,
        threads=args.threads,
        tweaks=OrtTweaks(allow_spinning=True if args.spinning else None,
                         mem_arena=False if args.no_arena else None),
        log_images=not args.no_images, mcap_dir=args.mcap_dir,
        ort_profile_dir=args.ort_profile_dir, sweep=args.sweep, measure_s=args.measure_s,
        json_path=args.json_path,
        plot_path=args.plot_path)


def main(argv: list[str] | None = None, out: TextIO = sys.stdout) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        config = config_from_args(args)
        if not Path(config.model_path).is_file():
            raise BenchError(f"--model {config.model_path}: no such file (export one with "
                             f"stlstm-export, or pass --model)")
        report = run_bench(config, lambda m: print(f"{PROG}: {m}", file=sys.stderr))
    except ERRORS as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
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

"""The bench's ways of running the model, one at a time, through the runtime's own loop.

Set-up (pinning to cores, the machine's description, the frames rendered into memory), the
ways (onnxruntime on the unrolled graph, on the streaming split, INT8; torch eager), and one
pass of ``loop.run_loop`` over the frames (paced or free-running) with its per-stage
statistics, CAN frames counted on a listening virtual bus and the outputs read back from the
MCAP. ``stlstm.runtime.bench`` orchestrates these and writes the report; torch is imported
only inside ``bench_torch``'s functions.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import os
import platform
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import can
import numpy as np

from ..can_tx import CanSender, SteeringDbc, bus_config_for
from ..core.config import (
    DEFAULT_DBC_PATH,
    CanConfig,
    LogConfig,
    LoopConfig,
    SessionConfig,
)
from ..core.contract import GRAPH_UNROLLED, ModelContract
from ..core.cpu import read_cpu
from ..core.errors import StlstmError, UsageError
from ..core.preprocess import FrameGeometry
from ..data.base import Drive
from ..data.synthetic import SyntheticDrive
from ..log.reader import read_log
from ..log.writer import TOPIC_MODEL_OUTPUT, McapLogger
from ..loop import RunSummary, run_loop
from ..model_file import LoadedModel, load_model, read_graph_file
from ..owner.link import spawn_owner
from ..selftest import self_tested
from ..sources.files import DriveSource
from ..steps import StepTimings
from ..window import FrameWindow
from . import torch_eager as bench_torch
from .stats import LatencyStats, summarize_ms, summarize_ns

PROG = "stlstm-bench"
DEFAULT_FRAMES = 200
DEFAULT_WARMUP_FRAMES = 10
STAGES = ("preprocess", "infer", "handoff", "envelope", "can", "after_send", "log", "queue")
_STAGE_FIELDS = {
    "preprocess": "preprocess_ns",
    "infer": "infer_ns",
    "handoff": "handoff_ns",
    "envelope": "envelope_ns",
    "can": "can_ns",
    "after_send": "post_ns",
    "log": "log_ns",
    "to_bus": "bus_ns",  # decision -> the command frame on the bus: within "can"
}
# The loop's busy time per frame (max Hz): every stage but the hand-off (a wake-up, not work).
_BUSY_STAGES = ("preprocess", "infer", "envelope", "can", "after_send", "log")
# frame -> CAN is queue + preprocess + infer + handoff + envelope + can: "queue" is the rest, the
# frame waiting in the mailbox until the perception thread takes it (behind the previous frame's
# tail) and the thread wake-ups between
_ON_PATH = ("preprocess_ns", "infer_ns", "handoff_ns", "envelope_ns", "can_ns")

WAY_UNROLLED = "ort_unrolled"
WAY_STREAMING = "ort_streaming"
WAY_INT8_UNROLLED = "ort_int8_unrolled"
WAY_INT8_STREAMING = "ort_int8_streaming"
WAY_TORCH = "torch_eager"


class BenchError(StlstmError, ValueError):
    """A bench argument or input that cannot be used (the message names it)."""


@dataclass(frozen=True)
class OrtTweaks:
    """Session options the bench varies beyond threads and optimisation level (None: the
    runtime's ``SessionConfig`` default)."""

    allow_spinning: bool | None = None  # SessionConfig.allow_spinning (the runtime: off)
    mem_arena: bool | None = None  # SessionConfig.mem_arena (the runtime: on)
    profile_prefix: str | None = None  # SessionConfig.profile_prefix (the way's name appended)
    tail_thread: bool | None = None  # SessionConfig.tail_thread (the runtime: off)

    def applied(self, config: SessionConfig) -> SessionConfig:
        """``config`` with every tweak that is set."""
        changes = {k: v for k, v in dataclasses.asdict(self).items() if v is not None}
        return dataclasses.replace(config, **changes)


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
    rt_priority: int | None = None  # LoopConfig.rt_priority of every pass (SCHED_FIFO)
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
        raise UsageError(
            f"--cores: {','.join(map(str, bad)) or '(none)'} not usable; this "
            f"process may use cores {','.join(map(str, allowed))}"
        )
    set_affinity(chosen)
    return chosen


def set_affinity(cores: Iterable[int]) -> None:
    """Every thread of this process (onnxruntime's pools, BLAS's) allowed on ``cores`` only."""
    cores = set(cores)
    for tid in _thread_ids():
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            os.sched_setaffinity(tid, cores)
    os.sched_setaffinity(0, cores)


def _thread_ids() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def parse_cores(text: str) -> tuple[int, ...]:
    """ "0,1" or "0-3" or "2" -> core numbers; raises BenchError."""
    cores: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                lo, hi = part.split("-", 1)
                cores.extend(range(int(lo), int(hi) + 1))
            elif part.strip():
                cores.append(int(part))
    except ValueError:
        raise UsageError(f"--cores: expected a list like 0,1 or 0-3, found {text!r}") from None
    return tuple(dict.fromkeys(cores))


def machine_info(cores: tuple[int, ...]) -> dict[str, Any]:
    """The CPU model, cores and library versions the numbers were measured with."""
    model = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    cpu = read_cpu()
    return {
        "cpu_model": model or platform.processor(),
        "cpu_class": cpu.cpu_class,
        "cpu_isa": list(cpu.isa),
        "int8_kernel": cpu.int8_kernel,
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


def cpu_class() -> str:
    """This machine's CPU class (``CpuInfo.cpu_class``), stated beside every figure."""
    return read_cpu().cpu_class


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
    return dataclasses.replace(
        drive, read_frame=frames.__getitem__, source=f"{drive.source} (in memory)"
    ), frames


def sub_drive(drive: Drive, start: int, stop: int) -> Drive:
    """Frames ``start:stop`` of an in-memory drive, timestamps from 0."""
    ts = drive.timestamps_ns[start:stop]
    read = drive.read_frame

    def read_frame(i: int) -> np.ndarray:
        return read(start + i)

    return dataclasses.replace(
        drive,
        timestamps_ns=ts - ts[0],
        steering_deg=drive.steering_deg[start:stop],
        read_frame=read_frame,
    )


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
            "no INT8 model (export with --int8, or pass --int8 PATH)"
        )
        return ways, missing
    c8 = read_graph_file(int8, GRAPH_UNROLLED).contract
    if (c8.model, c8.preset) != (main.model, main.preset):
        raise BenchError(
            f"--int8 {int8}: a {c8.model}/{c8.preset} model, but --model is "
            f"{main.model}/{main.preset}"
        )
    if c8.quantization == "fp32":  # the contract's unquantized value (export/metadata.py)
        raise BenchError(
            f"--int8 {int8}: not quantized (its contract says quantization {c8.quantization!r})"
        )
    if c8.checkpoint_sha256 != main.checkpoint_sha256:
        # e.g. a MODEL.int8.onnx left beside a later fp32 export of another checkpoint
        raise BenchError(
            f"--int8 {int8}: exported from checkpoint sha256 "
            f"{c8.checkpoint_sha256[:12]}..., --model from "
            f"{main.checkpoint_sha256[:12]}...: not the same model (export both "
            f"again, or pass --int8 PATH)"
        )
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


def load_way(
    way: Way, threads: int, opt_level: str, tweaks: OrtTweaks, warmup_runs: int = 2
) -> LoadedModel:
    """The runtime's ``LoadedModel`` for ``way``, its sessions built with ``tweaks``."""
    if tweaks.profile_prefix is not None:
        tweaks = dataclasses.replace(tweaks, profile_prefix=f"{tweaks.profile_prefix}{way.name}.")
    config = tweaks.applied(
        SessionConfig(
            intra_op_threads=threads, graph_optimization=opt_level, warmup_runs=warmup_runs
        )
    )
    return self_tested(load_model(way.model_path, config, stream=way.stream))


def sessions_of(model: LoadedModel) -> dict[str, Any]:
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
    host_steal: float | None = None  # share of the machine's CPU time the hypervisor took
    owner_stats: dict[str, Any] | None = None  # the bus owner's own measurements (wire.Stats)


def cpu_jiffies(stat_path: str = "/proc/stat") -> tuple[int, int] | None:
    """(steal, total) CPU ticks of the whole machine since boot, from ``/proc/stat``'s ``cpu``
    line; None where there is none (not Linux)."""
    try:
        with open(stat_path) as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu" or len(fields) < 9:
        return None
    ticks = [int(v) for v in fields[1:9]]  # user nice system idle iowait irq softirq steal
    return ticks[7], sum(ticks)


def steal_between(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """The share of CPU time stolen by the hypervisor between two ``cpu_jiffies`` readings: a
    virtual machine's neighbours, which every latency figure of that interval includes."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1])


@contextlib.contextmanager
def _virtual_can(channel: str) -> Iterator[tuple[Any, Any, Any]]:
    """A CanSender on python-can's virtual bus ``channel``, a listener bus, and the DBC."""
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    config = CanConfig(interface="virtual", channel=channel)
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        with CanSender(
            dbc, lambda: can.Bus(interface="virtual", channel=channel), config
        ) as sender:
            yield sender, listener, dbc
    finally:
        listener.shutdown()


def _drain(listener: can.BusABC, frame_id: int) -> int:
    n = 0
    while (msg := listener.recv(timeout=0)) is not None:
        n += msg.arbitration_id == frame_id
    return n


def run_pass(
    model: LoadedModel,
    drive: Drive,
    rate_hz: float,
    log_images: bool,
    mcap_path: Path | None,
    channel: str,
    bus_owner: bool = False,
    rt_priority: int | None = None,
) -> PassResult:
    """The runtime's loop over every frame of ``drive`` at ``rate_hz`` (0: free-running).

    ``bus_owner``: the commands go through the bus owner in a process of its own, as on a car
    (``owner.link.spawn_owner``; its ``virtual`` bus is its own, so nothing is heard here:
    ``can_commands_received`` is then the commands the owner reported sent). ``rt_priority``:
    ``LoopConfig.rt_priority`` (SCHED_FIFO for the loop's threads)."""
    # One end command (not two a period apart): the free-running pass's wall time is the
    # frames' own.
    loop_config = LoopConfig(
        stream=model.streaming,
        max_frames=len(drive),
        log_images=log_images,
        end_commands=1,
        rt_priority=rt_priority,
    )
    with contextlib.ExitStack() as stack:
        sender, listener, dbc = stack.enter_context(_virtual_can(channel))
        if bus_owner:
            can_config = CanConfig(interface="virtual", channel=channel)
            period_s = 1.0 / model.contract.frame_rate_hz
            sender = stack.enter_context(
                spawn_owner(
                    dbc,
                    bus_config_for(can_config),
                    can_config,
                    loop_config.envelope,
                    period_s,
                    rt_priority,
                )
            )
        logger = None
        if mcap_path is not None:
            mcap_path.unlink(missing_ok=True)  # the bench's own file from an earlier run
            logger = stack.enter_context(McapLogger(mcap_path, LogConfig(path=str(mcap_path))))
        source = stack.enter_context(DriveSource([drive], rate_hz=rate_hz, name=drive.name))
        _drain(listener, dbc.command.frame_id)
        cpu0, t0, j0 = _cpu_s(), time.perf_counter(), cpu_jiffies()
        summary = run_loop(loop_config, source, model, sender, logger)
        wall_s, cpu_s = time.perf_counter() - t0, _cpu_s() - cpu0
        steal = steal_between(j0, cpu_jiffies())
        if bus_owner:  # its virtual bus is its own: what it reported sent
            received = sender.sent // 2  # command + status per decided command
            owner_stats = sender.stats
        else:
            received = _drain(listener, dbc.command.frame_id)
            owner_stats = None
    messages = logger.messages if logger is not None else 0  # the writer thread has finished
    if summary.error is not None:
        raise BenchError(f"{model.unrolled.path}: the loop stopped: {summary.error}")
    outputs: dict[int, float] = {}
    if mcap_path is not None:
        for msg in read_log(mcap_path).topic(TOPIC_MODEL_OUTPUT):
            if msg["valid"] and msg["steering_deg"] is not None:
                outputs[int(msg["frame_index"])] = float(msg["steering_deg"])
    return PassResult(
        summary,
        wall_s,
        cpu_s,
        received,
        outputs,
        str(mcap_path) if mcap_path else None,
        messages,
        steal,
        dataclasses.asdict(owner_stats) if owner_stats is not None else None,
    )


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def queue_ns(t: StepTimings) -> int:
    """Frame -> CAN less its timed stages on the path (``_ON_PATH``): the frame waiting in the
    mailbox until the perception thread takes it, and the thread wake-ups between."""
    return max(0, t.latency_ns - sum(getattr(t, f) for f in _ON_PATH))


def stage_stats(
    summary: RunSummary, skip: int
) -> tuple[dict[str, LatencyStats], LatencyStats, LatencyStats]:
    """(per-stage stats, service-time stats, end-to-end stats), the first ``skip`` frames out."""
    timings = summary.timings[skip:]
    if not timings:
        raise BenchError(f"no timed frames left after the first {skip}: raise --frames")
    stages = {
        s: summarize_ns([getattr(t, f) for t in timings], s) for s, f in _STAGE_FIELDS.items()
    }
    # decision -> bus only where a frame is known (0: the send failed or its report is late)
    to_bus = [t.bus_ns for t in timings if t.bus_ns > 0]
    stages["to_bus"] = summarize_ns(to_bus or [0], "to_bus")
    stages["queue"] = summarize_ns([queue_ns(t) for t in timings], "queue")
    service = summarize_ns(
        [sum(getattr(t, _STAGE_FIELDS[s]) for s in _BUSY_STAGES) for t in timings], "service"
    )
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


def bench_way(
    way: Way,
    config: BenchConfig,
    frames: Frames,
    threads: int,
    rate_hz: float,
    workdir: Path,
    owner_pass: bool = False,
) -> tuple[dict[str, Any], dict[int, float], np.ndarray]:
    """One onnxruntime way through the loop: (its report, its outputs, end-to-end ms samples).
    ``owner_pass``: one more paced pass, through the bus owner's process (``bus_owner``)."""
    reset = reset_peak_rss()
    model = load_way(way, threads, config.opt_level, config.tweaks)
    skip = model.contract.clip_len - 1
    channel = f"{PROG}-{os.getpid()}-{way.name}"
    rt = config.rt_priority
    run_pass(model, frames.warmup, 0.0, config.log_images, None, channel, rt_priority=rt)
    paced = run_pass(
        model,
        frames.measure,
        rate_hz,
        config.log_images,
        workdir / f"{way.name}.paced.mcap",
        channel,
        rt_priority=rt,
    )
    free = run_pass(
        model,
        frames.measure,
        0.0,
        config.log_images,
        workdir / f"{way.name}.free.mcap",
        channel,
        rt_priority=rt,
    )
    owned = None
    if owner_pass:
        owned = run_pass(
            model,
            frames.measure,
            rate_hz,
            config.log_images,
            workdir / f"{way.name}.owner.mcap",
            channel,
            bus_owner=True,
            rt_priority=rt,
        )
    stages, service, e2e = stage_stats(paced.summary, skip)
    free_stages, free_service, _ = stage_stats(free.summary, skip)
    e2e_ms = np.array([t.latency_ns for t in paced.summary.timings[skip:]], np.float64) / 1e6
    report = {
        "available": True,
        "model_path": way.model_path,
        "runner": paced.summary.runner,
        "cpu_class": cpu_class(),
        "quantization": model.contract.quantization,
        "selftest": dict(model.selftest),  # its deviation and this CPU's instruction sets
        "stages": {s: v.to_dict() for s, v in stages.items()},
        "service": service.to_dict(),
        "end_to_end": e2e.to_dict(),
        "end_to_end_samples_ms": [round(float(v), 4) for v in e2e_ms],
        "paced": _pass_dict(paced, rate_hz),
        "free_run": {
            **_pass_dict(free, 0.0),
            "infer": free_stages["infer"].to_dict(),
            "service": free_service.to_dict(),
        },
        "sustained_fps": free.summary.frames / free.wall_s if free.wall_s > 0 else None,
        "max_rate_hz": {"mean": 1000.0 / service.mean_ms, "p99": service.max_rate_hz()},
        "peak_rss_mb": peak_rss_mb(reset),
        "peak_rss_scope": "way" if reset else "process",
        "bus_owner": None
        if owned is None
        else owner_hop(owned, e2e, stages["to_bus"], skip, rate_hz),
    }
    del model
    gc.collect()
    return report, free.outputs, e2e_ms


def owner_hop(
    owned: PassResult,
    direct_e2e: LatencyStats,
    direct_to_bus: LatencyStats,
    skip: int,
    rate_hz: float,
) -> dict[str, Any]:
    """What the hop through the bus owner's process costs: its own decision -> frame sent
    (``hop``), the round trip the control thread waits (the ``can`` stage: decision -> report
    back), decision -> frame on the bus through it against the direct pass's (``added``: what
    the hop adds to frame -> CAN, the frames' own times, the stages before the decision left
    out), and the two passes' frame -> CAN (``e2e_added``: inference's pass-to-pass noise in)."""
    stages, _, e2e = stage_stats(owned.summary, skip)
    stats = owned.owner_stats or {}
    to_bus = stages["to_bus"]
    return {
        "pass": _pass_dict(owned, rate_hz),
        "hop_ms": {k: stats.get(f"hop_{k}_ms") for k in ("p50", "p99", "max")},
        "round_trip": stages["can"].to_dict(),
        "to_bus": to_bus.to_dict(),
        "direct_to_bus": direct_to_bus.to_dict(),
        "end_to_end": e2e.to_dict(),
        "added_ms": {
            "p50": to_bus.p50_ms - direct_to_bus.p50_ms,
            "p99": to_bus.p99_ms - direct_to_bus.p99_ms,
        },
        "e2e_added_ms": {
            "p50": e2e.p50_ms - direct_e2e.p50_ms,
            "p99": e2e.p99_ms - direct_e2e.p99_ms,
        },
        "owner_stats": stats,
    }


def _pass_dict(p: PassResult, rate_hz: float) -> dict[str, Any]:
    s = p.summary
    return {
        "rate_hz": rate_hz,
        "frames": s.frames,
        "dropped": s.dropped,
        "commands": s.commands,
        "deadline_commands": s.stale_commands,
        "late_results": s.late_results,
        "max_command_gap_ms": s.max_command_gap_ms,
        "can_commands_received": p.can_commands_received,
        "can_errors": s.can_errors,
        "wall_s": p.wall_s,
        "cpu_s": p.cpu_s,
        "cpu_use": p.cpu_s / p.wall_s if p.wall_s > 0 else None,  # cores busy on average
        "mcap_path": p.mcap_path,
        "mcap_messages": p.mcap_messages,
        "host_steal": p.host_steal,
    }


def model_windows(
    images: list[np.ndarray], contract: ModelContract
) -> list[tuple[int, np.ndarray]]:
    """(frame index, clip copy) for every full window over ``images``, preprocessed like the
    loop does (``FrameWindow``), so torch sees exactly the onnxruntime ways' inputs."""
    window = FrameWindow(contract.clip_len, FrameGeometry.from_contract(contract))
    out = []
    for i, image in enumerate(images):
        window.push(image)
        if window.full:
            out.append((i, window.clip.copy()))
    return out


def bench_torch_way(
    config: BenchConfig, contract: ModelContract, images: list[np.ndarray], threads: int
) -> tuple[dict[str, Any], dict[int, float], np.ndarray]:
    """torch eager on the bench's windows, inference only; raises TorchBenchError."""
    if config.checkpoint is None:
        raise bench_torch.TorchBenchError("torch eager needs --checkpoint")
    windows = model_windows(images, contract)
    timing = bench_torch.time_eager(
        config.checkpoint,
        contract.model,
        contract.preset,
        [c for _, c in windows],
        threads,
        warmup=min(config.warmup_frames, len(windows)),
        expected_sha256=contract.checkpoint_sha256,
    )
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
    outputs = {i: y for (i, _), y in zip(windows, timing.outputs_deg, strict=False)}
    return report, outputs, np.asarray(timing.latencies_ms)


def max_abs_diff(a: dict[int, float], b: dict[int, float]) -> tuple[float | None, int]:
    """Largest |a - b| over the frames both have, and how many they share."""
    common = sorted(set(a) & set(b))
    if not common:
        return None, 0
    return float(max(abs(a[i] - b[i]) for i in common)), len(common)

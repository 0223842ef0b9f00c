"""``stlstm-export CKPT -o MODEL.onnx``: checkpoint -> checked ONNX model(s) with their contract.

Stages (each refuses to write anything on failure):
  1. load the checkpoint (and the data, with ``--data``);
  2. build the unrolled graph; parity with torch on >= 50 clips (``--parity-tol-deg``);
  3. ST-LSTM: build the streaming split, check it against the unrolled graph over >= 100
     consecutive frames (``--stream-tol-deg``);
  4. ``--int8``: calibrate and quantize (the ST-LSTM: its integer graphs, unrolled and split,
     ``stlstm.export.int8_split``; the CNNs: static QDQ), compare validation RMSE and latency
     (``--int8-max-rmse-increase-deg`` and ``-pct``), check the INT8 split against the INT8
     unrolled graph over >= 100 frames, list the integer kernels onnxruntime runs;
  5. write MODEL.onnx (+ MODEL.stream_head.onnx, MODEL.stream_tail.onnx, MODEL.int8.onnx and
     its split MODEL.int8.stream_{head,tail}.onnx), atomically, and verify what was written.

Exit status (``stlstm.runtime.core.errors``): 0 done; 1 bad input (not a checkpoint, unknown
model, other preset, unreadable data, unwritable output); 2 a usage error (a bad flag, flags
that do not fit the checkpoint); 3 a check failed: parity or the split (nothing written), or
the INT8 model lost too much accuracy (the fp32 files are written, the INT8 ones are not).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnxruntime import InferenceSession
from torch import nn

from ..models.checkpoint import (
    CheckpointError,
    CheckpointMeta,
    convention_of,
    file_sha256,
    geometry_of,
    load_checkpoint,
)
from ..models.registry import UnknownModelError
from ..models.stlstm import STLSTM
from ..runtime.core.cliargs import (
    EXIT_CHECK_FAILED,
    EXIT_FAILURE,
    EXIT_USAGE,
    OneLineParser,
    add_session_args,
    add_version,
    entry_point,
)
from ..runtime.core.contract import (
    GRAPH_STREAM_HEAD,
    GRAPH_STREAM_TAIL,
    ContractError,
    ModelContract,
)
from ..runtime.core.cpu import read_cpu
from ..runtime.core.errors import StlstmError
from ..runtime.data.base import DataError, Drive, label_convention
from ..runtime.data.spec import ACCEPTED_FORMS, load_drives
from ..runtime.data.synthetic import synthetic_drives
from ..runtime.session import zero_feeds
from .folding import fold_stlstm
from .int8_split import (
    DEFAULT_WEIGHT_BITS,
    DENSE_BITS,
    WEIGHT_BITS,
    build_int8,
    calibrate,
)
from .metadata import (
    QUANT_INT8,
    QUANT_INT8_QLINEAR,
    contract_from_meta,
    with_changes,
    write_contract,
)
from .onnx_export import ExportError, build_graph
from .onnx_graph import OPSET, op_types
from .ortutil import make_session, measure_latency
from .parity import (
    MIN_PARITY_CLIPS,
    PARITY_SEED,
    LabelledClips,
    check_parity,
    data_clips,
    drive_frames,
    pattern_frames,
    synthetic_clips,
)
from .quantize import (
    DEFAULT_OP_TYPES,
    INT8_KERNELS,
    compare_int8,
    executed_ops,
    quantize_int8,
)
from .selftest import selftest_fields
from .streaming import build_split, check_split, stream_file_names
from .verify import ModelFileError, verify_model

PROG = "stlstm-export"
EXIT_BAD_INPUT = EXIT_FAILURE  # 1
EXIT_INT8_REFUSED = EXIT_CHECK_FAILED  # 3, the fp32 files written (the message says so)
EXIT_MEANINGS = {
    EXIT_FAILURE: "bad input (not a checkpoint, unknown model, other preset, "
    "unreadable data, unwritable output)",
    EXIT_CHECK_FAILED: "a check failed: parity or the split (nothing written), or "
    "the INT8 accuracy gate (the fp32 files written, the INT8 ones not)",
}
MIN_STREAM_FRAMES = 100


class ExportFailed(StlstmError):
    """A stage refused: message for the user, and the exit status (see the module doc)."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.exit_status = status


@dataclass
class ExportConfig:
    """Everything one export needs (the CLI flags, typed)."""

    checkpoint: Path
    output: Path
    data: str | None = None
    stream: bool | None = None  # None: split the ST-LSTM, nothing else
    int8: bool = False
    int8_output: Path | None = None
    int8_max_rmse_increase_deg: float = 0.25
    int8_max_rmse_increase_pct: float = 3.0
    int8_calib_clips: int = 200
    int8_val_clips: int = 200
    int8_ops: tuple[str, ...] = DEFAULT_OP_TYPES
    int8_dense_bits: int = 8  # the ST-LSTM's Dense: int8 (QGemm) or 4-bit (MatMulNBits)
    # 7: exact on every CPU; 8: only where u8 x s8 products add in int32 (VNNI, AMX, ARM dot)
    int8_weight_bits: int = DEFAULT_WEIGHT_BITS
    parity_clips: int = 64
    parity_tol_deg: float = 1e-3
    stream_frames: int = 120
    stream_tol_deg: float = 1e-4
    expect_model: str | None = None
    expect_preset: str | None = None
    threads: int = 2
    latency_runs: int = 200
    report: Path | None = None


@dataclass
class ExportReport:
    """What the export did and measured (written as JSON with ``--report``)."""

    model: str = ""
    preset: str = ""
    checkpoint: str = ""
    checkpoint_sha256: str = ""
    checkpoint_metrics: dict[str, float] = field(default_factory=dict)
    opset: int = OPSET
    files: dict[str, str] = field(default_factory=dict)
    file_bytes: dict[str, int] = field(default_factory=dict)
    parity: dict[str, object] = field(default_factory=dict)
    streaming: dict[str, object] = field(default_factory=dict)
    latency_ms: dict[str, dict[str, float]] = field(default_factory=dict)
    int8: dict[str, Any] = field(default_factory=dict)
    op_types: list[str] = field(default_factory=list)
    # the start-up self-test's contract fields (export/selftest.py): "fp32", and "int8"
    selftest: dict[str, dict[str, Any]] = field(default_factory=dict)


Log = Callable[[str], None]


# ---------------------------------------------------------------- stages


def check_output_path(path: Path) -> None:
    """Refuse early an output that could not be written (before minutes of checks)."""
    if path.suffix != ".onnx":
        raise ExportFailed(f"output {path}: expected a file name ending in .onnx", EXIT_USAGE)
    if path.is_dir():
        raise ExportFailed(f"output {path}: is a directory", EXIT_BAD_INPUT)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ExportFailed(f"output {path}: directory {parent} does not exist", EXIT_BAD_INPUT)
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise ExportFailed(f"output {path}: not writable", EXIT_BAD_INPUT)


def _files_of(path: Path) -> set[Path]:
    """A model file and the split files named after it, resolved."""
    head, tail = stream_file_names(path.name)
    return {(path.parent / n).resolve() for n in (path.name, head, tail)}


def check_no_collision(output: Path, int8_output: Path) -> None:
    """Refuse an --int8-output that is, or whose split would be, a file of the fp32 model."""
    both = sorted(_files_of(output) & _files_of(int8_output))
    if both:
        raise ExportFailed(
            f"--int8-output {int8_output}: would overwrite {both[0]}, a file of "
            f"the fp32 model {output}; choose another name",
            EXIT_USAGE,
        )


@dataclass(frozen=True)
class ExportData:
    """The real data the checks use: its spec (as given or named by the checkpoint), its drives."""

    spec: str
    drives: list[Drive]


def load_inputs(cfg: ExportConfig) -> tuple[nn.Module, CheckpointMeta, ExportData | None]:
    """(model, its checkpoint's metadata, the data): the data where ``--data`` gives it, or, for
    the INT8 checks (which need it), where the checkpoint names it."""
    try:
        net, meta, _ = load_checkpoint(cfg.checkpoint, cfg.expect_model, cfg.expect_preset)
        convention = convention_of(meta, str(cfg.checkpoint))
    except (CheckpointError, UnknownModelError) as e:
        raise ExportFailed(str(e), EXIT_BAD_INPUT) from None
    spec = cfg.data
    if cfg.int8 and spec is None:
        spec = meta.data_spec or None
        if spec is None:
            raise ExportFailed(
                "--int8 needs --data SPEC (calibration and validation clips); the "
                "checkpoint names no training data",
                EXIT_USAGE,
            )
    if spec is None:
        return net, meta, None
    try:
        data = ExportData(spec, load_drives(spec))
        labels = label_convention(data.drives)
    except DataError as e:
        raise ExportFailed(str(e), EXIT_BAD_INPUT) from None
    if labels != convention:  # the INT8 check scores the model against these labels
        raise ExportFailed(
            f"--data {spec} labels the {labels.describe()}, the checkpoint "
            f"{cfg.checkpoint} predicts the {convention.describe()}: use data "
            f"of the checkpoint's quantity",
            EXIT_BAD_INPUT,
        )
    return net, meta, data


def run_parity(
    net: nn.Module,
    session: InferenceSession,
    meta: CheckpointMeta,
    cfg: ExportConfig,
    data: ExportData | None,
    log: Log,
) -> dict[str, object]:
    n = max(cfg.parity_clips, MIN_PARITY_CLIPS)
    parts = [synthetic_clips(n, meta.clip_len, geometry_of(meta))]
    sources = [f"{n} synthetic"]
    if data is not None:
        try:
            real = data_clips(data.spec, meta, n, "val", drives=data.drives)
        except DataError as e:
            raise ExportFailed(str(e), EXIT_BAD_INPUT) from None
        parts.append(real.clips)
        sources.append(f"{len(real.clips)} of {real.source}")
    result = check_parity(net, session, np.concatenate(parts), cfg.parity_tol_deg)
    verdict = "ok" if result.ok else "FAILED"
    log(
        f"parity: {result.clips} clips ({' + '.join(sources)}), max |torch - onnxruntime| = "
        f"{result.max_abs_diff_deg:.3g} deg (tol {cfg.parity_tol_deg:g}): {verdict}"
    )
    if not result.ok:
        raise ExportFailed(
            f"parity failed: max |torch - onnxruntime| {result.max_abs_diff_deg:.3g}"
            f" deg > {cfg.parity_tol_deg:g} deg; nothing written",
            EXIT_CHECK_FAILED,
        )
    return {
        "clips": result.clips,
        "sources": sources,
        "max_abs_diff_deg": result.max_abs_diff_deg,
        "tol_deg": cfg.parity_tol_deg,
    }


def stream_sequences(
    meta: CheckpointMeta, frames: int, drives: list[Drive] | None
) -> dict[str, np.ndarray]:
    """Consecutive-frame sequences for the split check: patterns, the synthetic drive, data."""
    geo = geometry_of(meta)
    seqs = {"patterns": pattern_frames(frames, geo.height_px, geo.width_px, PARITY_SEED)}
    drive = synthetic_drives(n_frames=frames, seed=PARITY_SEED, segment_frames=frames)[0]
    seqs["synthetic drive"] = drive_frames(drive, geo, 0, frames)
    if drives:
        longest = max(drives, key=len)
        seqs[longest.name] = drive_frames(longest, geo, 0, frames)
    return seqs


def run_split(
    unrolled_session: InferenceSession,
    head: onnx.ModelProto,
    tail: onnx.ModelProto,
    meta: CheckpointMeta,
    cfg: ExportConfig,
    drives: list[Drive] | None,
    log: Log,
    label: str = "streaming split",
) -> tuple[dict[str, object], InferenceSession, InferenceSession]:
    frames = max(cfg.stream_frames, MIN_STREAM_FRAMES)
    hs, ts = make_session(head, cfg.threads), make_session(tail, cfg.threads)
    worst, total, compared = 0.0, 0, 0
    for seq in stream_sequences(meta, frames, drives).values():
        res = check_split(unrolled_session, hs, ts, seq, meta.clip_len)
        worst = max(worst, res.max_abs_diff_deg)
        total, compared = total + res.frames, compared + res.compared
    ok = worst <= cfg.stream_tol_deg
    log(
        f"{label}: {total} frames in sequence, {compared} windows, max |split - unrolled| "
        f"= {worst:.3g} deg (tol {cfg.stream_tol_deg:g}): {'ok' if ok else 'FAILED'}"
    )
    if not ok:
        raise ExportFailed(
            f"{label} disagrees with its unrolled graph by {worst:.3g} deg "
            f"> {cfg.stream_tol_deg:g} deg; nothing written",
            EXIT_CHECK_FAILED,
        )
    return (
        {
            "frames": total,
            "windows": compared,
            "max_abs_diff_deg": worst,
            "tol_deg": cfg.stream_tol_deg,
        },
        hs,
        ts,
    )


def run_latency(
    sessions: dict[str, InferenceSession], cfg: ExportConfig, log: Log
) -> dict[str, dict[str, float]]:
    out = {}
    for name, sess in sessions.items():
        lat = measure_latency(sess, zero_feeds(sess), runs=cfg.latency_runs)
        out[name] = {"median": lat.median_ms, "p99": lat.p99_ms, "min": lat.min_ms}
        log(f"latency ({name}, onnxruntime, {cfg.threads} threads): {lat}")
    return out


def run_int8(
    net: nn.Module,
    fp32: onnx.ModelProto,
    meta: CheckpointMeta,
    cfg: ExportConfig,
    data: ExportData,
    log: Log,
) -> tuple[dict[str, onnx.ModelProto] | None, dict[str, Any]]:
    """({kind: INT8 graph} or None when refused, report dict). The ST-LSTM: its integer graphs
    (unrolled + split, checked against each other); the CNNs: static QDQ."""
    try:
        calib = data_clips(data.spec, meta, cfg.int8_calib_clips, "train", drives=data.drives)
        val = data_clips(data.spec, meta, cfg.int8_val_clips, "val", drives=data.drives)
    except DataError as e:
        raise ExportFailed(str(e), EXIT_BAD_INPUT) from None
    if isinstance(net, STLSTM):
        folded = fold_stlstm(net)
        try:
            un8, head8, tail8 = build_int8(
                folded, calibrate(folded, calib.clips), cfg.int8_dense_bits, cfg.int8_weight_bits
            )
        except (ExportError, onnx.checker.ValidationError) as e:
            raise ExportFailed(
                f"cannot build the INT8 {meta.model}/{meta.preset}: {e}", EXIT_BAD_INPUT
            ) from None
        graphs = {"int8": un8, "int8_stream_head": head8, "int8_stream_tail": tail8}
    else:
        graphs = {
            "int8": quantize_int8(
                fp32, calib.clips, op_types=cfg.int8_ops, weight_bits=cfg.int8_weight_bits
            )
        }
    rep = compare_int8(
        fp32,
        graphs["int8"],
        LabelledClips(val.clips, val.targets_deg, val.source),
        len(calib.clips),
        cfg.threads,
    )
    report = {
        **asdict(rep),
        "rmse_increase_deg": rep.rmse_increase_deg,
        "rmse_increase_pct": rep.rmse_increase_pct,
        "speedup": rep.speedup,
        "tol_deg": cfg.int8_max_rmse_increase_deg,
        "tol_pct": cfg.int8_max_rmse_increase_pct,
        "dense_bits": cfg.int8_dense_bits if isinstance(net, STLSTM) else 8,
        "weight_bits": cfg.int8_weight_bits,
        "executed_ops": {"unrolled": executed_ops(graphs["int8"], cfg.threads)},
    }
    if "int8_stream_head" in graphs:
        s8 = make_session(graphs["int8"], cfg.threads)
        report["streaming"], hs8, ts8 = run_split(
            s8, head8, tail8, meta, cfg, data.drives, log, "int8 streaming split"
        )
        report["latency_ms"] = run_latency(
            {"int8_unrolled": s8, "int8_stream_head": hs8, "int8_stream_tail": ts8}, cfg, log
        )
        for part in ("stream_head", "stream_tail"):
            report["executed_ops"][part] = executed_ops(graphs[f"int8_{part}"], cfg.threads)
    ok = (
        rep.rmse_increase_deg <= cfg.int8_max_rmse_increase_deg
        and rep.rmse_increase_pct <= cfg.int8_max_rmse_increase_pct
    )
    log(
        f"int8: val RMSE fp32 {rep.fp32_rmse_deg:.3f} deg -> int8 {rep.int8_rmse_deg:.3f} deg "
        f"({rep.rmse_increase_deg:+.3f} deg, {rep.rmse_increase_pct:+.1f} %; tol "
        f"+{cfg.int8_max_rmse_increase_deg:g} deg and +{cfg.int8_max_rmse_increase_pct:g} %) on "
        f"{rep.val_clips} clips of {val.source}; max |fp32 - int8| {rep.max_abs_diff_deg:.3f} deg"
    )
    log(
        f"int8: latency median {rep.fp32_latency_ms:.2f} ms -> {rep.int8_latency_ms:.2f} ms "
        f"(x{rep.speedup:.2f} on this machine, unrolled)"
    )
    for part, ops in report["executed_ops"].items():
        log(f"int8: onnxruntime runs ({part}): {format_ops(ops)}")
    report["written"] = ok
    return (graphs if ok else None), report


def format_ops(ops: dict[str, int]) -> str:
    """The integer kernels, then what moves data (Q/DQ, Transpose), of an executed-ops count."""
    kernels = [f"{k} x{v}" for k, v in ops.items() if k in INT8_KERNELS]
    moves = [f"{k} x{ops.get(k, 0)}" for k in ("QuantizeLinear", "DequantizeLinear", "Transpose")]
    return ", ".join(kernels or ["no integer kernel"]) + "; " + ", ".join(moves)


def stage_and_verify(
    outputs: list[tuple[str, onnx.ModelProto, str]], final_dir: Path
) -> list[tuple[str, Path, str]]:
    """Write every file into a staging folder beside the outputs, verify them there (so a file
    that fails verification is never put in place); returns [(kind, staged path, name)]."""
    try:
        stage = Path(tempfile.mkdtemp(prefix=".stlstm-export-", dir=final_dir))
    except OSError as e:
        raise ExportFailed(
            f"output folder {final_dir}: not writable ({e.strerror})", EXIT_BAD_INPUT
        ) from None
    staged = []
    try:
        for kind, graph, name in outputs:
            path = stage / name
            path.write_bytes(graph.SerializeToString())
            staged.append((kind, path, name))
        for kind, path, _ in staged:
            if kind in ("unrolled", "int8"):
                verify_model(path)  # the unrolled one checks its two halves too
    except OSError as e:
        shutil.rmtree(stage, ignore_errors=True)
        raise ExportFailed(
            f"output {final_dir}: cannot write ({e.strerror})", EXIT_BAD_INPUT
        ) from None
    except (ContractError, ModelFileError) as e:
        shutil.rmtree(stage, ignore_errors=True)
        raise ExportFailed(
            f"exported model fails verification: {e}; nothing written", EXIT_CHECK_FAILED
        ) from None
    return staged


# ---------------------------------------------------------------- the pipeline


def run_export(cfg: ExportConfig, log: Log) -> ExportReport:
    """Run every stage; raises ExportFailed (with its exit status)."""
    check_output_path(cfg.output)
    if cfg.int8_output is not None:
        check_output_path(cfg.int8_output)
        check_no_collision(cfg.output, cfg.int8_output)
    net, meta, data = load_inputs(cfg)
    if cfg.stream and meta.model != "stlstm":
        raise ExportFailed(
            f"--stream: the streaming split is for the ST-LSTM, not {meta.model!r}", EXIT_USAGE
        )
    stream = meta.model == "stlstm" if cfg.stream is None else cfg.stream
    sha = file_sha256(cfg.checkpoint)
    rep = ExportReport(
        model=meta.model,
        preset=meta.preset,
        checkpoint=str(cfg.checkpoint),
        checkpoint_sha256=sha,
        checkpoint_metrics=dict(meta.metrics),
    )
    log(
        f"checkpoint {cfg.checkpoint}: {meta.model}/{meta.preset}, input {meta.height_px}x"
        f"{meta.width_px}, clip {meta.clip_len}, epoch {meta.epoch}, sha256 {sha[:12]}"
    )
    try:
        unrolled = build_graph(net)
        split = None  # (stream head, stream tail)
        if stream:
            if not isinstance(net, STLSTM):
                raise ExportError(f"no streaming split for {type(net).__name__}")
            split = build_split(fold_stlstm(net))
    except (ExportError, onnx.checker.ValidationError) as e:
        raise ExportFailed(
            f"cannot export {meta.model}/{meta.preset}: {e}", EXIT_BAD_INPUT
        ) from None
    rep.op_types = sorted(op_types(unrolled))
    session = make_session(unrolled, cfg.threads)
    rep.parity = run_parity(net, session, meta, cfg, data, log)
    sessions = {"unrolled": session}
    if split is not None:
        drives = data.drives if data is not None else None
        rep.streaming, hs, ts = run_split(session, *split, meta, cfg, drives, log)
        sessions.update({"stream_head": hs, "stream_tail": ts})
    rep.latency_ms = run_latency(sessions, cfg, log)
    int8 = None
    if cfg.int8:
        assert data is not None, "load_inputs refuses --int8 without data"
        int8, rep.int8 = run_int8(net, unrolled, meta, cfg, data, log)
    base, quant = selftest_fields(
        session,
        contract_from_meta(meta, sha, OPSET),
        make_session(int8["int8"], cfg.threads) if int8 is not None else None,
    )
    rep.selftest = {"fp32": base, **({"int8": quant} if quant is not None else {})}
    log(
        f"self-test references: {base['selftest_clips']} clips, tolerance fp32 "
        f"{base['selftest_tol_deg']:g} deg"
        + (f", int8 {quant['selftest_tol_deg']:g} deg" if quant is not None else "")
        + f" (on {read_cpu().describe()})"
    )
    write_outputs(cfg, meta, sha, rep, unrolled, split, int8, log)
    if cfg.int8 and int8 is None:
        raise ExportFailed(
            f"int8 model not written: validation RMSE +{rep.int8['rmse_increase_deg']:.3f} deg "
            f"({rep.int8['rmse_increase_pct']:+.1f} %) > --int8-max-rmse-increase-deg "
            f"{cfg.int8_max_rmse_increase_deg:g} or -pct {cfg.int8_max_rmse_increase_pct:g} "
            f"(fp32 files written)",
            EXIT_INT8_REFUSED,
        )
    return rep


def int8_outputs(
    cfg: ExportConfig,
    meta: CheckpointMeta,
    sha: str,
    rep: ExportReport,
    contract: ModelContract,
    int8: dict[str, onnx.ModelProto],
) -> list[tuple[str, onnx.ModelProto, str]]:
    """The INT8 files (kind, graph, name) with their contracts: the split first."""
    name = (cfg.int8_output or cfg.output.with_name(cfg.output.stem + ".int8.onnx")).name
    extra = {
        "int8_val_rmse_deg": f"{rep.int8['int8_rmse_deg']:.4f}",
        "fp32_val_rmse_deg": f"{rep.int8['fp32_rmse_deg']:.4f}",
    }
    out = []
    head_name = tail_name = ""
    quant = QUANT_INT8
    weight_bits = int(rep.int8.get("weight_bits", DEFAULT_WEIGHT_BITS))
    if "int8_stream_head" in int8:
        quant = QUANT_INT8_QLINEAR
        extra["int8_dense_bits"] = str(rep.int8.get("dense_bits", 8))
        extra["stream_max_abs_diff_deg"] = f"{rep.int8['streaming']['max_abs_diff_deg']:.3g}"
        head_name, tail_name = stream_file_names(name)
        for kind, graph_kind, part_name in (
            ("int8_stream_head", GRAPH_STREAM_HEAD, head_name),
            ("int8_stream_tail", GRAPH_STREAM_TAIL, tail_name),
        ):
            part = contract_from_meta(
                meta, sha, OPSET, graph_kind=graph_kind, quantization=quant, extra=extra
            )
            write_contract(int8[kind], with_changes(part, int8_weight_bits=weight_bits))
            out.append((kind, int8[kind], part_name))
    write_contract(
        int8["int8"],
        with_changes(
            contract,
            quantization=quant,
            extra=extra,
            int8_weight_bits=weight_bits,
            **rep.selftest.get("int8", {}),
            stream_head_file=head_name,
            stream_tail_file=tail_name,
        ),
    )
    out.append(("int8", int8["int8"], name))
    return out


def write_outputs(
    cfg: ExportConfig,
    meta: CheckpointMeta,
    sha: str,
    rep: ExportReport,
    unrolled: onnx.ModelProto,
    split: tuple[onnx.ModelProto, onnx.ModelProto] | None,
    int8: dict[str, onnx.ModelProto] | None,
    log: Log,
) -> None:
    extra = {"parity_max_abs_diff_deg": f"{rep.parity['max_abs_diff_deg']:.3g}"}
    if rep.streaming:
        extra["stream_max_abs_diff_deg"] = f"{rep.streaming['max_abs_diff_deg']:.3g}"
    head_name, tail_name = stream_file_names(cfg.output.name) if split is not None else ("", "")
    contract = contract_from_meta(
        meta, sha, OPSET, stream_head_file=head_name, stream_tail_file=tail_name, extra=extra
    )
    if rep.selftest:
        contract = with_changes(contract, **rep.selftest["fp32"])
    outputs: list[tuple[str, onnx.ModelProto, str]] = []
    if split is not None:
        for kind, graph, name in (
            (GRAPH_STREAM_HEAD, split[0], head_name),
            (GRAPH_STREAM_TAIL, split[1], tail_name),
        ):
            write_contract(
                graph, contract_from_meta(meta, sha, OPSET, graph_kind=kind, extra=extra)
            )
            outputs.append((kind, graph, name))
    write_contract(unrolled, contract)
    outputs.append(("unrolled", unrolled, cfg.output.name))
    if int8 is not None:
        outputs += int8_outputs(cfg, meta, sha, rep, contract, int8)
    final_dir = cfg.output.parent
    int8_dir = cfg.int8_output.parent if cfg.int8_output else final_dir
    staged = stage_and_verify(outputs, final_dir)
    for kind, tmp_path, name in staged:  # the unrolled models last: they name their split
        dest = (int8_dir if kind.startswith("int8") else final_dir) / name
        try:
            shutil.move(tmp_path, dest)  # a rename within the output folder
        except OSError as e:
            raise ExportFailed(
                f"output {dest}: cannot write ({e.strerror})", EXIT_BAD_INPUT
            ) from None
        rep.files[kind], rep.file_bytes[kind] = str(dest), dest.stat().st_size
        log(f"wrote {dest} ({rep.file_bytes[kind] / 1e6:.2f} MB, {kind})")
    shutil.rmtree(staged[0][1].parent, ignore_errors=True)
    if cfg.report is not None:
        cfg.report.write_text(json.dumps(asdict(rep), indent=2, sort_keys=True) + "\n")
        log(f"wrote {cfg.report} (export report)")


# ---------------------------------------------------------------- command line


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, found {v}")
    return v


def _op_list(text: str) -> tuple[str, ...]:
    ops = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [o for o in ops if o not in ("Conv", "Gemm", "MatMul")]
    if not ops or bad:
        raise argparse.ArgumentTypeError(f"expected a list of Conv, Gemm, MatMul, found {text!r}")
    return ops


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog=PROG,
        description=__doc__.split("\n\n")[0],
        exit_statuses=EXIT_MEANINGS,
        epilog=__doc__.split("\n\n")[1],
    )
    add_version(p)
    p.add_argument("checkpoint", type=Path, help="a stlstm checkpoint (stlstm-train's best.ckpt)")
    p.add_argument("-o", "--output", type=Path, required=True, help="MODEL.onnx to write")
    p.add_argument(
        "--data",
        help=f"data spec for real parity clips and INT8 calibration/validation ({ACCEPTED_FORMS})",
    )
    p.add_argument(
        "--stream",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="write the streaming split beside MODEL.onnx (default: ST-LSTM yes)",
    )
    p.add_argument(
        "--int8",
        action="store_true",
        help="also write MODEL.int8.onnx, statically calibrated on --data (the "
        "ST-LSTM: integer kernels, with its streaming split MODEL.int8.stream_*.onnx; "
        "the CNNs: QDQ)",
    )
    p.add_argument("--int8-output", type=Path, help="INT8 file (default MODEL.int8.onnx)")
    p.add_argument(
        "--int8-max-rmse-increase-deg",
        type=float,
        default=0.25,
        help="write the INT8 model only if its val RMSE grows by at most this (0.25)",
    )
    p.add_argument(
        "--int8-max-rmse-increase-pct",
        type=float,
        default=3.0,
        help="... and by at most this percentage of the fp32 val RMSE (3)",
    )
    p.add_argument("--int8-calib-clips", type=_positive_int, default=200)
    p.add_argument("--int8-val-clips", type=_positive_int, default=200)
    p.add_argument(
        "--int8-ops",
        type=_op_list,
        default=DEFAULT_OP_TYPES,
        help=f"QDQ (the CNNs): op types to quantize, comma-separated "
        f"({','.join(DEFAULT_OP_TYPES)})",
    )
    p.add_argument(
        "--int8-dense-bits",
        type=int,
        choices=DENSE_BITS,
        default=8,
        help="the ST-LSTM's Dense weights: 8 (QGemm) or 4 (MatMulNBits, 4-bit blocks "
        "of 32, half the bytes read per frame; the accuracy gate still applies) (8)",
    )
    p.add_argument(
        "--int8-weight-bits",
        type=int,
        choices=WEIGHT_BITS,
        default=DEFAULT_WEIGHT_BITS,
        help="INT8 weight codes: 7 (|q| <= 63: exact on every CPU, x86 AVX2 without "
        "VNNI included) or 8 (exact only with VNNI, AMX or ARM dot product; the "
        f"runtime refuses it elsewhere) ({DEFAULT_WEIGHT_BITS})",
    )
    p.add_argument(
        "--parity-clips",
        type=_positive_int,
        default=64,
        help=f"synthetic parity clips (at least {MIN_PARITY_CLIPS}; as many real ones with --data)",
    )
    p.add_argument("--parity-tol-deg", type=float, default=1e-3)
    p.add_argument(
        "--stream-frames",
        type=_positive_int,
        default=120,
        help=f"frames per split-check sequence (at least {MIN_STREAM_FRAMES})",
    )
    p.add_argument("--stream-tol-deg", type=float, default=1e-4)
    p.add_argument("--expect-model", help="refuse a checkpoint of another model")
    p.add_argument("--expect-preset", help="refuse a checkpoint of another preset")
    add_session_args(p, opt_level=False)
    p.add_argument("--latency-runs", type=_positive_int, default=200)
    p.add_argument("--report", type=Path, help="write what was measured as JSON")
    return p


def config_from_args(args: argparse.Namespace) -> ExportConfig:
    fields = {k: v for k, v in vars(args).items() if k in ExportConfig.__dataclass_fields__}
    return ExportConfig(**fields)


@entry_point(PROG)
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    run_export(config_from_args(args), log=print)  # ExportFailed & co: the wrapper's one line
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The INT8 streaming split of one git revision against the working tree's, side by side.

Builds both from the same seeded random-weights ST-LSTM (latency does not depend on the
values; the calibration is 2 random clips) with ``export/int8_split.py`` as it is at ``--rev``
and as it is now, then times each head and tail in alternation (A, B, A, B, ...) so that a
drift of the machine hits both alike: the median and the minimum over the rounds.

    .venv/bin/python tools/experiments/int8_ab.py --rev ee519d4 \
        [--preset paper] [--threads 2] [--rounds 5]
        [--runs 20] [--dense-bits 8]

Run it on a quiet machine; only the ratio within one run means anything.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import numpy as np
import onnx
import onnxruntime as ort
import torch

from stlstm.export import int8_split
from stlstm.export.folding import fold_stlstm
from stlstm.models.registry import build_model
from stlstm.models.stlstm import STLSTM

ROOT = Path(__file__).resolve().parents[2]


def module_at(rev: str, tmp: Path) -> ModuleType:
    """``export/int8_split.py`` as of ``rev``, imported under its own name."""
    src = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:export/int8_split.py"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = tmp / f"int8_split_{rev}.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(path.stem, path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def graphs(module: ModuleType, preset: str, dense_bits: int) -> tuple[onnx.ModelProto, ...]:
    torch.manual_seed(0)
    net = build_model("stlstm", preset).eval()
    if not isinstance(net, STLSTM):
        raise SystemExit(f"stlstm/{preset} is not an ST-LSTM")
    with torch.no_grad():  # peepholes away from their zero initialisation
        for p in net.parameters():
            if p.dim() == 3:
                p.normal_(0, 0.1)
    folded = fold_stlstm(net)
    c = folded.config
    rng = np.random.default_rng(0)
    clips = [
        rng.integers(0, 255, (3, c.height_px, c.width_px, 3), dtype=np.uint8) for _ in range(2)
    ]
    cal = module.calibrate(folded, clips)
    built = (
        module.build_int8(folded, cal)
        if dense_bits == 8
        else module.build_int8(folded, cal, dense_bits)
    )
    return built[1], built[2]


def session(model: onnx.ModelProto, threads: int) -> tuple[ort.InferenceSession, dict]:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    s = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(1)
    feeds = {
        i.name: rng.integers(
            0, 255, [d.dim_value for d in i.type.tensor_type.shape.dim], dtype=np.uint8
        )
        for i in model.graph.input
    }
    for _ in range(3):
        s.run(None, feeds)
    return s, feeds


def time_ms(s: ort.InferenceSession, feeds: dict, runs: int) -> list[float]:
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        s.run(None, feeds)
        out.append(1e3 * (time.perf_counter() - t0))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rev", required=True, help="the git revision to compare against")
    p.add_argument("--preset", default="paper")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--runs", type=int, default=20, help="timed runs per graph per round")
    p.add_argument(
        "--dense-bits",
        type=int,
        default=8,
        choices=(8, 4),
        help="the working tree's Dense (the revision's: 8)",
    )
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        old = module_at(a.rev, Path(tmp))
        sides = {a.rev: graphs(old, a.preset, 8), "now": graphs(int8_split, a.preset, a.dense_bits)}
    sessions = {k: [session(m, a.threads) for m in v] for k, v in sides.items()}
    times: dict[str, list[list[float]]] = {k: [[], []] for k in sessions}
    for _ in range(a.rounds):
        for k, parts in sessions.items():
            for i, (s, feeds) in enumerate(parts):
                times[k][i] += time_ms(s, feeds, a.runs)
    print(
        f"{a.preset} INT8 split, {a.threads} thread(s), {a.rounds} x {a.runs} runs each, ms "
        f"(median / min); 'now' Dense {a.dense_bits}-bit"
    )
    for i, part in enumerate(("head", "tail")):
        row = [f"{k} {np.median(v[i]):.2f} / {min(v[i]):.2f}" for k, v in times.items()]
        ratio = np.median(times[a.rev][i]) / np.median(times["now"][i])
        print(f"  {part}: " + ", ".join(row) + f"  ({a.rev} / now = {ratio:.2f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

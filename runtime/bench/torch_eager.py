"""torch eager timing for the bench: the training-side model on the same windows as onnxruntime.

The edge runtime never imports torch: every torch (and ``stlstm.models``) import here happens
inside a function, so ``import stlstm.runtime.bench.torch_eager`` works without torch installed, and
``torch_available()`` says whether the torch side of the bench can run.

Weights: the checkpoint the ONNX model was exported from (``stlstm-bench --checkpoint CKPT``).
When the model's contract names a checkpoint hash, the file must have that hash, so both sides
run the same weights; the bench also reports the largest output difference between them.
"""

from __future__ import annotations

import importlib.util
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..core.errors import StlstmError

if TYPE_CHECKING:  # torch is imported lazily, where a checkpoint is timed
    from torch import nn


class TorchBenchError(StlstmError, RuntimeError):
    """torch eager cannot be timed: torch missing, or a checkpoint that does not fit the model."""


@dataclass(frozen=True)
class TorchTiming:
    """torch eager on the bench's windows: one latency (ms) and one output (deg) per window."""

    latencies_ms: list[float]
    outputs_deg: list[float]
    threads: int
    torch_version: str
    checkpoint: str
    checkpoint_sha256: str


def torch_available() -> bool:
    """True when torch can be imported (without importing it)."""
    return importlib.util.find_spec("torch") is not None


def check_checkpoint(
    checkpoint: str | Path, model: str, preset: str, expected_sha256: str = ""
) -> str:
    """Check, before any timing, that ``checkpoint`` is the model's; returns its sha256.

    With the contract's hash the file's hash decides; without it, the checkpoint's header must
    name ``model``/``preset``. Raises TorchBenchError.
    """
    if not torch_available():
        raise TorchBenchError("torch is not installed (pip install 'stlstm[train]')")
    from ...models.checkpoint import CheckpointError, file_sha256, read_checkpoint

    path = Path(checkpoint)
    if not path.is_file():
        raise TorchBenchError(f"--checkpoint {path}: no such file")
    digest = file_sha256(path)
    if expected_sha256:
        if digest != expected_sha256:
            raise TorchBenchError(
                f"{path}: sha256 {digest[:12]}... but the ONNX model was exported from "
                f"checkpoint {expected_sha256[:12]}...: not the same weights"
            )
        return digest
    try:
        meta, _ = read_checkpoint(path)
    except CheckpointError as e:
        raise TorchBenchError(str(e)) from None
    if (meta.model, meta.preset) != (model, preset):
        raise TorchBenchError(
            f"{path}: a {meta.model}/{meta.preset} checkpoint, but the model is {model}/{preset}"
        )
    return digest


def load_eager_model(
    checkpoint: str | Path, model: str, preset: str, expected_sha256: str = ""
) -> tuple[nn.Module, str]:
    """The checkpoint's torch model in eval mode, and its sha256.

    ``model``/``preset`` are the ONNX contract's; ``expected_sha256`` (the contract's
    ``checkpoint_sha256``, may be empty) must match the file. Raises TorchBenchError.
    """
    if not torch_available():
        raise TorchBenchError("torch is not installed (pip install 'stlstm[train]')")
    from ...models.checkpoint import CheckpointError, file_sha256, load_checkpoint

    try:
        net, _meta, _payload = load_checkpoint(checkpoint, model=model, preset=preset)
    except CheckpointError as e:
        raise TorchBenchError(str(e)) from None
    digest = file_sha256(checkpoint)
    if expected_sha256 and digest != expected_sha256:
        raise TorchBenchError(
            f"{checkpoint}: sha256 {digest[:12]}... but the ONNX model was exported from "
            f"checkpoint {expected_sha256[:12]}...: not the same weights"
        )
    return net.eval(), digest


def time_eager(
    checkpoint: str | Path,
    model: str,
    preset: str,
    clips: Iterable[np.ndarray],
    threads: int,
    warmup: int = 2,
    expected_sha256: str = "",
) -> TorchTiming:
    """Time the eager model on each (1, T, H, W, 3) uint8 clip, one call per clip.

    ``threads``: torch intra-op threads (the bench passes its core count). The first ``warmup``
    clips are run untimed first. Raises TorchBenchError (see ``load_eager_model``).
    """
    import torch

    net, digest = load_eager_model(checkpoint, model, preset, expected_sha256)
    torch.set_num_threads(max(threads, 1))
    clips = [np.ascontiguousarray(c) for c in clips]
    if not clips:
        raise TorchBenchError("no clips to time torch eager on")
    latencies: list[float] = []
    outputs: list[float] = []
    with torch.inference_mode():
        for c in clips[:warmup]:
            net(torch.from_numpy(c))
        for c in clips:
            x = torch.from_numpy(c)
            t0 = time.perf_counter_ns()
            y = net(x)
            latencies.append((time.perf_counter_ns() - t0) / 1e6)
            outputs.append(float(y.reshape(-1)[0]))
    return TorchTiming(
        latencies, outputs, torch.get_num_threads(), torch.__version__, str(checkpoint), digest
    )

"""Processes, devices and precision for training: one process, or one per rank under torchrun.

``torchrun`` (``torch.distributed.run``) starts one process per rank and tells each, in its
environment, who it is: ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``LOCAL_WORLD_SIZE``, and where
the rendezvous is (``MASTER_ADDR``/``MASTER_PORT``). ``start`` reads them (a plain ``python``
process has none: one rank), resolves ``--device`` (``auto``: CUDA when torch sees a GPU),
picks the process-group backend from the device (``nccl`` on CUDA, ``gloo`` on CPU), binds each
rank to GPU ``LOCAL_RANK`` and opens the process group (``env://``). ``DistContext`` is the
result, passed explicitly to whatever needs it; the helpers below are the only collectives the
trainer uses (each a no-op with one rank).

Precision: ``fp32``; ``bf16`` (autocast: convolutions and matrix products in bfloat16, the AMX /
AVX-512-BF16 units of a recent x86 CPU or a GPU's tensor cores); ``fp16`` (CUDA only, with a
gradient scaler). Autocast changes the arithmetic, never the stored weights: parameters,
optimizer state and checkpoints stay fp32.

``sync_batchnorm``: BatchNorm statistics over the global batch, across ranks, so a run of N ranks
trains the model a 1-process run of the same global batch does. torch's ``nn.SyncBatchNorm`` on
GPUs; on CPU, where torch's refuses, ``CpuSyncBatchNorm`` sums the statistics with a
differentiable all-reduce.
"""

from __future__ import annotations

import contextlib
import os
import types
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from ..runtime.core.errors import StlstmError

DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("fp32", "bf16", "fp16")
BACKENDS = {"cpu": "gloo", "cuda": "nccl"}
PROCESS_GROUP_TIMEOUT_S = 30 * 60  # a rank that waits longer than this on the others gives up


class DistError(StlstmError, ValueError):
    """A device, precision or launch environment that cannot work (one line, for the CLI)."""


@dataclass(frozen=True)
class Ranks:
    """Who this process is among the ranks of a run (torchrun's environment variables)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1


def _env_int(env: Mapping[str, str], name: str, default: int) -> int:
    text = env.get(name)
    if text is None or text == "":
        return default
    try:
        return int(text)
    except ValueError:
        raise DistError(
            f"environment {name}={text!r}: expected an integer (set by torchrun)"
        ) from None


def ranks_from_env(env: Mapping[str, str]) -> Ranks:
    """Ranks from torchrun's variables (absent: a single process). Raises DistError."""
    world = _env_int(env, "WORLD_SIZE", 1)
    rank = _env_int(env, "RANK", 0)
    local_rank = _env_int(env, "LOCAL_RANK", rank if world > 1 else 0)
    local_world = _env_int(env, "LOCAL_WORLD_SIZE", world)
    if world < 1 or not 0 <= rank < world:
        raise DistError(
            f"environment RANK={rank}, WORLD_SIZE={world}: expected 0 <= RANK < WORLD_SIZE"
        )
    if local_world < 1 or not 0 <= local_rank < local_world:
        raise DistError(
            f"environment LOCAL_RANK={local_rank}, LOCAL_WORLD_SIZE={local_world}: "
            "expected 0 <= LOCAL_RANK < LOCAL_WORLD_SIZE"
        )
    return Ranks(rank, world, local_rank, local_world)


def resolve_device(request: str, cuda_devices: int) -> str:
    """``cpu`` or ``cuda`` for ``--device`` (``auto``: CUDA when torch sees a GPU). Raises
    DistError for an unknown name or ``cuda`` without a GPU."""
    if request not in DEVICES:
        raise DistError(f"--device: expected one of {', '.join(DEVICES)}, found {request!r}")
    if request == "auto":
        return "cuda" if cuda_devices > 0 else "cpu"
    if request == "cuda" and cuda_devices == 0:
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise DistError(
            f"--device cuda: torch sees no CUDA device (torch {torch.__version__}, "
            f"{build}); use --device cpu or auto"
        )
    return request


def device_for(kind: str, ranks: Ranks, cuda_devices: int) -> torch.device:
    """The device of this rank: the CPU, or GPU ``LOCAL_RANK`` (one GPU per rank)."""
    if kind == "cpu":
        return torch.device("cpu")
    if ranks.local_rank >= cuda_devices:
        raise DistError(
            f"local rank {ranks.local_rank} needs CUDA device {ranks.local_rank}, but "
            f"only {cuda_devices} are visible: start at most {cuda_devices} processes "
            "per node (torchrun --nproc_per_node)"
        )
    return torch.device("cuda", ranks.local_rank)


def backend_for(kind: str) -> str:
    """The process-group backend of a device kind: nccl for CUDA, gloo for CPU."""
    return BACKENDS[kind]


def autocast_dtype(kind: str, precision: str) -> torch.dtype | None:
    """The autocast dtype of ``--precision`` on a device kind (None: fp32, no autocast).
    Raises DistError for an unknown precision or fp16 on CPU."""
    if precision not in PRECISIONS:
        raise DistError(
            f"--precision: expected one of {', '.join(PRECISIONS)}, found {precision!r}"
        )
    if precision == "fp32":
        return None
    if precision == "fp16":
        if kind != "cuda":
            raise DistError(
                "--precision fp16 needs a CUDA device (its gradient scaler is for "
                "GPUs); on CPU use bf16"
            )
        return torch.float16
    return torch.bfloat16


def cpu_has_fast_bf16() -> bool:
    """Whether oneDNN reports native bf16 on this CPU (AVX-512-BF16 or AMX); else emulated."""
    return bool(
        torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()
    )


def _conv3d_in_fp32(self: nn.Conv3d, x: torch.Tensor) -> torch.Tensor:
    with torch.autocast("cpu", enabled=False):
        return nn.Conv3d.forward(self, x.float())


def prepare_for_precision(net: nn.Module, device: torch.device, precision: str) -> nn.Module:
    """``net`` adjusted for autocast where a backend needs it (in place; weights unchanged).

    CPU bf16: every Conv3d runs in fp32. oneDNN's bf16 Conv3d backward (torch 2.13, CPU)
    corrupts the heap for large inputs (the paper preset's (N, 8, 3, 160, 320) aborts the
    process with "double free or corruption"; 128x256 and up fail, 100x200 works); the ST-LSTM's
    Conv3D is about 1.5 % of its multiply-accumulates, so fp32 there costs little.
    """
    if device.type == "cpu" and precision == "bf16":
        for m in net.modules():
            if isinstance(m, nn.Conv3d):
                m.forward = types.MethodType(_conv3d_in_fp32, m)  # type: ignore[method-assign]
    return net


@dataclass(frozen=True)
class DistContext:
    """This process's place in a run: ranks, device, precision, and the backend (None: one
    process, no process group)."""

    ranks: Ranks = field(default_factory=Ranks)
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    precision: str = "fp32"
    backend: str | None = None

    @property
    def rank(self) -> int:
        return self.ranks.rank

    @property
    def world_size(self) -> int:
        return self.ranks.world_size

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that logs and writes."""
        return self.ranks.rank == 0

    @property
    def distributed(self) -> bool:
        return self.backend is not None

    def autocast(self) -> contextlib.AbstractContextManager:
        """The forward pass's precision context (nothing for fp32)."""
        dtype = autocast_dtype(self.device.type, self.precision)
        if dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=dtype)

    def grad_scaler(self) -> torch.amp.GradScaler | None:
        """A gradient scaler for fp16 (small gradients would underflow), else None."""
        if self.precision != "fp16":
            return None
        return torch.amp.GradScaler(self.device.type)


def start(
    device: str = "auto", precision: str = "fp32", env: Mapping[str, str] | None = None
) -> DistContext:
    """Resolve the device and precision, join the process group when there are several ranks.
    Raises DistError. Pair with ``stop``."""
    ranks = ranks_from_env(os.environ if env is None else env)
    cuda_devices = torch.cuda.device_count() if torch.cuda.is_available() else 0
    kind = resolve_device(device, cuda_devices)
    dev = device_for(kind, ranks, cuda_devices)
    autocast_dtype(kind, precision)  # refuse fp16 on CPU before anything starts
    if kind == "cuda" and precision == "bf16" and not torch.cuda.is_bf16_supported():
        raise DistError(
            f"--precision bf16: {torch.cuda.get_device_name(dev)} has no bf16 "
            "(compute capability below 8.0); use --precision fp16"
        )
    if ranks.world_size == 1:
        return DistContext(ranks, dev, precision, None)
    backend = backend_for(kind)
    if kind == "cuda":
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group(
            backend,
            timeout=timedelta(seconds=PROCESS_GROUP_TIMEOUT_S),
            device_id=dev if kind == "cuda" else None,
        )
    return DistContext(ranks, dev, precision, backend)


def stop(ctx: DistContext) -> None:
    """Leave the process group (if this context joined one)."""
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


# --- collectives (each a no-op with one rank) --------------------------------------------------
def _comm(ctx: DistContext, values: torch.Tensor) -> torch.Tensor:
    """A tensor on the device the backend communicates from (nccl: the GPU; gloo: the CPU)."""
    return values.to(ctx.device if ctx.backend == "nccl" else torch.device("cpu"))


def all_sum(ctx: DistContext, values: list[float]) -> list[float]:
    """Element-wise sums of ``values`` over the ranks (float64)."""
    if not ctx.distributed:
        return [float(v) for v in values]
    t = _comm(ctx, torch.tensor(values, dtype=torch.float64))
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return [float(v) for v in t.cpu()]


def any_rank(ctx: DistContext, flag: bool) -> bool:
    """True on every rank when ``flag`` is True on any."""
    return all_sum(ctx, [1.0 if flag else 0.0])[0] > 0


def gather_rows(ctx: DistContext, rows: np.ndarray) -> np.ndarray:
    """Every rank's ``(k, m)`` float64 rows, concatenated in rank order (k may differ)."""
    rows = np.asarray(rows, np.float64)
    if not ctx.distributed:
        return rows
    counts = [
        int(c)
        for c in all_sum(
            ctx, [float(rows.shape[0]) if r == ctx.rank else 0.0 for r in range(ctx.world_size)]
        )
    ]
    padded = np.zeros((max(counts), rows.shape[1]), np.float64)
    padded[: rows.shape[0]] = rows
    local = _comm(ctx, torch.from_numpy(padded))
    parts = [torch.empty_like(local) for _ in range(ctx.world_size)]
    dist.all_gather(parts, local)
    return np.concatenate([p.cpu().numpy()[:c] for p, c in zip(parts, counts, strict=False)])


def broadcast_object(ctx: DistContext, obj: Any, src: int = 0) -> Any:
    """Rank ``src``'s ``obj`` (any picklable value) on every rank."""
    if not ctx.distributed:
        return obj
    box = [obj if ctx.rank == src else None]
    dist.broadcast_object_list(box, src=src, device=ctx.device if ctx.backend == "nccl" else None)
    return box[0]


def settle(ctx: DistContext, error: BaseException | None) -> None:
    """Agree, after a step that may fail on some ranks, on whether it failed anywhere.

    Every rank calls this with its own error (or None). If any failed, every rank raises the
    error of the lowest failing rank; on the other ranks it carries ``reported_elsewhere =
    True``, so that only one rank prints it. Without a failure, returns on every rank.
    """
    if not ctx.distributed:
        if error is not None:
            raise error
        return
    codes = all_sum(
        ctx, [1.0 if (error is not None and r == ctx.rank) else 0.0 for r in range(ctx.world_size)]
    )
    failed = [r for r, c in enumerate(codes) if c > 0]
    if not failed:
        return
    first = failed[0]
    shared = broadcast_object(ctx, error if ctx.rank == first else None, src=first)
    if ctx.rank == first:
        assert error is not None
        raise error
    shared.reported_elsewhere = True
    raise shared


@contextlib.contextmanager
def settled(ctx: DistContext) -> Iterator[None]:
    """``settle`` around a block: a StlstmError inside it stops every rank, printed once."""
    error: StlstmError | None = None
    try:
        yield
    except StlstmError as e:
        error = e
    settle(ctx, error)


# --- BatchNorm over the global batch --------------------------------------------------------------
class _AllReduceSum(torch.autograd.Function):
    """Sum over the ranks, differentiable: the backward sums the gradients over the ranks."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        y = x.clone()
        dist.all_reduce(y, op=dist.ReduceOp.SUM)
        return y

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        g = grad.clone()
        dist.all_reduce(g, op=dist.ReduceOp.SUM)
        return g


class CpuSyncBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm whose training statistics are those of the global batch, on CPU (gloo), where
    torch's ``nn.SyncBatchNorm`` refuses (and DDP refuses it on CPU modules).

    With several ranks, in training: the per-channel sum, sum of squares and count are summed
    over the ranks with a differentiable all-reduce (its backward sums the gradients over
    the ranks, as torch's CUDA kernel does), the batch is
    normalised with the global mean and biased variance, and the running statistics take the
    unbiased one, exactly as ``BatchNorm`` does in one process. Otherwise: plain BatchNorm.
    Parameters, buffers and state-dict keys are BatchNorm's.
    """

    def _check_input_dim(self, input: torch.Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        if not (
            self.training
            and dist.is_available()
            and dist.is_initialized()
            and dist.get_world_size() > 1
        ):
            return super().forward(input)
        self._check_input_dim(input)
        dims = [0, *range(2, input.dim())]
        x = input.float()
        c = x.shape[1]
        local = torch.cat(
            [
                x.sum(dims, dtype=torch.float64),
                (x * x).sum(dims, dtype=torch.float64),
                torch.tensor([float(x.numel() // c)], dtype=torch.float64),
            ]
        )
        total = _AllReduceSum.apply(local)
        s, ss, n = total[:c], total[c : 2 * c], total[2 * c]
        mean = s / n
        var = (ss / n - mean * mean).clamp_min(0.0)  # biased: what BatchNorm normalises with
        shape = [1, c] + [1] * (x.dim() - 2)
        y = (x - mean.float().view(shape)) * torch.rsqrt(var.float().view(shape) + self.eps)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        if self.track_running_stats:
            self._update_running(mean.detach(), var.detach(), float(n.detach()))
        return y

    def _update_running(self, mean: torch.Tensor, var: torch.Tensor, n: float) -> None:
        assert self.running_mean is not None and self.running_var is not None
        assert self.num_batches_tracked is not None
        with torch.no_grad():
            self.num_batches_tracked.add_(1)
            m = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
            unbiased = var * (n / max(n - 1.0, 1.0))
            self.running_mean.mul_(1 - m).add_(mean.to(self.running_mean.dtype), alpha=m)
            self.running_var.mul_(1 - m).add_(unbiased.to(self.running_var.dtype), alpha=m)


def _to_cpu_sync(module: nn.Module) -> nn.Module:
    out = module
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(
        module, (CpuSyncBatchNorm, nn.SyncBatchNorm)
    ):
        out = CpuSyncBatchNorm(
            module.num_features,
            module.eps,
            module.momentum,
            module.affine,
            module.track_running_stats,
        )
        if module.affine:
            out.weight = module.weight
            out.bias = module.bias
        out.running_mean = module.running_mean
        out.running_var = module.running_var
        out.num_batches_tracked = module.num_batches_tracked
        out.train(module.training)
    for name, child in module.named_children():
        out.add_module(name, _to_cpu_sync(child))
    return out


def sync_batchnorm(module: nn.Module, device: torch.device) -> nn.Module:
    """``module`` with every BatchNorm computing global-batch statistics: torch's
    ``nn.SyncBatchNorm`` on CUDA, ``CpuSyncBatchNorm`` on CPU. Same parameters, buffers and
    state-dict keys, so a checkpoint loads into the plain model."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    return _to_cpu_sync(module)


def epoch_seed(seed: int, epoch: int, rank: int) -> int:
    """The torch RNG seed of one rank in one epoch (dropout): a function of where the run is, so
    a resumed run draws what an uninterrupted one would, and ranks draw differently."""
    return int(np.random.SeedSequence([seed, epoch, rank]).generate_state(1, np.uint64)[0] >> 1)

"""models/distributed.py: launch environment, device and backend choice, autocast dtype, the
collectives with one rank, and BatchNorm over the global batch across 2 real (gloo) ranks."""

from __future__ import annotations

import multiprocessing
import os
import warnings

import numpy as np
import pytest
import torch
import torch.distributed as dist
from torch import nn

from stlstm.models.distributed import (
    CpuSyncBatchNorm,
    DistContext,
    DistError,
    Ranks,
    all_sum,
    any_rank,
    autocast_dtype,
    backend_for,
    broadcast_object,
    device_for,
    epoch_seed,
    gather_rows,
    ranks_from_env,
    resolve_device,
    settle,
    start,
    sync_batchnorm,
)
from stlstm.models.train import TrainError
from tests.models.dist_worker import free_port

TORCHRUN_ENV = {
    "RANK": "3",
    "WORLD_SIZE": "4",
    "LOCAL_RANK": "1",
    "LOCAL_WORLD_SIZE": "2",
    "MASTER_ADDR": "10.0.0.1",
    "MASTER_PORT": "29500",
}


def test_ranks_from_the_environment():
    assert ranks_from_env({}) == Ranks(0, 1, 0, 1)  # a plain process
    assert ranks_from_env(TORCHRUN_ENV) == Ranks(3, 4, 1, 2)
    with pytest.raises(DistError, match="WORLD_SIZE='two': expected an integer"):
        ranks_from_env({"WORLD_SIZE": "two"})
    with pytest.raises(DistError, match="RANK=4, WORLD_SIZE=4"):
        ranks_from_env({**TORCHRUN_ENV, "RANK": "4"})
    with pytest.raises(DistError, match="LOCAL_RANK=2, LOCAL_WORLD_SIZE=2"):
        ranks_from_env({**TORCHRUN_ENV, "LOCAL_RANK": "2"})


def test_device_choice():
    assert resolve_device("auto", cuda_devices=0) == "cpu"
    assert resolve_device("auto", cuda_devices=8) == "cuda"
    assert resolve_device("cpu", cuda_devices=8) == "cpu"
    assert resolve_device("cuda", cuda_devices=1) == "cuda"
    with pytest.raises(DistError, match="--device cuda: torch sees no CUDA device"):
        resolve_device("cuda", cuda_devices=0)
    with pytest.raises(DistError, match="--device: expected one of auto, cpu, cuda, found 'tpu'"):
        resolve_device("tpu", cuda_devices=0)
    # One GPU per rank: the rank's local index.
    assert device_for("cuda", Ranks(3, 4, 1, 2), cuda_devices=2) == torch.device("cuda", 1)
    assert device_for("cpu", Ranks(3, 4, 1, 2), cuda_devices=2) == torch.device("cpu")
    with pytest.raises(DistError, match="local rank 1 needs CUDA device 1, but only 1 are visible"):
        device_for("cuda", Ranks(1, 2, 1, 2), cuda_devices=1)


def test_backend_follows_the_device():
    assert backend_for("cpu") == "gloo"
    assert backend_for("cuda") == "nccl"


def test_autocast_dtype_per_device_and_precision():
    for kind in ("cpu", "cuda"):
        assert autocast_dtype(kind, "fp32") is None
        assert autocast_dtype(kind, "bf16") == torch.bfloat16
    assert autocast_dtype("cuda", "fp16") == torch.float16
    with pytest.raises(DistError, match="--precision fp16 needs a CUDA device"):
        autocast_dtype("cpu", "fp16")
    with pytest.raises(DistError, match="--precision: expected one of fp32, bf16, fp16"):
        autocast_dtype("cpu", "int8")


def test_context_autocast_and_grad_scaler():
    cpu_bf16 = DistContext(precision="bf16")
    with cpu_bf16.autocast():
        y = nn.Linear(4, 2)(torch.ones(1, 4))
    assert y.dtype == torch.bfloat16
    with DistContext().autocast():
        assert nn.Linear(4, 2)(torch.ones(1, 4)).dtype == torch.float32
    assert DistContext().grad_scaler() is None and cpu_bf16.grad_scaler() is None
    with warnings.catch_warnings():  # no GPU here: the scaler is built, and disables itself
        warnings.simplefilter("ignore")
        scaler = DistContext(device=torch.device("cuda", 0), precision="fp16").grad_scaler()
    assert isinstance(scaler, torch.amp.GradScaler)


def test_start_without_torchrun_is_one_process():
    ctx = start("auto", "bf16", env={})
    assert (ctx.world_size, ctx.rank, ctx.is_main, ctx.distributed) == (1, 0, True, False)
    assert ctx.device.type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert not dist.is_initialized()
    if not torch.cuda.is_available():
        with pytest.raises(DistError, match="no CUDA device"):
            start("cuda", "fp32", env={})
        with pytest.raises(DistError, match="fp16 needs a CUDA device"):
            start("cpu", "fp16", env={})


def test_collectives_with_one_rank():
    ctx = DistContext()
    assert all_sum(ctx, [1.5, 2.0]) == [1.5, 2.0]
    assert any_rank(ctx, True) and not any_rank(ctx, False)
    rows = np.arange(6.0).reshape(3, 2)
    assert np.array_equal(gather_rows(ctx, rows), rows)
    assert broadcast_object(ctx, {"a": 1}) == {"a": 1}
    settle(ctx, None)
    with pytest.raises(TrainError, match="boom"):
        settle(ctx, TrainError("boom"))


def test_epoch_seed_is_a_function_of_seed_epoch_and_rank():
    seeds = {epoch_seed(s, e, r) for s in (0, 1) for e in (0, 1, 2) for r in (0, 1)}
    assert len(seeds) == 12
    assert epoch_seed(3, 4, 1) == epoch_seed(3, 4, 1)
    assert 0 <= epoch_seed(3, 4, 1) < 2**63


def _bn() -> nn.BatchNorm2d:
    torch.manual_seed(1)
    bn = nn.BatchNorm2d(3, momentum=0.3)
    with torch.no_grad():
        bn.weight.uniform_(0.5, 1.5)
        bn.bias.uniform_(-0.5, 0.5)
    return bn


def test_sync_batchnorm_keeps_keys_and_is_plain_batchnorm_on_one_process():
    plain, synced = _bn(), sync_batchnorm(nn.Sequential(_bn()), torch.device("cpu"))
    bn = synced.get_submodule("0")
    assert isinstance(bn, CpuSyncBatchNorm)
    assert list(synced.state_dict()) == [f"0.{k}" for k in plain.state_dict()]
    x = torch.randn(6, 3, 4, 5) * 3 + 1
    assert torch.allclose(synced(x), plain(x), atol=1e-6)
    np.testing.assert_allclose(_np_of(bn.running_var), _np_of(plain.running_var), rtol=1e-6)


def _np_of(t: torch.Tensor | None) -> np.ndarray:
    assert t is not None
    return t.detach().numpy()


def _bn_rank(rank: int, port: int, x: np.ndarray, gy: np.ndarray, results) -> None:
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    bn = sync_batchnorm(_bn(), torch.device("cpu"))
    assert isinstance(bn, CpuSyncBatchNorm)
    xt = torch.from_numpy(x).requires_grad_()
    y = bn(xt)
    (y * torch.from_numpy(gy)).sum().backward()
    results.put(
        (
            rank,
            y.detach().numpy(),
            _np_of(xt.grad),
            _np_of(bn.weight.grad),
            _np_of(bn.bias.grad),
            _np_of(bn.running_mean),
            _np_of(bn.running_var),
        )
    )
    dist.destroy_process_group()
    os._exit(0)


def test_cpu_sync_batchnorm_over_two_ranks_equals_batchnorm_over_the_whole_batch():
    """Forward, running statistics and every gradient of 2 ranks x 4 samples (gloo) equal
    BatchNorm's over the 8 samples in one process (the ranks' parameter gradients summed, as
    DDP then averages them)."""
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(8, 3, 4, 5)) * [[[[2.0]], [[0.5]], [[1.0]]]] + 1.0).astype(np.float32)
    gy = rng.normal(size=x.shape).astype(np.float32)
    ref = _bn()
    xt = torch.from_numpy(x).requires_grad_()
    y = ref(xt)
    (y * torch.from_numpy(gy)).sum().backward()

    fork = multiprocessing.get_context("fork")
    results = fork.Queue()
    port = free_port()
    procs = [
        fork.Process(
            target=_bn_rank, args=(r, port, x[4 * r : 4 * r + 4], gy[4 * r : 4 * r + 4], results)
        )
        for r in (0, 1)
    ]
    for p in procs:
        p.start()
    got = sorted(results.get(timeout=300) for _ in procs)
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0, 0]
    (_, y0, gx0, gw0, gb0, rm0, rv0), (_, y1, gx1, gw1, gb1, rm1, rv1) = got
    np.testing.assert_allclose(np.concatenate([y0, y1]), y.detach().numpy(), atol=1e-5)
    np.testing.assert_allclose(np.concatenate([gx0, gx1]), _np_of(xt.grad), atol=1e-5)
    np.testing.assert_allclose(gw0 + gw1, _np_of(ref.weight.grad), atol=1e-4)
    np.testing.assert_allclose(gb0 + gb1, _np_of(ref.bias.grad), atol=1e-4)
    for rm, rv in ((rm0, rv0), (rm1, rv1)):
        np.testing.assert_allclose(rm, _np_of(ref.running_mean), atol=1e-6)
        np.testing.assert_allclose(rv, _np_of(ref.running_var), atol=1e-5)

"""models/step.py: the training step in fp32 and bf16 autocast (its loss close to fp32's, the
weights fp32 throughout), and its timing."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from stlstm.models.checkpoint import read_checkpoint
from stlstm.models.distributed import DistContext, prepare_for_precision
from stlstm.models.registry import build_model
from stlstm.models.step import step_timing, train_step
from stlstm.models.train import TrainConfig, train

# bf16 keeps 8 bits of mantissa; the tiny ST-LSTM's loss on one batch moved by 1e-4 (relative).
BF16_LOSS_RTOL = 0.01


def _batch(n: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    clips = torch.randint(0, 256, (n, 3, 16, 32, 3), dtype=torch.uint8, generator=g)
    return clips, torch.randn(n, 1, generator=g) * 5.0


def _step(precision: str) -> tuple[float, list[torch.dtype], nn.Module]:
    torch.manual_seed(0)
    net = build_model("stlstm", "tiny").train()
    dtypes: list[torch.dtype] = []
    net.get_submodule("dense").register_forward_hook(lambda _m, _i, out: dtypes.append(out.dtype))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    clips, target = _batch()
    torch.manual_seed(1)  # the same dropout mask in both precisions
    loss = train_step(net, opt, clips, target, DistContext(precision=precision))
    return float(loss), dtypes, net


def test_bf16_step_runs_in_bf16_and_its_loss_is_close_to_fp32():
    loss32, dtypes32, net32 = _step("fp32")
    loss16, dtypes16, net16 = _step("bf16")
    assert dtypes32 == [torch.float32] and dtypes16 == [torch.bfloat16]  # autocast did run
    assert loss16 == pytest.approx(loss32, rel=BF16_LOSS_RTOL)
    assert loss16 != loss32  # ...in another arithmetic
    for (name, _p32), (_, p16) in zip(
        net32.named_parameters(), net16.named_parameters(), strict=False
    ):
        assert p16.dtype == torch.float32 and torch.isfinite(p16).all(), name  # weights stay fp32
    torch.manual_seed(0)
    before = build_model("stlstm", "tiny")
    with torch.no_grad():
        moved = max(
            float((a - b).abs().max())
            for a, b in zip(net16.parameters(), before.parameters(), strict=False)
        )
    assert moved > 1e-4  # the bf16 step trained


def test_bf16_training_writes_fp32_checkpoints(tmp_path):
    s = train(
        TrainConfig(
            model="stlstm",
            preset="tiny",
            data_spec="synthetic:200:5",
            epochs=1,
            out_dir=tmp_path,
            max_train_clips=40,
            threads=1,
            progress=False,
            precision="bf16",
            device="cpu",
        )
    )
    assert s["precision"] == "bf16" and s["device"] == "cpu" and s["world_size"] == 1
    assert json.loads((tmp_path / "metrics.json").read_text())["precision"] == "bf16"
    for name in ("best.ckpt", "last.ckpt"):
        _, payload = read_checkpoint(tmp_path / name)
        floats = [t for t in payload["model"].values() if t.is_floating_point()]
        assert floats and all(t.dtype == torch.float32 for t in floats), name


def test_step_timing():
    t = step_timing(
        "stlstm", "tiny", batch_size=2, device="cpu", precision="bf16", steps=3, threads=1
    )
    assert (t.model, t.preset, t.device, t.precision, t.threads) == (
        "stlstm",
        "tiny",
        "cpu",
        "bf16",
        1,
    )
    assert len(t.step_seconds) == 3 and t.seconds_per_clip > 0
    assert t.peak_memory_bytes > 10**7 and t.peak_memory_kind == "process peak RSS"


def test_cpu_bf16_runs_the_conv3d_in_fp32_at_the_paper_size():
    """oneDNN's bf16 Conv3d backward aborts the process at (1, 8, 3, 160, 320) (torch 2.13):
    under CPU bf16 the Conv3d runs in fp32, the rest of the model in bf16."""
    conv = prepare_for_precision(nn.Sequential(nn.Conv3d(8, 3, 3)), torch.device("cpu"), "bf16")
    x = torch.randn(1, 8, 3, 160, 320, requires_grad=True)
    with DistContext(precision="bf16").autocast():
        y = conv(x)
    assert y.dtype == torch.float32
    y.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    torch.manual_seed(0)
    net = prepare_for_precision(build_model("stlstm", "tiny"), torch.device("cpu"), "bf16")
    seen: dict[str, torch.dtype] = {}
    for name in ("conv3d", "dense"):
        net.get_submodule(name).register_forward_hook(
            lambda _m, _i, out, name=name: seen.__setitem__(name, out.dtype)
        )
    with DistContext(precision="bf16").autocast():
        net(_batch()[0])
    assert seen == {"conv3d": torch.float32, "dense": torch.bfloat16}
    assert list(net.state_dict()) == list(build_model("stlstm", "tiny").state_dict())

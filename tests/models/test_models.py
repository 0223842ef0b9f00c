"""Every model preset builds, takes its uint8 NTHWC clip and returns (N, 1) degrees."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from stlstm.models.hotz import HotzCNN, same_pad
from stlstm.models.pilotnet import PilotNet
from stlstm.models.registry import (
    PRESETS,
    STLSTM_PRESETS,
    UnknownModelError,
    build_model,
    model_spec,
)
from stlstm.models.stlstm import STLSTM
from stlstm.runtime.model_file import read_graph_file

ALL = [(m, p) for m in PRESETS for p in PRESETS[m]]


def _clip(spec, n: int = 1, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    shape = (n, spec.clip_len, spec.height_px, spec.width_px, 3)
    return torch.randint(0, 256, shape, dtype=torch.uint8, generator=g)


@pytest.mark.parametrize("model,preset", ALL)
def test_output_shape_batch_1(model, preset):
    torch.manual_seed(0)
    net = build_model(model, preset).eval()
    spec = model_spec(model, preset)
    with torch.no_grad():
        out = net(_clip(spec))
    assert out.shape == (1, 1) and out.dtype == torch.float32
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("model", ["stlstm", "hotz"])
def test_tiny_presets_batch_and_grad(model):
    net = build_model(model, "tiny").train()
    out = net(_clip(model_spec(model, "tiny"), n=4))
    assert out.shape == (4, 1)
    out.sum().backward()
    grads = [p.grad for p in net.parameters() if p.requires_grad]
    assert all(g is not None for g in grads)


def test_clip_lengths():
    assert model_spec("stlstm", "paper").clip_len == 3
    assert model_spec("hotz", "paper").clip_len == 1
    assert model_spec("pilotnet", "paper").clip_len == 1


def test_hotz_layer_sizes_are_the_originals():
    net = build_model("hotz", "paper")
    assert isinstance(net, HotzCNN)
    assert net.conv1.out_hw == (40, 80)
    assert net.conv2.out_hw == (20, 40)
    assert net.conv3.out_hw == (10, 20)
    assert net.dense.in_features == 12_800
    assert same_pad(160, 8, 4) == (2, 2, 40)  # Keras 'same' with stride
    assert same_pad(40, 5, 2) == (1, 2, 20)  # asymmetric: the extra row goes after


def test_hotz_uses_the_last_frame_only():
    net = build_model("hotz", "tiny").eval()
    spec = model_spec("hotz", "tiny")
    three = torch.randint(0, 256, (2, 3, spec.height_px, spec.width_px, 3), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(net(three), net(three[:, -1:]))


def test_pilotnet_layers():
    net = build_model("pilotnet", "paper")
    assert isinstance(net, PilotNet)
    assert net.fcs[0].in_features == 1152  # 64 x 1 x 18, as in the DAVE-2 paper
    assert [fc.out_features for fc in net.fcs] == [100, 50, 10, 1]


def test_stlstm_structure_and_temporal_dependence():
    torch.manual_seed(0)
    net = build_model("stlstm", "tiny").eval()
    assert isinstance(net, STLSTM)
    assert len(net.convlstm) == 4 and len(net.bn) == 4
    assert net.conv3d.kernel_size == (3, 3, 3) and net.conv3d.out_channels == 3
    spec = model_spec("stlstm", "tiny")
    clip = _clip(spec, n=1)
    other = clip.clone()
    other[:, 0] = 255 - other[:, 0]  # change only the oldest frame
    with torch.no_grad():
        assert (net(clip) - net(other)).abs().item() > 1e-6


def test_stlstm_paper_preset_sizes():
    cfg = STLSTM_PRESETS["paper"]
    assert cfg.flat_features == 3 * 1 * 158 * 318  # Conv3D 'valid' on 3 x 160 x 320
    assert (cfg.layers, cfg.filters, cfg.kernel, cfg.dense_units) == (4, 8, 3, 512)


def test_unknown_model_and_preset():
    with pytest.raises(UnknownModelError, match="unknown model 'resnet'"):
        build_model("resnet")
    with pytest.raises(UnknownModelError, match="unknown preset 'huge'"):
        model_spec("stlstm", "huge")


def test_shipped_model_is_the_code_edge_preset():
    """The shipped model's contract (read the runtime's way) has the edge preset's geometry."""
    path = Path(__file__).resolve().parents[2] / "runtime" / "assets" / "stlstm-edge.onnx"
    if not path.exists():
        pytest.skip("runtime/assets/stlstm-edge.onnx not built yet: tools/train_shipped_model.sh")
    contract = read_graph_file(path, "unrolled").contract
    cfg = STLSTM_PRESETS["edge"]
    assert (contract.model, contract.preset) == ("stlstm", "edge")
    assert (contract.input_height_px, contract.input_width_px) == (cfg.height_px, cfg.width_px)
    assert contract.clip_len == cfg.clip_len

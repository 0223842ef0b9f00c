"""Checkpoints: a round trip keeps weights and header; wrong or broken files are clear errors."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from stlstm.models.checkpoint import (
    CheckpointError,
    CheckpointMeta,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from stlstm.models.registry import build_model, model_spec


def _meta(model: str = "stlstm", preset: str = "tiny", **kw) -> CheckpointMeta:
    s = model_spec(model, preset)
    return CheckpointMeta(model, s.preset, s.height_px, s.width_px, s.clip_len, **kw)


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(0)
    net = build_model("stlstm", "tiny")
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.randint(0, 256, (2, 3, 16, 32, 3), dtype=torch.uint8)).sum().backward()
    opt.step()
    meta = _meta(data_spec="synthetic:100", epoch=2, metrics={"val_rmse_deg": 1.5})
    path = tmp_path / "a.ckpt"
    save_checkpoint(
        path,
        net,
        meta,
        optimizer_state=opt.state_dict(),
        train_state={"best_epoch": 2, "torch_rng": torch.arange(4, dtype=torch.uint8)},
    )
    return path, net, meta


def test_round_trip(saved):
    path, net, meta = saved
    loaded, meta2, payload = load_checkpoint(path, model="stlstm", preset="tiny")
    assert meta2 == meta
    for (k, a), (_, b) in zip(net.state_dict().items(), loaded.state_dict().items(), strict=False):
        assert torch.equal(a, b), k
    assert "optimizer" in payload and payload["optimizer"]["state"]
    assert payload["train_state"]["best_epoch"] == 2
    assert torch.equal(payload["train_state"]["torch_rng"], torch.arange(4, dtype=torch.uint8))
    assert not path.with_name(path.name + ".tmp").exists()  # atomic write leaves no temp file


def test_wrong_model_or_preset(saved):
    path, _, _ = saved
    with pytest.raises(CheckpointError, match="checkpoint of model 'stlstm', expected 'hotz'"):
        load_checkpoint(path, model="hotz")
    with pytest.raises(CheckpointError, match="checkpoint of preset 'tiny', expected 'edge'"):
        load_checkpoint(path, model="stlstm", preset="edge")


def test_missing_and_corrupt_files(tmp_path, saved):
    with pytest.raises(CheckpointError, match="no such checkpoint file"):
        read_checkpoint(tmp_path / "none.ckpt")
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match=r"junk.ckpt: not a stlstm checkpoint"):
        read_checkpoint(junk)
    path, _, _ = saved
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CheckpointError, match=r"truncated.ckpt"):
        read_checkpoint(truncated)


def test_foreign_torch_file(tmp_path):
    path = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, path)
    with pytest.raises(CheckpointError, match="format None, expected 'stlstm-checkpoint/1'"):
        read_checkpoint(path)


def test_input_size_mismatch_and_wrong_weights(tmp_path):
    net = build_model("stlstm", "tiny")
    path = tmp_path / "size.ckpt"
    save_checkpoint(path, net, dataclasses.replace(_meta(), height_px=99))
    with pytest.raises(CheckpointError, match=r"input \(H, W, T\) is \(99, 32, 3\)"):
        load_checkpoint(path)
    other = tmp_path / "weights.ckpt"
    save_checkpoint(other, build_model("hotz", "tiny"), _meta())  # hotz weights, stlstm header
    with pytest.raises(CheckpointError, match=r"weights do not fit stlstm/tiny .*Missing key"):
        load_checkpoint(other)


def test_weights_that_are_not_finite_are_refused_naming_a_tensor(tmp_path):
    # export reported them as "parity failed ... inf deg"
    net = build_model("stlstm", "tiny")
    with torch.no_grad():
        net.state_dict()["dense.weight"].view(-1)[3] = float("nan")
    path = tmp_path / "nan.ckpt"
    save_checkpoint(path, net, _meta())
    with pytest.raises(CheckpointError, match=r"weights not finite .* first 'dense.weight'"):
        load_checkpoint(path)


def test_an_unknown_resize_interpolation_is_refused_on_reading(tmp_path):
    # export and eval failed on it later with a KeyError traceback
    path = tmp_path / "interp.ckpt"
    save_checkpoint(
        path, build_model("stlstm", "tiny"), dataclasses.replace(_meta(), resize_interp="lanczos9")
    )
    with pytest.raises(
        CheckpointError,
        match="header resize_interp 'lanczos9', expected one of area, linear, nearest",
    ):
        read_checkpoint(path)


def test_header_is_plain_json(saved):
    path, _, _ = saved
    _, payload = read_checkpoint(path)
    header = json.loads(payload["meta"])
    assert header["model"] == "stlstm" and header["metrics"] == {"val_rmse_deg": 1.5}

"""Parity: torch vs onnxruntime on >= 50 clips; the exporter refuses to write on a mismatch."""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from stlstm.export.cli import main
from stlstm.export.onnx_export import build_graph
from stlstm.export.ortutil import make_session
from stlstm.export.parity import (
    MIN_PARITY_CLIPS,
    check_parity,
    data_clips,
    geometry_of,
    pattern_frames,
    synthetic_clips,
)
from stlstm.models.checkpoint import read_checkpoint
from stlstm.runtime.data.synthetic import MAX_ROAD_WHEEL_DEG, STEERING_RATIO
from tests.export_fixtures import make_checkpoint, randomized_model


def test_synthetic_clips_are_deterministic_and_varied(tmp_path):
    meta, _ = read_checkpoint(make_checkpoint(tmp_path / "c.ckpt"))
    a = synthetic_clips(50, 3, geometry_of(meta))
    b = synthetic_clips(50, 3, geometry_of(meta))
    assert a.shape == (50, 3, 16, 32, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert a.min() == 0 and a.max() == 255 and len({c.tobytes() for c in a}) == 50


def test_pattern_frames_move():
    f = pattern_frames(5, 8, 16, seed=0)
    assert not np.array_equal(f[0], f[1])


def test_parity_holds_for_a_correct_graph():
    net = randomized_model("stlstm", "tiny")
    clips = synthetic_clips(MIN_PARITY_CLIPS, 3, geometry_of_config(net))
    res = check_parity(net, make_session(build_graph(net)), clips)
    assert res.ok and res.clips == 50 and res.max_abs_diff_deg < 1e-4


def test_parity_detects_a_wrong_graph():
    net = randomized_model("hotz", "tiny")
    graph = build_graph(net)
    bias = next(i for i in graph.graph.initializer if i.name == "out.bias")  # torch names it
    arr = onnx.numpy_helper.to_array(bias) + 0.01  # 0.01 degrees off
    bias.CopyFrom(onnx.numpy_helper.from_array(arr, "out.bias"))
    clips = synthetic_clips(MIN_PARITY_CLIPS, 1, geometry_of_config(net))
    res = check_parity(net, make_session(graph), clips)
    assert not res.ok and res.max_abs_diff_deg == pytest.approx(0.01, rel=1e-3)


def test_parity_needs_fifty_clips():
    net = randomized_model("hotz", "tiny")
    with pytest.raises(ValueError, match="at least 50"):
        check_parity(net, make_session(build_graph(net)), np.zeros((10, 1, 32, 64, 3), np.uint8))


def test_data_clips_from_a_spec(tmp_path):
    meta, _ = read_checkpoint(make_checkpoint(tmp_path / "c.ckpt"))
    val = data_clips("synthetic:200:4", meta, 20, "val")
    train = data_clips("synthetic:200:4", meta, 20, "train")
    assert val.clips.shape == (20, 3, 16, 32, 3) and val.targets_deg.shape == (20,)
    assert np.all(np.abs(val.targets_deg) <= STEERING_RATIO * MAX_ROAD_WHEEL_DEG)  # wheel deg
    assert not np.array_equal(val.clips[0], train.clips[0])


def test_cli_refuses_to_write_on_parity_failure(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "c.ckpt", "hotz", "tiny")
    out = tmp_path / "m.onnx"
    assert main([str(ckpt), "-o", str(out), "--parity-tol-deg", "0"]) == 3  # check failed
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("stlstm-export: error: parity failed")
    assert not list(tmp_path.glob("*.onnx"))


def test_cli_prints_parity_with_real_clips(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "c.ckpt", "hotz", "tiny")
    out = tmp_path / "m.onnx"
    assert (
        main([str(ckpt), "-o", str(out), "--data", "synthetic:300:9", "--latency-runs", "3"]) == 0
    )
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("parity:"))
    assert "64 synthetic" in line and "synthetic:300:9 (val)" in line and line.endswith("ok")


def geometry_of_config(net):
    from stlstm.runtime.core.preprocess import FrameGeometry

    return FrameGeometry(net.config.height_px, net.config.width_px)

"""INT8: static QDQ quantization (the CNNs), the accuracy/speed report, and the exporter's
decision for both kinds (the ST-LSTM's integer graphs: tests/export/test_int8_split.py)."""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from stlstm.export.cli import main
from stlstm.export.onnx_export import build_graph
from stlstm.export.parity import LabelledClips, synthetic_clips
from stlstm.export.quantize import (
    ClipCalibrationReader,
    QuantizeError,
    compare_int8,
    executed_ops,
    quantize_int8,
)
from stlstm.export.verify import verify_model
from stlstm.runtime.core.preprocess import FrameGeometry
from tests.export_fixtures import make_checkpoint, randomized_model


@pytest.fixture(scope="module")
def tiny():
    net = randomized_model("stlstm", "tiny")
    clips = synthetic_clips(60, 3, FrameGeometry(16, 32))
    return build_graph(net), clips


def test_reader_feeds_every_clip_once(tiny):
    _, clips = tiny
    r = ClipCalibrationReader(clips[:3])
    feeds = [r.get_next() for _ in range(4)]
    assert feeds[3] is None and feeds[0] is not None
    assert feeds[0]["clip_u8"].shape == (1, 3, 16, 32, 3)
    r.rewind()
    again = r.get_next()
    assert again is not None and np.array_equal(again["clip_u8"], clips[:1])


def test_quantized_graph_is_qdq_and_runs_int8_kernels(tiny):
    fp32, clips = tiny
    q = quantize_int8(fp32, clips[:20])
    onnx.checker.check_model(q)
    ops = {n.op_type for n in q.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    assert not q.metadata_props  # the contract is re-added by the exporter
    run = executed_ops(q)
    assert run.get("QLinearConv", 0) + run.get("QGemm", 0) > 0, run
    report = compare_int8(
        fp32, q, LabelledClips(clips[20:], np.zeros(40, np.float32), "t"), 20, latency_runs=5
    )
    assert np.isfinite(report.int8_rmse_deg) and report.val_clips == 40
    assert report.fp32_latency_ms > 0 and report.int8_latency_ms > 0
    assert report.max_abs_diff_deg < 1.0  # int8 is close to fp32 on a random tiny model


def test_only_the_asked_ops_are_quantized(tiny):
    fp32, clips = tiny
    q = quantize_int8(fp32, clips[:10], op_types=("Gemm",))
    run = executed_ops(q)
    assert "QLinearConv" not in run and run.get("QGemm", 0) >= 1


def test_no_calibration_data(tiny):
    with pytest.raises(QuantizeError):
        quantize_int8(tiny[0], np.zeros((0, 3, 16, 32, 3), np.uint8))


def test_cli_writes_int8_when_within_tolerance(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "c.ckpt", "hotz", "tiny")
    out = tmp_path / "m.onnx"
    args = [
        str(ckpt),
        "-o",
        str(out),
        "--int8",
        "--data",
        "synthetic:300:2",
        "--int8-calib-clips",
        "20",
        "--int8-val-clips",
        "20",
        "--latency-runs",
        "5",
    ]
    assert (
        main([*args, "--int8-max-rmse-increase-deg", "100", "--int8-max-rmse-increase-pct", "1e9"])
        == 0
    )
    text = capsys.readouterr().out
    assert "int8: val RMSE fp32" in text and "latency median" in text
    assert "int8: onnxruntime runs (unrolled): QLinearConv" in text
    c = verify_model(tmp_path / "m.int8.onnx")
    assert c.quantization == "int8-qdq" and c.stream_head_file == ""
    assert verify_model(out).quantization == "fp32"


@pytest.mark.parametrize(
    "gate", [["--int8-max-rmse-increase-deg", "-1"], ["--int8-max-rmse-increase-pct", "-1"]]
)
def test_cli_refuses_int8_beyond_either_tolerance(tmp_path, capsys, gate):
    ckpt = make_checkpoint(tmp_path / "c.ckpt", "hotz", "tiny")
    out = tmp_path / "m.onnx"
    args = [
        str(ckpt),
        "-o",
        str(out),
        "--int8",
        "--data",
        "synthetic:300:2",
        "--int8-calib-clips",
        "10",
        "--int8-val-clips",
        "10",
        "--latency-runs",
        "5",
        *gate,
    ]
    assert main(args) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "int8 model not written" in err[0]
    assert out.exists() and not (tmp_path / "m.int8.onnx").exists()


def test_cli_int8_without_any_data(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "c.ckpt", "hotz", "tiny", data_spec="")
    assert main([str(ckpt), "-o", str(tmp_path / "m.onnx"), "--int8"]) == 2
    assert "--int8 needs --data" in capsys.readouterr().err

"""stlstm-export end to end: the files it writes, and one clear error for each bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from stlstm.export.cli import main
from stlstm.export.verify import verify_model
from stlstm.models.checkpoint import CheckpointMeta, file_sha256, save_checkpoint
from stlstm.models.registry import build_model
from stlstm.runtime.core.contract import ModelContract
from stlstm.runtime.model_file import read_onnx_metadata
from tests.export_fixtures import make_checkpoint
from tests.fixtures_data import write_udacity_fixture

FAST = ["--latency-runs", "3"]


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("stlstm-export: error: ")
    return err[0]


def test_export_tiny_stlstm_writes_model_split_and_report(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "c.ckpt")
    out = tmp_path / "m.onnx"
    report = tmp_path / "m.json"
    assert main([str(ckpt), "-o", str(out), "--report", str(report), *FAST]) == 0
    text = capsys.readouterr().out
    for needle in ("parity:", "streaming split:", "latency (stream_head", "wrote"):
        assert needle in text
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["c.ckpt", "m.json", "m.onnx", "m.stream_head.onnx", "m.stream_tail.onnx"]
    c = verify_model(out)
    assert c.checkpoint_sha256 == file_sha256(ckpt)
    assert (c.stream_head_file, c.stream_tail_file) == ("m.stream_head.onnx", "m.stream_tail.onnx")
    assert float(c.extra["parity_max_abs_diff_deg"]) <= 1e-3
    rep = json.loads(report.read_text())
    assert rep["parity"]["clips"] >= 50 and rep["streaming"]["frames"] >= 100
    assert rep["streaming"]["max_abs_diff_deg"] <= 1e-4
    assert set(rep["latency_ms"]) == {"unrolled", "stream_head", "stream_tail"}
    assert "BatchNormalization" not in rep["op_types"] and "Loop" not in rep["op_types"]


def test_no_stream_and_other_models(tmp_path):
    ckpt = make_checkpoint(tmp_path / "c.ckpt")
    assert main([str(ckpt), "-o", str(tmp_path / "a.onnx"), "--no-stream", *FAST]) == 0
    assert verify_model(tmp_path / "a.onnx").stream_head_file == ""
    assert not list(tmp_path.glob("a.stream_*"))
    pilot = make_checkpoint(tmp_path / "p.ckpt", "pilotnet", "paper")
    assert main([str(pilot), "-o", str(tmp_path / "p.onnx"), *FAST]) == 0
    c = verify_model(tmp_path / "p.onnx")
    assert (c.model, c.input_height_px, c.input_width_px, c.clip_len) == ("pilotnet", 66, 200, 1)


def test_the_steering_quantity_travels_into_every_graph(tmp_path):
    """Checkpoint -> export -> the contract of the unrolled graph and both streaming halves."""
    ckpt = make_checkpoint(tmp_path / "c.ckpt", steering_quantity="road_wheel_angle")
    out = tmp_path / "m.onnx"
    assert main([str(ckpt), "-o", str(out), *FAST]) == 0
    for path in (out, tmp_path / "m.stream_head.onnx", tmp_path / "m.stream_tail.onnx"):
        c = ModelContract.from_metadata(read_onnx_metadata(path.read_bytes(), str(path)))
        assert (c.steering_quantity, c.steering_units, c.steering_sign) == (
            "road_wheel_angle",
            "deg",
            "positive_left",
        )


def test_a_checkpoint_that_states_no_quantity_is_refused(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "c.ckpt", steering_quantity="", steering_sign="")
    assert main([str(ckpt), "-o", str(tmp_path / "m.onnx"), *FAST]) == 1
    line = _error_line(capsys)
    assert "steering quantity must be one of" in line and "retrain it" in line
    assert not (tmp_path / "m.onnx").exists()


def test_data_of_another_quantity_is_refused(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "c.ckpt")  # the steering-wheel angle
    udacity = write_udacity_fixture(tmp_path / "sim", n_frames=12)  # the road-wheel angle
    assert (
        main([str(ckpt), "-o", str(tmp_path / "m.onnx"), "--data", f"udacity:{udacity}", *FAST])
        == 1
    )
    line = _error_line(capsys)
    assert "labels the road-wheel angle" in line and "predicts the steering-wheel angle" in line


def test_not_a_checkpoint(tmp_path, capsys):
    bad = tmp_path / "x.ckpt"
    bad.write_bytes(b"hello")
    assert main([str(bad), "-o", str(tmp_path / "m.onnx")]) == 1
    assert "not a stlstm checkpoint" in _error_line(capsys)
    assert main([str(tmp_path / "missing.ckpt"), "-o", str(tmp_path / "m.onnx")]) == 1
    assert "no such checkpoint" in _error_line(capsys)


def test_unknown_model(tmp_path, capsys):
    path = tmp_path / "u.ckpt"
    meta = CheckpointMeta("resnet", "tiny", 16, 32, 3)
    save_checkpoint(path, build_model("stlstm", "tiny"), meta)
    assert main([str(path), "-o", str(tmp_path / "m.onnx")]) == 1
    assert "unknown model 'resnet'" in _error_line(capsys)


def test_checkpoint_of_another_preset(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "c.ckpt")
    assert main([str(ckpt), "-o", str(tmp_path / "m.onnx"), "--expect-preset", "edge"]) == 1
    assert "preset 'tiny', expected 'edge'" in _error_line(capsys)
    assert main([str(ckpt), "-o", str(tmp_path / "m.onnx"), "--expect-model", "hotz"]) == 1
    assert "expected 'hotz'" in _error_line(capsys)
    assert not list(tmp_path.glob("*.onnx"))


def test_unwritable_output(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "c.ckpt")
    assert main([str(ckpt), "-o", str(tmp_path / "nope" / "m.onnx")]) == 1
    assert "does not exist" in _error_line(capsys)
    (tmp_path / "adir.onnx").mkdir()
    assert main([str(ckpt), "-o", str(tmp_path / "adir.onnx")]) == 1
    assert "is a directory" in _error_line(capsys)
    assert main([str(ckpt), "-o", str(tmp_path / "m.txt")]) == 2
    assert "ending in .onnx" in _error_line(capsys)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main([str(ckpt), "-o", str(blocker / "m.onnx")]) == 1
    _error_line(capsys)


@pytest.mark.parametrize("name", ["m.onnx", "m.stream_head.onnx"])
def test_an_int8_output_over_the_fp32_files_is_refused_before_anything_is_written(
    tmp_path, capsys, name
):
    # it used to write the INT8 graphs under the fp32 names and leave a staging folder behind
    ckpt = make_checkpoint(tmp_path / "c.ckpt")
    assert (
        main(
            [
                str(ckpt),
                "-o",
                str(tmp_path / "m.onnx"),
                "--int8",
                "--int8-output",
                str(tmp_path / name),
                "--data",
                "synthetic:200:7",
            ]
        )
        == 2
    )  # flags collide
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "would overwrite" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == [ckpt.name]


def test_stream_for_a_baseline_is_refused(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "h.ckpt", "hotz", "tiny")
    assert main([str(ckpt), "-o", str(tmp_path / "m.onnx"), "--stream"]) == 2
    assert "streaming split is for the ST-LSTM" in _error_line(capsys)


def test_bad_data_spec(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "c.ckpt")
    assert main([str(ckpt), "-o", str(tmp_path / "m.onnx"), "--data", "floppy:/dev/fd0"]) == 1
    assert "unknown kind 'floppy'" in _error_line(capsys)


def test_console_script_exit_status(tmp_path):
    bad = tmp_path / "x.ckpt"
    bad.write_bytes(b"hello")
    cmd = [sys.executable, "-m", "stlstm.export.cli", str(bad), "-o", str(tmp_path / "m.onnx")]
    proc = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.startswith("stlstm-export: error: ") and proc.stdout == ""


@pytest.mark.parametrize("flag", ["--parity-clips", "--stream-frames"])
def test_minimum_check_sizes_are_enforced(tmp_path, flag):
    ckpt = make_checkpoint(tmp_path / "c.ckpt")
    report = tmp_path / "r.json"
    assert (
        main([str(ckpt), "-o", str(tmp_path / "m.onnx"), flag, "5", "--report", str(report), *FAST])
        == 0
    )
    rep = json.loads(report.read_text())
    assert rep["parity"]["clips"] >= 50 and rep["streaming"]["frames"] >= 2 * 100  # 2 sequences

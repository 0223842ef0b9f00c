"""Broken model files are refused with the intended errors, by verify_model and by the
runtime's own loader (stlstm.runtime.model_file)."""

from __future__ import annotations

import shutil

import onnx
import pytest

from stlstm.export.cli import main
from stlstm.export.metadata import read_contract, with_changes, write_contract
from stlstm.export.ortutil import make_session
from stlstm.export.verify import ModelFileError, half_of_model, verify_model
from stlstm.runtime.core.contract import ContractError
from stlstm.runtime.stream_spec import half_of_session
from tests.export_fixtures import make_checkpoint


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("verify")
    ckpt = make_checkpoint(d / "tiny.ckpt")
    assert main([str(ckpt), "-o", str(d / "m.onnx"), "--latency-runs", "5"]) == 0
    return d


@pytest.fixture
def model_dir(exported, tmp_path):
    for f in exported.glob("m*.onnx"):
        shutil.copy(f, tmp_path / f.name)
    return tmp_path


def _runtime_load(path):
    model_file = pytest.importorskip("stlstm.runtime.model_file")
    config = pytest.importorskip("stlstm.runtime.core.config")
    return model_file.load_model(path, config.SessionConfig(warmup_runs=0))


def _runtime_errors():
    session = pytest.importorskip("stlstm.runtime.session")
    return (session.ModelFileError, ContractError)


def _edit_contract(path, **changes):
    m = onnx.load(str(path))
    write_contract(m, with_changes(read_contract(m), **changes))
    onnx.save(m, str(path))


def test_good_export_verifies_and_loads(model_dir):
    c = verify_model(model_dir / "m.onnx")
    assert c.stream_head_file == "m.stream_head.onnx"
    loaded = _runtime_load(model_dir / "m.onnx")
    assert loaded.streaming and loaded.contract == c


def test_truncated_file(model_dir):
    path = model_dir / "m.onnx"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match=r"m.onnx"):
        verify_model(path)
    with pytest.raises(_runtime_errors(), match=r"truncated|corrupt|cannot load"):
        _runtime_load(path)


def test_not_onnx_at_all(model_dir):
    path = model_dir / "m.onnx"
    path.write_bytes(b"\x00\x01 definitely not a protobuf \xff" * 10)
    with pytest.raises(ModelFileError):
        verify_model(path)
    with pytest.raises(_runtime_errors()):
        _runtime_load(path)


def test_metadata_missing(model_dir):
    path = model_dir / "m.onnx"
    m = onnx.load(str(path))
    del m.metadata_props[:]
    onnx.save(m, str(path))
    with pytest.raises(ContractError, match="no stlstm contract"):
        verify_model(path)
    with pytest.raises(ContractError, match="no stlstm contract"):
        _runtime_load(path)


@pytest.mark.parametrize(
    "changes,match",
    [
        ({"input_height_px": 17}, "shape"),
        ({"input_name": "frames"}, "clip_u8|inputs"),
        ({"output_name": "angle"}, "outputs"),
        ({"clip_len": 2}, "shape"),
        ({"opset": 13}, "opset"),
        ({"graph_kind": "stream_head"}, "streaming graph|layout"),
    ],
)
def test_metadata_contradicting_the_graph(model_dir, changes, match):
    path = model_dir / "m.onnx"
    _edit_contract(path, stream_head_file="", stream_tail_file="", **changes)
    with pytest.raises(ContractError, match=match):
        verify_model(path)


def test_runtime_refuses_a_contradicting_size(model_dir):
    path = model_dir / "m.onnx"
    _edit_contract(path, input_width_px=31)
    with pytest.raises(ContractError):
        _runtime_load(path)


def test_split_half_of_another_preset(model_dir):
    _edit_contract(model_dir / "m.stream_head.onnx", preset="edge")
    with pytest.raises(ContractError, match="preset"):
        verify_model(model_dir / "m.onnx")


def test_split_half_missing(model_dir):
    (model_dir / "m.stream_tail.onnx").unlink()
    with pytest.raises(ModelFileError, match="stream_tail"):
        verify_model(model_dir / "m.onnx")
    assert verify_model(model_dir / "m.onnx", follow_split=False).model == "stlstm"


@pytest.mark.parametrize("half", ["head", "tail"])
def test_the_onnx_and_onnxruntime_adapters_read_a_half_alike(model_dir, half):
    """The exporter and the runtime check the same protocol on the same data."""
    path = model_dir / f"m.stream_{half}.onnx"
    by_onnx = half_of_model(str(path), onnx.load(str(path)))
    assert by_onnx == half_of_session(str(path), make_session(str(path)))
    assert len(by_onnx.inputs) > 1 and by_onnx.outputs


def _edit_tail_output(path, index, **changes):
    m = onnx.load(str(path))
    out = m.graph.output[index]
    if "shape" in changes:
        dims = out.type.tensor_type.shape.dim
        del dims[:]
        for d in changes["shape"]:
            dims.add().dim_value = d
    if changes.get("drop"):
        del m.graph.output[index]
    onnx.save(m, str(path))
    return out.name


def test_a_tail_that_drops_a_state_is_refused(model_dir):
    tail = model_dir / "m.stream_tail.onnx"
    name = _edit_tail_output(tail, 0, drop=True)
    state = name.removeprefix("next_")
    with pytest.raises(ContractError, match=f"m.stream_tail.onnx: no next_ output .*'{state}'"):
        verify_model(model_dir / "m.onnx")


def test_a_tail_output_of_another_shape_is_refused(model_dir):
    tail = model_dir / "m.stream_tail.onnx"
    name = _edit_tail_output(tail, 0, shape=[1, 2, 3])
    with pytest.raises(
        ContractError,
        match=rf"m.stream_tail.onnx: tail output '{name}' has shape \[1, 2, 3\], state input",
    ):
        verify_model(model_dir / "m.onnx")

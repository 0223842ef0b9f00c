"""Loading a model: the contract from the file, checked against the graph ORT sees."""

from __future__ import annotations

import hashlib

import onnx
import pytest
from onnx import helper

from stlstm.runtime.core.config import SessionConfig
from stlstm.runtime.core.contract import SPLIT_SHARED_FIELDS, ContractError
from stlstm.runtime.model_file import (
    load_model,
    read_graph_file,
    read_onnx_fields,
    read_onnx_metadata,
)
from stlstm.runtime.session import ModelFileError
from tests.onnx_fixtures import (
    set_contract,
    stream_models,
    tiny_contract,
    unrolled_model,
    write_mean_model,
)
from tools.stamp_graph_hash import stamp

CFG = SessionConfig(warmup_runs=1)


def test_metadata_read_from_the_wire_format_matches_onnx(tmp_path):
    path = write_mean_model(tmp_path)
    expected = {p.key: p.value for p in onnx.load(path).metadata_props}
    assert read_onnx_metadata(path.read_bytes(), str(path)) == expected
    assert expected["stlstm.input_height_px"] == "16"


def test_unrolled_model_loads_with_hash_and_contract(tmp_path):
    path = write_mean_model(tmp_path)
    model = load_model(path, CFG)
    assert not model.streaming and model.unrolled.session is not None
    assert model.contract.input_width_px == 32 and model.contract.clip_len == 3
    record = model.metadata_record()
    assert record["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert record["runner"] == "unrolled" and record["stlstm.preset"] == "tiny"


def test_streaming_split_is_used_when_named_and_asked_for(tmp_path):
    path = write_mean_model(tmp_path, stream=True)
    model = load_model(path, CFG)
    assert model.streaming and model.unrolled.session is None  # only what runs is loaded
    assert model.head is not None and model.head.contract.graph_kind == "stream_head"
    assert set(model.metadata_record()) >= {"stream_head.sha256", "stream_tail.sha256"}
    assert not load_model(path, CFG, stream=False).streaming


def test_model_without_contract_is_refused(tmp_path):
    path = tmp_path / "bare.onnx"
    onnx.save(unrolled_model(None), path)
    with pytest.raises(ContractError, match="no stlstm contract"):
        load_model(path, CFG)


@pytest.mark.parametrize(
    "changes, graph_kw, message",
    [
        ({"input_height_px": 20}, {}, r"shape \[.*16, 32, 3\].*implies \[.*20, 32, 3\]"),
        ({"clip_len": 2}, {}, "shape"),
        ({"input_name": "frames"}, {}, "graph input is 'clip_u8', contract says 'frames'"),
        ({"output_name": "angle"}, {}, "contract output 'angle' is not a graph output"),
        ({"input_layout": "NHWC"}, {}, "layout must be NTHWC"),
        ({"graph_kind": "stream_head"}, {}, "graph_kind"),
    ],
)
def test_contract_contradicting_the_graph_is_refused(tmp_path, changes, graph_kw, message):
    path = tmp_path / "bad.onnx"
    graph_contract = tiny_contract()
    model = unrolled_model(graph_contract, **graph_kw)
    set_contract(model, tiny_contract(**changes))
    onnx.save(model, path)
    with pytest.raises(ContractError, match=message):
        load_model(path, CFG)


def test_wrong_input_dtype_is_refused(tmp_path):
    path = tmp_path / "float.onnx"
    model = unrolled_model(tiny_contract())
    model.graph.input[0].type.tensor_type.elem_type = onnx.TensorProto.FLOAT
    model.graph.node[0].attribute[0].i = onnx.TensorProto.FLOAT
    set_contract(model, tiny_contract())
    onnx.save(model, path)
    with pytest.raises(ContractError, match=r"tensor\(float\), expected tensor\(uint8\)"):
        load_model(path, CFG)


def test_corrupt_files_give_a_clear_error(tmp_path):
    good = write_mean_model(tmp_path).read_bytes()
    truncated = tmp_path / "truncated.onnx"
    # cut inside the graph field: a cut between two metadata_props entries would be a valid
    # (shorter) protobuf, which no reader can tell from a whole one
    start, end = read_onnx_fields(good, "good")[1]
    truncated.write_bytes(good[: (start + end) // 2])
    with pytest.raises(ModelFileError, match=r"truncated.onnx: ONNX file truncated or corrupt"):
        load_model(truncated, CFG)
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"\xff" * 64)
    with pytest.raises(ModelFileError, match=r"garbage.onnx"):
        load_model(garbage, CFG)
    with pytest.raises(ModelFileError, match="cannot read model file"):
        load_model(tmp_path / "absent.onnx", CFG)


def test_missing_or_broken_stream_halves(tmp_path):
    path = write_mean_model(tmp_path, stream=True)
    (tmp_path / "mean.stream_tail.onnx").unlink()
    with pytest.raises(ModelFileError, match=r"mean.stream_tail.onnx"):
        load_model(path, CFG)
    assert not load_model(path, CFG, stream=False).streaming  # --no-stream still works


def test_tail_must_produce_every_state(tmp_path):
    path = write_mean_model(tmp_path, stream=True)
    contract = tiny_contract(
        stream_head_file="mean.stream_head.onnx", stream_tail_file="mean.stream_tail.onnx"
    )
    _, tail = stream_models(contract)
    del tail.graph.output[2]  # next_b_y2 gone
    set_contract(tail, read_graph_file(tmp_path / "mean.stream_tail.onnx", "stream_tail").contract)
    onnx.save(tail, tmp_path / "mean.stream_tail.onnx")
    with pytest.raises(ContractError, match=r"no next_ output for state inputs \['b_y2'\]"):
        load_model(path, CFG)


@pytest.mark.parametrize("half", ["head", "tail"])
@pytest.mark.parametrize(
    "field,value",
    [
        ("frame_rate_hz", "10.0"),
        ("checkpoint_sha256", "f" * 64),
        ("opset", "18"),
        ("output_name", "angle"),
        ("crop_top_frac", "0.25"),
    ],
)
def test_stream_half_contradicting_the_model_is_refused(tmp_path, half, field, value):
    """Every model field of SPLIT_SHARED_FIELDS (the exporter's verify checks the same list)."""
    assert field in SPLIT_SHARED_FIELDS
    path = write_mean_model(tmp_path, stream=True)
    part_path = tmp_path / f"mean.stream_{half}.onnx"
    part = onnx.load(part_path)
    props = {p.key: p.value for p in part.metadata_props}
    props[f"stlstm.{field}"] = value  # metadata only: the graph hash still holds
    del part.metadata_props[:]
    helper.set_model_props(part, props)
    onnx.save(part, part_path)
    with pytest.raises(ContractError, match=f"{part_path.name}: contract {field}=.* contradicts"):
        load_model(path, CFG)


def test_flipped_weight_bytes_are_refused_before_any_session(tmp_path):
    path = write_mean_model(tmp_path)
    data = bytearray(path.read_bytes())
    model = onnx.load(path)
    raw = model.graph.node[0].SerializeToString()  # the first node: its bytes are in the graph
    at = bytes(data).find(raw)
    assert at > 0
    for i in range(at, at + min(64, len(raw))):
        data[i] ^= 0x5A
    bad = tmp_path / "flipped.onnx"
    bad.write_bytes(bytes(data))
    with pytest.raises(
        ContractError,
        match=r"flipped.onnx: the weights do not match the contract .*damaged or was modified",
    ):
        load_model(bad, CFG)


def test_a_model_without_the_graph_hash_is_refused_and_can_be_stamped(tmp_path):
    path = tmp_path / "old.onnx"
    model = unrolled_model(None)
    helper.set_model_props(model, tiny_contract().to_metadata())  # as exported before the hash
    onnx.save(model, path)
    with pytest.raises(ContractError, match=r"no stlstm.graph_sha256.*stamp_graph_hash.py"):
        load_model(path, CFG)
    before = onnx.load(path).graph.SerializeToString()
    assert "stamped" in stamp(path) and "already stamped" in stamp(path)
    assert onnx.load(path).graph.SerializeToString() == before  # the weights untouched
    assert load_model(path, CFG).contract.graph_sha256 == hashlib.sha256(before).hexdigest()
    data = bytearray(path.read_bytes())
    data[data.find(b"Mul") + 1] ^= 1  # an op changed after stamping
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="damaged or modified since"):
        stamp(path)


def test_a_fifo_as_the_model_is_refused_without_opening_it(tmp_path):
    import os

    fifo = tmp_path / "model.onnx"
    os.mkfifo(fifo)
    with pytest.raises(ModelFileError, match=r"not a regular file \(a FIFO\)"):
        load_model(fifo, SessionConfig())

"""The contract in metadata_props: built from the checkpoint header, written, read back."""

from __future__ import annotations

import dataclasses
import hashlib
import math

import onnx
import pytest

from stlstm.export.metadata import (
    QUANT_INT8,
    contract_from_meta,
    graph_sha256,
    read_contract,
    with_changes,
    write_contract,
)
from stlstm.export.onnx_export import build_graph
from stlstm.models.checkpoint import CheckpointMeta
from stlstm.runtime.core.contract import ContractError, ModelContract, package_version
from tests.export_fixtures import randomized_model

META = CheckpointMeta(
    model="stlstm",
    preset="tiny",
    height_px=16,
    width_px=32,
    clip_len=3,
    data_spec="synthetic:600:3",
    epoch=7,
    seed=5,
    frame_rate_hz=20.0,
    steering_min_deg=-30.0,
    steering_max_deg=30.0,
    crop_top_frac=0.1,
    crop_bottom_frac=0.05,
    resize_interp="linear",
    metrics={"val_rmse_deg": 1.25, "val_mae_deg": 0.75, "epoch_s": 3.0},
    steering_quantity="road_wheel_angle",
    steering_sign="positive_left",
)


def test_contract_carries_everything_the_issue_lists():
    c = contract_from_meta(
        META,
        "ab" * 32,
        17,
        stream_head_file="m.stream_head.onnx",
        stream_tail_file="m.stream_tail.onnx",
    )
    assert (c.model, c.preset, c.input_name, c.input_layout) == (
        "stlstm",
        "tiny",
        "clip_u8",
        "NTHWC",
    )
    assert (c.input_height_px, c.input_width_px, c.color_order, c.clip_len) == (16, 32, "RGB", 3)
    assert (c.frame_rate_hz, c.steering_units) == (20.0, "deg")
    assert (c.steering_quantity, c.steering_sign) == ("road_wheel_angle", "positive_left")
    back = ModelContract.from_metadata(c.to_metadata())  # what an ONNX file carries
    assert back.steering_convention == c.steering_convention == META.steering_convention
    assert (c.steering_min_deg, c.steering_max_deg) == (-30.0, 30.0)
    assert (c.crop_top_frac, c.crop_bottom_frac, c.resize_interp) == (0.1, 0.05, "linear")
    assert c.train_data == "synthetic:600:3"
    assert (c.val_rmse_deg, c.val_mae_deg) == (1.25, 0.75)
    assert c.checkpoint_sha256 == "ab" * 32
    assert c.package_version == package_version()
    assert (c.opset, c.quantization, c.graph_kind) == (17, "fp32", "unrolled")
    assert c.output_name == "steering_deg"
    assert c.extra["metric.epoch_s"] == "3.0" and c.extra["checkpoint_epoch"] == "7"


def test_stream_contracts_take_one_frame():
    head = contract_from_meta(META, "", 17, graph_kind="stream_head")
    tail = contract_from_meta(META, "", 17, graph_kind="stream_tail")
    for c in (head, tail):
        assert (c.input_name, c.input_layout) == ("frame_u8", "NHWC")
        assert c.output_name == "steering_deg"  # shared with the unrolled model
    assert tail.graph_kind == "stream_tail"


def test_missing_metrics_are_nan():
    meta = CheckpointMeta(
        "hotz",
        "tiny",
        32,
        64,
        1,
        steering_quantity="steering_wheel_angle",
        steering_sign="positive_left",
    )
    c = contract_from_meta(meta, "", 17)
    assert math.isnan(c.val_rmse_deg) and math.isnan(c.val_mae_deg)


def test_round_trip_through_an_onnx_file(tmp_path):
    model = build_graph(randomized_model("stlstm", "tiny"))
    model.metadata_props.add(key="other.key", value="kept")
    model.metadata_props.add(key="stlstm.stale", value="dropped")
    c = contract_from_meta(META, "cd" * 32, 17)
    write_contract(model, c)
    path = tmp_path / "m.onnx"
    onnx.save(model, str(path))
    back = read_contract(onnx.load(str(path)), str(path))
    # write_contract stamps the graph's hash (the runtime's integrity check): the rest as given
    assert back == dataclasses.replace(c, graph_sha256=graph_sha256(model))
    assert (
        back.graph_sha256
        == hashlib.sha256(onnx.load(str(path)).graph.SerializeToString()).hexdigest()
    )
    keys = {p.key for p in onnx.load(str(path)).metadata_props}
    assert "other.key" in keys and "stlstm.stale" not in keys
    # the plain runtime parser agrees
    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert ModelContract.from_metadata(props) == back


def test_model_without_contract_is_refused():
    model = build_graph(randomized_model("hotz", "tiny"))
    with pytest.raises(ContractError, match="no stlstm contract"):
        read_contract(model, "bare.onnx")


def test_with_changes_merges_extra():
    c = contract_from_meta(META, "", 17, extra={"a": "1"})
    q = with_changes(c, quantization=QUANT_INT8, extra={"b": "2"})
    assert q.quantization == "int8-qdq" and q.extra["a"] == "1" and q.extra["b"] == "2"
    assert c.quantization == "fp32"


def test_a_contract_without_the_quantity_is_refused():
    props = contract_from_meta(META, "", 17).to_metadata()
    del props["stlstm.steering_quantity"]
    with pytest.raises(
        ContractError,
        match=r"missing stlstm.steering_quantity .*does not say what angle it predicts",
    ):
        ModelContract.from_metadata(props, "old.onnx")
    props = contract_from_meta(META, "", 17).to_metadata() | {"stlstm.steering_sign": "right"}
    with pytest.raises(ContractError, match="steering sign must be 'positive_left'"):
        ModelContract.from_metadata(props, "odd.onnx")

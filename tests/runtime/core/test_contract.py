"""The contract (runtime/contract.py): values checked on reading, and the one list of fields a
streaming half shares with its model (SPLIT_SHARED_FIELDS, check_same_model)."""

from __future__ import annotations

import dataclasses

import pytest

from stlstm.runtime.core.contract import (
    GRAPH_STREAM_HEAD,
    PER_GRAPH_FIELDS,
    RESIZE_INTERPS,
    SPLIT_SHARED_FIELDS,
    ContractError,
    ModelContract,
    check_same_model,
)
from stlstm.runtime.core.preprocess import _INTERP
from tests.onnx_fixtures import tiny_contract


def test_every_resize_interp_the_contract_accepts_is_one_preprocessing_knows():
    assert set(RESIZE_INTERPS) == set(_INTERP)


@pytest.mark.parametrize(
    "changes,message",
    [
        (
            {"resize_interp": "cubic"},
            "resize_interp must be one of area, linear, nearest, found 'cubic'",
        ),
        ({"crop_top_frac": 0.5, "crop_bottom_frac": 0.5}, "crop fractions must leave part"),
        ({"color_order": "RGBA"}, "color_order must be RGB or BGR"),
        ({"graph_kind": "both"}, "unknown graph_kind 'both'"),
    ],
)
def test_a_bad_value_is_refused_on_reading_naming_the_field(changes, message):
    props = tiny_contract(**changes).to_metadata()
    with pytest.raises(ContractError, match=f"^m.onnx: {message}"):
        ModelContract.from_metadata(props, "m.onnx")


def test_the_shared_fields_are_every_field_but_the_per_graph_ones():
    names = {f.name for f in dataclasses.fields(ModelContract)}
    assert names >= PER_GRAPH_FIELDS  # no stale name in the per-graph list
    assert set(SPLIT_SHARED_FIELDS) == names - PER_GRAPH_FIELDS
    assert {"checkpoint_sha256", "crop_top_frac", "frame_rate_hz", "opset"} <= set(
        SPLIT_SHARED_FIELDS
    )


def test_check_same_model_ignores_per_graph_fields_and_names_the_first_shared_one():
    model = tiny_contract()
    head = dataclasses.replace(
        model,
        graph_kind=GRAPH_STREAM_HEAD,
        input_layout="NHWC",
        input_name="frame_u8",
        extra={"state": "c0"},
    )
    check_same_model(model, head, "h.onnx")  # differs only where a half may
    with pytest.raises(
        ContractError,
        match=r"^h.onnx: contract opset=18 contradicts the "
        r"unrolled model's 17$",
    ):
        check_same_model(model, dataclasses.replace(head, opset=18), "h.onnx")


def test_a_metric_missing_in_both_agrees_and_missing_in_one_does_not():
    model = tiny_contract()  # val_rmse_deg: NaN (no validation metric)
    check_same_model(model, dataclasses.replace(model), "h.onnx")
    with pytest.raises(ContractError, match=r"val_rmse_deg=1.5"):
        check_same_model(model, dataclasses.replace(model, val_rmse_deg=1.5), "h.onnx")

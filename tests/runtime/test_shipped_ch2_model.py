"""The second shipped model (runtime/assets/stlstm-edge-ch2.onnx, made by
``NAME=stlstm-edge-ch2 tools/train_shipped_model.sh`` on Udacity CH2's real footage): the edge
preset's contract trained on ``udacity-ch2``, the bus's angle, its split (through the runner that
ships) equal to its unrolled graph, and the figures its training recorded on the real validation
split clearly better than the zero predictor's.

The footage is not in the repository (tests never read ../shared/data), so the model is judged
here on what it carries and on synthetic frames for the split's parity; its accuracy on the real
validation split is docs/training-results.md's CH2 benchmark (tools/experiments/bench_ch2.sh).
Runtime-side only, as on the edge: no torch.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.angle import dbc_convention
from stlstm.runtime.core.config import DEFAULT_DBC_PATH, SessionConfig
from stlstm.runtime.core.preprocess import FrameGeometry, preprocess_frame
from stlstm.runtime.data.synthetic import synthetic_drives
from stlstm.runtime.model_file import LoadedModel, load_model
from tests.runtime.test_shipped_model import ASSETS, MAX_TOTAL_BYTES, split_vs_unrolled

MODEL = ASSETS / "stlstm-edge-ch2.onnx"

pytestmark = pytest.mark.skipif(
    not MODEL.exists(),
    reason=f"{MODEL.relative_to(ASSETS.parents[1])} not built yet: run NAME=stlstm-edge-ch2 "
    "tools/train_shipped_model.sh (see its header)",
)


@pytest.fixture(scope="module")
def unrolled() -> LoadedModel:
    return load_model(MODEL, SessionConfig(), stream=False)


@pytest.fixture(scope="module")
def report() -> dict:
    return json.loads((ASSETS / "stlstm-edge-ch2.json").read_text())


def test_contract_is_an_edge_model_of_the_real_footage(unrolled):
    c = unrolled.contract
    assert (c.model, c.preset, c.graph_kind, c.quantization) == (
        "stlstm",
        "edge",
        "unrolled",
        "fp32",
    )
    assert c.train_data.startswith("udacity-ch2:")
    assert c.frame_rate_hz == pytest.approx(20.0, abs=0.05)  # the drive's recorded rate
    assert (
        0.0 < c.crop_top_frac < 1.0
    )  # trained on frames with the sky cropped: the runtime crops too
    assert c.stream_head_file and c.stream_tail_file
    bus = dbc_convention(SteeringDbc(DEFAULT_DBC_PATH).angle_signal, "steering.dbc")
    assert c.steering_convention == bus  # no --steering-ratio for it


def test_its_training_beat_the_zero_predictor_on_the_real_validation_split(unrolled, report):
    training = report["training"]
    assert training["data_spec"].startswith("udacity-ch2:")
    assert training["val_rmse_deg"] == pytest.approx(unrolled.contract.val_rmse_deg)
    assert training["val_clips"] > 500  # the last 20 % of the drive
    assert training["val_rmse_deg"] < 0.6 * training["zero_rmse_deg"], training


def test_files_fit_the_budget_and_the_export_checks_passed(report):
    files = sorted(ASSETS.glob("stlstm-edge-ch2*"))
    assert sum(f.stat().st_size for f in files) <= MAX_TOTAL_BYTES
    assert report["export"]["parity"]["max_abs_diff_deg"] <= 1e-3
    assert report["export"]["streaming"]["max_abs_diff_deg"] <= 1e-4


def test_the_shipped_runner_matches_unrolled(unrolled):
    geo = FrameGeometry.from_contract(unrolled.contract)
    drive = synthetic_drives(n_frames=120, seed=7, segment_frames=120)[0]
    frames = [preprocess_frame(drive.read_frame(k), geo) for k in range(100)]
    worst, compared = split_vs_unrolled(MODEL, unrolled, frames)
    assert compared == 98 and worst <= 1e-4
    assert np.isfinite(worst)


def test_its_int8_split_kept_its_accuracy_and_loads_as_one(report):
    int8 = report["export"]["int8"]
    assert int8["written"] and int8["rmse_increase_pct"] <= 3.0 and int8["val_clips"] >= 100
    assert int8["streaming"]["max_abs_diff_deg"] <= 1e-4
    model = load_model(ASSETS / "stlstm-edge-ch2.int8.onnx", SessionConfig())  # with its split
    assert model.contract.quantization == "int8-qlinear"
    assert model.head is not None and model.tail is not None  # the runtime runs the INT8 split
    assert model.contract.stream_head_file == "stlstm-edge-ch2.int8.stream_head.onnx"

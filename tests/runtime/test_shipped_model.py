"""The shipped model (runtime/assets/stlstm-edge.onnx, made by tools/train_shipped_model.sh):
its contract is the edge preset's, its split (through the runner that ships) matches its
unrolled graph, and it beats the zero predictor clearly on freshly generated synthetic clips of a
seed not used in training.

Runtime-side only (numpy + onnxruntime, the runtime's loader and runners), as on the edge: no
torch, no onnx. That the contract matches the code's preset is checked on the training side
(tests/models/test_models.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stlstm.models.clips import clip_refs, clip_targets, read_clip
from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.angle import dbc_convention
from stlstm.runtime.core.config import DEFAULT_DBC_PATH, SessionConfig
from stlstm.runtime.core.preprocess import FrameGeometry, preprocess_frame
from stlstm.runtime.data.spec import parse_data_spec
from stlstm.runtime.data.synthetic import synthetic_drives
from stlstm.runtime.model_file import LoadedModel, load_model
from stlstm.runtime.runner import StreamingRunner, make_runner
from stlstm.runtime.window import FrameWindow

ASSETS = Path(__file__).resolve().parents[2] / "runtime" / "assets"
MODEL = ASSETS / "stlstm-edge.onnx"
MAX_TOTAL_BYTES = 25_000_000

pytestmark = pytest.mark.skipif(
    not MODEL.exists(),
    reason=f"{MODEL.relative_to(ASSETS.parents[1])} not built yet: "
    "run tools/train_shipped_model.sh",
)


def predict(model: LoadedModel, clips: np.ndarray) -> np.ndarray:
    """(N,) degrees: the unrolled graph on each clip (batch 1, as the runtime runs it)."""
    c, session = model.contract, model.unrolled.live_session()
    return np.array(
        [
            session.run([c.output_name], {c.input_name: clip[None]})[0].reshape(-1)[0]
            for clip in clips
        ],
        np.float64,
    )


@pytest.fixture(scope="module")
def unrolled() -> LoadedModel:
    """The model as the runtime loads it (contract checked against the graph), unrolled."""
    return load_model(MODEL, SessionConfig(), stream=False)


@pytest.fixture(scope="module")
def contract(unrolled):
    return unrolled.contract


@pytest.fixture(scope="module")
def fresh(contract):
    """150 clips of a synthetic drive whose seed the training did not use."""
    seed = parse_data_spec(contract.train_data).seed + 1000
    drives = synthetic_drives(n_frames=900, seed=seed, segment_frames=900)
    refs = clip_refs(drives, contract.clip_len)
    refs = [refs[i] for i in np.linspace(0, len(refs) - 1, 150).round().astype(int)]
    geo = FrameGeometry.from_contract(contract)
    clips = np.empty((len(refs), contract.clip_len, geo.height_px, geo.width_px, 3), np.uint8)
    for k, ref in enumerate(refs):
        for t, frame in enumerate(read_clip(drives, ref, contract.clip_len)):
            preprocess_frame(frame, geo, out=clips[k, t])
    return clips, clip_targets(drives, refs), drives[0], geo


def test_contract_is_the_edge_models(contract):
    assert (contract.model, contract.preset, contract.graph_kind) == ("stlstm", "edge", "unrolled")
    assert contract.quantization == "fp32"
    assert contract.train_data.startswith("synthetic:")
    assert np.isfinite(contract.val_rmse_deg) and len(contract.checkpoint_sha256) == 64
    assert contract.stream_head_file and contract.stream_tail_file


def test_it_predicts_the_angle_the_bus_carries(contract):
    """The demo runs with no --steering-ratio: the model's output is the DBC's quantity."""
    bus = dbc_convention(SteeringDbc(DEFAULT_DBC_PATH).angle_signal, "steering.dbc")
    assert contract.steering_convention == bus
    assert contract.steering_quantity == "steering_wheel_angle"


def test_files_fit_the_budget_and_metrics_are_beside(contract):
    files = sorted(ASSETS.glob("stlstm-edge.*"))  # this model's files (not stlstm-edge-ch2.*)
    assert sum(f.stat().st_size for f in files) <= MAX_TOTAL_BYTES
    doc = json.loads((ASSETS / "stlstm-edge.json").read_text())
    assert doc["training"]["val_rmse_deg"] == pytest.approx(contract.val_rmse_deg)
    assert doc["export"]["parity"]["max_abs_diff_deg"] <= 1e-3
    assert doc["export"]["streaming"]["max_abs_diff_deg"] <= 1e-4


def test_beats_the_zero_predictor_on_fresh_clips(unrolled, fresh):
    clips, targets, _, _ = fresh
    pred = predict(unrolled, clips)
    rmse = float(np.sqrt(np.mean((pred - targets) ** 2)))
    zero = float(np.sqrt(np.mean(targets.astype(np.float64) ** 2)))
    assert rmse < 0.6 * zero, (rmse, zero)


def test_int8_if_shipped_also_beats_zero(fresh):
    path = ASSETS / "stlstm-edge.int8.onnx"
    if not path.exists():
        pytest.skip("no INT8 model shipped (it did not keep its accuracy)")
    int8 = load_model(path, SessionConfig(), stream=False)
    assert int8.contract.quantization == "int8-qdq"
    clips, targets, _, _ = fresh
    pred = predict(int8, clips)
    rmse = float(np.sqrt(np.mean((pred - targets) ** 2)))
    assert rmse < 0.6 * float(np.sqrt(np.mean(targets.astype(np.float64) ** 2)))


def split_vs_unrolled(
    path: Path, unrolled: LoadedModel, frames: list[np.ndarray]
) -> tuple[float, int]:
    """The runner the edge loop builds for ``path`` (load_model + make_runner: the split)
    against its unrolled graph on consecutive preprocessed frames: (max |diff| deg, compared)."""
    stream = make_runner(load_model(path, SessionConfig()))
    reference = make_runner(unrolled)
    assert isinstance(stream, StreamingRunner)
    geo = FrameGeometry.from_contract(unrolled.contract)
    windows = [FrameWindow(3, geo) for _ in range(2)]
    worst, compared = 0.0, 0
    for frame in frames:
        for w in windows:
            w.push_preprocessed(frame)
        got = stream.infer(windows[0])
        stream.after_send(windows[0])
        ref = reference.infer(windows[1])
        assert got.valid == ref.valid
        if got.valid:
            worst, compared = max(worst, abs(got.angle_deg - ref.angle_deg)), compared + 1
    return worst, compared


def test_the_shipped_runner_matches_unrolled_on_fresh_frames(unrolled, fresh):
    _, _, drive, geo = fresh
    frames = [preprocess_frame(drive.read_frame(100 + k), geo) for k in range(100)]
    worst, compared = split_vs_unrolled(MODEL, unrolled, frames)
    assert compared == 98 and worst <= 1e-4

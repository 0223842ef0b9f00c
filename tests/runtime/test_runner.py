"""Runners: the unrolled graph, and the streaming split matching it."""

from __future__ import annotations

import numpy as np
import pytest

from stlstm.runtime.core.config import SessionConfig
from stlstm.runtime.core.preprocess import FrameGeometry
from stlstm.runtime.model_file import load_model
from stlstm.runtime.runner import (
    InferenceError,
    StreamingRunner,
    UnrolledRunner,
    make_runner,
)
from stlstm.runtime.window import FrameWindow
from tests.onnx_fixtures import expected_deg, write_mean_model


def frames(n: int, seed: int = 1) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (16, 32, 3), dtype=np.uint8) for _ in range(n)]


def window_for(model) -> FrameWindow:
    return FrameWindow(model.contract.clip_len, FrameGeometry.from_contract(model.contract))


def test_unrolled_runner_matches_the_reference(tmp_path):
    model = load_model(write_mean_model(tmp_path), SessionConfig())
    runner = make_runner(model)
    assert isinstance(runner, UnrolledRunner)
    win = window_for(model)
    outs, expected = [], []
    for f in frames(5):
        win.push(f)
        outs.append(runner.infer(win))
        expected.append(expected_deg(win.clip[0]))
    assert [o.valid for o in outs] == [False, False, True, True, True]
    assert np.isnan(outs[0].angle_deg)
    assert [o.angle_deg for o in outs[2:]] == pytest.approx(expected[2:], abs=1e-4)
    assert len({round(o.angle_deg, 4) for o in outs[2:]}) == 3  # input-dependent


def test_streaming_split_equals_unrolled_from_the_third_frame(tmp_path):
    path = write_mean_model(tmp_path, stream=True)
    stream_model = load_model(path, SessionConfig())
    unrolled_model = load_model(path, SessionConfig(), stream=False)
    stream, unrolled = make_runner(stream_model), make_runner(unrolled_model)
    assert isinstance(stream, StreamingRunner)
    assert set(stream.state) == {"a_y", "b_y1", "b_y2"}
    w1, w2 = window_for(stream_model), window_for(unrolled_model)
    valid = []
    for f in frames(12):
        w1.push(f)
        w2.push(f)
        s = stream.infer(w1)
        stream.after_send(w1)
        u = unrolled.infer(w2)
        valid.append(s.valid)
        if s.valid:
            assert s.angle_deg == pytest.approx(u.angle_deg, abs=1e-4)
    assert valid == [False, False] + [True] * 10
    stream.reset()
    assert all(not v.any() for v in stream.state.values())
    assert not stream.infer(w1).valid


def test_ort_failure_becomes_inference_error(tmp_path):
    model = load_model(write_mean_model(tmp_path), SessionConfig())
    runner = make_runner(model)
    wrong = FrameWindow(3, FrameGeometry(height_px=8, width_px=8))
    for f in frames(3):
        wrong.push(f)
    with pytest.raises(InferenceError, match="unrolled graph"):
        runner.infer(wrong)

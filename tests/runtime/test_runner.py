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


# ---------------------------------------------------------------- the tail's frame-only part


SHIPPED_SPLITS = ["stlstm-edge.onnx", "stlstm-edge-ch2.int8.onnx"]


def shipped(name: str, tail_thread: bool):
    from stlstm.runtime.core.config import DEFAULT_MODEL_PATH

    return load_model(DEFAULT_MODEL_PATH.parent / name, SessionConfig(tail_thread=tail_thread))


def model_frames(model, n: int, seed: int = 3) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    c = model.contract
    return [
        rng.integers(0, 256, (c.input_height_px, c.input_width_px, 3), dtype=np.uint8)
        for _ in range(n)
    ]


def drive(runner: StreamingRunner, frames_: list[np.ndarray], reset_at: int = -1) -> list[float]:
    out = []
    for i, f in enumerate(frames_):
        if i == reset_at:
            runner.reset()
        out.append(runner.steer(f).angle_deg)
        runner.advance(f)
    return out


@pytest.mark.parametrize("name", SHIPPED_SPLITS)
def test_the_tail_thread_gives_the_same_steering_bit_for_bit(name):
    plain, threaded = shipped(name, False), shipped(name, True)
    assert plain.tail_parts is None and threaded.tail_parts is not None
    fs = model_frames(plain, 14)
    runner = StreamingRunner(threaded)
    try:
        got = drive(runner, fs, reset_at=9)  # a reset while the part may still run
        stats = runner.early_stats
    finally:
        runner.close()
    assert got == drive(StreamingRunner(plain), fs, reset_at=9)
    assert stats is not None and stats["runs"] == len(fs)


def test_a_part_the_thread_has_not_run_is_run_by_the_next_tail(monkeypatch):
    from stlstm.runtime import runner as runner_module

    # a thread that never gets the CPU (a busy machine): every part is run inline by the next tail
    monkeypatch.setattr(runner_module._EarlyWorker, "_serve", lambda self: None)
    plain, threaded = shipped(SHIPPED_SPLITS[0], False), shipped(SHIPPED_SPLITS[0], True)
    fs = model_frames(plain, 6)
    runner = StreamingRunner(threaded)
    assert drive(runner, fs) == drive(StreamingRunner(plain), fs)
    assert runner.early_stats == {"runs": 6, "inline": 5}  # the last one nobody needed yet


def test_a_part_still_running_is_stopped_and_run_inline(monkeypatch):
    import threading

    from stlstm.runtime import runner as runner_module

    started, release = threading.Event(), threading.Event()
    real_run = runner_module._EarlyWorker._run

    def slow_run(self, k, options=None):  # the thread's run blocks until it is told to stop
        if options is not None:
            started.set()
            while not options.terminate:
                release.wait(0.001)
            return False
        return real_run(self, k, options)

    monkeypatch.setattr(runner_module._EarlyWorker, "_run", slow_run)
    plain, threaded = shipped(SHIPPED_SPLITS[0], False), shipped(SHIPPED_SPLITS[0], True)
    fs = model_frames(plain, 5)
    runner = StreamingRunner(threaded)
    want = drive(StreamingRunner(plain), fs)
    got = []
    for f in fs:
        got.append(runner.steer(f).angle_deg)
        runner.advance(f)
        assert started.wait(5.0)  # the thread is inside its run when the next tail needs it
        started.clear()
    assert got == want
    assert runner.early_stats == {"runs": 5, "inline": 4}
    runner.close()


def test_a_failing_part_fails_the_next_tail(monkeypatch):
    from stlstm.runtime import runner as runner_module

    def failing_run(self, k, options=None):
        self._error = "bad column"
        return True

    monkeypatch.setattr(runner_module._EarlyWorker, "_run", failing_run)
    runner = StreamingRunner(shipped(SHIPPED_SPLITS[0], True))
    f = model_frames(runner_model := shipped(SHIPPED_SPLITS[0], False), 2)
    del runner_model
    runner.steer(f[0])
    runner.advance(f[0])
    runner.steer(f[1])
    with pytest.raises(InferenceError, match=r"frame-only part\): bad column"):
        runner.advance(f[1])
    runner.close()


def test_a_part_that_raises_something_else_fails_the_next_tail_and_the_thread_goes_on(
    monkeypatch,
):
    from stlstm.runtime import runner as runner_module

    calls = []
    real_run = runner_module._EarlyWorker._run

    def run_once_failing(self, k, options=None):
        calls.append(k)
        if len(calls) == 1:
            self._session = None  # run_with_iobinding on None: an AttributeError in the thread
        out = real_run(self, k, options)
        self._session = session
        return out

    model = shipped(SHIPPED_SPLITS[0], True)
    session = model.tail_parts[0]
    monkeypatch.setattr(runner_module._EarlyWorker, "_run", run_once_failing)
    runner = StreamingRunner(model)
    fs = model_frames(model, 4)
    runner.steer(fs[0])
    runner.advance(fs[0])
    runner.steer(fs[1])
    with pytest.raises(InferenceError, match="frame-only part\\): AttributeError"):
        runner.advance(fs[1])
    runner.reset()  # what Perception does; then the thread serves the next frames
    got = drive(runner, fs)
    runner.close()
    assert got == drive(StreamingRunner(shipped(SHIPPED_SPLITS[0], False)), fs)


def test_a_split_that_does_not_give_the_tails_outputs_is_refused(monkeypatch):
    from stlstm.runtime import model_file
    from stlstm.runtime.core.config import DEFAULT_MODEL_PATH
    from stlstm.runtime.core.contract import ContractError
    from stlstm.runtime.tail_split import split_tail

    other = DEFAULT_MODEL_PATH.parent / "stlstm-edge-ch2.stream_tail.onnx"  # same shapes
    other_parts = split_tail(other.read_bytes(), "frame_u8", str(other))

    monkeypatch.setattr(model_file, "split_tail", lambda *a, **k: other_parts)
    with pytest.raises(ContractError, match="--tail-thread: its split gives next_a_"):
        shipped(SHIPPED_SPLITS[0], True)

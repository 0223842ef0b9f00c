"""The abstract source (``runtime/sources/base.py``): pacing at the recorded rate or a given
one, no burst after a stall, frames checked for type and size, events drained in order."""

from __future__ import annotations

import time

import numpy as np
import pytest

from stlstm.runtime.sources.base import MAX_LAG_NS, EndOfSource, Frame, FrameSource, SourceError


class _Counter(FrameSource):
    """n frames 10 ms apart on their own clock (a recording)."""

    def __init__(self, n: int, rate_hz: float | None, shape=(4, 6, 3)) -> None:
        super().__init__("counter", rate_hz)
        self.n, self.i, self.shape = n, 0, shape

    def _read_internal(self, timeout_s: float) -> Frame | None:
        if self.i >= self.n:
            raise EndOfSource
        image = self._checked(np.zeros(self.shape, np.uint8), f"frame {self.i}")
        frame = Frame(index=self.i, t_ns=self.i * 10_000_000, image_rgb=image)
        self.i += 1
        return frame


def _read(source: FrameSource) -> Frame:
    frame = source.read(1.0)
    assert frame is not None
    return frame


def _read_all(source: FrameSource) -> list[Frame]:
    out: list[Frame] = []
    while True:
        try:
            frame = source.read(1.0)
        except EndOfSource:
            return out
        if frame is not None:
            out.append(frame)


def test_a_recording_plays_at_its_own_timestamps():
    start = time.monotonic_ns()
    frames = _read_all(_Counter(6, rate_hz=None))
    assert [f.index for f in frames] == list(range(6))
    assert time.monotonic_ns() - start >= 50_000_000  # 5 periods of 10 ms, never faster
    assert all(f.capture_ns >= start for f in frames)


def test_rate_zero_is_unpaced_and_not_realtime():
    source = _Counter(50, rate_hz=0)
    assert not source.realtime
    start = time.monotonic_ns()
    assert len(_read_all(source)) == 50
    assert time.monotonic_ns() - start < 50 * 10_000_000  # far below the recording's 0.5 s


def test_a_stalled_source_resumes_at_its_rate_instead_of_bursting():
    source = _Counter(3, rate_hz=100.0)
    assert _read(source).index == 0
    time.sleep(MAX_LAG_NS / 1e9 + 0.05)  # fell behind by more than the allowed lag
    t1 = time.monotonic_ns()
    assert _read(source).index == 1  # due at once: pacing restarted here
    assert _read(source).index == 2
    assert time.monotonic_ns() - t1 >= 9_000_000  # one period after the restart, not a burst


def test_a_frame_of_another_size_or_type_is_refused_naming_it():
    source = _Counter(2, rate_hz=0)
    _read(source)
    with pytest.raises(SourceError, match=r"frame 1: frame is 5x4 \(W x H\), expected 6x4"):
        source._checked(np.zeros((4, 5, 3), np.uint8), "frame 1")
    with pytest.raises(SourceError, match="expected an \\(H, W, 3\\) uint8 RGB frame"):
        source._checked(np.zeros((4, 6), np.float32), "frame 1")


def test_events_come_out_once_oldest_first():
    source = _Counter(1, rate_hz=0)
    source.post_event("info", "a")
    source.post_event("warning", "b")
    assert source.take_events() == [("info", "a"), ("warning", "b")]
    assert source.take_events() == []

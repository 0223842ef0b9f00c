"""Frame sources behind the abstract base, pacing, and the latest-frame mailbox."""

from __future__ import annotations

import math
import threading
import time

import cv2
import numpy as np
import pytest

from stlstm.runtime.core.config import SourceConfig
from stlstm.runtime.sources.files import (
    DriveSource,
    EndOfSource,
    Frame,
    FrameMailbox,
    FrameSource,
    ImageFolderSource,
    SourceError,
    SourceReader,
    VideoSource,
    camera_request,
    open_source,
)
from tests.fixtures_data import ch2_angle_rad, ch2_times_ns, write_ch2_fixture
from tests.onnx_fixtures import tiny_contract
from tests.runtime_helpers import level_frames, make_drive, read_frame, write_video


def read_all(source: FrameSource, timeout_s: float = 1.0) -> list[Frame]:
    out: list[Frame] = []
    with source:
        while True:
            try:
                frame = source.read(timeout_s)
            except EndOfSource:
                return out
            if frame is not None:
                out.append(frame)


def test_drive_source_plays_drives_in_order_with_continuous_time():
    a = make_drive(level_frames([10, 20, 30]), name="a")
    b = make_drive(level_frames([40, 50]), name="b")
    got = read_all(DriveSource([a, b], rate_hz=0))
    assert [f.index for f in got] == [0, 1, 2, 3, 4]
    assert [round(f.image_rgb.mean()) for f in got] == [10, 20, 30, 40, 50]
    assert [f.t_ns for f in got] == [i * 50_000_000 for i in range(5)]
    assert all(f.capture_ns > 0 for f in got)


def test_recorded_rate_paces_and_fast_does_not():
    drive = make_drive(level_frames([1] * 6, 8, 8), rate_hz=50.0)
    start = time.monotonic()
    read_all(DriveSource([drive]))
    assert time.monotonic() - start >= 0.09  # 5 periods of 20 ms at least
    source = DriveSource([drive], rate_hz=0)
    assert not source.realtime and DriveSource([drive]).realtime


def test_udacity_ch2_recording_plays_at_its_recorded_times(tmp_path):
    root = write_ch2_fixture(tmp_path, n_frames=6, gap_at=3, gap_s=0.3)
    source = open_source(SourceConfig(kind="udacity-ch2", path=str(root)), tiny_contract())
    assert source.realtime
    start = time.monotonic()
    got = read_all(source)
    recorded = np.array(ch2_times_ns(6, gap_at=3, gap_s=0.3))
    assert [f.t_ns for f in got] == (recorded - recorded[0]).tolist()
    assert time.monotonic() - start >= (recorded[-1] - recorded[0]) * 1e-9 - 0.01
    assert got[0].label_deg == pytest.approx(math.degrees(ch2_angle_rad(0)), abs=1e-4)


def test_read_times_out_while_the_next_frame_is_not_due():
    drive = make_drive(level_frames([1, 2], 8, 8), rate_hz=2.0)  # 0.5 s apart
    with DriveSource([drive]) as source:
        assert read_frame(source).index == 0
        assert source.read(0.05) is None  # frame 1 is due in ~0.5 s
        assert read_frame(source).index == 1


def test_drive_frame_of_the_wrong_size_names_the_frame():
    frames = level_frames([1, 2, 3], 16, 32)
    frames[2] = np.zeros((10, 32, 3), np.uint8)
    source = DriveSource([make_drive(frames, name="rec")], rate_hz=0)
    with pytest.raises(
        SourceError, match=r"rec.rec: frame 2: frame is 32x10 \(W x H\), expected 32x16"
    ):
        read_all(source)


def test_video_source_reads_an_mjpg_avi(tmp_path):
    path = tmp_path / "drive.avi"
    write_video(path, level_frames([30, 90, 150, 210], 48, 64), fps=25.0)
    source = VideoSource(path, rate_hz=0)
    assert source.recorded_rate_hz == pytest.approx(25.0)
    got = read_all(source)
    assert len(got) == 4 and got[1].t_ns == 40_000_000
    assert [
        abs(f.image_rgb.mean() - lvl) < 6 for f, lvl in zip(got, [30, 90, 150, 210], strict=False)
    ] == [True] * 4


def test_video_errors(tmp_path):
    with pytest.raises(SourceError, match="not found"):
        VideoSource(tmp_path / "none.avi")
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"not a video at all" * 10)
    with pytest.raises(SourceError, match=r"bad.avi"):
        read_all(VideoSource(bad, rate_hz=0))


def test_image_folder_in_name_order_and_its_errors(tmp_path):
    for i, lvl in enumerate([200, 50, 120]):
        cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), np.full((20, 40, 3), lvl, np.uint8))
    (tmp_path / "notes.txt").write_text("ignored")
    got = read_all(ImageFolderSource(tmp_path, recorded_rate_hz=10.0, rate_hz=0))
    assert [int(f.image_rgb.mean()) for f in got] == [200, 50, 120]
    assert got[2].t_ns == 200_000_000
    (tmp_path / "f003.png").write_bytes(b"\x89PNG broken")
    with pytest.raises(SourceError, match=r"f003.png: cannot decode"):
        read_all(ImageFolderSource(tmp_path, 10.0, rate_hz=0))
    (tmp_path / "f003.png").unlink()
    cv2.imwrite(str(tmp_path / "f004.png"), np.zeros((21, 40, 3), np.uint8))
    with pytest.raises(SourceError, match=r"f004.png: frame is 40x21"):
        read_all(ImageFolderSource(tmp_path, 10.0, rate_hz=0))
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="no image files"):
        ImageFolderSource(tmp_path / "empty", 10.0)


def test_camera_is_asked_for_the_size_that_crops_to_the_model():
    assert camera_request(160, 320, 0.25, 0.0) == (320, 213)
    assert camera_request(66, 200, 0.0, 0.0) == (200, 66)


def test_open_source_gives_the_synthetic_drive_by_default():
    source = open_source(SourceConfig(synthetic_frames=3, rate_hz=0), tiny_contract())
    got = read_all(source)
    assert len(got) == 3 and got[0].image_rgb.shape == (160, 320, 3)
    assert np.isfinite(got[0].label_deg)


def _frame(i: int) -> Frame:
    return Frame(i, i, np.zeros((2, 2, 3), np.uint8))


def test_mailbox_latest_wins_and_counts_drops():
    box = FrameMailbox()
    for i in range(4):
        box.put(_frame(i))
    assert read_frame(box, 0.0).index == 3 and box.dropped == 3
    assert box.get(0.01) is None
    box.put(_frame(9))
    box.close()
    assert read_frame(box, 0.0).index == 9  # the last frame still comes out
    with pytest.raises(EndOfSource):
        box.get(0.0)


def test_lossless_mailbox_waits_instead_of_dropping():
    box = FrameMailbox(lossless=True)
    box.put(_frame(0))
    done = threading.Event()

    def put_one() -> None:
        box.put(_frame(1))
        done.set()

    threading.Thread(target=put_one, daemon=True).start()
    assert not done.wait(0.05)  # blocked: the slot is full
    assert read_frame(box).index == 0
    assert done.wait(1.0) and read_frame(box).index == 1 and box.dropped == 0


def test_mailbox_hands_a_source_error_to_the_reader_of_it():
    box = FrameMailbox()
    box.close(SourceError("x.png: cannot decode"))
    with pytest.raises(SourceError, match=r"x.png"):
        box.get(0.0)


def test_source_reader_thread_reads_everything_of_an_unpaced_source():
    drive = make_drive(level_frames(list(range(30)), 8, 8))
    got = []
    with DriveSource([drive], rate_hz=0) as source, SourceReader(source) as reader:
        while True:
            try:
                frame = reader.mailbox.get(1.0)
            except EndOfSource:
                break
            if frame is not None:
                got.append(frame.index)
                time.sleep(0.001)
    assert got == list(range(30)) and reader.mailbox.dropped == 0

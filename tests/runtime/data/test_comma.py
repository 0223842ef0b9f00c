"""Tests of the comma.ai HDF5 loader (stlstm.runtime.data.comma), on a tiny fixture."""

from __future__ import annotations

import pickle
from pathlib import Path

import h5py
import numpy as np
import pytest

from stlstm.runtime.core.angle import STEERING_WHEEL
from stlstm.runtime.data import comma
from stlstm.runtime.data.base import DataError
from stlstm.runtime.data.comma import CommaFrameReader, _OpenFiles, close_drives, load_comma
from tests.fixtures_data import comma_frame_value, write_comma_fixture


def test_alignment_through_cam1_ptr(tmp_path: Path) -> None:
    (drive,) = load_comma(write_comma_fixture(tmp_path, n_frames=10))
    assert len(drive) == 10
    # Frame k's 5 log rows have 2k - 10 + {0, .1, .2, .3, .4}: mean 2k - 9.8.
    np.testing.assert_allclose(drive.steering_deg, 2.0 * np.arange(10) - 9.8, atol=1e-5)
    # Time of frame k = its first log row: 1000 s + k * 50 ms.
    np.testing.assert_array_equal(drive.timestamps_ns, 1000 * 10**9 + np.arange(10) * 50_000_000)
    assert drive.rate_hz == pytest.approx(20.0)
    close_drives([drive])


def test_label_is_the_steering_wheel_angle_as_logged(tmp_path: Path) -> None:
    """comma.ai logs the steering-wheel angle in degrees, positive = left: kept as it is (the
    fixture's frame 9 steers left by 8.2 deg, frame 0 right by 9.8 deg)."""
    (drive,) = load_comma(write_comma_fixture(tmp_path, n_frames=10))
    assert drive.steering_quantity == STEERING_WHEEL
    assert drive.steering_deg[9] == pytest.approx(8.2) and drive.steering_deg[0] < 0
    close_drives([drive])


def test_frame_transposed_chw_to_hwc(tmp_path: Path) -> None:
    (drive,) = load_comma(write_comma_fixture(tmp_path, n_frames=6))
    f = drive.read_frame(4)
    assert f.shape == (160, 320, 3) and f.dtype == np.uint8 and f.flags.c_contiguous
    assert [int(f[50, 50, c]) for c in range(3)] == [comma_frame_value(4, c) for c in range(3)]
    assert f[0, 1, 0] == 255 and f[1, 0, 0] != 255  # row 0, col 1: height and width not swapped
    close_drives([drive])


def test_single_camera_file_path(tmp_path: Path) -> None:
    root = write_comma_fixture(tmp_path, n_frames=5, name="a")
    write_comma_fixture(tmp_path, n_frames=7, name="b")
    assert [len(d) for d in load_comma(root)] == [5, 7]
    (only_b,) = load_comma(root / "camera" / "b.h5")
    assert len(only_b) == 7 and "b" in only_b.name


def test_frames_without_log_rows_dropped_and_split(tmp_path: Path) -> None:
    drives = load_comma(write_comma_fixture(tmp_path, n_frames=10, skip_frames=(0, 4, 5)))
    assert [len(d) for d in drives] == [3, 4]  # frames 1-3 and 6-9
    assert int(drives[1].read_frame(0)[50, 50, 0]) == comma_frame_value(6, 0)
    assert drives[1].steering_deg[0] == pytest.approx(2.0 * 6 - 9.8)


def test_no_times_uses_frame_rate(tmp_path: Path) -> None:
    (drive,) = load_comma(write_comma_fixture(tmp_path, n_frames=4, with_times=False))
    np.testing.assert_array_equal(drive.timestamps_ns, np.arange(4) * 50_000_000)


def test_streaming_reads_one_frame_at_a_time(tmp_path: Path, monkeypatch) -> None:
    """read_frame reads X[k] only: never the whole dataset, and the Drive holds no frames."""
    (drive,) = load_comma(write_comma_fixture(tmp_path, n_frames=8))
    reader = drive.read_frame
    assert isinstance(reader, CommaFrameReader)
    held = [v for v in vars(reader).values() if isinstance(v, np.ndarray)]
    assert all(a.ndim == 1 and a.dtype == np.int64 for a in held)  # frame indices only
    selections = []
    original = h5py.Dataset.__getitem__

    def spy(self, args, *rest, **kw):
        if self.name == "/X":
            selections.append(args)
        return original(self, args, *rest, **kw)

    monkeypatch.setattr(h5py.Dataset, "__getitem__", spy)
    for i in (3, 0, 7):
        drive.read_frame(i)
    assert selections == [3, 0, 7]
    close_drives([drive])


def test_reader_pickles_without_file_handle(tmp_path: Path) -> None:
    (drive,) = load_comma(write_comma_fixture(tmp_path, n_frames=3))
    first = drive.read_frame(2)
    clone = pickle.loads(pickle.dumps(drive.read_frame))
    np.testing.assert_array_equal(clone(2), first)
    clone.close()
    close_drives([drive])


# --- bad input -----------------------------------------------------------------------------
def test_missing_log_file(tmp_path: Path) -> None:
    root = write_comma_fixture(tmp_path, n_frames=3)
    (root / "log" / "tiny.h5").unlink()
    with pytest.raises(DataError, match=r"camera/tiny.h5: log file not found .*log/tiny.h5"):
        load_comma(root)


def test_not_a_dataset(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"not a comma.ai dataset"):
        load_comma(tmp_path)


def test_camera_without_x(tmp_path: Path) -> None:
    root = write_comma_fixture(tmp_path, n_frames=3)
    with h5py.File(root / "camera" / "tiny.h5", "w") as f:
        f.create_dataset("Y", data=np.zeros(3))
    with pytest.raises(DataError, match=r"camera/tiny.h5: no dataset 'X'"):
        load_comma(root)


def test_camera_wrong_frame_size(tmp_path: Path) -> None:
    root = write_comma_fixture(tmp_path, n_frames=3)
    with h5py.File(root / "camera" / "tiny.h5", "w") as f:
        f.create_dataset("X", data=np.zeros((3, 3, 80, 160), np.uint8))
    with pytest.raises(DataError, match=r"tiny.h5: X: expected uint8 N x 3 x 160 x 320"):
        load_comma(root)


def test_log_without_cam1_ptr(tmp_path: Path) -> None:
    root = write_comma_fixture(tmp_path, n_frames=3)
    with h5py.File(root / "log" / "tiny.h5", "a") as f:
        del f["cam1_ptr"]
    with pytest.raises(DataError, match=r"log/tiny.h5: no dataset 'cam1_ptr'"):
        load_comma(root)


def test_nan_steering_names_row(tmp_path: Path) -> None:
    root = write_comma_fixture(tmp_path, n_frames=3)
    with h5py.File(root / "log" / "tiny.h5", "a") as f:
        f["steering_angle"][7] = np.nan
    with pytest.raises(DataError, match=r"log/tiny.h5: steering_angle: row 7: expected a finite"):
        load_comma(root)


def test_corrupt_h5(tmp_path: Path) -> None:
    root = write_comma_fixture(tmp_path, n_frames=3)
    (root / "camera" / "tiny.h5").write_bytes(b"garbage")
    with pytest.raises(DataError, match=r"camera/tiny.h5: cannot open camera file"):
        load_comma(root)


def test_log_pointing_nowhere(tmp_path: Path) -> None:
    root = write_comma_fixture(tmp_path, n_frames=3)
    with h5py.File(root / "log" / "tiny.h5", "a") as f:
        f["cam1_ptr"][:] = 99.0
    with pytest.raises(DataError, match=r"no cam1_ptr row points at a frame"):
        load_comma(root)


def test_open_camera_files_are_bounded_per_process(tmp_path: Path, monkeypatch) -> None:
    """Many camera files: at most MAX_OPEN_CAMERA_FILES stay open, least recently read closed
    first, a closed one reopens on its next read, and the Drives of one file share a handle."""
    files = _OpenFiles(limit=2)
    monkeypatch.setattr(comma, "OPEN_CAMERA_FILES", files)
    for name in ("a", "b", "c"):
        write_comma_fixture(tmp_path, n_frames=6, name=name, skip_frames=(3,))
    drives = load_comma(tmp_path)
    assert len(drives) == 6  # each file split in two at the frame without a log row
    first = {d.name: d.read_frame(0) for d in drives}
    assert [p.stem for p in files.open_paths()] == ["b", "c"]  # "a" was evicted
    np.testing.assert_array_equal(drives[0].read_frame(0), first[drives[0].name])  # reopened
    assert [p.stem for p in files.open_paths()] == ["c", "a"]
    close_drives(drives)
    assert files.open_paths() == []


def test_timestamps_in_milliseconds_are_refused_at_load(tmp_path: Path) -> None:
    # times in ms read as seconds: 0.02 Hz, accepted until an export refused the trained model
    root = write_comma_fixture(tmp_path)
    with h5py.File(root / "log" / "tiny.h5", "r+") as f:
        f["times"][...] = f["times"][...] * 1000.0
    with pytest.raises(
        DataError,
        match=r"tiny\.h5 .*frame rate 0\.02 Hz from its timestamps, "
        r"allowed a number in \[0\.1, 200\] Hz",
    ):
        load_comma(root)

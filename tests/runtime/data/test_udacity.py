"""Tests of the Udacity simulator loader (stlstm.runtime.data.udacity), on a tiny fixture."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from stlstm.runtime.core.angle import ROAD_WHEEL
from stlstm.runtime.data.base import DataError
from stlstm.runtime.data.udacity import UdacityConfig, image_time_ns, load_udacity
from tests.fixtures_data import (
    udacity_file_name,
    udacity_frame_level,
    write_udacity_fixture,
)


def _rewrite_field(csv_path: Path, row: int, col: int, value: str) -> None:
    lines = csv_path.read_text().splitlines()
    fields = lines[row].split(", ")
    fields[col] = value
    lines[row] = ", ".join(fields)
    csv_path.write_text("\n".join(lines) + "\n")


def test_quirks_windows_paths_spaces_side_files(tmp_path: Path) -> None:
    csv_path = write_udacity_fixture(tmp_path, n_frames=8)
    text = csv_path.read_text()
    assert "C:\\" in text and ", " in text  # the fixture has the quirks under test
    assert not list((tmp_path / "IMG").glob("left_*"))
    (drive,) = load_udacity(csv_path)
    assert len(drive) == 8
    assert (drive.frame_height_px, drive.frame_width_px) == (160, 320)
    frame = drive.read_frame(5)
    assert frame.shape == (160, 320, 3) and frame.dtype == np.uint8
    assert abs(float(frame.mean()) - udacity_frame_level(5)) < 3


def test_folder_path_accepted(tmp_path: Path) -> None:
    write_udacity_fixture(tmp_path, n_frames=4)
    assert len(load_udacity(tmp_path)[0]) == 4


def test_steering_is_the_road_wheel_angle_positive_left(tmp_path: Path) -> None:
    """The simulator's +-1 is +-25 deg of road-wheel angle, positive = right: the loader gives
    degrees, positive = left (negated), and says the quantity."""
    (drive,) = load_udacity(write_udacity_fixture(tmp_path, n_frames=5))  # raw -1 .. +1
    assert drive.steering_deg.dtype == np.float32
    np.testing.assert_allclose(drive.steering_deg, [25.0, 12.5, 0.0, -12.5, -25.0], atol=1e-4)
    assert drive.steering_quantity == ROAD_WHEEL
    (half,) = load_udacity(tmp_path, UdacityConfig(steering_full_scale_deg=10.0))
    assert half.steering_deg[0] == pytest.approx(10.0)


def test_a_left_bend_is_positive(tmp_path: Path) -> None:
    """A simulator row steering left (negative in its CSV) is a positive label."""
    csv_path = write_udacity_fixture(tmp_path, n_frames=4)
    _rewrite_field(csv_path, 2, 3, "-0.4")  # the simulator's left turn of 10 deg
    (drive,) = load_udacity(csv_path)
    assert drive.steering_deg[2] == pytest.approx(10.0)


def test_timestamps_and_rate_from_file_names(tmp_path: Path) -> None:
    (drive,) = load_udacity(write_udacity_fixture(tmp_path, n_frames=6))
    assert drive.timestamps_ns.dtype == np.int64
    np.testing.assert_array_equal(np.diff(drive.timestamps_ns), 75_000_000)
    assert drive.rate_hz == pytest.approx(1000 / 75)
    assert image_time_ns("center_2024_01_31_22_05_51_453.jpg") % 10**9 == 453_000_000
    assert image_time_ns("center_1970_01_01_00_00_01_002.jpg") == 1_002_000_000


def test_gap_splits_drives(tmp_path: Path) -> None:
    drives = load_udacity(write_udacity_fixture(tmp_path, n_frames=10, gap_at=4))
    assert [len(d) for d in drives] == [4, 6]
    assert drives[0].name != drives[1].name
    assert abs(float(drives[1].read_frame(0).mean()) - udacity_frame_level(4)) < 3


def test_time_going_backwards_splits(tmp_path: Path) -> None:
    csv_path = write_udacity_fixture(tmp_path, n_frames=6)
    lines = csv_path.read_text().splitlines()
    csv_path.write_text("\n".join(lines[3:] + lines[:3]) + "\n")  # a later recording first
    drives = load_udacity(csv_path)
    assert [len(d) for d in drives] == [3, 3]
    assert all((np.diff(d.timestamps_ns) > 0).all() for d in drives)


def test_a_frame_listed_twice_is_named(tmp_path: Path) -> None:
    # it used to start a new drive at the repeated row, exit 0 (the README says one line)
    csv_path = write_udacity_fixture(tmp_path, n_frames=6)
    lines = csv_path.read_text().splitlines()
    csv_path.write_text("\n".join([*lines[:4], lines[2], *lines[4:]]) + "\n")
    with pytest.raises(DataError, match=r"driving_log\.csv: row 5: timestamp \d+ already at row 3"):
        load_udacity(csv_path)


def test_small_gap_does_not_split(tmp_path: Path) -> None:
    drives = load_udacity(write_udacity_fixture(tmp_path, n_frames=6, gap_at=3, gap_s=0.5))
    assert [len(d) for d in drives] == [6]


def test_header_row_skipped(tmp_path: Path) -> None:
    csv_path = write_udacity_fixture(tmp_path, n_frames=4)
    header = "center,left,right,steering,throttle,brake,speed\n"
    csv_path.write_text(header + csv_path.read_text())
    assert len(load_udacity(csv_path)[0]) == 4


def test_frames_read_lazily(tmp_path: Path) -> None:
    csv_path = write_udacity_fixture(tmp_path, n_frames=4)
    (drive,) = load_udacity(csv_path)
    (tmp_path / "IMG" / udacity_file_name(2 * 75)).write_bytes(b"not a jpeg")
    drive.read_frame(1)  # other frames still fine: nothing was decoded at load time
    with pytest.raises(DataError, match=r"center_.*\.jpg: cannot decode the image"):
        drive.read_frame(2)


# --- bad input: one clear DataError naming the file and row -------------------------------
def test_missing_csv(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"driving_log.csv"):
        load_udacity(tmp_path)


def test_missing_image_names_row(tmp_path: Path) -> None:
    csv_path = write_udacity_fixture(tmp_path, n_frames=5)
    (tmp_path / "IMG" / udacity_file_name(3 * 75)).unlink()
    with pytest.raises(DataError, match=r"driving_log.csv: row 4, field center: image not found"):
        load_udacity(csv_path)


def test_nan_steering_names_row(tmp_path: Path) -> None:
    csv_path = write_udacity_fixture(tmp_path, n_frames=5)
    _rewrite_field(csv_path, 2, 3, "nan")
    with pytest.raises(DataError, match=r"driving_log.csv: row 3, field steering: .*'nan'"):
        load_udacity(csv_path)


def test_non_numeric_steering_names_row(tmp_path: Path) -> None:
    csv_path = write_udacity_fixture(tmp_path, n_frames=5)
    _rewrite_field(csv_path, 0, 3, "left")
    with pytest.raises(DataError, match=r"row 1, field steering: expected a number, found 'left'"):
        load_udacity(csv_path)


def test_out_of_range_steering(tmp_path: Path) -> None:
    csv_path = write_udacity_fixture(tmp_path, n_frames=5)
    _rewrite_field(csv_path, 1, 3, "1.7")
    with pytest.raises(DataError, match=r"row 2, field steering: expected a finite value"):
        load_udacity(csv_path)


def test_wrong_column_count_names_row(tmp_path: Path) -> None:
    csv_path = write_udacity_fixture(tmp_path, n_frames=5)
    lines = csv_path.read_text().splitlines()
    lines[4] = lines[4].rsplit(", ", 1)[0]
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"driving_log.csv: row 5: expected 7 columns .*found 6"):
        load_udacity(csv_path)


def test_bad_file_name(tmp_path: Path) -> None:
    csv_path = write_udacity_fixture(tmp_path, n_frames=3)
    _rewrite_field(csv_path, 1, 0, r"C:\x\IMG\frame_0001.jpg")
    with pytest.raises(DataError, match=r"row 2, field center: expected center_YYYY"):
        load_udacity(csv_path)


def test_wrong_image_size_on_read(tmp_path: Path) -> None:
    (drive,) = load_udacity(write_udacity_fixture(tmp_path, n_frames=3))
    path = tmp_path / "IMG" / udacity_file_name(75)
    cv2.imwrite(str(path), np.zeros((100, 200, 3), np.uint8))
    with pytest.raises(DataError, match=r"center_.*\.jpg: expected a 320x160 image, found 200x100"):
        drive.read_frame(1)

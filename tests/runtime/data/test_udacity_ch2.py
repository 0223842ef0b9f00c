"""Tests of the Udacity challenge-2 loader (stlstm.runtime.data.udacity_ch2), on tiny fixtures."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from stlstm.models.clips import clip_refs
from stlstm.runtime.core.angle import STEERING_WHEEL
from stlstm.runtime.data.base import DataError
from stlstm.runtime.data.spec import load_drives, parse_data_spec
from stlstm.runtime.data.udacity_ch2 import load_udacity_ch2
from tests.fixtures_data import (
    ch2_angle_rad,
    ch2_times_ns,
    udacity_frame_level,
    write_ch2_fixture,
)

FORMATS = ("challenge", "interpolated")


def _label_file(root: Path) -> Path:
    return next(
        p for p in (root / "CH2_final_evaluation.csv", root / "interpolated.csv") if p.is_file()
    )


def _set_field(csv_path: Path, line: int, column: str, value: str) -> None:
    """Replace ``column`` of 1-based ``line`` (the header is line 1)."""
    lines = csv_path.read_text().splitlines()
    header = lines[0].split(",")
    fields = lines[line - 1].split(",")
    fields[header.index(column)] = value
    lines[line - 1] = ",".join(fields)
    csv_path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("fmt", FORMATS)
def test_radians_become_degrees_positive_left(tmp_path: Path, fmt: str) -> None:
    (drive,) = load_udacity_ch2(write_ch2_fixture(tmp_path, 12, fmt))
    expected = [math.degrees(ch2_angle_rad(i)) for i in range(12)]
    np.testing.assert_allclose(drive.steering_deg, expected, rtol=1e-6, atol=1e-4)
    assert drive.steering_deg.dtype == np.float32
    assert drive.steering_quantity == STEERING_WHEEL
    # Row 11 steers left by 0.5 rad: +28.6 deg; row 0 right by 0.3 rad: -17.2 deg.
    assert drive.steering_deg[11] == pytest.approx(28.6479, abs=1e-3)
    assert drive.steering_deg[0] == pytest.approx(-17.1887, abs=1e-3)


@pytest.mark.parametrize("fmt", FORMATS)
def test_time_and_rate_from_the_timestamps(tmp_path: Path, fmt: str) -> None:
    (drive,) = load_udacity_ch2(write_ch2_fixture(tmp_path, 12, fmt))
    np.testing.assert_array_equal(drive.timestamps_ns, ch2_times_ns(12))
    assert drive.rate_hz == pytest.approx(20.0, rel=0.06)
    assert len(clip_refs([drive], 3)) == 10  # 48.6 / 51.4 ms jitter is no gap


def test_both_formats_give_the_same_drive(tmp_path: Path) -> None:
    (a,) = load_udacity_ch2(write_ch2_fixture(tmp_path / "a", 9, "challenge"))
    (b,) = load_udacity_ch2(write_ch2_fixture(tmp_path / "b", 9, "interpolated"))
    np.testing.assert_array_equal(a.timestamps_ns, b.timestamps_ns)
    np.testing.assert_array_equal(a.steering_deg, b.steering_deg)
    np.testing.assert_array_equal(a.read_frame(4), b.read_frame(4))


def test_interpolated_keeps_only_the_centre_camera(tmp_path: Path) -> None:
    root = write_ch2_fixture(tmp_path, 6, "interpolated")
    assert sum("left_camera" in line for line in (root / "interpolated.csv").open()) == 6
    (drive,) = load_udacity_ch2(root)
    assert len(drive) == 6  # 18 rows, 6 of them centre


@pytest.mark.parametrize("size_wh", [(640, 480), (320, 240), (200, 66)])
def test_any_frame_size(tmp_path: Path, size_wh: tuple[int, int]) -> None:
    (drive,) = load_udacity_ch2(write_ch2_fixture(tmp_path, 5, size_wh=size_wh))
    assert (drive.frame_width_px, drive.frame_height_px) == size_wh
    frame = drive.read_frame(3)
    assert frame.shape == (size_wh[1], size_wh[0], 3) and frame.dtype == np.uint8
    assert abs(float(frame.mean()) - udacity_frame_level(3)) < 3


def test_a_frame_of_another_size_is_named(tmp_path: Path) -> None:
    root = write_ch2_fixture(tmp_path, 5)
    odd = root / "center" / f"{ch2_times_ns(5)[2]}.jpg"
    cv2.imwrite(str(odd), np.zeros((480, 640, 3), np.uint8))
    (drive,) = load_udacity_ch2(root)
    with pytest.raises(DataError, match=rf"{odd.name}: image is 640x480, expected 320x240"):
        drive.read_frame(2)


@pytest.mark.parametrize("fmt", FORMATS)
def test_gap_splits_drives(tmp_path: Path, fmt: str) -> None:
    drives = load_udacity_ch2(write_ch2_fixture(tmp_path, 10, fmt, gap_at=6, gap_s=2.0))
    assert [len(d) for d in drives] == [6, 4]
    assert drives[1].steering_deg[0] == pytest.approx(math.degrees(ch2_angle_rad(6)), abs=1e-4)
    assert abs(float(drives[1].read_frame(0).mean()) - udacity_frame_level(6)) < 3
    if fmt == "challenge":  # frame 6 is line 8 (the header is line 1)
        assert drives[1].source.endswith("CH2_final_evaluation.csv rows 8-11")


def test_short_gap_stays_one_drive_but_no_clip_crosses_it(tmp_path: Path) -> None:
    (drive,) = load_udacity_ch2(write_ch2_fixture(tmp_path, 10, gap_at=5, gap_s=0.3))
    refs = clip_refs([drive], 3)
    assert all(not (r.end - 2 < 5 <= r.end) for r in refs)  # 6 clips: 3 before, 3 after
    assert len(refs) == 6


def test_time_going_backwards_starts_a_new_drive(tmp_path: Path) -> None:
    root = write_ch2_fixture(tmp_path, 8)
    csv_path = root / "CH2_final_evaluation.csv"
    lines = csv_path.read_text().splitlines()
    csv_path.write_text("\n".join([lines[0], *lines[5:], *lines[1:5]]) + "\n")
    assert [len(d) for d in load_udacity_ch2(root)] == [4, 4]


@pytest.mark.parametrize(
    ("fmt", "column", "value", "message"),
    [
        (
            "challenge",
            "steering_angle",
            "abc",
            r"field steering_angle: expected a number, found 'abc'",
        ),
        ("challenge", "steering_angle", "nan", r"field steering_angle: expected a finite number"),
        ("challenge", "steering_angle", "30.0", r"field steering_angle: expected a steering-wheel"),
        ("challenge", "frame_id", "12x", r"field frame_id: expected an integer"),
        ("interpolated", "angle", "", r"field angle: expected a number"),
        ("interpolated", "timestamp", "-5", r"field timestamp: expected a positive"),
    ],
)
def test_bad_rows_are_named_by_file_and_row(tmp_path: Path, fmt, column, value, message) -> None:
    root = write_ch2_fixture(tmp_path, 6, fmt)
    csv_path = _label_file(root)
    line = 4 if fmt == "challenge" else 6  # interpolated: line 6 is frame 1's centre camera
    _set_field(csv_path, line, column, value)
    with pytest.raises(DataError, match=rf"{csv_path.name}: row {line}, {message}"):
        load_udacity_ch2(root)


def test_missing_image_is_named(tmp_path: Path) -> None:
    root = write_ch2_fixture(tmp_path, 6)
    gone = root / "center" / f"{ch2_times_ns(6)[3]}.jpg"
    gone.unlink()
    with pytest.raises(DataError, match=rf"row 5, field frame_id: image not found: .*{gone.name}"):
        load_udacity_ch2(root)


@pytest.mark.parametrize("cut", ["empty", "truncated"])
def test_an_empty_or_cut_frame_is_named_when_read(tmp_path: Path, cut: str) -> None:
    # cv2.imread gave grey rows for a cut JPEG and an OpenCV assertion for an empty one
    root = write_ch2_fixture(tmp_path, 6)
    victim = root / "center" / f"{ch2_times_ns(6)[3]}.jpg"
    data = victim.read_bytes()
    victim.write_bytes(b"" if cut == "empty" else data[: len(data) // 2])
    drive = load_udacity_ch2(root)[0]
    drive.read_frame(2)  # the others are fine
    why = "empty image file" if cut == "empty" else "JPEG cut short"
    with pytest.raises(DataError, match=rf"{victim.name}: {why}"):
        drive.read_frame(3)


def test_wrong_column_count_and_header(tmp_path: Path) -> None:
    root = write_ch2_fixture(tmp_path, 6)
    csv_path = root / "CH2_final_evaluation.csv"
    lines = csv_path.read_text().splitlines()
    lines[2] += ",extra"
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(
        DataError,
        match=r"row 3: expected 3 columns \(frame_id,steering_angle,"
        r"public\), found 4",
    ):
        load_udacity_ch2(root)
    csv_path.write_text("time,steer\n1,0.1\n")
    with pytest.raises(DataError, match=r"row 1: expected the header frame_id,steering_angle"):
        load_udacity_ch2(csv_path)


def test_duplicate_timestamp_is_a_bad_row(tmp_path: Path) -> None:
    root = write_ch2_fixture(tmp_path, 6)
    csv_path = root / "CH2_final_evaluation.csv"
    lines = csv_path.read_text().splitlines()
    lines.insert(4, lines[2])
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"row 5: timestamp \d+ already at row 3"):
        load_udacity_ch2(root)


def test_label_file_resolution(tmp_path: Path) -> None:
    root = write_ch2_fixture(tmp_path, 5)
    assert len(load_udacity_ch2(root / "CH2_final_evaluation.csv")[0]) == 5  # the CSV itself
    (root / "CH2_final_evaluation.csv").rename(root / "labels.csv")  # any name, known header
    assert len(load_udacity_ch2(root)[0]) == 5
    write_ch2_fixture(tmp_path, 5, "interpolated")
    (root / "labels.csv").rename(root / "CH2_final_evaluation.csv")
    with pytest.raises(DataError, match=r"both interpolated.csv and CH2_final_evaluation.csv"):
        load_udacity_ch2(root)
    with pytest.raises(DataError, match="no such folder"):
        load_udacity_ch2(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match=r"expected one label file .*found none"):
        load_udacity_ch2(empty)


def test_data_spec(tmp_path: Path) -> None:
    root = write_ch2_fixture(tmp_path, 7, "interpolated")
    spec = parse_data_spec(f"udacity-ch2:{root}")
    assert (spec.kind, spec.path) == ("udacity-ch2", str(root))
    assert str(spec) == f"udacity-ch2:{root}"
    (drive,) = load_drives(spec)
    assert len(drive) == 7 and drive.steering_quantity == STEERING_WHEEL

"""Image files read whole or refused: a JPEG cut short is an error naming the file, not a frame
whose lower part libjpeg fills with grey."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stlstm.runtime.data.base import DataError
from stlstm.runtime.data.imagefile import incomplete_reason, read_image_rgb
from stlstm.runtime.data.udacity import load_udacity
from tests.fixtures_data import write_udacity_fixture


def textured(h: int = 160, w: int = 320) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_a_whole_jpeg_and_png_read_back_as_rgb(tmp_path):
    img = textured()
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    assert np.array_equal(read_image_rgb(tmp_path / "a.png"), img)  # lossless, RGB order
    cv2.imwrite(str(tmp_path / "a.jpg"), img)
    assert read_image_rgb(tmp_path / "a.jpg").shape == (160, 320, 3)


def test_a_jpeg_cut_to_a_third_is_refused_though_opencv_decodes_it(tmp_path):
    path = tmp_path / "cut.jpg"
    cv2.imwrite(str(path), textured())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    assert cv2.imread(str(path)) is not None  # libjpeg: "premature end", grey rows, no error
    with pytest.raises(DataError, match=r"cut\.jpg: JPEG cut short .*premature end"):
        read_image_rgb(path)


def test_a_cut_png_and_garbage_are_refused(tmp_path):
    path = tmp_path / "cut.png"
    cv2.imwrite(str(path), textured())
    path.write_bytes(path.read_bytes()[:-20])
    with pytest.raises(DataError, match=r"cut.png: PNG cut short"):
        read_image_rgb(path)
    (tmp_path / "junk.jpg").write_bytes(b"not an image")
    with pytest.raises(DataError, match=r"junk.jpg: cannot decode"):
        read_image_rgb(tmp_path / "junk.jpg")
    with pytest.raises(DataError, match=r"none.jpg: cannot read image"):
        read_image_rgb(tmp_path / "none.jpg")
    assert incomplete_reason(b"\xff\xd8\xff\xe0 no scan") is not None


def test_an_empty_image_file_is_named_not_an_opencv_assertion(tmp_path):
    (tmp_path / "zero.jpg").write_bytes(b"")
    with pytest.raises(DataError, match=r"zero\.jpg: empty image file \(0 bytes\)"):
        read_image_rgb(tmp_path / "zero.jpg")


def test_a_udacity_drive_with_a_cut_frame_names_the_file(tmp_path):
    csv = write_udacity_fixture(tmp_path, n_frames=6)
    victim = sorted((tmp_path / "IMG").glob("center_*.jpg"))[3]
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) * 2 // 3])
    drive = load_udacity(csv)[0]
    drive.read_frame(2)  # the others are fine
    with pytest.raises(DataError, match=f"{victim.name}: JPEG cut short"):
        drive.read_frame(3)

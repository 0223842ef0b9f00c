"""preprocess_frame: the crop, the resize, the colour order and the in-place write, on frames whose
expected result is computed here from the definition (rows kept, pixel means), not from the
function itself; bad frames are one-line FrameErrors."""

from __future__ import annotations

import numpy as np
import pytest

from stlstm.runtime.core.preprocess import FrameError, FrameGeometry, preprocess_frame
from tests.onnx_fixtures import tiny_contract


def _row_coded(height: int, width: int) -> np.ndarray:
    """A frame whose every pixel of row r is (r, 100, 200): the rows kept can be read back."""
    frame = np.empty((height, width, 3), np.uint8)
    frame[:, :, 0] = np.arange(height, dtype=np.uint8)[:, None]
    frame[:, :, 1], frame[:, :, 2] = 100, 200
    return frame


def test_the_crop_keeps_the_rows_between_the_fractions_of_the_height():
    frame = _row_coded(40, 8)
    geom = FrameGeometry(height_px=20, width_px=8, crop_top_frac=0.25, crop_bottom_frac=0.25)
    out = preprocess_frame(frame, geom)
    assert out.shape == (20, 8, 3) and out.dtype == np.uint8
    assert out[:, 0, 0].tolist() == list(range(10, 30))  # rows 10..29 of 40: same size, no resize


def test_the_resize_averages_the_area_to_the_model_size():
    frame = np.zeros((4, 4, 3), np.uint8)
    frame[:2, :2] = 200  # top-left quarter bright
    out = preprocess_frame(frame, FrameGeometry(height_px=2, width_px=2, resize_interp="area"))
    assert out.shape == (2, 2, 3)
    assert out[0, 0].tolist() == [200, 200, 200] and out[1, 1].tolist() == [0, 0, 0]
    wide = preprocess_frame(_row_coded(30, 60), FrameGeometry(height_px=10, width_px=20))
    assert wide.shape == (10, 20, 3)
    assert [int(v) for v in wide[:, 0, 0]] == [3 * i + 1 for i in range(10)]  # mean of 3 rows


def test_bgr_reverses_the_channels():
    frame = _row_coded(6, 4)
    rgb = preprocess_frame(frame, FrameGeometry(height_px=6, width_px=4))
    bgr = preprocess_frame(frame, FrameGeometry(height_px=6, width_px=4, color_order="BGR"))
    assert rgb[2, 1].tolist() == [2, 100, 200] and bgr[2, 1].tolist() == [200, 100, 2]
    assert bgr.flags.c_contiguous


def test_out_is_written_in_place():
    out = np.full((5, 4, 3), 7, np.uint8)
    frame = _row_coded(10, 8)
    result = preprocess_frame(frame, FrameGeometry(height_px=5, width_px=4), out=out)
    assert result is out
    assert out[:, 0, 1].tolist() == [100] * 5 and out[0, 0, 0] != 7


def test_the_geometry_is_the_contracts():
    contract = tiny_contract(
        input_height_px=24,
        input_width_px=32,
        crop_top_frac=0.3,
        crop_bottom_frac=0.1,
        resize_interp="linear",
        color_order="BGR",
    )
    assert FrameGeometry.from_contract(contract) == FrameGeometry(24, 32, 0.3, 0.1, "linear", "BGR")


@pytest.mark.parametrize(
    "frame,expected",
    [
        (np.zeros((8, 8, 3), np.float32), "expected a uint8 array, found float32"),
        ([[0, 0, 0]], "expected a uint8 array, found list"),
        (np.zeros((8, 8), np.uint8), r"expected shape \(H, W, 3\), found \(8, 8\)"),
        (np.zeros((8, 8, 4), np.uint8), r"expected shape \(H, W, 3\), found \(8, 8, 4\)"),
        (np.zeros((1, 8, 3), np.uint8), r"found \(1, 8, 3\)"),
    ],
)
def test_a_bad_frame_is_a_frame_error(frame, expected):
    with pytest.raises(FrameError, match=expected):
        preprocess_frame(frame, FrameGeometry(height_px=4, width_px=4))


def test_a_frame_too_short_for_the_crop_is_a_frame_error_not_an_opencv_one():
    geom = FrameGeometry(height_px=4, width_px=4, crop_top_frac=0.3, crop_bottom_frac=0.3)
    with pytest.raises(FrameError, match="2 rows leave none after the crop"):
        preprocess_frame(np.zeros((2, 8, 3), np.uint8), geom)
    assert preprocess_frame(np.zeros((10, 8, 3), np.uint8), geom).shape == (4, 4, 3)

"""Preprocessing: a source frame to the model's input frame (crop, resize, colour order).

One function serves training (``stlstm.models``) and the edge loop, so the two can never
disagree. The geometry comes from the model's contract (``ModelContract``), never a constant.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .contract import ModelContract
from .errors import StlstmError

_INTERP = {  # one per contract.RESIZE_INTERPS (tests/runtime/test_contract.py)
    "area": cv2.INTER_AREA,
    "linear": cv2.INTER_LINEAR,
    "nearest": cv2.INTER_NEAREST,
}


class FrameError(StlstmError, ValueError):
    """A frame that cannot be preprocessed (wrong dtype, shape, empty)."""


@dataclass(frozen=True)
class FrameGeometry:
    """Where a model's input frame comes from in a source frame."""

    height_px: int
    width_px: int
    crop_top_frac: float = 0.0
    crop_bottom_frac: float = 0.0
    resize_interp: str = "area"
    color_order: str = "RGB"

    @classmethod
    def from_contract(cls, contract: ModelContract) -> FrameGeometry:
        return cls(
            height_px=contract.input_height_px,
            width_px=contract.input_width_px,
            crop_top_frac=contract.crop_top_frac,
            crop_bottom_frac=contract.crop_bottom_frac,
            resize_interp=contract.resize_interp,
            color_order=contract.color_order,
        )


def preprocess_frame(
    frame_rgb: np.ndarray, geometry: FrameGeometry, out: np.ndarray | None = None
) -> np.ndarray:
    """Crop and resize one (H, W, 3) uint8 RGB frame to the model's (h, w, 3) uint8 input.

    ``out``, when given, is a preallocated (h, w, 3) uint8 array written in place (the edge
    loop's window buffer). Raises FrameError for a frame of the wrong dtype or shape.
    """
    if not isinstance(frame_rgb, np.ndarray) or frame_rgb.dtype != np.uint8:
        found = getattr(frame_rgb, "dtype", type(frame_rgb).__name__)
        raise FrameError(f"frame: expected a uint8 array, found {found}")
    if (
        frame_rgb.ndim != 3
        or frame_rgb.shape[2] != 3
        or frame_rgb.shape[0] < 2
        or frame_rgb.shape[1] < 2
    ):
        raise FrameError(f"frame: expected shape (H, W, 3), found {frame_rgb.shape}")
    h = frame_rgb.shape[0]
    top = round(h * geometry.crop_top_frac)
    bottom = h - round(h * geometry.crop_bottom_frac)
    view = frame_rgb[top:bottom]
    if (
        view.shape[0] < 1
    ):  # a frame too short for the crop (the contract leaves part of any tall one)
        raise FrameError(
            f"frame: {h} rows leave none after the crop (top {geometry.crop_top_frac}, "
            f"bottom {geometry.crop_bottom_frac})"
        )
    size = (geometry.width_px, geometry.height_px)
    if view.shape[0] == geometry.height_px and view.shape[1] == geometry.width_px:
        resized = view
    else:
        resized = cv2.resize(view, size, interpolation=_INTERP[geometry.resize_interp])
    if geometry.color_order == "BGR":
        resized = resized[:, :, ::-1]
    if out is None:
        return np.ascontiguousarray(resized)
    np.copyto(out, resized)
    return out

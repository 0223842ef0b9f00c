"""The preallocated clip window: the model input of the last ``clip_len`` preprocessed frames.

One (1, clip_len, H, W, 3) uint8 array (NTHWC, the unrolled graph's input) allocated once;
each new frame is preprocessed into a preallocated staging frame (``preprocess_frame(out=...)``,
so a bad frame leaves the window untouched), the older frames move down one slot and the new
one is copied into the newest slot. ``newest`` is the (1, H, W, 3) view the streaming
graphs take. The graph never holds state: the runtime owns this buffer (openpilot's
``features_buffer`` habit).
"""

from __future__ import annotations

import numpy as np

from .core.preprocess import FrameError, FrameGeometry, preprocess_frame


class FrameWindow:
    """The last ``clip_len`` model-input frames, oldest first, zeros until filled."""

    def __init__(self, clip_len: int, geometry: FrameGeometry) -> None:
        if clip_len < 1:
            raise ValueError(f"clip_len must be >= 1, found {clip_len}")
        self.geometry = geometry
        self.clip = np.zeros((1, clip_len, geometry.height_px, geometry.width_px, 3), np.uint8)
        self._staging = np.zeros(self.clip.shape[2:], np.uint8)
        self.frames_seen = 0

    @property
    def clip_len(self) -> int:
        return self.clip.shape[1]

    @property
    def full(self) -> bool:
        """True once ``clip_len`` frames have been pushed (the model's output is valid)."""
        return self.frames_seen >= self.clip_len

    @property
    def newest(self) -> np.ndarray:
        """The newest frame as a contiguous (1, H, W, 3) view."""
        return self.clip[:, -1]

    def push(self, frame_rgb: np.ndarray) -> np.ndarray:
        """Preprocess a native (H, W, 3) uint8 RGB frame into the newest slot; returns the slot.

        Raises ``stlstm.runtime.core.preprocess.FrameError`` for a frame of the wrong dtype or shape
        (checked before anything is written, so the window keeps its frames).
        """
        preprocess_frame(frame_rgb, self.geometry, out=self._staging)  # raises before any move
        self._shift()
        np.copyto(self.clip[0, -1], self._staging)
        self.frames_seen += 1
        return self.clip[0, -1]

    def push_preprocessed(self, model_frame: np.ndarray) -> None:
        """Push an already preprocessed (H, W, 3) uint8 frame (replay of a logged model input)."""
        expected = self.clip.shape[2:]
        if model_frame.shape != expected or model_frame.dtype != np.uint8:
            raise FrameError(
                f"model frame: expected uint8 {expected}, found "
                f"{model_frame.dtype} {model_frame.shape}"
            )
        self._shift()
        np.copyto(self.clip[0, -1], model_frame)
        self.frames_seen += 1

    def _shift(self) -> None:
        # Slot by slot, oldest first: no overlapping copy, so no temporary array.
        for i in range(self.clip_len - 1):
            np.copyto(self.clip[0, i], self.clip[0, i + 1])

    def reset(self) -> None:
        self.clip.fill(0)
        self.frames_seen = 0

"""Read one image file as RGB, refusing a file that decodes only in part.

OpenCV (libjpeg) decodes a JPEG cut short without an error: it warns "Premature end of JPEG
file" on stderr and fills the missing rows with grey, and that image would be trained on or
steered from as if it were real. :func:`read_image_rgb` checks the file is whole before
decoding: a JPEG must end its last scan with the EOI marker (``FF D9`` after the last ``FF DA``
start-of-scan: inside a scan every ``FF`` byte is stuffed, so neither marker can appear in the
data), a PNG must end with its ``IEND`` chunk. Anything else is left to OpenCV.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .base import DataError

JPEG_SOI, JPEG_SOS, JPEG_EOI = b"\xff\xd8", b"\xff\xda", b"\xff\xd9"
PNG_MAGIC, PNG_IEND = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"


def incomplete_reason(data: bytes) -> str | None:
    """Why ``data`` (an encoded JPEG or PNG) is cut short, or None when it is whole."""
    if data.startswith(JPEG_SOI):
        sos = data.rfind(JPEG_SOS)
        if sos < 0:
            return "JPEG cut short before its image data (no start of scan)"
        if data.find(JPEG_EOI, sos) < 0:
            return "JPEG cut short (no end-of-image marker after its last scan: premature end)"
    elif data.startswith(PNG_MAGIC) and PNG_IEND not in data[-64:]:
        return "PNG cut short (no IEND chunk)"
    return None


def read_image_rgb(path: str | Path) -> np.ndarray:
    """The image at ``path`` as (H, W, 3) uint8 RGB. Raises DataError naming the file when it is
    missing, not an image, or only partly there."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{path}: cannot read image: {exc.strerror}") from None
    if not data:
        raise DataError(f"{path}: empty image file (0 bytes)")
    reason = incomplete_reason(data)
    if reason is not None:
        raise DataError(f"{path}: {reason}")
    try:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:  # OpenCV asserts on some inputs instead of returning None
        bgr = None
    if bgr is None:
        raise DataError(f"{path}: cannot decode the image (corrupt or not an image)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

"""The protobuf wire format, as far as the runtime reads ONNX files without the onnx package
(``model_file``: the contract and the graph's span; ``tail_split``: the tail's nodes)."""

from __future__ import annotations

import mmap

from .session import ModelFileError


def read_varint(data: bytes | mmap.mmap, pos: int, source: str) -> tuple[int, int]:
    """The protobuf varint at ``pos`` and the position after it; raises ModelFileError."""
    result = shift = 0
    while True:
        if pos >= len(data):
            raise ModelFileError(f"{source}: ONNX file truncated or corrupt (at byte {pos})")
        byte = data[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise ModelFileError(f"{source}: not an ONNX model (bad varint at byte {pos})")

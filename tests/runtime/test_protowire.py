"""The protobuf varint reader the runtime uses to read ONNX files without the onnx package."""

from __future__ import annotations

import pytest

from runtime.protowire import read_varint
from runtime.session import ModelFileError


def _encode(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def test_reads_the_protobuf_documentation_examples():
    assert read_varint(b"\x01", 0, "m.onnx") == (1, 1)
    assert read_varint(b"\xac\x02", 0, "m.onnx") == (300, 2)


_VALUES = [0, 127, 128, 16383, 16384, 2**31 - 1, 2**32, 2**63 - 1, 2**64 - 1]


@pytest.mark.parametrize("value", _VALUES)
def test_round_trips_at_an_offset_and_returns_the_position_after(value):
    data = b"\x08\x96\x01" + _encode(value) + b"\xff"
    got, pos = read_varint(data, 3, "m.onnx")
    assert got == value
    assert pos == len(data) - 1


def test_a_truncated_varint_names_the_file_and_byte():
    expected = r"m\.onnx: ONNX file truncated or corrupt \(at byte 2\)"
    with pytest.raises(ModelFileError, match=expected):
        read_varint(b"\x80\x80", 0, "m.onnx")


def test_a_varint_longer_than_ten_bytes_is_not_an_onnx_model():
    with pytest.raises(ModelFileError, match=r"m\.onnx: not an ONNX model \(bad varint"):
        read_varint(b"\xff" * 11 + b"\x01", 0, "m.onnx")

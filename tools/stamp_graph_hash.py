#!/usr/bin/env python3
"""Stamp ``stlstm.graph_sha256`` onto exported ONNX files that predate it (weights untouched).

    python tools/stamp_graph_hash.py runtime/assets/stlstm-edge.onnx [MORE.onnx ...]

The runtime refuses a model whose contract has no ``stlstm.graph_sha256`` (the sha256 of the
file's serialized graph, checked before the first frame: ``runtime/model_file.py``).
``stlstm-export`` writes it; this appends it to an older file as one more ``metadata_props``
entry (protobuf: a repeated field may be appended to a message's bytes), so the graph's bytes,
and thus the weights, stay exactly as they were. A file already stamped is left alone when
its graph still matches, and refused (exit 1) when it does not: that file was damaged or
modified after it was stamped. Exit 2 for a file that is not an ONNX model.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
from pathlib import Path

from stlstm.runtime.model_file import read_onnx_fields
from stlstm.runtime.session import ModelFileError

KEY = "stlstm.graph_sha256"
METADATA_FIELD = 14  # onnx.ModelProto.metadata_props


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _length_delimited(field: int, payload: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def metadata_entry(key: str, value: str) -> bytes:
    """One serialized ``metadata_props`` entry (StringStringEntryProto: key 1, value 2)."""
    entry = _length_delimited(1, key.encode()) + _length_delimited(2, value.encode())
    return _length_delimited(METADATA_FIELD, entry)


def stamp(path: Path) -> str:
    """Stamp one file; returns what was done. Raises ModelFileError, ValueError."""
    data = path.read_bytes()
    props, (start, end) = read_onnx_fields(data, str(path))
    digest = hashlib.sha256(data[start:end]).hexdigest()
    if KEY in props:
        if props[KEY] != digest:
            raise ValueError(
                f"{path}: stamped {props[KEY][:16]}... but its graph hashes to "
                f"{digest[:16]}...: damaged or modified since; not touched"
            )
        return f"{path}: already stamped ({digest[:16]}...)"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "wb") as f:
        f.write(data + metadata_entry(KEY, digest))
    os.chmod(tmp, path.stat().st_mode & 0o777)
    os.replace(tmp, path)
    return f"{path}: stamped {KEY} = {digest[:16]}..."


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs="+", type=Path)
    args = p.parse_args(argv)
    rc = 0
    for path in args.models:
        try:
            print(stamp(path))
        except (ModelFileError, OSError) as exc:
            print(f"stamp_graph_hash: error: {exc}", file=sys.stderr)
            rc = 2
        except ValueError as exc:
            print(f"stamp_graph_hash: error: {exc}", file=sys.stderr)
            rc = max(rc, 1)
    return rc


if __name__ == "__main__":
    sys.exit(main())

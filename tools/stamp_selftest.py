#!/usr/bin/env python3
"""Stamp the start-up self-test references onto an exported model and its INT8 version.

    python tools/stamp_selftest.py runtime/assets/stlstm-edge-ch2.onnx \
        [--int8 runtime/assets/stlstm-edge-ch2.int8.onnx]

``stlstm-export`` writes the ``stlstm.selftest_*`` fields (``export/selftest.py``); this adds
them to a file exported before they existed: the fp32 graph's outputs on the reference clips
(run here, with onnxruntime), its tolerance, and the INT8 file's tolerance (from its deviation
on this CPU). Entries are appended to ``metadata_props`` like ``tools/stamp_graph_hash.py``
does, so the graph's bytes (and its ``graph_sha256``) stay as they were. Prints each file's
fields and this CPU's instruction sets (the tolerance of the INT8 file depends on them).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository: tools.*
from stlstm.export.selftest import selftest_fields
from stlstm.runtime.core.config import SessionConfig
from stlstm.runtime.core.contract import KEY_PREFIX
from stlstm.runtime.core.cpu import read_cpu
from stlstm.runtime.model_file import load_model
from tools.stamp_graph_hash import metadata_entry


def append_fields(path: Path, fields: dict[str, object]) -> None:
    data = path.read_bytes() + b"".join(
        metadata_entry(KEY_PREFIX + k, str(v)) for k, v in fields.items()
    )
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, path.stat().st_mode & 0o777)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", type=Path, help="the unrolled fp32 MODEL.onnx")
    p.add_argument("--int8", type=Path, help="its INT8 unrolled file")
    args = p.parse_args(argv)
    cfg = SessionConfig()
    fp32 = load_model(args.model, cfg, stream=False)
    q = load_model(args.int8, cfg, stream=False) if args.int8 else None
    base, quant = selftest_fields(
        fp32.unrolled.live_session(), fp32.contract, q.unrolled.live_session() if q else None
    )
    print(f"CPU: {read_cpu().describe()}")
    append_fields(args.model, base)
    print(f"{args.model}: {base}")
    if args.int8 and quant is not None:
        append_fields(args.int8, quant)
        print(f"{args.int8}: {quant}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""How far INT8 files are from their fp32 model on the self-test's reference clips, on this CPU.

    python tools/selftest_dev.py runtime/assets/stlstm-edge-ch2.onnx INT8.onnx [INT8.onnx ...] \
        [--clips 16]

Prints this CPU's instruction sets, then per INT8 file its weight bits (from the contract) and
the largest |int8 - fp32| over the clips (``runtime.selftest.reference_clips``, seed of the
fp32 contract or the exporter's default): the figure docs/cpus.md gives for 8-bit against
7-bit weights on a CPU whose u8 x s8 kernels saturate.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from stlstm.export.selftest import SELFTEST_SEED, session_outputs
from stlstm.runtime.core.config import SessionConfig
from stlstm.runtime.core.cpu import read_cpu
from stlstm.runtime.model_file import load_model
from stlstm.runtime.selftest import reference_clips


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("fp32")
    p.add_argument("int8", nargs="+")
    p.add_argument("--clips", type=int, default=16)
    args = p.parse_args(argv)
    print(f"CPU: {read_cpu().describe()}")
    fp32 = load_model(args.fp32, SessionConfig(), stream=False)
    c = fp32.contract
    x = reference_clips(
        c.selftest_seed or SELFTEST_SEED,
        args.clips,
        c.clip_len,
        c.input_height_px,
        c.input_width_px,
    )
    ref = session_outputs(fp32.unrolled.live_session(), c, x)
    print(f"{args.fp32}: fp32 outputs {ref.min():.2f} .. {ref.max():.2f} deg on {args.clips} clips")
    for path in args.int8:
        m = load_model(path, SessionConfig(), stream=False)
        out = session_outputs(m.unrolled.live_session(), c, x)
        bits = m.contract.int8_weight_bits or 8
        print(f"{path}: {bits}-bit weights, max |int8 - fp32| {np.abs(out - ref).max():.4f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())

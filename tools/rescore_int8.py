#!/usr/bin/env python3
"""Re-score a shipped INT8 model against its fp32 file on the validation clips, without the
checkpoint, and write the figures into the export report beside them.

    .venv/bin/python tools/rescore_int8.py runtime/assets/stlstm-edge-ch2.onnx \\
        --data udacity-ch2:../shared/data/udacity-ch2 --write

For INT8 files changed after their export (``tools/requantize_int8_7bit.py``): the report's
``export.int8`` block still holds the figures of the old graph. This takes the geometry and the
validation split from the fp32 file's contract and the report's ``checkpoint_metrics`` (the same
time split export used: never the test block), runs both graphs on the clips export's INT8 check
uses (``--clips``, spread evenly over the validation block), and prints fp32 RMSE, INT8 RMSE and
the largest |fp32 - INT8|. ``--write`` replaces those fields of ``export.int8`` in the report
(``<model>.json``) and records how they were made (``rescored_by``, ``weight_bits``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import onnx

from stlstm.export.metadata import read_contract
from stlstm.export.parity import LabelledClips, data_clips
from stlstm.export.quantize import compare_int8
from stlstm.models.checkpoint import CheckpointMeta
from stlstm.runtime.core.contract import ModelContract


def meta_of(contract: ModelContract, metrics: dict[str, float]) -> CheckpointMeta:
    """The checkpoint header export read, rebuilt from the contract and the report."""
    return CheckpointMeta(
        model=contract.model,
        preset=contract.preset,
        height_px=contract.input_height_px,
        width_px=contract.input_width_px,
        clip_len=contract.clip_len,
        frame_rate_hz=contract.frame_rate_hz,
        steering_min_deg=contract.steering_min_deg,
        steering_max_deg=contract.steering_max_deg,
        crop_top_frac=contract.crop_top_frac,
        crop_bottom_frac=contract.crop_bottom_frac,
        resize_interp=contract.resize_interp,
        metrics=dict(metrics),
        steering_quantity=contract.steering_quantity,
        steering_unit=contract.steering_units,
        steering_sign=contract.steering_sign,
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="the fp32 unrolled ONNX (its .int8.onnx beside it)")
    ap.add_argument("--data", required=True, help="the data spec the model was trained on")
    ap.add_argument("--clips", type=int, default=200, help="validation clips (export's default)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--write", action="store_true", help="update the report beside the model")
    args = ap.parse_args(argv)
    int8_path = args.model.with_name(args.model.name.removesuffix(".onnx") + ".int8.onnx")
    report_path = args.model.with_suffix(".json")
    for path in (args.model, int8_path, report_path):
        if not path.is_file():
            print(f"rescore_int8: {path}: no such file", file=sys.stderr)
            return 1
    fp32, int8 = onnx.load(str(args.model)), onnx.load(str(int8_path))
    contract, contract8 = read_contract(fp32, str(args.model)), read_contract(int8, str(int8_path))
    report = json.loads(report_path.read_text())
    meta = meta_of(contract, report["export"]["checkpoint_metrics"])
    val = data_clips(args.data, meta, args.clips, "val")
    rep = compare_int8(
        fp32, int8, LabelledClips(val.clips, val.targets_deg, val.source), 0, args.threads
    )
    bits = contract8.int8_weight_bits or 8  # 0: exported before the field, 8-bit
    print(
        f"{int8_path.name} ({bits}-bit weights) on {rep.val_clips} clips of {val.source}: "
        f"fp32 RMSE {rep.fp32_rmse_deg:.3f} deg, INT8 {rep.int8_rmse_deg:.3f} deg "
        f"({rep.rmse_increase_pct:+.2f} %), max |fp32 - int8| {rep.max_abs_diff_deg:.3f} deg"
    )
    if args.write:
        block = report["export"]["int8"]
        block.update(
            fp32_rmse_deg=rep.fp32_rmse_deg,
            int8_rmse_deg=rep.int8_rmse_deg,
            max_abs_diff_deg=rep.max_abs_diff_deg,
            rmse_increase_deg=rep.rmse_increase_deg,
            rmse_increase_pct=rep.rmse_increase_pct,
            val_clips=rep.val_clips,
            weight_bits=bits,
            rescored_by=f"tools/rescore_int8.py --data {args.data} --clips {args.clips}",
        )
        report_path.write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
        print(f"rescore_int8: wrote {report_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

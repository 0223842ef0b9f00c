"""Edge-preset trade-off: ST-LSTM at three input sizes (pool 2), same short budget, synthetic.

Registers the candidate sizes as extra stlstm presets in this process only, trains each with
stlstm.models.train.train (same code path as stlstm-train), then times the exported graphs with
onnxruntime (2 threads): the unrolled 3-frame window and the streaming head (critical path).
Usage: .venv/bin/python tools/experiments/edge_study.py OUT_DIR [EPOCHS [MAX_TRAIN_CLIPS]]
"""

import json
import sys
from pathlib import Path

from stlstm.export.folding import fold_stlstm
from stlstm.export.onnx_export import build_graph
from stlstm.export.ortutil import make_session, measure_latency
from stlstm.export.streaming import build_split
from stlstm.models.checkpoint import load_checkpoint
from stlstm.models.registry import STLSTM_PRESETS
from stlstm.models.stlstm import STLSTM, STLSTMConfig
from stlstm.models.summary import model_cost
from stlstm.models.train import TrainConfig, train
from stlstm.runtime.session import zero_feeds

DATA = "synthetic:3000:0"
SIZES = [(32, 64), (48, 96), (64, 128)]


def main() -> None:
    out = Path(sys.argv[1])
    epochs = int(sys.argv[2]) if len(sys.argv) > 2 else 2
    max_clips = int(sys.argv[3]) if len(sys.argv) > 3 else 1200
    rows = []
    for h, w in SIZES:
        name = f"s{h}x{w}"
        STLSTM_PRESETS[name] = STLSTMConfig(name, h, w, pool=2)
        run = out / name
        s = train(
            TrainConfig(
                model="stlstm",
                preset=name,
                data_spec=DATA,
                epochs=epochs,
                out_dir=run,
                max_train_clips=max_clips,
                threads=1,
                progress=False,
            ),
            log=lambda m: print(m, file=sys.stderr, flush=True),
        )
        net, _, _ = load_checkpoint(run / "best.ckpt")
        if not isinstance(net, STLSTM):
            sys.exit(f"{run / 'best.ckpt'}: not an ST-LSTM checkpoint")
        graph = build_graph(net)
        head, _tail = build_split(fold_stlstm(net.eval()))
        unrolled, head_s = make_session(graph, threads=2), make_session(head, threads=2)
        lat_u = measure_latency(unrolled, zero_feeds(unrolled), runs=300)
        lat_h = measure_latency(head_s, zero_feeds(head_s), runs=300)
        u1 = make_session(graph, threads=1)
        lat_u1 = measure_latency(u1, zero_feeds(u1), runs=300)
        cost = model_cost("stlstm", name)
        rows.append(
            {
                "input": f"{h}x{w}",
                "pool": 2,
                "params": cost.params,
                "macs_per_clip": cost.macs_per_clip,
                "stream_head_macs": cost.stream_head_macs,
                "epochs": s["epochs"],
                "train_seconds": s["seconds"],
                "val_rmse_deg": s["val_rmse_deg"],
                "val_mae_deg": s["val_mae_deg"],
                "val_error_std_deg": s["val_error_std_deg"],
                "zero_rmse_deg": s["zero_rmse_deg"],
                "unrolled_median_ms": lat_u.median_ms,
                "unrolled_p99_ms": lat_u.p99_ms,
                "head_median_ms": lat_h.median_ms,
                "head_p99_ms": lat_h.p99_ms,
                "unrolled_1thread_median_ms": lat_u1.median_ms,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    (out / "edge_study.json").write_text(json.dumps(rows, indent=2))
    print(
        "| input (pool 2) | params | MACs/clip | epochs in budget | val RMSE | val MAE "
        "| zero RMSE | ORT unrolled, 2 thr: median (p99) | 1 thr median "
        "| ORT stream head, 2 thr: median (p99) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['input']} | {r['params']:,} | {r['macs_per_clip'] / 1e6:.0f} M "
            f"| {r['epochs']} | {r['val_rmse_deg']:.3f} | {r['val_mae_deg']:.3f} "
            f"| {r['zero_rmse_deg']:.3f} "
            f"| {r['unrolled_median_ms']:.2f} ({r['unrolled_p99_ms']:.2f}) ms "
            f"| {r['unrolled_1thread_median_ms']:.2f} ms "
            f"| {r['head_median_ms']:.2f} ({r['head_p99_ms']:.2f}) ms |"
        )


if __name__ == "__main__":
    main()

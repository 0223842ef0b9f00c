#!/usr/bin/env bash
# The README's latency tables: for each ST-LSTM preset, a checkpoint with seeded random weights
# (latency does not depend on the weights' values), exported with stlstm-export (fp32, streaming
# split, INT8 calibrated on synthetic clips), then stlstm-bench on 2 cores with torch eager
# beside it. Run it on a quiet machine: other jobs on the two cores show up in every percentile.
#
#   tools/bench_latency.sh [OUT_DIR] [PRESETS...]      (defaults: runs/bench, edge paper)
#   CKPT=runs/paper-ch2/best.ckpt DATA=udacity-ch2:../shared/data/udacity-ch2 DENSE_BITS=4 \
#       tools/bench_latency.sh runs/bench-paper paper
#       a trained checkpoint instead (one preset): exported with the INT8 accuracy gate on DATA's
#       validation clips, torch eager on its weights; DENSE_BITS: --int8-dense-bits (default 8);
#       GATE_DEG: the gate's absolute part (default the exporter's 0.25 deg; 3 % always applies)
#
# Writes OUT_DIR/<preset>.{ckpt,onnx,stream_head.onnx,stream_tail.onnx,int8.onnx,json,png},
# OUT_DIR/<preset>-prof/ (onnxruntime per-operator profiles) and OUT_DIR/<preset>.txt (the table).
# The paper preset's export needs ~4 GB of memory and a few minutes; its bench ~10 minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
OUT="${1:-runs/bench}"
shift || true
[ $# -gt 0 ] && PRESETS=("$@") || PRESETS=(edge paper)
CKPT="${CKPT:-}"
DATA="${DATA:-synthetic:600:0}"
DENSE_BITS="${DENSE_BITS:-8}"
if [ -n "$CKPT" ] && [ ${#PRESETS[@]} -ne 1 ]; then
  echo "bench_latency.sh: CKPT names one checkpoint: give exactly one preset" >&2; exit 2
fi
mkdir -p "$OUT"
for preset in "${PRESETS[@]}"; do
  frames=1000; extra=(--sweep)  # >= 1,000 frames: the "0 dropped" target
  [ "$preset" = paper ] && extra=()
  if [ -n "$CKPT" ]; then
    echo "== $preset: trained checkpoint $CKPT, export with the INT8 accuracy gate on $DATA"
    cp "$CKPT" "$OUT/$preset.ckpt"
    gate=(--expect-model stlstm --expect-preset "$preset"
          --int8-max-rmse-increase-deg "${GATE_DEG:-0.25}" --int8-max-rmse-increase-pct 3)
  else
    echo "== $preset: random-weights checkpoint"
    $BIN/python - "$preset" "$OUT/$preset.ckpt" <<'PY'
import sys

import torch

from stlstm.models.checkpoint import CheckpointMeta, save_checkpoint
from stlstm.models.registry import build_model, model_spec
from stlstm.runtime.core.angle import dbc_convention
from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.config import DEFAULT_DBC_PATH
from stlstm.runtime.core.contract import package_version

preset, path = sys.argv[1], sys.argv[2]
torch.manual_seed(0)
spec = model_spec("stlstm", preset)
net = build_model("stlstm", preset)
bus = dbc_convention(SteeringDbc(DEFAULT_DBC_PATH).angle_signal, "steering.dbc")
meta = CheckpointMeta("stlstm", spec.preset, spec.height_px, spec.width_px, spec.clip_len,
                      data_spec="random weights (latency only)", package_version=package_version(),
                      steering_quantity=bus.quantity, steering_unit=bus.unit,
                      steering_sign=bus.sign)  # the bus's meaning: no --steering-ratio
save_checkpoint(path, net, meta)
PY
    echo "== $preset: export (random weights: the INT8 accuracy gate is left open, latency only)"
    gate=(--int8-max-rmse-increase-deg 1000 --int8-max-rmse-increase-pct 1e9)
  fi
  $BIN/stlstm-export "$OUT/$preset.ckpt" -o "$OUT/$preset.onnx" --int8 --data "$DATA" \
    --int8-dense-bits "$DENSE_BITS" "${gate[@]}" --report "$OUT/$preset.export.json"
  echo "== $preset: bench"
  $BIN/stlstm-bench --model "$OUT/$preset.onnx" --checkpoint "$OUT/$preset.ckpt" --frames "$frames" \
    --json "$OUT/$preset.json" --plot "$OUT/$preset.png" --ort-profile "$OUT/$preset-prof" \
    "${extra[@]}" | tee "$OUT/$preset.txt"
done

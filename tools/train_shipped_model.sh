#!/usr/bin/env bash
# Train the shipped ST-LSTM `edge` model on the synthetic drive and export it to runtime/assets/.
#
#   tools/train_shipped_model.sh            # ~10 minutes on 2 cores
#
# Writes (all package data of stlstm.runtime, <= 25 MB together):
#   runtime/assets/stlstm-edge.onnx               unrolled fp32 reference (names the split)
#   runtime/assets/stlstm-edge.stream_head.onnx   streaming split, critical path
#   runtime/assets/stlstm-edge.stream_tail.onnx   streaming split, after the command
#   runtime/assets/stlstm-edge.int8.onnx          INT8 on the integer kernels (+ its streaming split
#                                                 stlstm-edge.int8.stream_{head,tail}.onnx), only if
#                                                 it keeps its accuracy (the exporter's 0.25 deg / 3 %)
#   runtime/assets/stlstm-edge.json               training metrics + export report (parity,
#                                                 split check, latency, INT8 before/after)
# Knobs (environment): FRAMES, SEED, EPOCHS, MAX_MINUTES, THREADS, RUN_DIR, PYTHON;
# SKIP_TRAIN=1 re-exports the checkpoint already in RUN_DIR (e.g. after an exporter change).
# The training seed is SEED; tests/runtime/test_shipped_model.py evaluates on another seed.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-.venv/bin/python}
FRAMES=${FRAMES:-3000}
SEED=${SEED:-0}
EPOCHS=${EPOCHS:-4}
MAX_MINUTES=${MAX_MINUTES:-8}
THREADS=${THREADS:-2}
RUN_DIR=${RUN_DIR:-runs/shipped-edge}
DATA="synthetic:${FRAMES}:${SEED}"
OUT=runtime/assets/stlstm-edge.onnx
REPORT="${RUN_DIR}/export.json"

mkdir -p "$RUN_DIR" runtime/assets
if [ "${SKIP_TRAIN:-0}" != "1" ]; then
    echo "== training stlstm/edge on ${DATA} (${EPOCHS} epochs, at most ${MAX_MINUTES} min)"
    "$PY" -m stlstm.models.train --model stlstm --preset edge --data "$DATA" --epochs "$EPOCHS" \
        --out "$RUN_DIR" --seed "$SEED" --max-minutes "$MAX_MINUTES" --threads "$THREADS" \
        --no-progress
fi

echo "== exporting ${RUN_DIR}/best.ckpt -> ${OUT}"
rm -f runtime/assets/stlstm-edge.int8.onnx runtime/assets/stlstm-edge.int8.stream_head.onnx \
    runtime/assets/stlstm-edge.int8.stream_tail.onnx
status=0
"$PY" -m stlstm.export.cli "${RUN_DIR}/best.ckpt" -o "$OUT" --expect-model stlstm \
    --expect-preset edge --data "$DATA" --int8 --threads "$THREADS" --report "$REPORT" \
    || status=$?
if [ "$status" -eq 3 ]; then
    echo "== INT8 lost too much accuracy: shipping fp32 (and its streaming split) only"
elif [ "$status" -ne 0 ]; then
    echo "== export failed (status ${status})" >&2
    exit "$status"
fi

"$PY" - "$RUN_DIR/metrics.json" "$REPORT" runtime/assets/stlstm-edge.json <<'PYEOF'
import json, sys
from pathlib import Path
train, export, out = (Path(p) for p in sys.argv[1:])
doc = {"training": json.loads(train.read_text()), "export": json.loads(export.read_text())}
for kind, path in doc["export"]["files"].items():  # paths relative to the assets folder
    doc["export"]["files"][kind] = Path(path).name
out.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
print(f"wrote {out}")
PYEOF
du -ch runtime/assets/stlstm-edge* | tail -1

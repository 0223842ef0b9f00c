#!/usr/bin/env bash
# Train a shipped ST-LSTM `edge` model and export it to runtime/assets/: the default one on the
# synthetic drive, or (NAME=stlstm-edge-ch2) the one trained on Udacity CH2's real footage.
#
#   tools/train_shipped_model.sh            # ~10 minutes on 2 cores
#   NAME=stlstm-edge-ch2 DATA=udacity-ch2:../shared/data/udacity-ch2 CROP=0.4 EPOCHS=8 \
#       MAX_MINUTES=25 TRAIN_FLAGS="--augment-flip --augment-brightness 0.3 \
#       --augment-contrast 0.3 --augment-saturation 0.3" tools/train_shipped_model.sh
#                                            # the real-footage model (README, CH2 benchmark)
#
# Writes (package data of stlstm.runtime; NAME = stlstm-edge by default):
#   runtime/assets/stlstm-edge.onnx               unrolled fp32 reference (names the split)
#   runtime/assets/stlstm-edge.stream_head.onnx   streaming split, critical path
#   runtime/assets/stlstm-edge.stream_tail.onnx   streaming split, after the command
#   runtime/assets/stlstm-edge.int8.onnx          INT8 on the integer kernels (+ its streaming split
#                                                 stlstm-edge.int8.stream_{head,tail}.onnx), only if
#                                                 it keeps its accuracy (the exporter's 0.25 deg / 3 %)
#   runtime/assets/stlstm-edge.json               training metrics + export report (parity,
#                                                 split check, latency, INT8 before/after)
# Knobs (environment): NAME, DATA (default synthetic:FRAMES:SEED), CROP (--crop-top-frac),
# TRAIN_FLAGS (more stlstm-train flags, e.g. the augmentation), FRAMES,
# SEED, EPOCHS, MAX_MINUTES, THREADS, RUN_DIR, PYTHON;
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
NAME=${NAME:-stlstm-edge}
RUN_DIR=${RUN_DIR:-runs/shipped-${NAME#stlstm-}}
DATA=${DATA:-synthetic:${FRAMES}:${SEED}}
CROP=${CROP:-0}
TRAIN_FLAGS=${TRAIN_FLAGS:-}
OUT=runtime/assets/${NAME}.onnx
REPORT="${RUN_DIR}/export.json"

mkdir -p "$RUN_DIR" runtime/assets
if [ "${SKIP_TRAIN:-0}" != "1" ]; then
    echo "== training stlstm/edge on ${DATA} (${EPOCHS} epochs, at most ${MAX_MINUTES} min)"
    "$PY" -m stlstm.models.train --model stlstm --preset edge --data "$DATA" --epochs "$EPOCHS" \
        --out "$RUN_DIR" --seed "$SEED" --max-minutes "$MAX_MINUTES" --threads "$THREADS" \
        --crop-top-frac "$CROP" $TRAIN_FLAGS --no-progress
fi

echo "== exporting ${RUN_DIR}/best.ckpt -> ${OUT}"
rm -f "runtime/assets/${NAME}.int8.onnx" "runtime/assets/${NAME}.int8.stream_head.onnx" \
    "runtime/assets/${NAME}.int8.stream_tail.onnx"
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

"$PY" - "$RUN_DIR/metrics.json" "$REPORT" "runtime/assets/${NAME}.json" <<'PYEOF'
import json, sys
from pathlib import Path
train, export, out = (Path(p) for p in sys.argv[1:])
doc = {"training": json.loads(train.read_text()), "export": json.loads(export.read_text())}
for kind, path in doc["export"]["files"].items():  # paths relative to the assets folder
    doc["export"]["files"][kind] = Path(path).name
out.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
print(f"wrote {out}")
PYEOF
du -ch runtime/assets/"${NAME}".* | tail -1

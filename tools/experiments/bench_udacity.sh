#!/usr/bin/env bash
# docs/training-results.md's udacity-sim benchmark: ST-LSTM (edge), Hotz CNN and PilotNet, the same wall-clock
# training budget each (5 minutes, one torch thread), the ST-LSTM resumed to 10 minutes, then
# stlstm-eval over all checkpoints; then the edge-preset study on the synthetic drive.
# Usage: tools/experiments/bench_udacity.sh [UDACITY_DIR] [OUT_DIR]   (defaults: ../shared/data/udacity-sim, runs/udacity)
set -euo pipefail
cd "$(dirname "$0")/../.."
B=.venv/bin
DATA="udacity:${1:-../shared/data/udacity-sim}"
R="${2:-runs/udacity}"
MINUTES="${MINUTES:-5}"
mkdir -p "$R"
for spec in "stlstm edge" "hotz paper" "pilotnet paper"; do
  set -- $spec
  echo "=== $1/$2 $(date -Is)"
  $B/stlstm-train --model "$1" --preset "$2" --data "$DATA" --epochs 100 \
    --max-minutes "$MINUTES" --threads 1 --seed 0 --out "$R/$1-$2" --no-progress
done
rm -rf "$R/stlstm-edge-10min" && cp -r "$R/stlstm-edge" "$R/stlstm-edge-10min"
echo "=== resume stlstm/edge to $((2 * MINUTES)) min $(date -Is)"
$B/stlstm-train --model stlstm --preset edge --data "$DATA" --epochs 100 \
  --max-minutes "$((2 * MINUTES))" --threads 1 --seed 0 --out "$R/stlstm-edge-10min" --resume --no-progress
echo "=== eval $(date -Is)"
$B/stlstm-eval --data "$DATA" --threads 1 "$R/stlstm-edge/best.ckpt" "$R/stlstm-edge-10min/best.ckpt" \
  "$R/hotz-paper/best.ckpt" "$R/pilotnet-paper/best.ckpt" --json "$R/eval.json" --plot "$R/fig8.png" \
  | tee "$R/eval.md"
echo "=== edge study $(date -Is)"
$B/python tools/experiments/edge_study.py "$R/../edge-study" 2 1200
$B/python tools/experiments/edge_latency.py "$R/../edge-study"
echo "=== done $(date -Is)"

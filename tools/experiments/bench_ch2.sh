#!/usr/bin/env bash
# docs/training-results.md's real-footage benchmark (Udacity CH2): ST-LSTM (edge), Hotz's CNN and PilotNet
# trained on udacity-ch2:DIR with the same wall-clock budget each (MINUTES, one torch thread,
# seed SEED, the top CROP of every frame cropped away), then stlstm-eval over the three
# checkpoints on the same validation clips (the last 20 % of the drive), with the zero predictor.
#
#   tools/experiments/bench_ch2.sh [CH2_DIR] [OUT_DIR]   (defaults: ../shared/data/udacity-ch2, runs/ch2)
#   MINUTES=3 SEED=0 CROP=0.4 NICE=15 tools/experiments/bench_ch2.sh      # the documented run
#
# Writes OUT_DIR/<model>-<preset>/ (checkpoints, metrics.json, val_plot.png), OUT_DIR/eval.md
# (the table), OUT_DIR/eval.json and OUT_DIR/fig8.png (predictions against the truth).
set -euo pipefail
cd "$(dirname "$0")/../.."
B=.venv/bin
DATA="udacity-ch2:${1:-../shared/data/udacity-ch2}"
R="${2:-runs/ch2}"
MINUTES="${MINUTES:-3}"
SEED="${SEED:-0}"
CROP="${CROP:-0.4}"
NICE="${NICE:-15}"
mkdir -p "$R"
$B/stlstm-data "$DATA" --json "$R/data.json" | tee "$R/data.txt"
ckpts=()
for spec in "stlstm edge" "hotz paper" "pilotnet paper"; do
  set -- $spec
  echo "=== $1/$2 $(date -Is) load $(cut -d' ' -f1-3 /proc/loadavg)"
  nice -n "$NICE" $B/stlstm-train --model "$1" --preset "$2" --data "$DATA" --epochs 100 \
    --max-minutes "$MINUTES" --threads 1 --seed "$SEED" --crop-top-frac "$CROP" \
    --out "$R/$1-$2" --no-progress
  ckpts+=("$R/$1-$2/best.ckpt")
done
echo "=== eval $(date -Is) load $(cut -d' ' -f1-3 /proc/loadavg)"
nice -n "$NICE" $B/stlstm-eval --data "$DATA" --threads 1 "${ckpts[@]}" \
  --json "$R/eval.json" --plot "$R/fig8.png" | tee "$R/eval.md"
echo "=== done $(date -Is)"

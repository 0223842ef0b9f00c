#!/usr/bin/env bash
# docs/training-results.md's CH2 training-recipe table: each option of stlstm-train for real footage measured
# on its own against one baseline (PilotNet: the fastest model to train, and the one that
# overfits at once, so the one where an augmentation can show), the same seed, epochs and crop,
# one torch thread each. The figure is the best validation RMSE over the epochs (metrics.json's
# val_rmse_deg, best.ckpt's; validation = the last 20 % of the drive, labels as recorded).
#
#   tools/experiments/ch2_recipe.sh [CH2_DIR] [OUT_DIR]      (defaults: ../shared/data/udacity-ch2, runs/ch2-recipe)
#   EPOCHS=5 SEED=0 CROP=0.4 NICE=15 JOBS=2 tools/experiments/ch2_recipe.sh     # the documented run
#
# Writes OUT_DIR/<option>/ (checkpoints, metrics.json) and OUT_DIR/recipe.md (the table).
set -euo pipefail
cd "$(dirname "$0")/../.."
B=.venv/bin
DATA="udacity-ch2:${1:-../shared/data/udacity-ch2}"
R="${2:-runs/ch2-recipe}"
EPOCHS="${EPOCHS:-5}"
SEED="${SEED:-0}"
CROP="${CROP:-0.4}"
NICE="${NICE:-15}"
JOBS="${JOBS:-2}"
mkdir -p "$R"
# name|flags (on top of the baseline: --crop-top-frac CROP)
options=(
  "baseline|"
  "no-crop|--crop-top-frac 0"
  "photometric|--augment-brightness 0.3 --augment-contrast 0.3 --augment-saturation 0.3"
  "shift-6px|--augment-shift-px 6"
  "flip|--augment-flip"
  "smooth-5|--label-smooth-frames 5"
  "patience-2|--patience 2"
)
run_one() {
  local name="${1%%|*}" flags="${1#*|}"
  rm -rf "$R/$name"
  # shellcheck disable=SC2086
  nice -n "$NICE" $B/stlstm-train --model pilotnet --data "$DATA" --epochs "$EPOCHS" --threads 1 \
    --seed "$SEED" --crop-top-frac "$CROP" $flags --out "$R/$name" --no-progress \
    > "$R/$name.log" 2>&1 || { echo "ch2_recipe: $name failed (see $R/$name.log)"; return 1; }
  echo "ch2_recipe: $name done $(date -Is)"
}
echo "ch2_recipe: ${#options[@]} runs, pilotnet/paper, $EPOCHS epochs, seed $SEED, $JOBS at a time, load $(cut -d' ' -f1-3 /proc/loadavg)"
pids=()
for opt in "${options[@]}"; do
  run_one "$opt" &
  pids+=($!)
  while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do sleep 2; done
done
rc=0
for pid in "${pids[@]}"; do wait "$pid" || rc=1; done
"$B/python" - "$R" "${options[@]}" <<'PY' | tee "$R/recipe.md"
import json, sys
from pathlib import Path
out, options = Path(sys.argv[1]), sys.argv[2:]
rows, base = [], None
for opt in options:
    name, flags = opt.split("|", 1)
    path = out / name / "metrics.json"
    if not path.is_file():
        rows.append(f"| {name} | `{flags or '(baseline)'}` | – | – | – | failed |")
        continue
    m = json.loads(path.read_text())
    epochs = m["history"]
    curve = ", ".join(f"{e['val_rmse_deg']:.2f}" for e in epochs)
    best = m["val_rmse_deg"]  # the best epoch's (best.ckpt)
    base = best if name == "baseline" else base
    delta = "" if base is None or name == "baseline" else f"{best - base:+.2f}"
    rows.append(f"| {name} | `{flags or '(baseline)'}` | {best:.2f} | {delta} | {len(epochs)} | {curve} |")
print("| option | flags (on the baseline) | best val RMSE (deg) | vs baseline | epochs | val RMSE per epoch |")
print("|---|---|---:|---:|---:|---|")
print("\n".join(rows))
PY
exit $rc

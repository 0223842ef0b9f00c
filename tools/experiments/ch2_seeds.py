"""Several seeds of docs/training-results.md's CH2 runs side by side, with the mean and the range.

    python tools/experiments/ch2_seeds.py bench runs/ch2-s0 runs/ch2-s1 runs/ch2-s2
        each DIR from `SEED=s tools/experiments/bench_ch2.sh DATA DIR`: stlstm-eval's eval.json
    python tools/experiments/ch2_seeds.py recipe \
        runs/ch2-recipe runs/ch2-recipe-s1 runs/ch2-recipe-s2
        each DIR from `SEED=s tools/experiments/ch2_recipe.sh DATA DIR`: every option's metrics.json

Prints a Markdown table: per model (bench: RMSE and error std from stlstm-eval) or per option
(recipe: best validation RMSE, and how many seeds beat that seed's baseline), one column per
seed, then the mean and min-max.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path


def bench_rows(dirs: list[Path]) -> list[str]:
    evals = [json.loads((d / "eval.json").read_text()) for d in dirs]
    lines = [
        "| model | "
        + " | ".join(f"RMSE / err std, {d.name}" for d in dirs)
        + " | mean RMSE | range | mean err std |",
        "|---|" + "---:|" * (len(dirs) + 3),
    ]
    names = [(m["model"], m["preset"]) for m in evals[0]["models"]]
    for i, (model, preset) in enumerate(names):
        got = [e["models"][i] for e in evals]
        if any((m["model"], m["preset"]) != (model, preset) for m in got):
            sys.exit(f"ch2_seeds: {dirs}: the eval.json files list different models")
        rmse = [m["rmse_deg"] for m in got]
        std = [m["error_std_deg"] for m in got]
        cells = " | ".join(f"{r:.2f} / {s:.2f}" for r, s in zip(rmse, std, strict=True))
        lines.append(
            f"| {model}/{preset} | {cells} | {statistics.mean(rmse):.2f} | "
            f"{min(rmse):.2f}-{max(rmse):.2f} | {statistics.mean(std):.2f} |"
        )
    zero = [e["zero_predictor"]["rmse_deg"] for e in evals]
    lines.append(
        f"| zero predictor | {' | '.join(f'{z:.2f}' for z in zero)} | "
        f"{statistics.mean(zero):.2f} | – | – |"
    )
    return lines


def recipe_rows(dirs: list[Path]) -> list[str]:
    options = sorted(p.parent.name for p in dirs[0].glob("*/metrics.json"))
    options.sort(key=lambda name: (name != "baseline", name))
    best = {
        d: {o: json.loads((d / o / "metrics.json").read_text())["val_rmse_deg"] for o in options}
        for d in dirs
    }
    lines = [
        "| option | "
        + " | ".join(d.name for d in dirs)
        + " | mean | vs baseline (mean) | seeds better than their baseline |",
        "|---|" + "---:|" * (len(dirs) + 3),
    ]
    base = statistics.mean(best[d]["baseline"] for d in dirs)
    for o in options:
        values = [best[d][o] for d in dirs]
        mean = statistics.mean(values)
        better = sum(best[d][o] < best[d]["baseline"] for d in dirs)
        delta = "" if o == "baseline" else f"{mean - base:+.2f}"
        wins = "" if o == "baseline" else f"{better} of {len(dirs)}"
        lines.append(
            f"| {o} | {' | '.join(f'{v:.2f}' for v in values)} | {mean:.2f} | {delta} | {wins} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("kind", choices=("bench", "recipe"))
    p.add_argument("dirs", nargs="+", type=Path)
    a = p.parse_args(argv)
    missing = [d for d in a.dirs if not d.is_dir()]
    if missing:
        print(f"ch2_seeds: error: not a folder: {missing[0]}", file=sys.stderr)
        return 2
    print("\n".join(bench_rows(a.dirs) if a.kind == "bench" else recipe_rows(a.dirs)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``stlstm-data SPEC``: what a loader made of a data set, before anyone trains on it.

    stlstm-data udacity-ch2:../shared/data/udacity-ch2
    stlstm-data synthetic:3000:0 --json data.json --plot data.png

Prints the figures (frames, drives, clips and the train/validation split stlstm-train would use,
duration and rate, the label's quantity / unit / sign and its statistics, the share of
near-zero labels, how fast the label changes, image sizes), one line per drive, and with
``--json FILE`` writes them (keys ``frames``, ``drives``, ``clips``, ``train_clips``,
``val_clips``, ``duration_s``, ``rate_hz``, ``quantity``, ``unit``, ``sign``, ``label_*_deg``,
``near_zero_share``, ``image_sizes``, ``per_drive``, ...). ``--plot FILE`` draws the label over
time, drive by drive, the validation part shaded, with a few frames under it (matplotlib, the
``train`` extra). Works for every data spec; numpy only otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..runtime.core.cliargs import OneLineParser, add_version, entry_point, ranged
from ..runtime.core.config import Range
from ..runtime.data.base import DataError, Drive, label_convention
from ..runtime.data.spec import load_drives, parse_data_spec
from .clips import (
    block_cuts,
    check_fractions,
    clip_refs,
    fraction_flags_error,
    gap_after,
    split_blocks,
)

PROG = "stlstm-data"
CLIP_LEN = 3  # the clips every model trains on (models.dataset.TARGET_CLIP_LEN)
DEFAULT_VAL_FRACTION = 0.2  # stlstm-train's default
DEFAULT_NEAR_ZERO_DEG = 1.0
PLOT_FRAMES = 6


@dataclass(frozen=True)
class DriveFigures:
    name: str
    source: str
    frames: int
    duration_s: float
    rate_hz: float
    image_width_px: int
    image_height_px: int
    time_gaps: int  # breaks inside the drive that clips do not cross
    label_min_deg: float
    label_mean_deg: float
    label_max_deg: float


@dataclass(frozen=True)
class DataFigures:
    """What ``stlstm-data`` reports (all angles in the data's own quantity, degrees)."""

    spec: str
    frames: int
    drives: int
    clips: int
    clip_len: int
    train_clips: int
    val_clips: int
    val_fraction: float
    duration_s: float
    rate_hz: float
    quantity: str
    unit: str
    sign: str
    label_min_deg: float
    label_mean_deg: float
    label_max_deg: float
    label_std_deg: float
    label_abs_p95_deg: float
    near_zero_deg: float
    near_zero_share: float
    exactly_zero_share: float
    label_rate_p99_deg_per_s: float
    label_rate_max_deg_per_s: float
    val_zero_rmse_deg: float | None
    train_label_std_deg: float | None
    image_sizes: list[str]
    per_drive: list[DriveFigures] = field(default_factory=list)
    test_fraction: float = 0.0  # the test block, last in each drive (0: none)
    test_clips: int = 0
    test_zero_rmse_deg: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def _rates(drive: Drive) -> np.ndarray:
    """|d label / dt| between consecutive frames not separated by a gap (deg/s)."""
    dt = np.diff(np.asarray(drive.timestamps_ns, np.int64)) * 1e-9
    ok = ~gap_after(drive) & (dt > 0)
    return np.abs(np.diff(drive.steering_deg.astype(np.float64)))[ok] / dt[ok]


def _drive_figures(drive: Drive) -> DriveFigures:
    t = np.asarray(drive.timestamps_ns, np.int64)
    duration = float(t[-1] - t[0]) * 1e-9 + (1.0 / drive.rate_hz if drive.rate_hz > 0 else 0.0)
    y = drive.steering_deg.astype(np.float64)
    return DriveFigures(
        name=drive.name,
        source=drive.source,
        frames=len(drive),
        duration_s=duration,
        rate_hz=float(drive.rate_hz),
        image_width_px=drive.frame_width_px,
        image_height_px=drive.frame_height_px,
        time_gaps=int(gap_after(drive).sum()),
        label_min_deg=float(y.min()),
        label_mean_deg=float(y.mean()),
        label_max_deg=float(y.max()),
    )


def describe(
    drives: list[Drive],
    spec: str,
    val_fraction: float = DEFAULT_VAL_FRACTION,
    near_zero_deg: float = DEFAULT_NEAR_ZERO_DEG,
    test_fraction: float = 0.0,
) -> DataFigures:
    """The figures of ``drives`` (as ``load_drives(spec)`` made them), with the training,
    validation and (``test_fraction`` > 0) test blocks stlstm-train would cut. Raises
    DataError."""
    try:
        check_fractions(val_fraction, test_fraction)
    except DataError as e:
        raise DataError(f"--val-fraction / --test-fraction: {e}") from None
    if not drives or not any(len(d) for d in drives):
        raise DataError(f"{spec}: no frames")
    convention = label_convention(drives)
    y = np.concatenate([d.steering_deg.astype(np.float64) for d in drives])
    bad = np.nonzero(~np.isfinite(y))[0]
    if bad.size:
        raise DataError(f"{spec}: label {bad[0]} is not finite ({y[bad[0]]})")
    per_drive = [_drive_figures(d) for d in drives if len(d)]
    rates = np.concatenate([_rates(d) for d in drives]) if drives else np.zeros(0)
    try:
        blocks = split_blocks(drives, CLIP_LEN, val_fraction, test_fraction)
        train, val, test = blocks.train, blocks.val, blocks.test
    except DataError:
        train, val, test = [], [], []
    val_y = np.array([drives[r.drive].steering_deg[r.end] for r in val], np.float64)
    test_y = np.array([drives[r.drive].steering_deg[r.end] for r in test], np.float64)
    train_y = np.array([drives[r.drive].steering_deg[r.end] for r in train], np.float64)
    duration = sum(f.duration_s for f in per_drive)
    return DataFigures(
        spec=spec,
        frames=int(y.size),
        drives=len(drives),
        clips=len(clip_refs(drives, CLIP_LEN)),
        clip_len=CLIP_LEN,
        train_clips=len(train),
        val_clips=len(val),
        val_fraction=val_fraction,
        duration_s=duration,
        rate_hz=float(np.median([d.rate_hz for d in drives if len(d)])),
        **convention.as_dict(),
        label_min_deg=float(y.min()),
        label_mean_deg=float(y.mean()),
        label_max_deg=float(y.max()),
        label_std_deg=float(y.std()),
        label_abs_p95_deg=float(np.percentile(np.abs(y), 95)),
        near_zero_deg=near_zero_deg,
        near_zero_share=float(np.mean(np.abs(y) < near_zero_deg)),
        exactly_zero_share=float(np.mean(y == 0.0)),
        label_rate_p99_deg_per_s=float(np.percentile(rates, 99)) if rates.size else 0.0,
        label_rate_max_deg_per_s=float(rates.max()) if rates.size else 0.0,
        val_zero_rmse_deg=float(np.sqrt(np.mean(val_y**2))) if val_y.size else None,
        train_label_std_deg=float(train_y.std()) if train_y.size else None,
        image_sizes=sorted({f"{f.image_width_px}x{f.image_height_px}" for f in per_drive}),
        per_drive=per_drive,
        test_fraction=test_fraction,
        test_clips=len(test),
        test_zero_rmse_deg=float(np.sqrt(np.mean(test_y**2))) if test_y.size else None,
    )


def format_figures(f: DataFigures) -> str:
    """The human-readable report."""
    q = f"{f.quantity} ({f.unit}, {f.sign})"
    if not f.val_clips:
        val = "no train/validation split (too few frames)"
    elif f.test_fraction > 0:
        val = (
            f"blocks in time per drive: {f.train_clips} training / {f.val_clips} validation "
            f"({f.val_fraction:g}) / {f.test_clips} test clips (last {f.test_fraction:g})"
        )
    else:
        val = (
            f"{f.train_clips} training / {f.val_clips} validation clips (last "
            f"{f.val_fraction:g} of each drive; no test block)"
        )
    zero = f"{f.val_zero_rmse_deg:.3f} deg" if f.val_zero_rmse_deg is not None else "-"
    if f.test_zero_rmse_deg is not None:
        zero += f"; on the test clips: RMSE {f.test_zero_rmse_deg:.3f} deg"
    lines = [f"{f.spec}"]
    lines.append(
        f"  frames {f.frames} in {f.drives} drive(s), {f.duration_s:.1f} s at "
        f"{f.rate_hz:.2f} Hz (median); images {', '.join(f.image_sizes)} (W x H)"
    )
    lines.append(f"  clips of {f.clip_len} frames: {f.clips}; {val}")
    lines.append(f"  label: {q}")
    lines.append(
        f"  label min / mean / max / std: {f.label_min_deg:.3f} / "
        f"{f.label_mean_deg:.3f} / {f.label_max_deg:.3f} / {f.label_std_deg:.3f} deg; "
        f"|label| p95 {f.label_abs_p95_deg:.3f}"
    )
    lines.append(
        f"  near zero (|label| < {f.near_zero_deg:g} deg): "
        f"{100 * f.near_zero_share:.1f} %; exactly 0: {100 * f.exactly_zero_share:.1f} %"
    )
    lines.append(
        f"  label rate of change p99 / max: {f.label_rate_p99_deg_per_s:.1f} / "
        f"{f.label_rate_max_deg_per_s:.1f} deg/s"
    )
    lines.append(f"  zero predictor on the validation clips: RMSE {zero}")
    for d in f.per_drive:
        gaps = f", {d.time_gaps} time gap(s)" if d.time_gaps else ""
        lines.append(
            f"  - {d.name}: {d.frames} frames, {d.duration_s:.1f} s, {d.rate_hz:.2f} Hz, "
            f"{d.image_width_px}x{d.image_height_px}, label {d.label_min_deg:.2f} .. "
            f"{d.label_max_deg:.2f} deg{gaps} ({d.source})"
        )
    return "\n".join(lines)


def write_plot(
    path: str | Path, drives: list[Drive], figures: DataFigures, n_frames: int = PLOT_FRAMES
) -> Path:
    """PNG: the label over time (drives one after the other, validation shaded), a few frames."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise DataError("--plot needs matplotlib (pip install 'stlstm[train]')") from None
    fig = Figure(figsize=(12, 6.5), dpi=100)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, n_frames, height_ratios=[2.2, 1.0])
    ax = fig.add_subplot(grid[0, :])
    offset_s, picks = 0.0, []
    total = max(figures.frames, 1)
    wanted = set(np.linspace(0, total - 1, n_frames).round().astype(int).tolist())
    seen = 0
    for k, d in enumerate(drives):
        if not len(d):
            continue
        t = (np.asarray(d.timestamps_ns, np.int64) - int(d.timestamps_ns[0])) * 1e-9 + offset_s
        ax.plot(
            t, d.steering_deg, color="tab:blue", linewidth=1.0, label="label" if k == 0 else None
        )
        cut, test_cut = block_cuts(len(d), figures.val_fraction, figures.test_fraction)
        if figures.val_clips and cut < test_cut:
            ax.axvspan(
                t[cut],
                t[test_cut - 1],
                color="tab:orange",
                alpha=0.12,
                label="validation" if k == 0 else None,
            )
        if figures.test_clips and test_cut < len(d):
            ax.axvspan(
                t[test_cut], t[-1], color="tab:green", alpha=0.12, label="test" if k == 0 else None
            )
        for i in range(len(d)):
            if seen + i in wanted:
                picks.append((d, i, float(t[i])))
        seen += len(d)
        if k:
            ax.axvline(offset_s, color="grey", linewidth=0.8, linestyle="--")
        offset_s = float(t[-1]) + 1.0 / max(d.rate_hz, 1e-9)
    for _, _, ts in picks:
        ax.axvline(ts, color="tab:red", linewidth=0.6, alpha=0.6)
    ax.axhline(0.0, color="black", linewidth=0.5)
    ax.set_xlabel("time (s), drives one after another")
    ax.set_ylabel(f"{figures.quantity} ({figures.unit}, + = left)")
    ax.set_title(
        f"{figures.spec}: {figures.frames} frames, {figures.drives} drive(s), "
        f"{figures.duration_s:.0f} s"
    )
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right")
    for j, (d, i, ts) in enumerate(picks[:n_frames]):
        sub = fig.add_subplot(grid[1, j])
        sub.imshow(d.read_frame(i))
        sub.set_title(f"t={ts:.1f} s, {float(d.steering_deg[i]):+.1f} deg", fontsize=8)
        sub.axis("off")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png")
    return out


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0])
    add_version(p)
    p.add_argument(
        "spec",
        metavar="SPEC",
        help="a data spec: synthetic[:N[:SEED]], udacity:PATH, udacity-ch2:PATH or comma:PATH",
    )
    p.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    p.add_argument("--plot", metavar="FILE", help="PNG of the label over time with a few frames")
    p.add_argument(
        "--val-fraction",
        type=ranged(Range(0, 1, lo_open=True, hi_open=True)),
        default=DEFAULT_VAL_FRACTION,
        help="the split to report (stlstm-train's default: 0.2)",
    )
    p.add_argument(
        "--test-fraction",
        type=float,
        default=0.0,
        help="the test block, last in each drive, to report (as stlstm-train's "
        "--test-fraction; default 0: none)",
    )
    p.add_argument(
        "--near-zero-deg",
        type=float,
        default=DEFAULT_NEAR_ZERO_DEG,
        help="|label| below this counts as near zero (default 1 deg)",
    )
    return p


@entry_point(PROG)
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if (why := fraction_flags_error(args.val_fraction, args.test_fraction)) is not None:
        parser.error(why)  # flags that do not go together: a usage error
    spec = str(parse_data_spec(args.spec))  # DataError & co: one line, 1 (the wrapper)
    drives = load_drives(spec)
    figures = describe(drives, spec, args.val_fraction, args.near_zero_deg, args.test_fraction)
    print(format_figures(figures))
    if args.plot:  # first: it reads frames, and a failure leaves no --json behind
        write_plot(args.plot, drives, figures)
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(figures.to_dict(), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

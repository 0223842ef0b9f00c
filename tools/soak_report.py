#!/usr/bin/env python3
"""What a soak's logs say over time: per minute, commands, inactive ones, frames dropped (the
source's mailbox), log steps dropped (the writer's queue); and the memory samples' trend.

    python tools/soak_report.py LOG_DIR [SAMPLES.txt]

Also draws them into LOG_DIR/../soak.png (needs matplotlib; without it, one line says so).
Reads the run's rotated MCAP files in name order with the runtime's streaming reader (bounded
memory, whatever their size). The samples file is tools/soak.sh's (t_s rss_mib log_mb files).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from stlstm.runtime.core.errors import StlstmError
from stlstm.runtime.log.plot import figure, save
from stlstm.runtime.log.reader import LogReader
from stlstm.runtime.log.writer import TOPIC_STATUS


def per_minute(files: list[Path]) -> list[tuple[int, int, int, int, int]]:
    """(minute, commands, inactive, frames dropped, log steps dropped) per minute of log time."""
    rows: dict[int, list[int]] = {}
    t0, last_dropped, last_log = None, 0, 0
    for path in files:
        with LogReader(path, topics={TOPIC_STATUS}) as reader:
            for message in reader:
                t0 = message.log_time_ns if t0 is None else t0
                minute = int((message.log_time_ns - t0) / 60e9)
                row = rows.setdefault(minute, [0, 0, 0, 0])
                status = message.value
                row[0] += 1
                row[1] += status["state_name"] != "ACTIVE"
                row[2] += status["dropped_total"] - last_dropped
                row[3] += status.get("log_dropped", 0) - last_log
                last_dropped, last_log = status["dropped_total"], status.get("log_dropped", 0)
    return [(m, v[0], v[1], v[2], v[3]) for m, v in sorted(rows.items())]


def plot(rows: list[tuple[int, int, int, int, int]], samples: np.ndarray, out: Path) -> Path:
    """Per minute: inactive commands and drops; and the memory samples (RSS, log size)."""
    fig, (rates, memory) = figure(2, 6.0)
    minutes = [r[0] for r in rows]
    rates.plot(minutes, [r[2] for r in rows], "o-", ms=3, label="inactive commands")
    rates.plot(minutes, [r[3] for r in rows], "s-", ms=3, label="frames dropped")
    rates.plot(minutes, [r[4] for r in rows], "^-", ms=3, label="log steps dropped")
    rates.set_ylabel("per minute")
    rates.set_xlabel("minute of log time")
    rates.legend(loc="upper right", fontsize=8)
    if len(samples):
        memory.plot(samples[:, 0] / 60, samples[:, 1], color="tab:red", label="RSS (MiB)")
        memory.plot(samples[:, 0] / 60, samples[:, 2], color="tab:gray", label="log (MB)")
        memory.legend(loc="upper left", fontsize=8)
    memory.set_ylabel("MiB / MB")
    memory.set_xlabel("minutes since start")
    memory.tick_params(labelbottom=True)
    for ax in (rates, memory):
        ax.grid(True, alpha=0.3)
    fig.suptitle(f"soak: {sum(r[1] for r in rows)} commands over {len(rows)} minutes")
    return save(fig, out)


def main(argv: list[str]) -> int:
    folder = Path(argv[0])
    files = sorted(folder.glob("*.mcap"))
    rows = per_minute(files)
    print(f"\n{len(files)} log files, {sum(f.stat().st_size for f in files) / 1e6:.0f} MB")
    print(
        f"{'minute':>6} {'commands':>9} {'inactive':>9} {'frames dropped':>15} {'log dropped':>12}"
    )
    for row in rows:
        print(f"{row[0]:>6} {row[1]:>9} {row[2]:>9} {row[3]:>15} {row[4]:>12}")
    data = np.loadtxt(argv[1], skiprows=1, ndmin=2) if len(argv) > 1 else np.zeros((0, 4))
    try:
        print(f"\nwrote {plot(rows, data, folder.parent / 'soak.png')}")
    except StlstmError as exc:
        print(f"\nno figure: {exc}")
    if len(argv) > 1 and len(data) >= 4:
        t, rss = data[:, 0], data[:, 1]
        half = len(t) // 2
        slope = np.polyfit(t[half:], rss[half:], 1)[0] * 3600
        print(
            f"\nRSS: {rss[0]:.0f} MiB at {t[0]:.0f} s, {rss.max():.0f} MiB peak, "
            f"{rss[-1]:.0f} MiB at {t[-1]:.0f} s; trend over the second half "
            f"{slope:+.1f} MiB/h; log {data[-1, 2]:.0f} MB in {int(data[-1, 3])} files"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

#!/usr/bin/env python3
"""What a soak's logs say over time: per minute, commands, inactive ones, frames dropped (the
source's mailbox), log steps dropped (the writer's queue); the memory samples' trend; and what
the independent listener heard: the longest silence between command frames.

    python tools/soak_report.py LOG_DIR [SAMPLES.txt [HEARD.jsonl]]

Also draws them into LOG_DIR/../soak.png (needs matplotlib; without it, one line says so).
Reads the run's rotated MCAP files in name order with the runtime's streaming reader (bounded
memory, whatever their size). The samples file is tools/soak.sh's (t_s rss_mib log_mb files
[owner_mib]); the heard file its listener's (one JSON line per frame: arrival monotonic ns,
arbitration id, data hex).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.config import DEFAULT_DBC_PATH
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


def silences_ms(heard: Path) -> np.ndarray:
    """The gaps between the command frames the listener heard (ms, its own clock)."""
    command_id = SteeringDbc(DEFAULT_DBC_PATH).command.frame_id
    times = []
    with heard.open() as f:
        for line in f:
            try:
                t_ns, frame_id, _ = json.loads(line)
            except ValueError:
                continue  # the last line, cut by the listener's end
            if frame_id == command_id:
                times.append(t_ns)
    return np.diff(np.asarray(times, dtype=np.int64)) / 1e6


def trend_mib_per_h(t_s: np.ndarray, mib: np.ndarray) -> float:
    """The slope over the second half of the samples (the first half has the warm-up)."""
    half = len(t_s) // 2
    return float(np.polyfit(t_s[half:], mib[half:], 1)[0] * 3600)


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
        print(
            f"\nRSS: {rss[0]:.0f} MiB at {t[0]:.0f} s, {rss.max():.0f} MiB peak, "
            f"{rss[-1]:.0f} MiB at {t[-1]:.0f} s; trend over the second half "
            f"{trend_mib_per_h(t, rss):+.1f} MiB/h; log {data[-1, 2]:.0f} MB in "
            f"{int(data[-1, 3])} files"
        )
        if data.shape[1] > 4 and data[:, 4].max() > 0:
            seen = data[:, 4] > 0
            owner = data[seen, 4]
            print(
                f"bus owner RSS: {owner[0]:.1f} MiB at {t[seen][0]:.0f} s, {owner.max():.1f} "
                f"MiB peak; trend over the second half "
                f"{trend_mib_per_h(t[seen], owner):+.2f} MiB/h"
            )
    if len(argv) > 2:
        gaps = silences_ms(Path(argv[2]))
        if len(gaps):
            print(
                f"listener: {len(gaps) + 1} command frames heard; silence between them p50 "
                f"{np.percentile(gaps, 50):.1f} ms, p99.9 {np.percentile(gaps, 99.9):.1f} ms, "
                f"longest {gaps.max():.1f} ms; over 100 ms: {int((gaps > 100).sum())}"
            )
        else:
            print("listener: heard no command frame")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

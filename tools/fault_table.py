#!/usr/bin/env python3
"""The README's "Failure behaviour" table: inject each fault into the real runtime, print what
the bus saw.

    .venv/bin/python tools/fault_table.py [--model M.onnx] [--rt-priority N] [--json OUT]

Every timing row runs the real loop (``loop.run_loop``: the shipped model by default, its
contract's 20 Hz, the default envelope and deadline) on python-can's ``virtual`` bus, with an
independent listener on the same channel: the times are the listener's frames' (python-can
stamps a frame when it goes on the bus), never the loop's own records. Faults are injected by
wrapping the real components (the runner, the source, the log file, the bus), as the tests
do. The other rows run the commands (``stlstm-run``, ``-train``, ``-eval``, ``-models``,
``stlstm-replay``) in this process and report their exit status and first stderr line.

Timings depend on the machine: say its load (``uptime``) next to them. ``--rt-priority N``
runs the loop's threads under SCHED_FIFO (needs root / CAP_SYS_NICE), as on a car computer.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cv2
import numpy as np
from can.interfaces.virtual import VirtualBus

from stlstm.runtime import cli
from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.config import (
    DEFAULT_DBC_PATH,
    DEFAULT_MODEL_PATH,
    CanConfig,
    EnvelopeConfig,
    LogConfig,
    LoopConfig,
    SessionConfig,
)
from stlstm.runtime.core.dbc_names import ACTIVE_SIGNAL, ANGLE_SIGNAL, STATE_SIGNAL
from stlstm.runtime.data.base import Drive
from stlstm.runtime.data.synthetic import SyntheticDrive
from stlstm.runtime.envelope import Fault, State
from stlstm.runtime.hil.faults import GatedFile, StallOnce
from stlstm.runtime.log.reader import read_log
from stlstm.runtime.log.writer import TOPIC_COMMAND, McapLogger, default_log_path, open_new_file
from stlstm.runtime.loop import run_loop
from stlstm.runtime.model_file import load_model
from stlstm.runtime.owner.link import start_in_process_owner
from stlstm.runtime.runner import make_runner
from stlstm.runtime.sources.files import DriveSource

DBC = SteeringDbc(DEFAULT_DBC_PATH)


@dataclass
class Seen:
    """What the listener received: STEERING_CMD send times (s) and signals, statuses."""

    t_s: list[float] = field(default_factory=list)
    active: list[bool] = field(default_factory=list)
    angle: list[float] = field(default_factory=list)
    states: list[int] = field(default_factory=list)

    def max_gap_ms(self) -> float:
        return float(np.max(np.diff(self.t_s)) * 1e3) if len(self.t_s) > 1 else float("nan")

    def first_inactive_after(self, t_s: float) -> float | None:
        return next(
            (t for t, a in zip(self.t_s, self.active, strict=False) if t >= t_s and not a), None
        )

    def last_active_before(self, t_s: float) -> float | None:
        before = [t for t, a in zip(self.t_s, self.active, strict=False) if t < t_s and a]
        return before[-1] if before else None


def drain(bus: can.BusABC) -> Seen:
    seen = Seen()
    while (msg := bus.recv(timeout=0)) is not None:
        signals = DBC.decode(msg.arbitration_id, msg.data)
        if msg.arbitration_id == DBC.command.frame_id:
            seen.t_s.append(msg.timestamp)
            seen.active.append(bool(signals[ACTIVE_SIGNAL]))
            seen.angle.append(float(signals[ANGLE_SIGNAL]))
        else:
            seen.states.append(int(signals[STATE_SIGNAL]))
    return seen


class Bench:
    """Runs the loop once per scenario on a fresh virtual channel."""

    def __init__(self, model_path: Path, rt_priority: int | None, workdir: Path) -> None:
        self.model_path = model_path
        self.model = load_model(model_path, SessionConfig(), stream=True)
        self.rate_hz = self.model.contract.frame_rate_hz
        self.rt = rt_priority
        self.workdir = workdir
        drive = SyntheticDrive(n_frames=160, seed=1)
        self.frames = [drive.read_frame(i) for i in range(160)]
        self._n = 0

    def drive(self, n: int, rate_hz: float | None = None) -> Drive:
        rate = rate_hz or self.rate_hz
        period_ns = int(1e9 / rate)
        frames = [self.frames[i % len(self.frames)] for i in range(n)]
        return Drive(
            "fault-table",
            np.arange(n, dtype=np.int64) * period_ns,
            np.zeros(n, np.float32),
            160,
            320,
            rate,
            lambda i: frames[i],
            "synthetic",
        )

    def run(
        self,
        source,
        runner=None,
        opener=None,
        bus_factory=None,
        log_config=None,
        stop=None,
        **loop_kw,
    ):
        self._n += 1
        channel = f"fault-table-{os.getpid()}-{self._n}"
        mcap = self.workdir / f"run{self._n}.mcap"
        listener = can.Bus(interface="virtual", channel=channel)
        opener_bus = (
            bus_factory(channel)
            if bus_factory
            else (lambda: can.Bus(interface="virtual", channel=channel))
        )
        loop_config = LoopConfig(rt_priority=self.rt, **loop_kw)
        config = log_config or LogConfig(path=str(mcap))
        log_path = Path(config.path or mcap)
        try:
            with (
                start_in_process_owner(
                    DBC, opener_bus, CanConfig(), loop_config.envelope, 1.0 / self.rate_hz
                ) as tx,
                McapLogger(
                    log_path,
                    config,
                    opener=opener or open_new_file,
                    on_error=(lambda m: stop.set()) if stop is not None else None,
                ) as logger,
                source,
            ):
                summary = run_loop(
                    loop_config,
                    source,
                    self.model,
                    tx,
                    logger,
                    stop=stop,
                    runner=runner,
                )
            seen = drain(listener)
        finally:
            listener.shutdown()
        return summary, seen, log_path


# ---------------------------------------------------------------------------- fault wrappers


class OnFrame(DriveSource):
    """A drive that calls ``action(self)`` when it reads frame ``at`` (in the source thread)."""

    def __init__(self, drive: Drive, at: int, action, rate_hz=None) -> None:
        super().__init__([drive], rate_hz=rate_hz)
        self.at, self.action = at, action
        self.when: float | None = None

    def _read_internal(self, timeout_s):
        if self._i == self.at and self.when is None:
            self.when = time.time()
            self.action(self)
        return super()._read_internal(timeout_s)


class DownBus(VirtualBus):
    def __init__(self, channel: str, down: threading.Event) -> None:
        super().__init__(channel=channel)
        self.down = down

    def send(self, msg, timeout=None):
        if self.down.is_set():
            raise can.CanOperationError("Network is down")
        super().send(msg, timeout)


# ---------------------------------------------------------------------------- the rows


def ms(x: float | None) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.0f} ms"


def row_inference_stall(b: Bench, stall_s: float, stage: str = "infer") -> dict:
    stalling = StallOnce(make_runner(b.model), stage, 30, stall_s)  # one frame's stage
    _summary, seen, mcap = b.run(DriveSource([b.drive(80)]), runner=stalling)
    start = stalling.started
    last = seen.last_active_before(start)
    first = seen.first_inactive_after(start)
    cmds = read_log(mcap).topic(TOPIC_COMMAND)
    late_active = sum(1 for c in cmds if c["input_faults"] & Fault.LATE_RESULT and c["active"])
    gap_active = sum(1 for c in cmds if c["tick_faults"] & Fault.FRAME_GAP and c["active"])
    what = "streaming-tail" if stage == "tail" else "inference"
    return {
        "fault": f"{what} stall {stall_s:g} s",
        "first_inactive_ms": None if first is None or last is None else (first - last) * 1e3,
        "fault_to_inactive_ms": None if first is None else (first - start) * 1e3,
        "max_gap_ms": seen.max_gap_ms(),
        "saw": f"longest gap {ms(seen.max_gap_ms())}; first inactive "
        f"{ms((first - last) * 1e3 if first and last else None)} after the last "
        f"active command ({ms((first - start) * 1e3 if first else None)} after the "
        f"stall began); late results sent active: {late_active}; active commands on "
        f"a window across the gap: {gap_active}",
    }


def row_log_stall(b: Bench, stall_s: float) -> dict:
    gate = threading.Event()
    gate.set()

    def stall(_src) -> None:
        gate.clear()
        threading.Timer(stall_s, gate.set).start()

    source = OnFrame(b.drive(60), 25, stall)
    summary, seen, _ = b.run(source, opener=lambda p: GatedFile(p, gate=gate))
    start = source.when
    assert start is not None, "the stall never started"
    during = [
        a for t, a in zip(seen.t_s, seen.active, strict=False) if start <= t <= start + stall_s
    ]
    return {
        "fault": f"MCAP write stall {stall_s:g} s",
        "max_gap_ms": seen.max_gap_ms(),
        "saw": f"longest gap {ms(seen.max_gap_ms())}; {len(during)} commands during the "
        f"stall, {during.count(False)} inactive; log steps dropped "
        f"{summary.log.dropped}",
    }


def row_disk_full(b: Bench) -> dict:
    path = b.workdir / "full.mcap"
    cfg = LogConfig(path=str(path), flush_period_s=0.2, chunk_size_bytes=64 * 1024)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        summary, seen, _ = b.run(
            DriveSource([b.drive(100)]),
            opener=lambda p: GatedFile(p, space=2_000_000),
            log_config=cfg,
        )
    log = read_log(path)
    return {
        "fault": "disk full under the MCAP (2 MB left)",
        "max_gap_ms": seen.max_gap_ms(),
        "saw": f"logging stopped once ({(summary.log.error or '')[:60]}...), the run went "
        f"on to the end of the source ({summary.frames} frames, ended: "
        f"{summary.end_reason}); last 2 commands active: "
        f"{seen.active[-2:].count(True)}; the file reads back "
        f"{len(log.topic(TOPIC_COMMAND))} commands (truncated: {log.truncated})",
    }


def row_same_second(b: Bench) -> dict:
    """Two runs' loggers opening the same default name at once (``stlstm-run`` without
    ``--mcap`` in the same second: ``default_log_path()`` is the same for both)."""
    first = default_log_path(b.workdir / "same-second")
    cfg = LogConfig(path=str(first), auto_name=True, min_free_mb=0)
    with McapLogger(first, cfg) as one, McapLogger(first, cfg) as two:
        for logger in (one, two):
            logger.log_event("info", "hello")
    files = [Path(f) for f in one.stats.files + two.stats.files]
    whole = [not read_log(f).truncated for f in files]
    return {
        "fault": "two runs started in the same second (default log name)",
        "saw": f"{len(files)} logs ({', '.join(f.name for f in files)}), each complete: "
        f"{all(whole)}",
    }


def row_source_stall(b: Bench, stall_s: float) -> dict:
    source = OnFrame(b.drive(60), 25, lambda _src: time.sleep(stall_s))
    _summary, seen, _ = b.run(source)
    first = seen.first_inactive_after(source.when)
    idx = seen.t_s.index(first) if first is not None else None
    last = seen.t_s[idx - 1] if idx else None
    return {
        "fault": f"source stall {stall_s:g} s",
        "max_gap_ms": seen.max_gap_ms(),
        "first_inactive_ms": None if first is None else (first - last) * 1e3,
        "saw": f"first inactive {ms((first - last) * 1e3 if first else None)} after the last "
        f"frame's command; longest gap {ms(seen.max_gap_ms())}",
    }


def row_ends(b: Bench) -> list[dict]:
    rows = []
    for how in ("end of source", "--max-frames", "--duration"):
        ends: dict[str, dict[str, Any]] = {
            "--max-frames": {"max_frames": 30},
            "--duration": {"duration_s": 2.0},
        }
        kw = ends.get(how, {})
        n = 400 if how == "--duration" else 50
        summary, seen, _ = b.run(DriveSource([b.drive(n)]), **kw)
        rows.append(_end_row(how, seen, summary.end_reason))
    return rows


def _end_row(how: str, seen: Seen, reason: str) -> dict:
    stopped = seen.states[-2:].count(State.STOPPED)
    return {
        "fault": how,
        "saw": f"last 2 frames on the bus: active bits "
        f"{[int(a) for a in seen.active[-2:]]}, STATE STOPPED x{stopped} "
        f"(ended: {reason}); longest gap {ms(seen.max_gap_ms())}",
    }


def row_signals(b: Bench) -> list[dict]:
    rows = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        channel = f"fault-table-sig-{sig}"
        listener = can.Bus(interface="virtual", channel=channel)
        mcap = b.workdir / f"sig{int(sig)}.mcap"

        def send(sig=sig, mcap=mcap) -> None:
            while not (mcap.exists() and mcap.stat().st_size > 100_000):
                time.sleep(0.05)
            time.sleep(1.0)
            os.kill(os.getpid(), sig)

        threading.Thread(target=send, daemon=True).start()
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            rc = cli.main(
                [
                    "--model",
                    str(b.model_path),
                    "--synthetic-frames",
                    "2000",
                    "--mcap",
                    str(mcap),
                    "--can-interface",
                    "virtual",
                    "--can-channel",
                    channel,
                    *(["--rt-priority", str(b.rt)] if b.rt else []),
                ]
            )
        seen = drain(listener)
        listener.shutdown()
        rows.append(_end_row(f"{signal.Signals(sig).name} (exit {rc})", seen, "stopped"))
    return rows


def row_can_outage(b: Bench, down_s: float) -> dict:
    down = threading.Event()
    up_at = {}

    def outage(_src) -> None:
        down.set()

        def up() -> None:
            up_at["t"] = time.time()
            down.clear()

        threading.Timer(down_s, up).start()

    source = OnFrame(b.drive(80), 25, outage)
    _summary, seen, _ = b.run(source, bus_factory=lambda ch: lambda: DownBus(ch, down))
    back = next(t for t in seen.t_s if t >= up_at["t"])
    active = next(
        (t for t, a in zip(seen.t_s, seen.active, strict=False) if t >= up_at["t"] and a), None
    )
    return {
        "fault": f"CAN send failing for {down_s:g} s",
        "max_gap_ms": seen.max_gap_ms(),
        "saw": f"first command {ms((back - up_at['t']) * 1e3)} after the bus was usable again, "
        f"active again {ms((active - up_at['t']) * 1e3 if active else None)} after",
    }


def row_rate_limit(b: Bench, label: str, drive: Drive, rate_hz: float | None) -> dict:
    _summary, seen, _ = b.run(DriveSource([drive], rate_hz=rate_hz))
    worst = 0.0
    for i in range(1, len(seen.t_s)):
        if seen.active[i] and seen.active[i - 1]:
            dt = seen.t_s[i] - seen.t_s[i - 1]
            worst = max(worst, max(abs(seen.angle[i] - seen.angle[i - 1]) - 0.01, 0) / dt)
    return {
        "fault": label,
        "saw": f"fastest change between two active commands, in bus time: "
        f"{worst:.0f} deg/s (limit {EnvelopeConfig().max_rate_deg_per_s:g}: "
        f"the default envelope); active commands "
        f"{seen.active.count(True)} of {len(seen.active)}",
    }


def row_gil(b: Bench) -> dict:
    """A pure-Python busy thread beside the loop: what the GIL does to the deadline."""
    stop = threading.Event()

    def hog() -> None:
        x = 0
        while not stop.is_set():
            x = (x * 31 + 7) % 1_000_003  # holds the GIL between switch intervals

    thread = threading.Thread(target=hog, daemon=True)
    thread.start()
    try:
        source = OnFrame(b.drive(60), 25, lambda _src: time.sleep(0.5))  # a stall: deadlines
        summary, seen, _ = b.run(source)
    finally:
        stop.set()
    late = summary.deadline_late_ms
    return {
        "fault": f"a busy pure-Python thread (GIL, switch interval "
        f"{sys.getswitchinterval() * 1e3:g} ms) + source stall 0.5 s",
        "max_gap_ms": seen.max_gap_ms(),
        "saw": f"longest gap {ms(seen.max_gap_ms())}; deadline wake-up late by "
        f"{max(late, default=0):.1f} ms at most; handoff p99 "
        f"{np.percentile([t.handoff_ns / 1e6 for t in summary.timings], 99):.2f} ms",
    }


def run_cmd(main, argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except SystemExit as exc:  # a command that exits (argparse --help and the like)
            rc = int(exc.code or 0)
    lines = [line for line in err.getvalue().strip().splitlines() if line.strip()]
    errors = [line for line in lines if ": error: " in line]  # not a progress bar's line
    shown = errors[0] if errors else (lines[0] if lines else "")
    after = len(lines) - lines.index(shown) - 1 if shown else 0  # not the self-test's line
    return rc, shown + (f" (+{after} lines)" if after else "")


def _repo_on_path() -> None:
    """The checkout's root on sys.path: the rows borrow the tests' fixture writers."""
    root = str(Path(__file__).resolve().parents[1])
    if root not in sys.path:
        sys.path.insert(0, root)


def rows_inputs(b: Bench) -> list[dict]:
    """Bad values and paths: each command's exit status and its one line."""
    _repo_on_path()
    from tests.onnx_fixtures import write_mean_model  # the tiny contract models

    w = b.workdir
    rows = []
    model = str(b.model_path)
    base = ["--model", model, "--can-interface", "virtual", "--no-mcap", "--max-frames", "3"]
    for rate in (-20.0, 1e9, 0.0, float("nan")):
        path = write_mean_model(w / f"rate{rate}", frame_rate_hz=rate)
        rows.append(
            (
                "stlstm-run",
                f"contract frame_rate_hz = {rate:g}",
                run_cmd(
                    cli.main, ["--model", str(path), "--no-mcap", "--can-interface", "virtual"]
                ),
            )
        )
    for args in (
        ["--max-angle-deg", "1000"],
        ["--stale-periods", "1e300"],
        ["--stale-periods", "inf"],
        ["--rate", "nan"],
        ["--synthetic-seed", "-1"],
    ):
        rows.append(("stlstm-run", " ".join(args), run_cmd(cli.main, [*base, *args])))
    (w / "file").write_text("x")
    for where in (str(w), str(w / "file" / "run.mcap"), "/dev/full", "/proc/run.mcap"):
        rows.append(
            (
                "stlstm-run",
                f"--mcap {where}",
                run_cmd(cli.main, [*base[:-3], "--mcap", where, "--max-frames", "3"]),
            )
        )
    images = w / "imgs"
    images.mkdir(exist_ok=True)
    for i in range(8):
        cv2.imwrite(str(images / f"{i:03d}.jpg"), cv2.cvtColor(b.frames[i], cv2.COLOR_RGB2BGR))
    victim = images / "005.jpg"
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 3])
    rows.append(
        (
            "stlstm-run",
            "a JPEG cut to a third (--images)",
            run_cmd(
                cli.main,
                [
                    "--model",
                    model,
                    "--can-interface",
                    "virtual",
                    "--images",
                    str(images),
                    "--fast",
                    "--no-mcap",
                ],
            ),
        )
    )
    flipped = w / "flipped.onnx"
    data = bytearray(Path(model).read_bytes())
    for i in range(len(data) // 2, len(data) // 2 + 64):
        data[i] ^= 0xFF
    flipped.write_bytes(bytes(data))
    rows.append(
        (
            "stlstm-run",
            "64 flipped bytes in the model's weights",
            run_cmd(cli.main, ["--model", str(flipped), "--no-mcap", "--can-interface", "virtual"]),
        )
    )
    rows_same = row_same_second(b)
    rows += _training_rows(w, victim)
    return [
        {"fault": f"`{cmd} {what}`", "saw": f"exit {rc}: {line}"} for cmd, what, (rc, line) in rows
    ] + [rows_same]


def _training_rows(w: Path, cut_jpeg: Path) -> list[tuple[str, str, tuple[int, str]]]:
    try:
        from stlstm.models.evaluate import main as eval_main
        from stlstm.models.summary import main as models_main
        from stlstm.models.train import main as train_main
    except ImportError:  # an edge install: no torch
        return []
    from tests.fixtures_data import write_udacity_fixture

    csv = write_udacity_fixture(w / "udacity", n_frames=12)
    victim = sorted((w / "udacity" / "IMG").glob("*.jpg"))[5]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 3])
    train = [
        "--model",
        "stlstm",
        "--preset",
        "tiny",
        "--data",
        "synthetic:40",
        "--epochs",
        "1",
        "--out",
        str(w / "train"),
    ]
    rows = [
        (
            "stlstm-train",
            "--out under a file",
            run_cmd(train_main, [*train[:-1], str(w / "file" / "out")]),
        ),
        ("stlstm-train", "--batch-size 0", run_cmd(train_main, [*train, "--batch-size", "0"])),
        ("stlstm-train", "--lr nan", run_cmd(train_main, [*train, "--lr", "nan"])),
        (
            "stlstm-train",
            "--crop-top-frac 0.6 --crop-bottom-frac 0.5",
            run_cmd(train_main, [*train, "--crop-top-frac", "0.6", "--crop-bottom-frac", "0.5"]),
        ),
        (
            "stlstm-train",
            "a Udacity folder with a JPEG cut to a third",
            run_cmd(
                train_main,
                [
                    "--model",
                    "stlstm",
                    "--preset",
                    "tiny",
                    "--data",
                    f"udacity:{csv}",
                    "--epochs",
                    "1",
                    "--val-fraction",
                    "0.25",
                    "--out",
                    str(w / "train-cut"),
                ],
            ),
        ),
        (
            "stlstm-eval",
            "--json under a file",
            run_cmd(
                eval_main,
                ["--data", "synthetic:40", str(w / "x.ckpt"), "--json", str(w / "file" / "e")],
            ),
        ),
        (
            "stlstm-models",
            "--json under a file",
            run_cmd(models_main, ["--json", str(w / "file" / "m.json")]),
        ),
    ]
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL_PATH)
    p.add_argument("--rt-priority", type=int, default=None)
    p.add_argument("--json", type=Path, help="also write the rows as JSON")
    p.add_argument("--only", choices=("timing", "inputs"), help="only these rows")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="fault-table-") as tmp:
        b = Bench(args.model, args.rt_priority, Path(tmp))
        rows: list[dict] = []
        if args.only != "inputs":
            for stall_s in (1.0, 0.3, 0.12):
                rows.append(row_inference_stall(b, stall_s))
            rows.append(row_inference_stall(b, 1.0, stage="tail"))
            rows.append(row_log_stall(b, 0.5))
            rows.append(row_disk_full(b))
            for stall_s in (1.0, 0.3, 0.12, 0.08):
                rows.append(row_source_stall(b, stall_s))
            rows += row_signals(b) + row_ends(b)
            rows.append(row_can_outage(b, 0.5))
            rows.append(row_rate_limit(b, "`--fast`", b.drive(120), 0.0))
            rows.append(
                row_rate_limit(
                    b, "a 1-fps recording played with `--rate 20`", b.drive(40, rate_hz=1.0), 20.0
                )
            )
            rows.append(row_gil(b))
        if args.only != "timing":
            rows += rows_inputs(b)
    load = os.getloadavg()
    print(
        f"model {args.model.name} at {b.rate_hz:g} Hz; load average {load[0]:.1f} "
        f"{load[1]:.1f} {load[2]:.1f}; rt priority {args.rt_priority}\n"
    )
    print("| fault | what the bus (or the user) saw |\n|---|---|")
    for row in rows:
        print(f"| {row['fault']} | {row['saw']} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())

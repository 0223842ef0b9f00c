"""``stlstm-hil``: the hardware-in-the-loop bench: ``stlstm-run`` on a real SocketCAN bus.

The bench starts ``stlstm-run`` as a separate process on ``vcan0`` with a known recording (a
Udacity-format recording it writes from the synthetic drive, at the model's frame rate, with a
gap in its timestamps: the source stalls there), listens on the same bus with python-can,
decodes every frame with the repository's DBC and drives these faults while it runs:

1. the bus goes down and comes back (``ip link set vcan0 down/up``, needs root),
2. inference stalls (1 s, one frame's: injected inside the runtime process by
   ``stlstm.runtime.hil.faults``, which runs the real ``stlstm-run`` with a stalling runner),
3. the source stalls (the recording's gap),
4. the log's disk stalls (1 s of blocked writes, injected the same way),
5. the run ends: SIGKILL (default), SIGTERM (``--end-signal term``), or the end of the
   recording (``--no-kill``).

Then it checks what it saw on the bus and in the run's MCAP log (``stlstm.runtime.hil.checks``:
DBC IDs, checksums, counters, statuses, rate, frame→CAN time, bus = log, offline inference and
the replayed envelope, and each fault's promised behaviour).

It writes into ``--out``: ``bus.log`` (candump ``-L`` format: ``(t) vcan0 2E4#...``),
``report.json`` (every check, the numbers, the configuration), ``run.mcap``, ``run.png`` (the
run drawn: steering, latency, state and faults over time, when matplotlib is installed) and
``runtime.log`` (the runtime's own), ``recording/``; prints a table. Exit status
(``stlstm.runtime.core.errors``): 0 every check passed, 1 the bench could not run (no vcan0, a
model it refuses, no room for its output), 2 a usage error (a bad flag or value), 3 a check
failed (the table and report.json say which).

    stlstm-hil --model model.onnx --out runs/hil
    python3 tools/vcan_vm.py -- .venv/bin/stlstm-hil --model model.onnx   # kernel without CAN

Clocks: every bench time is ``time.monotonic_ns()``; bus frames carry the kernel's receive
timestamp (wall clock), converted to the monotonic clock with the offset read at start. The
runtime's MCAP times (``t_mono_ns``, latencies) use the same monotonic clock: one machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cv2
import numpy as np

from ..can_tx import ChecksumError, SteeringDbc
from ..core import config as cfg
from ..core.cliargs import (
    EXIT_CHECK_FAILED,
    EXIT_FAILURE,
    OneLineParser,
    add_session_args,
    add_version,
    entry_point,
    help_formatter,
    ranged,
)
from ..core.config import DEFAULT_DBC_PATH, DEFAULT_MODEL_PATH, Range
from ..core.contract import GRAPH_UNROLLED, ContractError
from ..core.dbc_names import ACTIVE_SIGNAL
from ..core.errors import StlstmError
from ..data.synthetic import SyntheticDrive
from ..data.udacity import UdacityConfig
from ..log.reader import LogContents, LogMessage, LogReader, LogReadError
from ..log.writer import TOPIC_LOG, TOPIC_STATUS
from ..model_file import read_graph_file
from ..session import ModelFileError
from .checks import FAIL, PASS, SKIP, Analysis, Check, analyse, fault_table

PROG = "stlstm-hil"
EXIT_BENCH = EXIT_FAILURE  # 1: the bench could not run (every command's "could not start")
EXIT_MEANINGS = {
    0: "every check passed",
    EXIT_FAILURE: "the bench could not run (no vcan0, the model refused, no room "
    "for its output, ...)",
    EXIT_CHECK_FAILED: "a check failed (the table and report.json say which)",
}


class HilError(StlstmError, RuntimeError):
    """The bench cannot run: no bus, no model, a configuration that cannot work."""


@dataclass(frozen=True)
class HilConfig:
    """One bench run. ``bus_down_at_s`` and ``kill_at_s`` count from the first *active*
    steering command on the bus (the runtime is steering); ``stall_at_s``, ``infer_stall_at_s``
    and ``log_stall_at_s`` are recording times (the frame at that time). None turns a fault
    off."""

    model_path: str = str(DEFAULT_MODEL_PATH)
    out_dir: str = "runs/hil"
    channel: str = "vcan0"
    # The faults are spaced so that each one starts while the runtime steers again after the
    # one before (recovering from a 1 s stall at 4 Hz takes ~2.2 s in the VM: the window
    # refills, then recover_frames good frames); overlapping faults test nothing clearly.
    duration_s: float = 19.5  # recording length, not counting the stall
    seed: int = 0
    bus_down_at_s: float | None = 1.5
    bus_down_s: float = 1.5
    stall_at_s: float | None = 10.5
    stall_s: float = 1.0  # at most UdacityConfig.max_gap_s (a longer gap splits the drive)
    infer_stall_at_s: float | None = 6.5  # recording time of the frame whose inference stalls
    infer_stall_s: float = 1.0
    log_stall_at_s: float | None = 14.0  # recording time of the frame from which writes block
    log_stall_s: float = 1.0
    kill_at_s: float | None = 17.0  # None: the recording ends the run
    end_signal: str = "kill"  # "kill" (SIGKILL) or "term" (SIGTERM) at kill_at_s
    stale_periods: float = 2.0  # passed to stlstm-run --stale-periods
    recover_frames: int = 3  # passed to stlstm-run --recover-frames
    threads: int = 1
    silence_periods: float = 5.0  # the bench reports no steering command for this long
    rate_tolerance: float = 0.2  # command rate within this fraction of the model's
    max_latency_ms: float | None = None  # frame -> CAN, p99; None: one frame period
    slack_s: float = 0.25  # allowance on every promised time (scheduling, emulation)
    tol_deg: float = 1e-3  # model outputs vs offline inference
    startup_timeout_s: float = 180.0  # spawn -> first command
    first_active_timeout_s: float = 20.0  # first command -> first active one (else the faults
    # are timed from the first command: a runtime that never steers)
    runtime_cmd: tuple[str, ...] = (sys.executable, "-m", "stlstm.runtime.cli")


@dataclass
class BenchReport:
    checks: list[Check]
    metrics: dict[str, Any]
    config: dict[str, Any]
    files: dict[str, str]

    @property
    def passed(self) -> bool:
        return all(c.status != FAIL for c in self.checks)

    def to_json(self) -> str:
        body = {
            "passed": self.passed,
            "checks": [dataclasses.asdict(c) for c in self.checks],
            "metrics": self.metrics,
            "config": self.config,
            "files": self.files,
        }
        return json.dumps(body, indent=1, default=_json_default)

    def table(self) -> str:
        width = max([len("check")] + [len(c.name) for c in self.checks])
        lines = [f"{'check':<{width}}  result  detail"]
        lines += [f"{c.name:<{width}}  {c.status:<6}  {c.detail}" for c in self.checks]
        rows = self.metrics.get("fault_to_inactive", [])
        if rows:
            lines += ["", "fault -> first inactive command on the bus:"]
            for row in rows:
                ms = row.get("first_inactive_ms")
                text = f"{ms:.0f} ms" if ms is not None else "none"
                if row.get("silence_noticed_ms") is not None:
                    text += (
                        f" (no command at all; silence noticed {row['silence_noticed_ms']:.0f} ms"
                        " after the last one)"
                    )
                lines.append(f"  {row['fault']}: {text}")
        return "\n".join(lines)


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    return str(value)


# ---------------------------------------------------------------- the recording


@dataclass(frozen=True)
class Recording:
    """The Udacity-format recording the runtime plays; ``stall_after_index``: the last frame
    before the gap (None: no gap). ``recorded_rate_hz``: its timestamps' rate when that is not
    ``rate_hz`` (a model slower than the Udacity loader's largest gap allows: the frames are
    recorded closer together and the runtime plays them at ``rate_hz``)."""

    folder: Path
    frames: int
    rate_hz: float
    stall_after_index: int | None
    recorded_rate_hz: float | None = None


def write_recording(folder: Path, config: HilConfig, rate_hz: float) -> Recording:
    """Write ``driving_log.csv`` + ``IMG/center_*.jpg`` from the synthetic drive (reused when
    the same one is already there). Raises HilError for a stall the loader would split."""
    n = max(round(config.duration_s * rate_hz), 10)
    max_gap_s = UdacityConfig().max_gap_s
    recorded_hz = None if 1.0 / rate_hz <= max_gap_s else 1.0 / max_gap_s  # one drive, unsplit
    period_ms = 1000.0 / (recorded_hz or rate_hz)
    stall_idx = None
    if config.stall_at_s is not None:
        if config.stall_s > UdacityConfig().max_gap_s:
            raise HilError(
                f"stall_s {config.stall_s} s: at most {UdacityConfig().max_gap_s} s "
                f"(a longer gap starts a new drive in the Udacity loader)"
            )
        stall_idx = min(max(int(config.stall_at_s * rate_hz), 3), n - 2)
    stamp = {
        "frames": n,
        "rate_hz": rate_hz,
        "seed": config.seed,
        "stall_after": stall_idx,
        "stall_s": config.stall_s,
        "recorded_rate_hz": recorded_hz,
        "format": 1,
    }
    recording = Recording(folder, n, rate_hz, stall_idx, recorded_hz)
    stamp_path = folder / "recording.json"
    if stamp_path.is_file() and json.loads(stamp_path.read_text()) == stamp:
        return recording
    (folder / "IMG").mkdir(parents=True, exist_ok=True)
    synth = SyntheticDrive(n_frames=n, seed=config.seed)
    drive = synth.as_drive()
    base_ms = 1_700_000_000_000  # 2023-11-14 22:13:20 UTC, any fixed time will do
    rows = []
    for i in range(n):
        t_ms = base_ms + round(i * period_ms)
        if stall_idx is not None and i > stall_idx:
            t_ms += round(config.stall_s * 1000 - period_ms)
        name = "center_" + time.strftime("%Y_%m_%d_%H_%M_%S", time.gmtime(t_ms // 1000))
        name += f"_{t_ms % 1000:03d}.jpg"
        rgb = drive.read_frame(i)
        cv2.imwrite(str(folder / "IMG" / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        # The simulator's own label: its road-wheel angle / 25 deg, positive = right.
        steer = float(np.clip(-synth.road_wheel_deg[i] / 25.0, -1.0, 1.0))
        rows.append(f"IMG/{name}, , , {steer:.6f}, 0, 0, 10\n")
    (folder / "driving_log.csv").write_text("".join(rows))
    stamp_path.write_text(json.dumps(stamp))
    return recording


# ---------------------------------------------------------------- the bus monitor


@dataclass(frozen=True)
class RxFrame:
    """A frame seen on the bus: ``t_ns`` monotonic (from the kernel's receive timestamp)."""

    t_ns: int
    arbitration_id: int
    data: bytes
    is_extended: bool


@dataclass
class Silence:
    """No steering command since ``last_ns``; noticed at ``detected_ns``; over at ``end_ns``."""

    last_ns: int
    detected_ns: int
    end_ns: int | None = None


class BusMonitor(threading.Thread):
    """Receives every frame on the bus, writes the candump log, watches for silence.

    Bus errors (the interface going down: ENETDOWN) are recorded, never fatal.
    """

    def __init__(
        self,
        bus: can.BusABC,
        channel: str,
        log_path: Path,
        command_id: int,
        silence_ns: int,
        is_active: Callable[[bytes], bool] = lambda data: False,
    ) -> None:
        super().__init__(name="hil-monitor", daemon=True)
        self.bus = bus
        self.writer = can.CanutilsLogWriter(str(log_path), channel=channel)
        self.command_id = command_id
        self.is_active = is_active
        self.first_active = threading.Event()
        self.silence_ns = silence_ns
        self.frames: list[RxFrame] = []
        self.bus_errors: list[tuple[int, str]] = []
        self.silences: list[Silence] = []
        self.first_command = threading.Event()
        self._stopping = threading.Event()
        self._wall_to_mono_ns = time.time_ns() - time.monotonic_ns()
        self._last_command_ns: int | None = None

    def run(self) -> None:
        while not self._stopping.is_set():
            try:
                msg = self.bus.recv(timeout=0.02)
            except (can.CanError, OSError) as exc:
                self.bus_errors.append((time.monotonic_ns(), str(exc)))
                time.sleep(0.02)
                continue
            now = time.monotonic_ns()
            if msg is not None:
                self._received(msg, now)
            last = self._last_command_ns
            in_silence = bool(self.silences) and self.silences[-1].end_ns is None
            if last is not None and now - last > self.silence_ns and not in_silence:
                self.silences.append(Silence(last, now))

    def _received(self, msg: can.Message, now_ns: int) -> None:
        msg.is_rx = True  # the bench received it (socketcan marks local senders as Tx)
        self.writer.on_message_received(msg)
        t_ns = int(msg.timestamp * 1e9) - self._wall_to_mono_ns if msg.timestamp else now_ns
        self.frames.append(RxFrame(t_ns, msg.arbitration_id, bytes(msg.data), msg.is_extended_id))
        if msg.arbitration_id == self.command_id and not msg.is_extended_id:
            if self.silences and self.silences[-1].end_ns is None:
                self.silences[-1].end_ns = t_ns
            self._last_command_ns = t_ns
            self.first_command.set()
            if not self.first_active.is_set() and self.is_active(bytes(msg.data)):
                self.first_active.set()

    def stop(self) -> None:
        self._stopping.set()
        self.join(timeout=5.0)
        self.writer.stop()


# ---------------------------------------------------------------- running the scenario


@dataclass
class Timeline:
    """What the bench did, when (monotonic ns)."""

    spawn_ns: int = 0
    first_command_ns: int | None = None
    bus_down_ns: int | None = None
    bus_up_ns: int | None = None  # ``ip link set up`` returned (the latest the link came up)
    bus_up_start_ns: int | None = None  # it was started (the earliest: under emulation the
    # command itself can take longer than the runtime needs to resume)
    bus_error: str | None = None
    kill_ns: int | None = None  # the end signal (SIGKILL or SIGTERM) was sent
    runtime_rc: int | None = None
    injected: dict[str, tuple[int, float]] = field(default_factory=dict)  # hil.faults' record
    injection_used: bool = False  # the runtime ran under hil.faults
    first_active_ns: int | None = None  # the first active command: the faults' time zero
    runtime_alive_after_bus: bool | None = None
    end_ns: int = 0


DEFAULT_RUNTIME_CMD = HilConfig.runtime_cmd
FAULTS_FILE = "faults.json"


def uses_injection(config: HilConfig) -> bool:
    """Whether the run goes through ``hil.faults`` (faults asked for, the real stlstm-run)."""
    asked = config.infer_stall_at_s is not None or config.log_stall_at_s is not None
    return asked and tuple(config.runtime_cmd) == DEFAULT_RUNTIME_CMD


def runtime_argv(config: HilConfig, recording: Recording, mcap_path: Path) -> list[str]:
    """The runtime's command line; the in-process faults go through ``hil.faults`` (only for
    the real stlstm-run: another runtime command gets none)."""
    cmd = list(config.runtime_cmd)
    injected = []
    rate = recording.rate_hz
    if config.infer_stall_at_s is not None:
        injected += [
            "--infer-stall-at-frame",
            str(round(config.infer_stall_at_s * rate)),
            "--infer-stall-s",
            str(config.infer_stall_s),
        ]
    if config.log_stall_at_s is not None:
        injected += [
            "--log-stall-at-frame",
            str(round(config.log_stall_at_s * rate)),
            "--log-stall-s",
            str(config.log_stall_s),
        ]
    if uses_injection(config):
        cmd = [
            sys.executable,
            "-m",
            "stlstm.runtime.hil.faults",
            *injected,
            "--record",
            str(mcap_path.parent / FAULTS_FILE),
            "--",
        ]
    return [
        *cmd,
        "--model",
        config.model_path,
        "--udacity",
        str(recording.folder),
        "--can-interface",
        "socketcan",
        "--can-channel",
        config.channel,
        "--mcap",
        str(mcap_path),
        "--no-images",
        "--threads",
        str(config.threads),
        "--stale-periods",
        str(config.stale_periods),
        "--recover-frames",
        str(config.recover_frames),
        *(("--rate", str(recording.rate_hz)) if recording.recorded_rate_hz else ()),
    ]


def set_link(channel: str, state: str) -> str | None:
    """``ip link set dev CHANNEL up|down``; returns ip's error, None when it worked."""
    try:
        done = subprocess.run(
            ["ip", "link", "set", "dev", channel, state],
            check=False,
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc)
    return None if done.returncode == 0 else (done.stderr.strip() or f"exit {done.returncode}")


Note = Callable[[str], None]


def _quiet(_message: str) -> None:
    """The default progress callback: nothing."""


@dataclass
class Scenario:
    """Drives the faults against one running ``stlstm-run`` process."""

    config: HilConfig
    proc: subprocess.Popen
    monitor: BusMonitor
    recording: Recording
    timeline: Timeline
    note: Note = _quiet

    def run(self) -> None:
        """Wait for the first command, then bring the bus down/up and kill the runtime."""
        if not self._wait_first_command():
            return
        cfg = self.config
        if cfg.bus_down_at_s is not None and self._sleep_until(cfg.bus_down_at_s):
            self._bus_fault()
        if cfg.kill_at_s is not None and self._sleep_until(cfg.kill_at_s):
            if cfg.end_signal == "term":
                self._terminate()
            else:
                self._kill()
        else:
            play_s = self.recording.frames / self.recording.rate_hz + cfg.stall_s
            try:
                self.proc.wait(timeout=play_s + 120.0)
            except subprocess.TimeoutExpired:
                self.note("the runtime did not end after the recording")

    def _wait_first_command(self) -> bool:
        deadline = time.monotonic() + self.config.startup_timeout_s
        while not self.monitor.first_command.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.note(f"no steering command (runtime exit {self.proc.poll()})")
                return False
        t0 = next(
            f.t_ns for f in self.monitor.frames if f.arbitration_id == self.monitor.command_id
        )
        self.timeline.first_command_ns = t0
        self.note(
            f"first steering command {(t0 - self.timeline.spawn_ns) / 1e9:.1f} s after "
            f"starting stlstm-run"
        )
        deadline = min(deadline, time.monotonic() + self.config.first_active_timeout_s)
        while not self.monitor.first_active.wait(0.1):  # the faults' time zero: steering
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.note("no active steering command; faults timed from the first command")
                self.timeline.first_active_ns = t0
                return True
        self.timeline.first_active_ns = next(
            f.t_ns
            for f in self.monitor.frames
            if f.arbitration_id == self.monitor.command_id and self.monitor.is_active(f.data)
        )
        return True

    def _sleep_until(self, offset_s: float) -> bool:
        """Sleep until ``offset_s`` after the first active command; False if the runtime
        ended. Call it once the first active command was seen."""
        if self.timeline.first_active_ns is None:
            raise HilError("the fault scenario started before the first active steering command")
        due_ns = self.timeline.first_active_ns + offset_s * 1e9
        while time.monotonic_ns() < due_ns:
            if self.proc.poll() is not None:
                return False
            time.sleep(0.01)
        return self.proc.poll() is None  # a fault due while the runtime was gone: not done

    def _bus_fault(self) -> None:
        t, cfg = self.timeline, self.config
        if os.geteuid() != 0:
            t.bus_error = "bringing the bus down needs root"
            self.note(f"bus fault skipped: {t.bus_error}")
            return
        t.bus_down_ns = time.monotonic_ns()
        t.bus_error = set_link(cfg.channel, "down")
        self.note(f"{cfg.channel} down for {cfg.bus_down_s:g} s")
        time.sleep(cfg.bus_down_s)
        t.bus_up_start_ns = time.monotonic_ns()
        error = set_link(cfg.channel, "up")
        t.bus_up_ns = time.monotonic_ns()
        t.bus_error = t.bus_error or error
        t.runtime_alive_after_bus = self.proc.poll() is None
        self.note(f"{cfg.channel} up; runtime alive: {t.runtime_alive_after_bus}")

    def _terminate(self) -> None:
        t = self.timeline
        self.proc.send_signal(signal.SIGTERM)
        t.kill_ns = time.monotonic_ns()
        self.note("runtime sent SIGTERM; it must end disengaged")
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.note("the runtime did not end within 60 s of SIGTERM")
        time.sleep(0.2)

    def _kill(self) -> None:
        t = self.timeline
        self.proc.send_signal(signal.SIGKILL)
        t.kill_ns = time.monotonic_ns()
        self.proc.wait(timeout=30)
        self.note("runtime killed (SIGKILL); watching the bus go silent")
        limit = time.monotonic() + self.monitor.silence_ns / 1e9 + 10.0
        while time.monotonic() < limit:
            if any(s.end_ns is None and s.detected_ns >= t.kill_ns for s in self.monitor.silences):
                silence = self.monitor.silences[-1]
                self.note(
                    f"silence noticed {(silence.detected_ns - silence.last_ns) / 1e9:.2f} "
                    f"s after the last steering command"
                )
                break
            time.sleep(0.02)
        time.sleep(0.2)


def open_bench_bus(channel: str) -> can.BusABC:
    """The bench's own SocketCAN bus; raises HilError saying how to get one."""
    try:
        return can.Bus(interface="socketcan", channel=channel)
    except (OSError, can.CanError, ImportError) as exc:
        raise HilError(
            f"cannot open SocketCAN {channel} ({exc}); create it with sudo "
            f"tools/vcan_setup.sh, or run the bench in the VM: python3 tools/vcan_vm.py -- "
            f".venv/bin/stlstm-hil ..."
        ) from None


def run_runtime(
    config: HilConfig,
    bus: can.BusABC,
    recording: Recording,
    out: Path,
    dbc: SteeringDbc,
    rate_hz: float,
    note: Note = _quiet,
) -> tuple[BusMonitor, Timeline]:
    """Start stlstm-run, monitor the bus while the scenario runs, stop everything."""
    timeline = Timeline()
    silence_ns = int(config.silence_periods / rate_hz * 1e9)
    monitor = BusMonitor(
        bus,
        config.channel,
        out / "bus.log",
        dbc.command.frame_id,
        silence_ns,
        is_active=lambda data: _active(dbc, data),
    )
    monitor.start()
    try:
        with open(out / "runtime.log", "wb") as runtime_log:
            timeline.spawn_ns = time.monotonic_ns()
            note(
                f"starting stlstm-run on {config.channel} ({recording.frames} frames at "
                f"{recording.rate_hz:g} Hz)"
            )
            proc = subprocess.Popen(
                runtime_argv(config, recording, out / "run.mcap"),
                stdin=subprocess.DEVNULL,
                stdout=runtime_log,
                stderr=subprocess.STDOUT,
            )
            try:
                Scenario(config, proc, monitor, recording, timeline, note).run()
            finally:
                _stop_process(proc)
                timeline.runtime_rc = proc.returncode
    finally:
        if timeline.bus_down_ns is not None:
            set_link(config.channel, "up")
        timeline.end_ns = time.monotonic_ns()
        monitor.stop()
    return monitor, timeline


def _active(dbc: SteeringDbc, data: bytes) -> bool:
    try:
        return bool(dbc.decode(dbc.command.frame_id, data)[ACTIVE_SIGNAL])
    except (ChecksumError, ValueError, KeyError):
        return False


def _stop_process(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ---------------------------------------------------------------- the run's log


def read_log_tolerant(path: Path) -> tuple[LogContents, bool, list[str]]:
    """Read an MCAP log that may be cut short (a killed runtime): every complete step.

    Streams it with the runtime's one reader (``log_reader.LogReader``). Returns (contents,
    complete, log texts). Messages after the last ``/status`` (the last message of a step) are
    dropped, so every kept step is whole; a damaged file keeps what came before the damage.
    """
    out = LogContents()
    pending: list[LogMessage] = []  # the step being read, kept once its /status arrives
    texts: list[str] = []
    complete = True
    reader = LogReader(path)
    try:
        with reader:
            for message in reader:
                pending.append(message)
                if message.topic == TOPIC_STATUS:
                    for kept in pending:
                        out.add(kept)
                        if kept.topic == TOPIC_LOG:
                            texts.append(kept.value.message)
                    pending = []
        complete = not reader.truncated
    except LogReadError as exc:
        if not Path(path).is_file():
            raise HilError(f"{path}: cannot read the run's log: {exc}") from None
        complete = False  # damaged: keep what was read
    out.metadata = reader.metadata
    out.truncated = not complete
    return out, complete, texts


# ---------------------------------------------------------------- the bench


def run_hil(config: HilConfig, note: Note = _quiet) -> BenchReport:
    """Run the scenario and the checks; write report.json. Raises HilError."""
    model_path = Path(config.model_path)
    try:
        contract = read_graph_file(model_path, GRAPH_UNROLLED).contract
    except (ContractError, ModelFileError) as exc:
        raise HilError(str(exc)) from None
    except OSError as exc:
        raise HilError(f"{model_path}: cannot read the model: {exc.strerror}") from None
    rate_hz = contract.frame_rate_hz
    if config.stall_at_s is not None and config.stall_s <= (config.stale_periods + 1) * (
        1.0 / rate_hz
    ):
        raise HilError(
            f"stall_s {config.stall_s} s is too short to go stale: more than "
            f"stale_periods + 1 frame periods needed (or no stall: --no-stall)"
        )
    if config.end_signal not in ("kill", "term"):
        raise HilError(f"end_signal {config.end_signal!r}: allowed kill or term")
    out = Path(config.out_dir)
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    with open_bench_bus(config.channel) as bus:
        out.mkdir(parents=True, exist_ok=True)
        recording = write_recording(out / "recording", config, rate_hz)
        for name in ("run.mcap", FAULTS_FILE):
            (out / name).unlink(missing_ok=True)
        monitor, timeline = run_runtime(config, bus, recording, out, dbc, rate_hz, note)
        timeline.injected = _injected_faults(out / FAULTS_FILE)
        timeline.injection_used = uses_injection(config)
    texts: list[str] = []
    log, complete = LogContents(), False
    if (out / "run.mcap").is_file():
        log, complete, texts = read_log_tolerant(out / "run.mcap")
    analysis = Analysis(
        config,
        contract,
        dbc,
        timeline,
        recording,
        monitor.frames,
        monitor.silences,
        log,
        complete,
        runtime_log_tail=_last_line(out / "runtime.log"),
    )
    checks = analyse(analysis)
    metrics: dict[str, Any] = {c.name: c.values for c in checks}
    if analysis.steps:
        metrics["fault_to_inactive"] = fault_table(analysis)
    metrics["runtime_log_events"] = texts[:50]
    metrics["bench_bus_errors"] = [text for _, text in monitor.bus_errors]
    files = {
        name: str(out / name)
        for name in ("bus.log", "run.mcap", "runtime.log", "report.json", "recording")
    }
    report = BenchReport(checks, metrics, dataclasses.asdict(config), files)
    (out / "report.json").write_text(report.to_json())
    return report


def _injected_faults(path: Path) -> dict[str, tuple[int, float]]:
    """What ``hil.faults`` recorded: fault name -> (start, monotonic ns; length, s)."""
    try:
        return {k: (int(v[0]), float(v[1])) for k, v in json.loads(path.read_text()).items()}
    except (OSError, ValueError, TypeError, IndexError):
        return {}


def _last_line(path: Path) -> str:
    try:
        lines = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return lines[-1] if lines else ""


SECONDS = Range(0, 3600, unit="s")
POSITIVE_S = Range(0, 3600, lo_open=True, unit="s")
EPILOG = """examples:
  stlstm-hil --model model.onnx --out runs/hil
  python3 tools/vcan_vm.py -- .venv/bin/stlstm-hil --model model.onnx   (kernel without CAN)
"""


def build_parser() -> argparse.ArgumentParser:
    d = HilConfig()
    p = OneLineParser(
        prog=PROG,
        formatter_class=help_formatter(),
        epilog=EPILOG,
        exit_statuses=EXIT_MEANINGS,
        description="The hardware-in-the-loop bench: stlstm-run on a real "
        "SocketCAN bus,\nwith bus, inference, source and log-disk faults "
        "injected, checked from the bus\nand the run's log.",
    )
    add_version(p)
    p.add_argument("--model", default=d.model_path, help="the ONNX model stlstm-run runs")
    p.add_argument(
        "--out",
        default=d.out_dir,
        metavar="DIR",
        help="output folder (bus.log, report.json, run.mcap, runtime.log)",
    )
    p.add_argument(
        "-c",
        "--channel",
        default=d.channel,
        help="the SocketCAN channel both stlstm-run and the bench use (python-can's "
        "-c; the bench is SocketCAN only: it takes the link down and up)",
    )
    p.add_argument(
        "--duration",
        type=ranged(POSITIVE_S),
        default=d.duration_s,
        metavar="S",
        help="recording length in seconds",
    )
    p.add_argument(
        "--seed", type=ranged(cfg.SEED), default=d.seed, metavar="N", help="synthetic drive seed"
    )
    f = p.add_argument_group("faults (times are recording seconds)")
    f.add_argument(
        "--bus-down-at",
        type=ranged(SECONDS),
        default=d.bus_down_at_s,
        metavar="S",
        help="when the bus goes down (ip link set down)",
    )
    f.add_argument(
        "--bus-down-for",
        type=ranged(POSITIVE_S),
        default=d.bus_down_s,
        metavar="S",
        help="how long it stays down",
    )
    f.add_argument("--no-bus-fault", action="store_true", help="leave the bus up")
    f.add_argument(
        "--stall-at",
        type=ranged(SECONDS),
        default=d.stall_at_s,
        metavar="S",
        help="recording time of the source stall (a gap in its timestamps)",
    )
    f.add_argument(
        "--stall-for",
        type=ranged(POSITIVE_S),
        default=d.stall_s,
        metavar="S",
        help="length of the source stall",
    )
    f.add_argument("--no-stall", action="store_true", help="no gap in the recording")
    f.add_argument(
        "--infer-stall-at",
        type=ranged(SECONDS),
        default=d.infer_stall_at_s,
        metavar="S",
        help="recording time of the frame whose inference stalls",
    )
    f.add_argument(
        "--infer-stall-for",
        type=ranged(POSITIVE_S),
        default=d.infer_stall_s,
        metavar="S",
        help="length of the inference stall",
    )
    f.add_argument("--no-infer-stall", action="store_true", help="no inference stall")
    f.add_argument(
        "--log-stall-at",
        type=ranged(SECONDS),
        default=d.log_stall_at_s,
        metavar="S",
        help="recording time from which the log's writes block",
    )
    f.add_argument(
        "--log-stall-for",
        type=ranged(POSITIVE_S),
        default=d.log_stall_s,
        metavar="S",
        help="how long the log's writes block",
    )
    f.add_argument("--no-log-stall", action="store_true", help="no log-disk stall")
    f.add_argument(
        "--kill-at",
        type=ranged(SECONDS),
        default=d.kill_at_s,
        metavar="S",
        help="when the end signal is sent",
    )
    f.add_argument(
        "--end-signal",
        choices=("kill", "term"),
        default=d.end_signal,
        help="SIGKILL (the process cannot speak) or SIGTERM (it must disengage)",
    )
    f.add_argument("--no-kill", action="store_true", help="let the recording end instead")
    r = p.add_argument_group("the runtime under test")
    r.add_argument(
        "--stale-periods",
        type=ranged(cfg.DEADLINE_PERIODS),
        default=d.stale_periods,
        metavar="P",
        help="stlstm-run --stale-periods",
    )
    r.add_argument(
        "--recover-frames",
        type=ranged(cfg.RECOVER_FRAMES),
        default=d.recover_frames,
        metavar="N",
        help="stlstm-run --recover-frames",
    )
    add_session_args(
        r,
        threads_default=d.threads,
        opt_level=False,
        threads_help="stlstm-run --threads (onnxruntime intra-op threads)",
    )
    c = p.add_argument_group("checks")
    c.add_argument(
        "--silence-periods",
        type=ranged(Range(0, 1000, lo_open=True)),
        default=d.silence_periods,
        metavar="P",
        help="frame periods without a steering command the bench calls silence",
    )
    c.add_argument(
        "--rate-tolerance",
        type=ranged(Range(0, 1, lo_open=True)),
        default=d.rate_tolerance,
        metavar="FRACTION",
        help="the command rate must be the model's within this fraction",
    )
    c.add_argument(
        "--max-latency-ms",
        type=ranged(Range(0, 10_000, lo_open=True, unit="ms")),
        default=d.max_latency_ms,
        metavar="MS",
        help="frame -> CAN p99 budget (default: one frame period)",
    )
    c.add_argument(
        "--slack",
        type=ranged(SECONDS),
        default=d.slack_s,
        metavar="S",
        help="allowance on every promised time (scheduling, emulation)",
    )
    c.add_argument(
        "--tol-deg",
        type=ranged(Range(0, 360, unit="deg")),
        default=d.tol_deg,
        metavar="DEG",
        help="model outputs vs offline inference",
    )
    c.add_argument(
        "--startup-timeout",
        type=ranged(POSITIVE_S),
        default=d.startup_timeout_s,
        metavar="S",
        help="stlstm-run start -> its first command",
    )
    c.add_argument(
        "--first-active-timeout",
        type=ranged(POSITIVE_S),
        default=d.first_active_timeout_s,
        metavar="S",
        help="first command -> first active one; after it the faults are timed "
        "from the first command",
    )
    return p


def config_from_args(args: argparse.Namespace) -> HilConfig:
    return HilConfig(
        model_path=args.model,
        out_dir=args.out,
        channel=args.channel,
        duration_s=args.duration,
        seed=args.seed,
        bus_down_at_s=None if args.no_bus_fault else args.bus_down_at,
        bus_down_s=args.bus_down_for,
        stall_at_s=None if args.no_stall else args.stall_at,
        stall_s=args.stall_for,
        kill_at_s=None if args.no_kill else args.kill_at,
        infer_stall_at_s=None if args.no_infer_stall else args.infer_stall_at,
        infer_stall_s=args.infer_stall_for,
        log_stall_at_s=None if args.no_log_stall else args.log_stall_at,
        log_stall_s=args.log_stall_for,
        end_signal=args.end_signal,
        stale_periods=args.stale_periods,
        recover_frames=args.recover_frames,
        threads=args.threads,
        silence_periods=args.silence_periods,
        rate_tolerance=args.rate_tolerance,
        max_latency_ms=args.max_latency_ms,
        slack_s=args.slack,
        tol_deg=args.tol_deg,
        startup_timeout_s=args.startup_timeout,
        first_active_timeout_s=args.first_active_timeout,
    )


def _print_note(message: str) -> None:
    print(f"{PROG}: {message}", file=sys.stderr, flush=True)


def draw_run(run_log: Path, note: Callable[[str], None]) -> Path | None:
    """``run.png`` beside the bench's ``run.mcap`` (``stlstm-log plot``'s picture: steering,
    latency, state and faults over time), or None with a note why not (no log, no matplotlib:
    a picture is never a reason to fail the bench)."""
    from ..log.plot import plot_run  # matplotlib, lazily, inside

    if not run_log.is_file():
        note(f"no run picture: {run_log} was not written")
        return None
    try:
        png, _ = plot_run(run_log, run_log.with_suffix(".png"))
    except StlstmError as exc:
        note(f"no run picture: {exc}")
        return None
    return png


@entry_point(PROG)
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    report = run_hil(config_from_args(args), note=_print_note)  # HilError & co: 1 (the wrapper)
    print(report.table())
    if (png := draw_run(Path(report.files["run.mcap"]), _print_note)) is not None:
        print(f"{PROG}: the run drawn: {png}")
    verdict = "PASS" if report.passed else "FAIL"
    counts = {s: sum(c.status == s for c in report.checks) for s in (PASS, FAIL, SKIP)}
    print(
        f"{PROG}: {verdict}: {counts[PASS]} passed, {counts[FAIL]} failed, {counts[SKIP]} "
        f"skipped; report {report.files['report.json']}, bus log {report.files['bus.log']}"
    )
    return 0 if report.passed else EXIT_CHECK_FAILED


if __name__ == "__main__":
    sys.exit(main())

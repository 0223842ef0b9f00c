"""``python -m stlstm.runtime.hil.faults [FAULTS] -- STLSTM-RUN ARGS``: the real stlstm-run, with
faults injected from inside, for the HIL bench.

Some faults cannot be made from outside a process: an inference that stalls, a disk that
stops taking writes. This runs ``stlstm.runtime.cli.main`` unchanged in this process (so the
bench still tests the real runtime, on the real bus, in a process of its own), after wrapping
two of its components, as the fault-injection tests do in-process:

- ``--infer-stall-at-frame N --infer-stall-s S``: the runner's critical-path inference of the
  N-th frame (0-based) sleeps S seconds first;
- ``--gil-hold-at-frame N --gil-hold-s S``: before the N-th frame's inference, one C call
  holds the GIL S seconds (:func:`hold_gil`: no thread of the process runs);
  ``--gil-hold-when PATH`` in place of the frame: before the first inference after PATH
  exists (the caller creates it once the run steers: the fault then hits an ACTIVE stream);
- ``--log-stall-at-frame N --log-stall-s S``: from the N-th frame on, the MCAP file's writes
  block for S seconds (a stalled disk).

Each fault's start (``time.monotonic_ns()``, the same clock as the bench's on one machine) and
length are written to ``--record FILE`` (JSON) the moment it begins, so a later SIGKILL does not
lose them. Exit status: stlstm-run's.
"""

from __future__ import annotations

import argparse
import ctypes
import errno
import functools
import json
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO, cast

from .. import cli, perception
from ..log.writer import open_new_file
from ..model_file import LoadedModel
from ..runner import Inference, Runner
from ..window import FrameWindow


class FaultRecord:
    """The faults as they happen, rewritten to ``path`` at each (JSON: name -> [start_ns, s])."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.faults: dict[str, list[float]] = {}
        self._lock = threading.Lock()

    def began(self, name: str, seconds: float) -> None:
        with self._lock:
            self.faults[name] = [time.monotonic_ns(), seconds]
            if self.path is not None:
                self.path.write_text(json.dumps(self.faults))


class StallOnce:
    """A runner (the real one underneath) with one stage of one frame stalled: ``stage``
    "infer" (the critical path) or "tail" (after the send), of frame ``at`` (0-based), for
    ``stall_s``, sleeping (``how`` "sleep") or holding the GIL (``how`` "gil", one C call:
    :func:`hold_gil`). ``started``: when it began (``time.time()``); ``on_start(name, s)``
    (a :meth:`FaultRecord.began`) is told then. The one stall of the fault tests
    (tests/runtime/test_loop.py), the fault table (tools/fault_table.py) and the HIL bench
    (this module's ``main``)."""

    def __init__(
        self,
        runner: Runner,
        stage: str,
        at: int,
        stall_s: float,
        how: str = "sleep",
        on_start: Callable[[str, float], None] | None = None,
        when: Callable[[], bool] | None = None,
    ) -> None:
        if stage not in ("infer", "tail") or how not in ("sleep", "gil"):
            raise ValueError(f"stall stage {stage!r} / how {how!r}")
        self._runner = runner
        self.kind = runner.kind
        self.model = getattr(runner, "model", None)
        self.contract = getattr(runner, "contract", None)
        self.stage, self.at, self.stall_s, self.how = stage, at, stall_s, how
        self.on_start = on_start
        self.when = when  # in place of ``at``: the first call once it says yes
        self.calls = {"infer": 0, "tail": 0}
        self.started: float | None = None

    def _maybe(self, stage: str) -> None:
        self.calls[stage] += 1
        if stage != self.stage or self.started is not None:
            return
        due = self.when() if self.when is not None else self.calls[stage] == self.at + 1
        if due:
            self.started = time.time()
            if self.on_start is not None:
                self.on_start(
                    f"{stage}_{'stall' if self.how == 'sleep' else 'gil_hold'}", self.stall_s
                )
            if self.how == "gil":
                hold_gil(self.stall_s)
            else:
                time.sleep(self.stall_s)

    def infer(self, window: FrameWindow) -> Inference:
        self._maybe("infer")
        return self._runner.infer(window)

    def after_send(self, window: FrameWindow) -> None:
        self._maybe("tail")
        self._runner.after_send(window)

    def reset(self) -> None:
        self._runner.reset()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._runner, name)


class StallingRunner:
    """Delegates to the real runner; stalls before one frame's inference, and starts the log
    stall at its frame (the frames are counted here, in the perception thread)."""

    def __init__(
        self, runner: Runner, config: argparse.Namespace, record: FaultRecord, disk: StallingDisk
    ) -> None:
        if config.infer_stall_at_frame is not None:
            runner = cast(
                Runner,
                StallOnce(
                    runner,
                    "infer",
                    config.infer_stall_at_frame,
                    config.infer_stall_s,
                    "sleep",
                    lambda _n, s: record.began("infer_stall", s),
                ),
            )
        if config.gil_hold_at_frame is not None or config.gil_hold_when is not None:
            trigger = config.gil_hold_when
            runner = cast(
                Runner,
                StallOnce(
                    runner,
                    "infer",
                    config.gil_hold_at_frame if config.gil_hold_at_frame is not None else -1,
                    config.gil_hold_s,
                    "gil",
                    lambda _n, s: record.began("gil_hold", s),
                    trigger.exists if trigger is not None else None,
                ),
            )
        self._runner, self._config, self._record, self._disk = runner, config, record, disk
        self.kind = runner.kind
        self._frames = 0

    def infer(self, window: FrameWindow) -> Inference:
        n, self._frames = self._frames, self._frames + 1
        cfg = self._config
        if cfg.log_stall_at_frame is not None and n == cfg.log_stall_at_frame:
            self._record.began("log_stall", cfg.log_stall_s)
            self._disk.stall(cfg.log_stall_s)
        return self._runner.infer(window)  # the stalls: StallOnce, wrapped in __init__

    def after_send(self, window: FrameWindow) -> None:
        self._runner.after_send(window)

    def reset(self) -> None:
        self._runner.reset()

    def close(self) -> None:
        self._runner.close()


def hold_gil(seconds: float) -> None:
    """One C call that keeps the GIL ``seconds`` long: libc's ``usleep`` through
    ``ctypes.PyDLL`` (which, unlike ``CDLL``, does not release the GIL around the call): no
    other thread of this process runs meanwhile."""
    ctypes.PyDLL(None).usleep(int(seconds * 1e6))


class StallingDisk:
    """Opens the log files; while stalled, their writes wait (the writer thread blocks)."""

    def __init__(self) -> None:
        self._until_ns = 0

    def stall(self, seconds: float) -> None:
        self._until_ns = time.monotonic_ns() + int(seconds * 1e9)

    def open(self, path: Path) -> BinaryIO:
        # a file object that delegates all but write(): a BinaryIO as far as the logger knows
        return cast(BinaryIO, _StallingFile(open_new_file(path), self))

    def wait(self) -> None:
        while (left := self._until_ns - time.monotonic_ns()) > 0:
            time.sleep(left / 1e9)


class _StallingFile:
    def __init__(self, f: BinaryIO, disk: StallingDisk) -> None:
        self._f, self._disk = f, disk

    def write(self, data: Any) -> int:
        self._disk.wait()
        return self._f.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)


class GatedFile:
    """A real file (``open_new_file``) for fault tests: writes wait while ``gate`` is clear (a
    stalled disk) and fail with ENOSPC past ``space`` bytes (a full disk)."""

    def __init__(
        self, path: Path, gate: threading.Event | None = None, space: int | None = None
    ) -> None:
        self._f = open_new_file(path)
        self.gate, self.space, self.written = gate, space, 0

    def write(self, data: Any) -> int:
        if self.gate is not None:
            self.gate.wait()
        if self.space is not None and self.written + len(data) > self.space:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.written += len(data)
        return self._f.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)

    @classmethod
    def open(cls, path: Path, **kw: Any) -> BinaryIO:
        """One, typed as the BinaryIO the logger's opener returns (it delegates all but write)."""
        return cast(BinaryIO, cls(path, **kw))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m stlstm.runtime.hil.faults", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--infer-stall-at-frame", type=int)
    p.add_argument("--infer-stall-s", type=float, default=1.0)
    p.add_argument("--gil-hold-at-frame", type=int)
    p.add_argument("--gil-hold-s", type=float, default=0.3)
    p.add_argument("--gil-hold-when", type=Path, help="hold once this file exists")
    p.add_argument("--log-stall-at-frame", type=int)
    p.add_argument("--log-stall-s", type=float, default=1.0)
    p.add_argument("--record", type=Path, help="JSON file of the faults' start times")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    split = argv.index("--") if "--" in argv else len(argv)
    config = build_parser().parse_args(argv[:split])
    record, disk = FaultRecord(config.record), StallingDisk()
    real_make_runner = perception.make_runner
    # the real stlstm-run with two of its factories wrapped (patched by name, as a test would)

    def stalling_make_runner(model: LoadedModel) -> StallingRunner:
        return StallingRunner(real_make_runner(model), config, record, disk)

    setattr(perception, "make_runner", stalling_make_runner)  # noqa: B010
    setattr(cli, "McapLogger", functools.partial(cli.McapLogger, opener=disk.open))  # noqa: B010
    return cli.main(argv[split + 1 :])


if __name__ == "__main__":
    sys.exit(main())

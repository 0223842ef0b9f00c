"""The run: the control path owns the bus and keeps its own clock; perception and logging beside it.

::

    source thread      perception thread                  control (the calling thread)
    ─────────────      ─────────────────                  ────────────────────────────
    read, pace ─Frame─▶ mailbox (latest wins; drops) ─▶ preprocess → window → infer ─Percept─┐
                                                                                             ▼
                        after "sent": the streaming tail ◀─sent── handoff ── wait ≤ deadline ◀┘
                                                     │  decide (envelope) → STEERING_CMD
                                                     │  + STEERING_STATUS → CAN
                                                     └─StepRecord─▶ log queue ─▶ writer → MCAP

Usable as a library (``stlstm-bench`` reuses it): ``run_loop(config, source, model, can_tx,
logger) -> RunSummary``.

**The control path never waits** on perception or logging. It waits for the next result only until
its deadline: ``stale_after_periods`` frame periods after the previous command. A result that comes
in time is decided and sent at once (its latency is what it was before the split: the handoff adds a
thread switch); none by the deadline gives an inactive command (``STALE_INPUT``: the source gave no
frame; ``DEADLINE_MISSED``: a frame was in inference, or waited while the tail of the previous one
ran). A result older than ``max_latency_periods`` frame periods when it arrives is late and goes out
inactive (``LATE_RESULT``). So the gap between two commands is at most the deadline (plus the
control thread's wake-up latency, measured in ``RunSummary``), whatever stalls. Logging is a
non-blocking put on a bounded queue (``mcap_log``). The policy of each decision is
``control.Controller``; the window's reset policy is ``perception.Perception``.

**Every way out is disengaged**: the end of the source, ``max_frames``, ``duration_s``, the
``stop`` event (SIGINT/SIGTERM in ``stlstm-run``), a source error, an exception anywhere, even
a second Ctrl-C: the control thread sends ``end_commands`` inactive commands (state STOPPED),
one period apart, before it returns. Only a kill (SIGKILL, a crash of the interpreter) cannot:
the receiver then sees the rolling counter stop and its own timeout (docs/failure-behaviour.md,
"Failure behaviour").

Clocks: every time here is ``time.monotonic_ns()``; a frame's ``t_ns`` is its source's clock.
"""

from __future__ import annotations

import contextlib
import gc
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .can_tx import CanSender, LateNews, SentFrame, SteeringDbc, TxResult
from .control import (
    TICK_DEADLINE,
    TICK_END,
    TICK_ERROR,
    TICK_FRAME,
    Controller,
    Decision,
    Tick,
)
from .core.angle import BusConversion, bus_conversion_for_signal
from .core.config import LoopConfig, flatten
from .core.preprocess import FrameError
from .envelope import Fault, State, fault_names
from .log.writer import METADATA_LOOP, METADATA_MODEL, LogStats, McapLogger
from .model_file import LoadedModel
from .owner.wire import Stats
from .perception import STAGE_AFTER_SEND, STAGE_INFER, Percept, Perception
from .realtime import CONTROL, WORKER, WRITER, set_thread_priority, thread_priority
from .runner import Runner
from .sources.files import EndOfSource, FrameSource, SourceError, SourceReader
from .steps import StepRecord, StepTimings, TimingRing

if TYPE_CHECKING:
    from .owner.link import OwnerLink

__all__ = ["STAGE_AFTER_SEND", "STAGE_INFER", "RunSummary", "StepRecord", "StepTimings", "run_loop"]

MAX_KEPT_TIMINGS = 72_000  # per-frame timings kept in RunSummary (1 hour at 20 Hz)
POLL_S = 0.05  # how often a waiting perception thread looks at its stop flag


@dataclass
class RunSummary:
    """What a run did; ``timings`` has one entry per processed frame, for the most recent
    frames only: a run on a car lasts hours, so it is a fixed-size ring (``MAX_KEPT_TIMINGS``,
    about an hour at 20 Hz, 5.8 MB allocated at the start; the MCAP log keeps every frame's
    timings).

    ``max_command_gap_ms``: the longest time between two commands put on the bus;
    ``deadline_late_ms``: how late the control thread woke up for a deadline (p99 and max):
    scheduling and the GIL, measured."""

    runner: str = ""
    frames: int = 0
    commands: int = 0
    stale_commands: int = 0  # deadline commands (no result in time), the start-up ones included
    late_results: int = 0
    dropped: int = 0
    can_errors: int = 0
    can_reopens: int = 0
    late_reports: int = 0  # frames a bus owner reported after the wait for them (not errors)
    fault_steps: dict[str, int] = field(default_factory=dict)  # fault name -> commands with it
    timings: TimingRing = field(default_factory=lambda: TimingRing(MAX_KEPT_TIMINGS))
    end_reason: str = ""
    error: str | None = None
    log: LogStats | None = None  # the recorder's (final once the logger is closed)
    max_command_gap_ms: float = 0.0
    deadline_late_ms: list[float] = field(default_factory=list)  # bounded like timings
    warnings: list[str] = field(default_factory=list)
    bus_owner: str = ""  # the bus owner's scheduling (format_owner_stats), when there is one
    # the tail's frame-only part on its own thread (SessionConfig.tail_thread): its runs, and
    # those the next tail ran inline since the thread had not
    tail_early: dict[str, int] | None = None

    def latency_ms(self, percentile: float) -> float:
        values = self.timings.column("latency_ns")
        return float(np.percentile(values, percentile)) / 1e6 if len(values) else float("nan")

    def late_wakeup_ms(self, percentile: float) -> float:
        values = self.deadline_late_ms
        return float(np.percentile(values, percentile)) if values else 0.0

    def format(self) -> str:
        faults = ", ".join(f"{k} {v}" for k, v in sorted(self.fault_steps.items())) or "none"
        return (
            f"frames {self.frames}, dropped {self.dropped}, commands {self.commands} "
            f"({self.stale_commands} on the deadline, {self.late_results} late), latency "
            f"p50 {self.latency_ms(50):.2f} ms p99 {self.latency_ms(99):.2f} ms, longest "
            f"gap between commands {self.max_command_gap_ms:.1f} ms, CAN errors "
            f"{self.can_errors} (reopens {self.can_reopens}, late reports "
            f"{self.late_reports}), fault steps: {faults}; runner "
            f"{self.runner}; ended: {self.end_reason}"
            + (f"; bus owner: {self.bus_owner}" if self.bus_owner else "")
            + (
                f"; tail thread: {self.tail_early['runs']} parts, "
                f"{self.tail_early['inline']} run inline"
                if self.tail_early
                else ""
            )
        )


def format_owner_stats(stats: Stats) -> str:
    """The bus owner's measurements in one line (the run summary's)."""
    return (
        f"heartbeats {stats.heartbeats} (woke late p50 {stats.late_p50_ms:.2f} p99 "
        f"{stats.late_p99_ms:.2f} max {stats.late_max_ms:.2f} ms), hop decision->bus p50 "
        f"{stats.hop_p50_ms:.3f} p99 {stats.hop_p99_ms:.3f} max {stats.hop_max_ms:.3f} ms "
        f"over {stats.forwarded} commands, longest gap {stats.max_gap_ms:.1f} ms, reports "
        f"lost {stats.lost_reports}"
    )


def model_bus_conversion(model: LoadedModel, dbc: SteeringDbc, config: LoopConfig) -> BusConversion:
    """How ``model``'s output becomes the DBC's angle; AngleError when it cannot (a road-wheel
    model without ``config.steering_ratio``, a DBC that states no quantity, a max angle the
    signal cannot carry)."""
    return bus_conversion_for_signal(
        model.contract.steering_convention,
        dbc.angle_signal,
        config.steering_ratio,
        f"model {model.unrolled.path}",
        str(dbc.path),
        config.envelope.max_angle_deg,
    )


def _keep_bounded(values: list, value: object) -> None:
    values.append(value)
    if len(values) > MAX_KEPT_TIMINGS:
        del values[: len(values) - MAX_KEPT_TIMINGS // 2]  # amortised: one cut per half-window


# ---------------------------------------------------------------------------- the handoff


@dataclass(frozen=True)
class _End:
    reason: str
    error: str | None = None


class _Handoff:
    """Perception -> control: results in order, and how perception ended (never blocks)."""

    def __init__(self) -> None:
        self._items: deque[Percept | _End] = deque()
        self._cond = threading.Condition()

    def put(self, item: Percept | _End) -> None:
        with self._cond:
            self._items.append(item)
            self._cond.notify_all()

    def get(self, timeout_s: float) -> Percept | _End | None:
        with self._cond:
            if not self._items and timeout_s > 0:
                self._cond.wait(timeout_s)
            return self._items.popleft() if self._items else None


@dataclass
class _Sent:
    """The control thread's side of a frame's timings, and the signal that its command is out."""

    event: threading.Event = field(default_factory=threading.Event)
    handoff_ns: int = 0
    envelope_ns: int = 0
    can_ns: int = 0
    log_ns: int = 0
    latency_ns: int = 0
    bus_ns: int = 0
    seq: int = -1


# ---------------------------------------------------------------------------- perception


class _PerceptionThread(threading.Thread):
    """Frames from the mailbox through :class:`Perception`; each result to the handoff; the
    tail once its command is out (or a period later, whatever control does)."""

    def __init__(
        self,
        perception: Perception,
        reader: SourceReader,
        handoff: _Handoff,
        config: LoopConfig,
        summary: RunSummary,
        logger: McapLogger | None,
        realtime: bool,
        period_s: float,
    ) -> None:
        super().__init__(name="stlstm-perception", daemon=True)
        self.perception = perception
        self.mailbox = reader.mailbox
        self.handoff = handoff
        self.config = config
        self.summary = summary
        self.logger = logger
        self.realtime = realtime
        self.period_s = period_s
        # a frame is being worked on (preprocess, inference) since then, until its result is
        # handed to control; the post-send work (the streaming tail) does not count: a deadline
        # during it, with no new frame waiting, is a source that delivered nothing (STALE_INPUT)
        self.busy_since_ns: int | None = None
        self.frames = 0
        self.dropped_seen = 0
        self._stopping = threading.Event()
        self.sent: dict[int, _Sent] = {}  # percept seq -> control's record of it

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stopping.set()
        self.join(timeout_s)

    def run(self) -> None:
        refused = set_thread_priority(self.config.rt_priority, WORKER)
        if refused is not None and self.logger is not None:
            self.logger.log_event("warning", f"perception thread: {refused}")
        try:
            self._run()
        except Exception as exc:
            detail = "".join(traceback.format_exception_only(type(exc), exc)).strip()
            self.handoff.put(
                _End("error", f"internal error in perception: {detail}\n{traceback.format_exc()}")
            )

    def _run(self) -> None:
        limit = self.config.max_frames
        while not self._stopping.is_set():
            if self.logger is not None and not self.realtime:
                self.logger.wait_for_room(POLL_S)  # an offline run logs every step
            wait_start = time.monotonic_ns()
            try:
                frame = self.mailbox.get(POLL_S)
            except EndOfSource:
                self.handoff.put(_End("end of source"))
                return
            except SourceError as exc:
                self.handoff.put(_End("error", str(exc)))
                return
            if frame is None:
                continue
            self.busy_since_ns = time.monotonic_ns()
            wait_ns = self.busy_since_ns - wait_start
            dropped = self.mailbox.dropped - self.dropped_seen
            self.dropped_seen = self.mailbox.dropped
            try:
                percept = self.perception.process(frame, dropped)
            except FrameError as exc:
                self.handoff.put(_End("error", str(exc)))
                return
            sent = _Sent()
            self.sent[percept.seq] = sent
            self.handoff.put(percept)
            self.busy_since_ns = None
            self.frames += 1
            sent.event.wait(self.period_s)  # the command goes out before the tail competes
            t0 = time.monotonic_ns()
            self.perception.after_send(percept)
            post_ns = time.monotonic_ns() - t0
            self.sent.pop(percept.seq, None)
            self._timings(percept, sent, wait_ns, post_ns)
            if limit is not None and self.frames >= limit:
                self.handoff.put(_End("max frames"))
                return

    def _timings(self, percept: Percept, sent: _Sent, wait_ns: int, post_ns: int) -> None:
        timings = StepTimings(
            frame_index=percept.frame.index,
            wait_ns=wait_ns,
            preprocess_ns=percept.preprocess_ns,
            infer_ns=percept.infer_ns,
            handoff_ns=sent.handoff_ns,
            envelope_ns=sent.envelope_ns,
            can_ns=sent.can_ns,
            post_ns=post_ns,
            log_ns=sent.log_ns,
            latency_ns=sent.latency_ns,
            bus_ns=sent.bus_ns,
        )
        self.summary.timings.append(timings)
        if self.logger is not None and sent.seq >= 0:
            self.logger.log_timing(sent.seq, timings)


# ---------------------------------------------------------------------------- control


class _ControlLoop:
    """The control thread's loop: wait for a result until the deadline, decide, send, log."""

    def __init__(
        self,
        config: LoopConfig,
        model: LoadedModel,
        perception: Perception,
        can_tx: CanSender | OwnerLink,
        logger: McapLogger | None,
        summary: RunSummary,
        source: FrameSource | None = None,
    ) -> None:
        self.config = config
        self.contract = model.contract
        self.period_s = 1.0 / model.contract.frame_rate_hz
        # the model's output in the bus's quantity (a road-wheel model x the steering ratio)
        self.controller = Controller(
            config, self.period_s, can_tx, to_bus=model_bus_conversion(model, can_tx.dbc, config)
        )
        self.perception = perception
        self.can_tx = can_tx
        self.logger = logger
        self.summary = summary
        self.worker: _PerceptionThread | None = None
        self.source = source  # its own events (a camera lost, reopened) go into the log
        self.seq = 0
        self.start_ns = time.monotonic_ns()
        self.last_cmd_ns: int | None = None  # the last send attempt (the deadline's origin)
        self.last_sent_ns: int | None = None  # the last command that reached the bus
        self._state = State.INIT
        self._log_error_said = False

    def run(self, handoff: _Handoff, stop: threading.Event | None) -> str:
        """Until the run ends; returns why."""
        duration_ns = None if self.config.duration_s is None else int(self.config.duration_s * 1e9)
        self.start_ns = time.monotonic_ns()
        while not (stop is not None and stop.is_set()):
            self.log_source_events()
            gone = getattr(self.can_tx, "gone", None)  # a bus owner that exited (killed)
            if gone is not None:
                self._error(f"bus owner: {gone}; nothing this process sends reaches the bus")
                return "error"
            now = time.monotonic_ns()
            if duration_ns is not None and now - self.start_ns >= duration_ns:
                return "duration"
            due = self._next_due_ns()
            item = handoff.get((due - now) / 1e9)
            if item is None:
                if time.monotonic_ns() >= due:
                    self._deadline(due)
                continue
            if isinstance(item, _End):
                if item.error is not None:
                    self._error(item.error)
                    return "error"
                return item.reason
            self._frame(item)
        return "stopped"

    def log_source_events(self) -> None:
        """What the source reported by itself (a camera lost and reopened) into the log."""
        if self.source is None:
            return
        for level, text in self.source.take_events():
            if self.logger is not None:
                self.logger.log_event(level, text)

    def _next_due_ns(self) -> int:
        if self.last_cmd_ns is None:
            return self.start_ns  # a first (inactive) command at once: the bus hears us
        due = self.last_cmd_ns + self.controller.deadline_ns
        retry = self.controller.retry_at_ns()
        return min(due, retry) if retry is not None else due

    def _deadline(self, due_ns: int) -> None:
        now = time.monotonic_ns()
        if self.last_cmd_ns is not None and due_ns < self.last_cmd_ns + self.controller.deadline_ns:
            # the CAN sender's retry after a failed send, before the command deadline: the
            # input is not stale; the command carries the pending CAN_TX_ERROR (inactive)
            self._command(Tick(TICK_DEADLINE, now), None)
            return
        _keep_bounded(self.summary.deadline_late_ms, (now - due_ns) / 1e6)
        # DEADLINE_MISSED: a frame is in perception or waits for it (the tail still busy);
        # STALE_INPUT: the source delivered nothing since
        busy = self.worker is not None and (
            self.worker.busy_since_ns is not None or self.worker.mailbox.waiting()
        )
        faults = self.controller.deadline_faults(busy, self.summary.frames, now - self.start_ns)
        self.summary.stale_commands += 1
        self._command(Tick(TICK_DEADLINE, now, faults=faults), None)

    def _frame(self, percept: Percept) -> None:
        t0 = time.monotonic_ns()
        self.summary.frames += 1
        angle = percept.angle_deg if percept.valid else None
        tick = Tick(TICK_FRAME, t0, angle, percept.frame.capture_ns, percept.faults)
        sent = self.worker.sent.get(percept.seq) if self.worker is not None else None
        self._command(tick, percept, sent, handoff_ns=t0 - percept.ready_ns)

    def _error(self, error: str) -> None:
        self.summary.error = error.split("\n", 1)[0]
        tick = Tick(TICK_ERROR, time.monotonic_ns(), faults=Fault.SOURCE_ERROR)
        self._command(tick, None, events=[("error", error)])

    def finish(self) -> None:
        """The last commands: inactive, state STOPPED, one period apart (never raises for the
        bus: the CAN sender reports trouble in its result). A KeyboardInterrupt meanwhile (a
        second Ctrl-C right after the first) does not cut them short: they all go out, then it
        is raised again."""
        interrupted: KeyboardInterrupt | None = None
        sent, attempts = 0, 0
        while sent < self.config.end_commands and attempts < 3 * self.config.end_commands:
            attempts += 1
            try:
                if sent:
                    self._between_end_commands()
                self._command(Tick(TICK_END, time.monotonic_ns()), None)
                sent += 1
            except KeyboardInterrupt as exc:
                interrupted = exc
        if interrupted is not None:
            raise interrupted

    def _between_end_commands(self) -> None:
        time.sleep(self.period_s)

    def _command(
        self,
        tick: Tick,
        percept: Percept | None,
        sent: _Sent | None = None,
        handoff_ns: int = 0,
        events: list[tuple[str, str]] | None = None,
    ) -> None:
        earlier = self.can_tx.take_frames()  # a bus owner's since the last step, late ones too
        late = self.can_tx.take_late()
        self.controller.late(late)  # before the snapshot: replay resumes after it
        before = self.controller.snapshot()
        t0 = time.monotonic_ns()
        decision = self.controller.decide(tick)
        command = decision.command
        t1 = time.monotonic_ns()
        latency_ns = t1 - tick.capture_ns if tick.capture_ns else 0
        dropped = self.worker.dropped_seen if self.worker is not None else 0
        command_tx, status_tx = self.controller.send(
            command, latency_ns / 1e6, dropped, self.seq, t1
        )
        t2 = time.monotonic_ns()
        self.last_cmd_ns = t2  # also after a failed send: the next attempt a deadline later
        owner_frames = earlier + self.can_tx.take_frames()  # and what it sent meanwhile
        self._gaps(owner_frames + ([command_tx.frame] if command_tx.frame is not None else []))
        bus_ns = 0
        if command_tx.frame is not None:
            sent_ns = command_tx.frame.t_ns
            latency_ns = sent_ns - tick.capture_ns if tick.capture_ns else 0
            bus_ns = max(0, sent_ns - t1)
        if sent is not None:
            sent.handoff_ns, sent.envelope_ns, sent.can_ns = handoff_ns, t1 - t0, t2 - t1
            sent.latency_ns, sent.bus_ns, sent.seq = latency_ns, bus_ns, self.seq
            sent.event.set()  # perception may run the tail now
        self._count(decision)
        events = list(events or []) + (percept.events if percept is not None else [])
        events += self._tx_events(command_tx, status_tx)
        self._record(
            tick,
            decision,
            percept,
            command_tx,
            status_tx,
            before,
            latency_ns,
            events,
            sent,
            owner_frames,
            late,
        )

    def _gaps(self, frames: list[SentFrame]) -> None:
        """The longest time between two command frames on the bus (a bus owner's own too)."""
        command_id = self.can_tx.dbc.command.frame_id
        for frame in sorted(frames, key=lambda f: f.t_ns):
            if frame.arbitration_id != command_id:
                continue
            if self.last_sent_ns is not None:
                gap_ms = (frame.t_ns - self.last_sent_ns) / 1e6
                self.summary.max_command_gap_ms = max(self.summary.max_command_gap_ms, gap_ms)
            self.last_sent_ns = frame.t_ns

    def _count(self, decision: Decision) -> None:
        self.summary.commands += 1
        if decision.input_faults & Fault.LATE_RESULT:
            self.summary.late_results += 1
        for name in fault_names(decision.command.faults):
            self.summary.fault_steps[name] = self.summary.fault_steps.get(name, 0) + 1

    def _tx_events(self, command_tx: TxResult, status_tx: TxResult) -> list[tuple[str, str]]:
        return [
            ("error", f"CAN: {tx.error or 'not sent'}")
            for tx in (command_tx, status_tx)
            if not tx.delivered
        ]

    def _record(
        self,
        tick: Tick,
        decision: Decision,
        percept: Percept | None,
        command_tx: TxResult,
        status_tx: TxResult,
        before: dict[str, Any],
        latency_ns: int,
        events: list[tuple[str, str]],
        sent: _Sent | None,
        owner_frames: list[SentFrame],
        late: LateNews | None = None,
    ) -> None:
        command = decision.command
        if command.state != self._state:
            names = fault_names(command.faults)
            level = "warning" if command.state == State.FAULT else "info"
            events.append(
                (
                    level,
                    (
                        f"state {self._state.name} -> {command.state.name} "
                        f"(faults: {', '.join(names) or 'none'})"
                    ),
                )
            )
            self._state = command.state
        self.seq += 1
        if self.logger is None:
            return
        t0 = time.monotonic_ns()
        stats = self.logger.stats
        if stats.error is not None and not self._log_error_said:
            self._log_error_said = True
            events.append(("error", f"logging stopped: {stats.error}"))
        record = StepRecord(
            seq=self.seq - 1,
            tick=tick,
            decision=decision,
            percept=percept,
            command_tx=command_tx,
            status_tx=status_tx,
            before=before,
            color_order=self.contract.color_order,
            runner=self.perception.runner.kind,
            frames=self.summary.frames,
            dropped_total=self.worker.dropped_seen if self.worker is not None else 0,
            can_errors=self.can_tx.errors,
            can_reopens=self.can_tx.reopens,
            log_dropped=stats.dropped,
            latency_ns=latency_ns,
            log_image=self.config.log_images,
            events=events,
            owner_frames=owner_frames,
            late=late or LateNews(),
        )
        self.logger.log_step(record)
        if sent is not None:
            sent.log_ns = time.monotonic_ns() - t0


# ---------------------------------------------------------------------------- the run


def _finish_bus(
    can_tx: CanSender | OwnerLink,
    control: _ControlLoop,
    logger: McapLogger | None,
    summary: RunSummary,
) -> None:
    """A bus owner's last frames (STOPPED x2) into the log, its measurements into the
    summary."""
    frames = can_tx.take_frames() + can_tx.finish()
    control._gaps(frames)
    if logger is not None:
        logger.log_frames(frames)
    stats = getattr(can_tx, "stats", None)
    if stats is not None:
        summary.bus_owner = format_owner_stats(stats)
        summary.max_command_gap_ms = max(summary.max_command_gap_ms, stats.max_gap_ms)


def run_loop(
    config: LoopConfig,
    source: FrameSource,
    model: LoadedModel,
    can_tx: CanSender | OwnerLink,
    logger: McapLogger | None = None,
    stop: threading.Event | None = None,
    runner: Runner | None = None,
) -> RunSummary:
    """Run until the source ends, a limit is hit, ``stop`` is set, or the source fails; the
    last commands on the bus are inactive whatever ends it (see the module doc).

    The caller owns (and closes) source, CAN sender and logger. Returns the summary; a bad
    frame's error is in ``summary.error`` (``end_reason`` "error"). Raises ConfigError for an
    angle limit beyond what the DBC encodes (before anything is sent).
    """
    perception = Perception(model, runner)
    summary = RunSummary(
        runner=perception.runner.kind, log=logger.stats if logger is not None else None
    )
    if logger is not None:
        logger.add_metadata(METADATA_LOOP, flatten(config))
        logger.add_metadata(METADATA_MODEL, model.metadata_record())
    control = _ControlLoop(config, model, perception, can_tx, logger, summary, source)
    handoff = _Handoff()
    reason = "error"
    gc.collect()
    gc.freeze()  # what set-up made is never collected again: a collection scans only new objects
    rt = config.rt_priority
    if logger is not None and rt is not None:
        logger.request_priority(rt - WRITER)
    try:
        with (
            thread_priority(rt, CONTROL) as refused,
            SourceReader(source, on_start=lambda: set_thread_priority(rt, WORKER)) as reader,
        ):
            if refused is not None:
                summary.warnings.append(f"control thread: {refused}")
            worker = _PerceptionThread(
                perception,
                reader,
                handoff,
                config,
                summary,
                logger,
                source.realtime,
                control.period_s,
            )
            control.worker = worker
            worker.start()
            try:
                reason = control.run(handoff, stop)
            finally:
                control.finish()  # disengaged, whatever ended the run (an exception too)
                _finish_bus(can_tx, control, logger, summary)
                worker.stop()
                control.log_source_events()
            summary.dropped = reader.mailbox.dropped
    finally:
        gc.unfreeze()
        summary.tail_early = getattr(perception.runner, "early_stats", None)
        close = getattr(perception.runner, "close", None)
        if runner is None and close is not None:  # made here: its thread ends with the run
            with contextlib.suppress(Exception):  # never in place of the run's own outcome
                close()
        summary.end_reason = reason
        summary.can_errors, summary.can_reopens = can_tx.errors, can_tx.reopens
        summary.late_reports = can_tx.late_reports
    return summary

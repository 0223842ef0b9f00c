"""The streaming loop: source -> window -> runner -> envelope -> CAN, everything -> MCAP.

Usable as a library (``stlstm-bench`` reuses it): ``run_loop(config, source, model, can_tx,
logger) -> RunSummary``, whose ``timings`` hold every step's per-stage durations (integer ns,
``time.monotonic_ns()``). :class:`Pipeline` is the set-up; ``Pipeline.step`` is one frame:

1. push the frame into the window (preprocessing per the model's contract),
2. ``runner.infer`` (critical path), 3. the safety envelope (on the output in the bus's
   quantity: ``model_bus_conversion``, a road-wheel model x the steering ratio), 4. send the command,
5. ``runner.after_send`` (the streaming tail) and the status message, 6. log the step.

Faults never stop the loop: a stale input (no fresh frame for ``stale_after_periods`` frame
periods, or ``first_frame_timeout_s`` for the first frame: an inactive command every period
meanwhile; realtime sources only, an unpaced offline run has no deadline and stays
deterministic), a non-finite output, an inference
error or a failed CAN send each give an inactive command (a failed send: on the next one),
then recovery. A corrupt or wrong-size frame ends the run with an inactive command and the
error in the summary; the logger keeps everything logged so far.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from stlstm.runtime.angle import BusConversion, bus_conversion_for_signal
from stlstm.runtime.can_tx import CanSender, SteeringDbc, TxResult
from stlstm.runtime.config import LoopConfig, flatten
from stlstm.runtime.envelope import Command, EnvelopeInput, Fault, SafetyEnvelope, State
from stlstm.runtime.mcap_log import METADATA_LOOP, METADATA_MODEL, LogStats, McapLogger
from stlstm.runtime.model_file import LoadedModel
from stlstm.runtime.preprocess import FrameError, FrameGeometry
from stlstm.runtime.runner import Inference, InferenceError, Runner, make_runner
from stlstm.runtime.sources import EndOfSource, Frame, FrameSource, SourceError, SourceReader
from stlstm.runtime.window import FrameWindow

STAGE_INFER, STAGE_AFTER_SEND = "infer", "after_send"


@dataclass(frozen=True)
class StepTimings:
    """One step's stage durations in ns (monotonic clock); ``latency_ns``: capture -> sent."""

    frame_index: int = -1
    wait_ns: int = 0
    preprocess_ns: int = 0
    infer_ns: int = 0
    envelope_ns: int = 0
    can_ns: int = 0
    post_ns: int = 0
    log_ns: int = 0
    latency_ns: int = 0

    def as_dict(self) -> dict[str, float]:
        # vars(), not dataclasses.asdict(): asdict deep-copies every field, on every logged step.
        return {**vars(self), "latency_ms": self.latency_ns / 1e6}


@dataclass
class StepRecord:
    """Plain data about one step, for the logger (and for tests)."""

    seq: int
    kind: str  # "frame" | "stale" | "error"
    frame: Frame | None
    model_input: np.ndarray | None
    color_order: str
    runner: str
    raw_deg: float  # the model's output (nan when not run)
    valid: bool
    input_deg: float | None  # what the envelope got (None: no valid output)
    input_faults: Fault
    inference_error: str | None  # the runner stage that raised, if any
    command: Command
    command_tx: TxResult
    status_tx: TxResult | None
    timings: StepTimings
    frames: int
    dropped_total: int
    dropped_since_last: int
    can_errors: int
    can_reopens: int
    log_image: bool = True
    events: list[tuple[str, str]] = field(default_factory=list)


MAX_KEPT_TIMINGS = 72_000  # per-frame timings kept in RunSummary (1 hour at 20 Hz)


@dataclass
class RunSummary:
    """What a run did; ``timings`` has one entry per processed frame, for the most recent
    frames only: a run on a car lasts hours, so the list is bounded (``MAX_KEPT_TIMINGS``, about
    an hour at 20 Hz; the MCAP log keeps every frame's timings)."""

    runner: str = ""
    frames: int = 0
    commands: int = 0
    stale_commands: int = 0
    dropped: int = 0
    can_errors: int = 0
    can_reopens: int = 0
    fault_steps: dict[str, int] = field(default_factory=dict)  # fault name -> steps with it
    timings: list[StepTimings] = field(default_factory=list)
    end_reason: str = ""
    error: str | None = None
    log: LogStats | None = None  # the recorder's (final once the logger is closed)

    def latency_ms(self, percentile: float) -> float:
        values = [t.latency_ns for t in self.timings]
        return float(np.percentile(values, percentile)) / 1e6 if values else float("nan")

    def format(self) -> str:
        faults = ", ".join(f"{k} {v}" for k, v in sorted(self.fault_steps.items())) or "none"
        return (f"frames {self.frames}, dropped {self.dropped}, commands {self.commands} "
                f"({self.stale_commands} stale), latency p50 {self.latency_ms(50):.2f} ms "
                f"p99 {self.latency_ms(99):.2f} ms, CAN errors {self.can_errors} "
                f"(reopens {self.can_reopens}), fault steps: {faults}; runner {self.runner}; "
                f"ended: {self.end_reason}")


def model_bus_conversion(model: LoadedModel, dbc: SteeringDbc, config: LoopConfig
                         ) -> BusConversion:
    """How ``model``'s output becomes the DBC's angle; AngleError when it cannot (a road-wheel
    model without ``config.steering_ratio``, a DBC that states no quantity, a max angle the
    signal cannot carry)."""
    return bus_conversion_for_signal(
        model.contract.steering_convention, dbc.angle_signal, config.steering_ratio,
        f"model {model.unrolled.path}", str(dbc.path), config.envelope.max_angle_deg)


class Pipeline:
    """The loop's stages, set up once; ``step`` / ``stale_step`` / ``fatal`` send one command."""

    def __init__(self, config: LoopConfig, model: LoadedModel, can_tx: CanSender,
                 logger: McapLogger | None = None, runner: Runner | None = None) -> None:
        contract = model.contract
        self.config = config
        self.contract = contract
        self.period_s = 1.0 / contract.frame_rate_hz
        self.window = FrameWindow(contract.clip_len, FrameGeometry.from_contract(contract))
        self.runner = runner or make_runner(model)
        # The model's output in the bus's quantity (a road-wheel model x the steering ratio).
        self.to_bus = model_bus_conversion(model, can_tx.dbc, config)
        self.envelope = SafetyEnvelope(config.envelope, self.period_s)
        can_tx.dbc.check_angle_limit(config.envelope.max_angle_deg)
        self.can_tx = can_tx
        self.logger = logger
        self.summary = RunSummary(runner=self.runner.kind,
                                  log=logger.stats if logger is not None else None)
        self.dropped_total = 0
        self._pending = Fault.NONE  # faults to report with the next command
        self._state = State.INIT
        self._last_t_ns: int | None = None
        self._seq = 0
        if logger is not None:
            logger.add_metadata(METADATA_LOOP, flatten(config))
            logger.add_metadata(METADATA_MODEL, model.metadata_record())

    def step(self, frame: Frame, dropped_since_last: int = 0, wait_ns: int = 0) -> StepTimings:
        """Process one frame; raises FrameError for a frame that cannot be preprocessed."""
        t0 = time.monotonic_ns()
        events: list[tuple[str, str]] = []
        faults = self._take_pending() | self._frame_faults(frame, dropped_since_last, events)
        self.window.push(frame.image_rgb)
        t1 = time.monotonic_ns()
        inference, failed = self._infer(frame, events)
        if failed is not None:
            faults |= Fault.INFERENCE_ERROR
        t2 = time.monotonic_ns()
        input_deg = self.to_bus.to_bus(inference.angle_deg) if inference.valid else None
        command = self.envelope.step(EnvelopeInput(frame.t_ns, input_deg, faults))
        t3 = time.monotonic_ns()
        command_tx = self._send(command, events)
        t4 = time.monotonic_ns()
        latency_ns = t4 - (frame.capture_ns or t0)
        self.dropped_total += dropped_since_last
        # The status follows its command at once; the streaming tail (the next windows' columns)
        # runs after both, off the critical path.
        status_tx = self._send_status(command, latency_ns, events)
        if failed is None:
            failed = self._after_send(frame, events)
        t5 = time.monotonic_ns()
        timings = StepTimings(frame.index, wait_ns, t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4,
                              0, latency_ns)
        self.summary.frames += 1
        record = self._record("frame", frame, inference, input_deg, faults, failed, command,
                              command_tx, status_tx, timings, dropped_since_last, events)
        timings = replace(timings, log_ns=self._log(record))
        kept = self.summary.timings
        kept.append(timings)
        if len(kept) > MAX_KEPT_TIMINGS:
            del kept[: len(kept) - MAX_KEPT_TIMINGS // 2]  # amortised: one cut per half-window
        return timings

    def _frame_faults(self, frame: Frame, dropped: int, events: list[tuple[str, str]]) -> Fault:
        """Faults a frame brings with it: drops before it, a timestamp that did not advance."""
        faults = Fault.NONE
        if dropped:
            faults |= Fault.FRAMES_DROPPED
            text = f"{dropped} frame(s) dropped before frame {frame.index} (inference too slow)"
            events.append(("warning", text))
        if self._last_t_ns is not None and frame.t_ns <= self._last_t_ns:
            faults |= Fault.STALE_INPUT  # a frozen source repeating its timestamp
        else:
            self._last_t_ns = frame.t_ns
        return faults

    def _infer(self, frame: Frame, events: list[tuple[str, str]]) -> tuple[Inference, str | None]:
        """The critical-path inference; a failure resets the runner and names the stage."""
        try:
            return self.runner.infer(self.window), None
        except InferenceError as exc:
            self.runner.reset()
            events.append(("error", f"frame {frame.index}: inference failed: {exc}"))
            return Inference(float("nan"), False), STAGE_INFER

    def _after_send(self, frame: Frame, events: list[tuple[str, str]]) -> str | None:
        """The runner's after-send stage; a failure is reported with the next command."""
        try:
            self.runner.after_send(self.window)
            return None
        except InferenceError as exc:
            self.runner.reset()  # a half-updated state would give wrong "valid" outputs
            self._pending |= Fault.INFERENCE_ERROR
            events.append(("error", f"frame {frame.index}: after-send stage failed: {exc}"))
            return STAGE_AFTER_SEND

    def stale_step(self) -> Command:
        """No fresh frame for too long: send (and log) an inactive command."""
        self.summary.stale_commands += 1
        return self._frameless("stale", Fault.STALE_INPUT, None)

    def fatal(self, error: str) -> Command:
        """The source failed (corrupt / wrong-size frame): inactive command, error logged."""
        self.summary.error = error
        return self._frameless("error", Fault.SOURCE_ERROR, ("error", error))

    def _frameless(self, kind: str, fault: Fault, event: tuple[str, str] | None) -> Command:
        faults = self._take_pending() | fault
        command = self.envelope.step(EnvelopeInput(0, None, faults))
        events = [event] if event else []
        command_tx = self._send(command, events)
        status_tx = self._send_status(command, 0, events)
        record = self._record(kind, None, None, None, faults, None, command, command_tx,
                              status_tx, StepTimings(), 0, events)
        self._log(record)
        return command

    def _take_pending(self) -> Fault:
        faults, self._pending = self._pending, Fault.NONE
        return faults

    def _send(self, command: Command, events: list[tuple[str, str]]) -> TxResult:
        tx = self.can_tx.send_command(command)
        self.summary.commands += 1
        if not tx.ok:
            self._pending |= Fault.CAN_TX_ERROR
            events.append(("error", f"CAN: {tx.error}"))
        return tx

    def _send_status(self, command: Command, latency_ns: int,
                     events: list[tuple[str, str]]) -> TxResult:
        tx = self.can_tx.send_status(command.state, command.faults, latency_ns / 1e6,
                                     self.dropped_total)
        if not tx.ok:
            self._pending |= Fault.CAN_TX_ERROR
            events.append(("error", f"CAN: {tx.error}"))
        return tx

    def _record(self, kind: str, frame: Frame | None, inference: Inference | None,
                input_deg: float | None, faults: Fault, failed: str | None, command: Command,
                command_tx: TxResult, status_tx: TxResult | None, timings: StepTimings,
                dropped: int, events: list[tuple[str, str]]) -> StepRecord:
        names = [bit.name for bit in Fault if bit and bit.name and command.faults & bit]
        for name in names:
            self.summary.fault_steps[name] = self.summary.fault_steps.get(name, 0) + 1
        if command.state != self._state:
            level = "warning" if command.state == State.FAULT else "info"
            text = (f"state {self._state.name} -> {command.state.name} "
                    f"(faults: {', '.join(names) or 'none'})")
            events.append((level, text))
            self._state = command.state
        self._seq += 1
        return StepRecord(
            seq=self._seq - 1, kind=kind, frame=frame,
            model_input=self.window.clip[0, -1].copy() if frame is not None else None,
            color_order=self.contract.color_order, runner=self.runner.kind,
            raw_deg=inference.angle_deg if inference else float("nan"),
            valid=bool(inference and inference.valid), input_deg=input_deg, input_faults=faults,
            inference_error=failed, command=command, command_tx=command_tx, status_tx=status_tx,
            timings=timings, frames=self.summary.frames, dropped_total=self.dropped_total,
            dropped_since_last=dropped, can_errors=self.can_tx.errors,
            can_reopens=self.can_tx.reopens, log_image=self.config.log_images, events=events)

    def _log(self, record: StepRecord) -> int:
        t0 = time.monotonic_ns()
        if self.logger is not None:
            self.logger.log_step(record)
        return time.monotonic_ns() - t0


def run_loop(config: LoopConfig, source: FrameSource, model: LoadedModel, can_tx: CanSender,
             logger: McapLogger | None = None, stop: threading.Event | None = None,
             runner: Runner | None = None) -> RunSummary:
    """Run until the source ends, a limit is hit, ``stop`` is set, or a frame is bad.

    The caller owns (and closes) source, CAN sender and logger. Returns the summary; a bad
    frame's error is in ``summary.error`` (``end_reason`` "error").
    """
    pipe = Pipeline(config, model, can_tx, logger, runner)
    stale_after_ns = int(config.envelope.stale_after_periods * pipe.period_s * 1e9)
    first_frame_ns = max(stale_after_ns, int(config.first_frame_timeout_s * 1e9))
    start_ns = last_fresh_ns = time.monotonic_ns()
    reason = "stopped"
    with SourceReader(source) as reader:
        mailbox = reader.mailbox
        while not (stop is not None and stop.is_set()):
            if config.max_frames is not None and pipe.summary.frames >= config.max_frames:
                reason = "max frames"
                break
            if config.duration_s is not None and \
                    time.monotonic_ns() - start_ns >= config.duration_s * 1e9:
                reason = "duration"
                break
            wait_start = time.monotonic_ns()
            _log_source_events(source, logger)
            try:
                frame = mailbox.get(pipe.period_s)
                if frame is None:
                    limit_ns = stale_after_ns if pipe.summary.frames else first_frame_ns
                    if source.realtime and time.monotonic_ns() - last_fresh_ns >= limit_ns:
                        pipe.stale_step()
                    continue
                dropped = mailbox.dropped - pipe.dropped_total
                if logger is not None and not source.realtime:
                    logger.wait_for_room(1.0)  # an offline run logs every step
                pipe.step(frame, dropped, time.monotonic_ns() - wait_start)
                last_fresh_ns = time.monotonic_ns()
            except EndOfSource:
                reason = "end of source"
                break
            except (SourceError, FrameError) as exc:
                pipe.fatal(str(exc))
                reason = "error"
                break
        pipe.summary.dropped = mailbox.dropped
    _log_source_events(source, logger)
    pipe.summary.can_errors, pipe.summary.can_reopens = can_tx.errors, can_tx.reopens
    pipe.summary.end_reason = reason
    return pipe.summary


def _log_source_events(source: FrameSource, logger: McapLogger | None) -> None:
    """What the source reported by itself (a camera lost and reopened) into the log."""
    for level, text in source.take_events():
        if logger is not None:
            logger.log_event(level, text)

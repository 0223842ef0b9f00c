"""Perception: frame -> preprocessed window -> model output, with the window's reset policy.

:class:`Perception` owns the 3-frame window and the model runner (streaming or unrolled) and
the one policy for when they restart, which the loop's perception thread and ``stlstm-replay``
share (replay feeds it the logged model-input frames and the logged failures instead of the
source's frames):

- **Frames must be consecutive.** A frame that does not follow the previous one (its index is
  not the next, its timestamp is more than ``GAP_PERIODS`` frame periods after the previous
  one's, or it starts a new recording) resets the window and the runner before it is pushed:
  the output is invalid until the window is full again, and the frame carries
  ``Fault.FRAME_GAP`` (a hard fault: inactive, then recovery). A window spanning a gap is never
  run as if its frames were consecutive. Frames the loop had no time for (dropped from the
  source's mailbox) are such a gap, and also set ``FRAMES_DROPPED``.
- A timestamp that did not advance (a frozen source repeating its frame) is ``STALE_INPUT``.
- An inference error resets the runner (``INFERENCE_ERROR`` on this frame); an error in the
  runner's after-send stage (the streaming tail) resets it too and is reported with the next
  frame (``INFERENCE_ERROR``, and ``tail_failed_before`` so that replay resets at the same
  place). The runner is reset in one place, here.

Timings are integer ns of ``time.monotonic_ns()``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .core.preprocess import FrameGeometry
from .envelope import Fault
from .model_file import LoadedModel
from .runner import Inference, InferenceError, Runner, make_runner
from .sources.files import Frame
from .window import FrameWindow

STAGE_INFER, STAGE_AFTER_SEND = "infer", "after_send"
GAP_PERIODS = 1.5  # consecutive frames are at most this many frame periods apart


@dataclass
class Percept:
    """One frame's result, handed from perception to control (plain data).

    ``model_input`` is a copy of the preprocessed frame (for the log: the window changes).
    ``ready_ns``: when the output was ready (monotonic). ``inference_error``: STAGE_INFER when
    this frame's inference failed. ``tail_failed_before``: the previous frame's after-send
    stage failed (the runner was reset before this frame).
    """

    seq: int
    frame: Frame
    model_input: np.ndarray
    angle_deg: float
    valid: bool
    faults: Fault
    dropped_since_last: int = 0
    inference_error: str | None = None
    tail_failed_before: bool = False
    preprocess_ns: int = 0
    infer_ns: int = 0
    ready_ns: int = 0
    events: list[tuple[str, str]] = field(default_factory=list)


class Perception:
    """The window, the runner, and the policy that restarts them (see the module doc)."""

    def __init__(self, model: LoadedModel, runner: Runner | None = None) -> None:
        contract = model.contract
        self.contract = contract
        self.period_ns = int(1e9 / contract.frame_rate_hz)
        self.window = FrameWindow(contract.clip_len, FrameGeometry.from_contract(contract))
        self.runner = runner or make_runner(model)
        self.seq = 0
        self._last: tuple[int, int] | None = None  # (index, t_ns) of the previous frame
        self._tail_failed = False

    # ------------------------------------------------------------------ the live path

    def process(self, frame: Frame, dropped_since_last: int = 0) -> Percept:
        """Push ``frame`` (preprocessing it) and run the critical-path inference.

        Raises ``preprocess.FrameError`` for a frame that cannot be preprocessed (the window is
        left as it was)."""
        t0 = time.monotonic_ns()
        events: list[tuple[str, str]] = []
        faults = self._continuity(
            frame.index, frame.t_ns, frame.starts_sequence, dropped_since_last, events
        )
        self.window.push(frame.image_rgb)
        t1 = time.monotonic_ns()
        return self._infer(frame, faults, dropped_since_last, events, t1 - t0)

    def after_send(self, percept: Percept) -> None:
        """The runner's after-send stage (the streaming tail), once ``percept``'s command is
        out; a failure resets the runner and is reported with the next frame."""
        if percept.inference_error is not None:
            return
        try:
            self.runner.after_send(self.window)
        except InferenceError as exc:
            self._restart_runner()
            self._tail_failed = True
            self._tail_error = f"frame {percept.frame.index}: after-send stage failed: {exc}"

    # ------------------------------------------------------------------ replay

    def replay(
        self,
        model_frame: np.ndarray,
        index: int,
        t_ns: int,
        starts_sequence: bool,
        dropped_since_last: int,
        inference_error: str | None,
        tail_failed_before: bool,
    ) -> Percept:
        """The same step from a log: the logged model-input frame, and the failures the run
        logged (which replay cannot cause) applied where the run met them."""
        if tail_failed_before:
            self._restart_runner()
            self._tail_failed, self._tail_error = True, "(logged) after-send stage failed"
        events: list[tuple[str, str]] = []
        faults = self._continuity(index, t_ns, starts_sequence, dropped_since_last, events)
        self.window.push_preprocessed(model_frame)
        frame = Frame(index, t_ns, model_frame, starts_sequence=starts_sequence)
        if inference_error == STAGE_INFER:
            return self._failed(frame, faults, dropped_since_last, events, 0, "(logged)")
        return self._infer(frame, faults, dropped_since_last, events, 0)

    def replay_after_send(self, percept: Percept) -> None:
        """After-send on replay: the run's failure, if any, is applied by the next ``replay``."""
        if percept.inference_error is None:
            self.runner.after_send(self.window)

    # ------------------------------------------------------------------ the policy

    def _continuity(
        self,
        index: int,
        t_ns: int,
        starts_sequence: bool,
        dropped: int,
        events: list[tuple[str, str]],
    ) -> Fault:
        """Faults from how this frame follows the previous one; restarts on a gap."""
        faults = Fault.NONE
        if dropped:
            faults |= Fault.FRAMES_DROPPED
            events.append(
                (
                    "warning",
                    (f"{dropped} frame(s) dropped before frame {index} (inference too slow)"),
                )
            )
        last, self._last = self._last, (index, t_ns)
        if last is None:
            return faults
        last_index, last_t_ns = last
        if t_ns <= last_t_ns:
            self._last = last  # a frozen source repeating its timestamp: not a new frame time
            return faults | Fault.STALE_INPUT
        gap_ns = t_ns - last_t_ns
        if starts_sequence or index != last_index + 1 or gap_ns > GAP_PERIODS * self.period_ns:
            why = (
                "a new recording starts"
                if starts_sequence
                else f"{index - last_index - 1} frame(s) missing"
                if index != last_index + 1
                else f"{gap_ns / 1e6:.0f} ms after the previous frame"
            )
            events.append(
                (
                    "warning",
                    (f"frame {index}: not consecutive ({why}): window and model state restarted"),
                )
            )
            self.window.reset()
            self._restart_runner()
            faults |= Fault.FRAME_GAP
        return faults

    def _infer(
        self,
        frame: Frame,
        faults: Fault,
        dropped: int,
        events: list[tuple[str, str]],
        preprocess_ns: int,
    ) -> Percept:
        tail_failed = self._take_tail_failure(events)
        if tail_failed:
            faults |= Fault.INFERENCE_ERROR
        t1 = time.monotonic_ns()
        try:
            inference: Inference = self.runner.infer(self.window)
        except InferenceError as exc:
            return self._failed(
                frame, faults, dropped, events, preprocess_ns, str(exc), tail_failed
            )
        t2 = time.monotonic_ns()
        self.seq += 1
        return Percept(
            self.seq - 1,
            frame,
            self.window.newest[0].copy(),
            inference.angle_deg,
            inference.valid,
            faults,
            dropped,
            None,
            tail_failed,
            preprocess_ns,
            t2 - t1,
            t2,
            events,
        )

    def _failed(
        self,
        frame: Frame,
        faults: Fault,
        dropped: int,
        events: list[tuple[str, str]],
        preprocess_ns: int,
        error: str,
        tail_failed: bool = False,
    ) -> Percept:
        self._restart_runner()
        events.append(("error", f"frame {frame.index}: inference failed: {error}"))
        self.seq += 1
        return Percept(
            self.seq - 1,
            frame,
            self.window.newest[0].copy(),
            float("nan"),
            False,
            faults | Fault.INFERENCE_ERROR,
            dropped,
            STAGE_INFER,
            tail_failed,
            preprocess_ns,
            0,
            time.monotonic_ns(),
            events,
        )

    def _take_tail_failure(self, events: list[tuple[str, str]]) -> bool:
        if not self._tail_failed:
            return False
        self._tail_failed = False
        events.append(("error", self._tail_error))
        return True

    def _restart_runner(self) -> None:
        """Forget the runner's state (the one place it is reset: a half-updated state would
        give wrong, "valid" outputs)."""
        self.runner.reset()

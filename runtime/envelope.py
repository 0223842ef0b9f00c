"""The safety envelope between the model and the bus (panda-style).

Pure logic over plain data, no I/O and no clock of its own: the loop and ``stlstm-replay``
feed it the same :class:`EnvelopeInput` records and get the same :class:`Command` back.

- Clamp the angle to ``max_angle_deg``; limit its change to ``max_rate_deg_per_s`` per second
  of frame time (the frames' ``t_ns``). The limiter starts at ``start_angle_deg`` and follows
  every good output, also while inactive, so going active never jumps.
- Inactive command (``active`` False, the limiter's angle held) on a stale input, a non-finite
  output, an inference error or a failed CAN send; state FAULT.
- Back to ACTIVE by itself after ``recover_after_frames`` consecutive good frames (state
  RECOVERING meanwhile). INIT: the window is still filling; the first valid output is active.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum, IntFlag

from stlstm.runtime.config import EnvelopeConfig


class State(IntEnum):
    """The envelope's state (also the status message's STATE signal, see steering.dbc)."""

    INIT = 0
    ACTIVE = 1
    FAULT = 2
    RECOVERING = 3


class Fault(IntFlag):
    """Fault and event bits (the status message's FAULTS signal, see steering.dbc)."""

    NONE = 0
    STALE_INPUT = 1
    NON_FINITE_OUTPUT = 2
    INFERENCE_ERROR = 4
    CAN_TX_ERROR = 8
    FRAMES_DROPPED = 16  # informational: frames dropped since the previous step
    ANGLE_CLAMPED = 32  # informational
    RATE_LIMITED = 64  # informational
    SOURCE_ERROR = 128  # a corrupt or wrong-size frame (the run then stops)


HARD_FAULTS = (
    Fault.STALE_INPUT | Fault.NON_FINITE_OUTPUT | Fault.INFERENCE_ERROR | Fault.CAN_TX_ERROR
    | Fault.SOURCE_ERROR
)


@dataclass(frozen=True)
class EnvelopeInput:
    """What the envelope decides on, for one command.

    ``angle_deg`` None: no valid model output (window filling, or no frame: stale).
    ``t_ns``: the frame's timestamp (source clock); ignored for a step without a frame.
    ``faults``: faults seen outside the envelope (stale, inference, CAN, source, drops).
    """

    t_ns: int
    angle_deg: float | None
    faults: Fault = Fault.NONE


@dataclass(frozen=True)
class Command:
    """The command for the bus: angle (deg), active bit, and the state and faults behind it."""

    angle_deg: float
    active: bool
    state: State
    faults: Fault


class SafetyEnvelope:
    """Clamp, rate-limit, fall back to inactive on faults, recover by itself."""

    def __init__(self, config: EnvelopeConfig, period_s: float) -> None:
        """``period_s``: the model's frame period, the time step assumed for the first frame."""
        self.config = config
        self.period_s = period_s
        self.state = State.INIT
        self.angle_deg = config.start_angle_deg
        self._last_t_ns: int | None = None
        self._good_frames = 0

    def step(self, inp: EnvelopeInput) -> Command:
        faults = Fault(inp.faults)
        if inp.angle_deg is not None and not math.isfinite(inp.angle_deg):
            faults |= Fault.NON_FINITE_OUTPUT
        if faults & HARD_FAULTS:
            self.state = State.FAULT
            self._good_frames = 0
            return Command(self.angle_deg, False, self.state, faults)
        if inp.angle_deg is None:  # window still filling
            return Command(self.angle_deg, False, self.state, faults)
        faults |= self._limit(inp.angle_deg, inp.t_ns)
        if self.state in (State.FAULT, State.RECOVERING):
            self._good_frames += 1
            done = self._good_frames >= self.config.recover_after_frames
            self.state = State.ACTIVE if done else State.RECOVERING
        else:
            self.state = State.ACTIVE
        return Command(self.angle_deg, self.state == State.ACTIVE, self.state, faults)

    def _limit(self, target_deg: float, t_ns: int) -> Fault:
        """Move the limiter towards ``target_deg``; returns the informational bits it set."""
        bits = Fault.NONE
        limit = self.config.max_angle_deg
        clamped = min(max(target_deg, -limit), limit)
        if clamped != target_deg:
            bits |= Fault.ANGLE_CLAMPED
        if self._last_t_ns is None:
            dt_s = self.period_s
        else:
            dt_s = max(t_ns - self._last_t_ns, 0) * 1e-9
        max_step = self.config.max_rate_deg_per_s * dt_s
        step = min(max(clamped - self.angle_deg, -max_step), max_step)
        if step != clamped - self.angle_deg:
            bits |= Fault.RATE_LIMITED
        self.angle_deg += step
        self._last_t_ns = t_ns
        return bits

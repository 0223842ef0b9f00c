"""The safety envelope between the model and the bus (panda-style).

Pure logic over plain data, no I/O and no clock of its own: the control loop and
``stlstm-replay`` feed it the same :class:`EnvelopeInput` records and get the same
:class:`Command` back.

- Clamp the angle to ``max_angle_deg``; limit its change to ``max_rate_deg_per_s`` per second
  of **bus time**: ``EnvelopeInput.t_ns`` is the monotonic time of the command being decided
  (before it is sent), and the step allowed is the rate times the time since the previous
  command *was sent* (:meth:`SafetyEnvelope.sent` tells it when, after
  the send returned), so between any two frames on the bus the angle changed by at most the
  rate times the time between them, whatever the source's clock says (``--fast``, a slow
  recording, jitter). The time is capped at one period (after a gap the angle ramps), and the
  rate enforced is ``max_rate_deg_per_s x rate_margin`` (:func:`effective_rate_deg_per_s`: a
  margin for the receiver's jitter). A command that was not sent is taken back. The limiter
  starts at ``start_angle_deg`` and follows every good output, also while inactive, so going
  active never jumps.
- Inactive command (``active`` False, the limiter's angle held) on any hard fault (stale input,
  a missed deadline, a late result, a gap in the frames, a non-finite output, an inference
  error, a failed CAN send, a source error); state FAULT.
- Back to ACTIVE by itself after ``recover_after_frames`` consecutive good frames (state
  RECOVERING meanwhile). INIT: the window is still filling; the first valid output is active.
- :meth:`SafetyEnvelope.stop`: the run is ending: inactive, state STOPPED.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum, IntFlag

from .core.config import EnvelopeConfig


class State(IntEnum):
    """The envelope's state (also the status message's STATE signal, see steering.dbc)."""

    INIT = 0
    ACTIVE = 1
    FAULT = 2
    RECOVERING = 3
    STOPPED = 4  # the run ended (any way but a kill): the last commands on the bus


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
    # STEERING_STATUS.FAULTS_EXT (bits 8..15 of this flag):
    DEADLINE_MISSED = 256  # no result by the command deadline while inference was busy
    LATE_RESULT = 512  # a result older than the latency budget when its command was due
    FRAME_GAP = 1024  # the frame does not follow the previous one: window restarted
    LOG_ERROR = 2048  # informational: logging stopped (disk full, write error)
    BUS_OWNER = 4096  # the bus owner sent inactive by itself (no fresh command, a gap...)


def fault_names(faults: Fault) -> list[str]:
    """The names of the bits set in ``faults``, lowest first."""
    return [bit.name for bit in Fault if bit and bit.name and faults & bit]


HARD_FAULTS = (
    Fault.STALE_INPUT
    | Fault.NON_FINITE_OUTPUT
    | Fault.INFERENCE_ERROR
    | Fault.CAN_TX_ERROR
    | Fault.SOURCE_ERROR
    | Fault.DEADLINE_MISSED
    | Fault.LATE_RESULT
    | Fault.FRAME_GAP
)


@dataclass(frozen=True)
class EnvelopeInput:
    """What the envelope decides on, for one command.

    ``angle_deg`` None: no valid model output (window filling, or no result in time).
    ``t_ns``: the command's time (monotonic ns, bus time): the rate limit's clock.
    ``faults``: faults seen outside the envelope (stale, deadline, inference, CAN, source...).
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


def effective_rate_deg_per_s(config: EnvelopeConfig) -> float:
    """The rate enforced on the sender's clock: ``max_rate_deg_per_s`` x ``rate_margin`` (the
    margin is for the receiver's arrival jitter; the bus owner enforces the same)."""
    return config.max_rate_deg_per_s * config.rate_margin


def max_step_dt_s(period_s: float, last_ns: int | None, t_ns: int) -> float:
    """The time the rate limit lets the angle move over: since ``last_ns`` (when the previous
    command reached the bus; None: one period), at most one period, so that after a gap (a
    frozen process, a send that blocked) the angle ramps from where it was instead of jumping
    by the rate times the gap. Summed over the frames, the angle moves at most the rate times
    the time between the first and the last frame sent."""
    if last_ns is None:
        return period_s
    return min(max(t_ns - last_ns, 0) * 1e-9, period_s)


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
        self._before: tuple[float, int | None] = (self.angle_deg, None)
        self._moved = False

    def step(self, inp: EnvelopeInput) -> Command:
        faults = Fault(inp.faults)
        self._before, self._moved = (self.angle_deg, self._last_t_ns), False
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

    def sent(self, ok: bool, sent_ns: int) -> None:
        """What became of the last command: sent (``sent_ns``: monotonic, after the send
        returned), or not (the limiter goes back to where it was)."""
        if not ok:
            self.angle_deg, self._last_t_ns = self._before
        else:  # every command sent counts, moving or not (the bus owner counts the same)
            self._last_t_ns = sent_ns
        self._moved = False

    def reported(self, sent_ns: int) -> None:
        """The last command, counted as sent when its report was late, went out at
        ``sent_ns`` (the bus owner's report): the rate limit's time base from now on."""
        self._last_t_ns = sent_ns

    def rebase(self, angle_deg: float, sent_ns: int) -> None:
        """The bus owner did not send what was decided: the angle it last put on the bus, at
        ``sent_ns``, is where the limiter goes on from (commands counted as sent while their
        reports were late may have moved it where the owner never went)."""
        self.angle_deg, self._last_t_ns = angle_deg, sent_ns

    def stop(self, faults: Fault = Fault.NONE) -> Command:
        """The run is ending: an inactive command, state STOPPED (the angle held)."""
        self.state = State.STOPPED
        self._good_frames = 0
        return Command(self.angle_deg, False, self.state, Fault(faults))

    def snapshot(self) -> dict[str, float | int | None]:
        """The state a replay needs to resume from this point (logged with each command)."""
        return {
            "state": int(self.state),
            "angle_deg": self.angle_deg,
            "good_frames": self._good_frames,
            "last_t_ns": self._last_t_ns,
        }

    def restore(self, snap: dict) -> None:
        """Resume from a :meth:`snapshot` (replay, after a gap in the log)."""
        self.state = State(int(snap["state"]))
        self.angle_deg = float(snap["angle_deg"])
        self._good_frames = int(snap["good_frames"])
        last = snap.get("last_t_ns")
        self._last_t_ns = None if last is None else int(last)

    def _limit(self, target_deg: float, t_ns: int) -> Fault:
        """Move the limiter towards ``target_deg``; returns the informational bits it set."""
        bits = Fault.NONE
        limit = self.config.max_angle_deg
        clamped = min(max(target_deg, -limit), limit)
        if clamped != target_deg:
            bits |= Fault.ANGLE_CLAMPED
        dt_s = max_step_dt_s(self.period_s, self._last_t_ns, t_ns)
        max_step = effective_rate_deg_per_s(self.config) * dt_s
        step = min(max(clamped - self.angle_deg, -max_step), max_step)
        if step != clamped - self.angle_deg:
            bits |= Fault.RATE_LIMITED
        self.angle_deg += step
        self._last_t_ns = t_ns  # until sent() says when it reached the bus
        self._moved = True
        return bits

"""The bus owner's safety state machine: pure logic, the owner's clock passed in.

The bus owner (``stlstm.runtime.owner.process``) is the only thing that puts frames on the bus.
It gets the commands the model process decided (:class:`Incoming`: the command, its sequence
number and its monotonic decision time) and asks :class:`OwnerSafety` what to send; when no
command came by :meth:`OwnerSafety.due_ns` it asks for the heartbeat. Every answer is a
:class:`Verdict`: the command to put on the bus, and whether it is the decided command
(``forwarded``) or one the owner made itself (always inactive, ``Fault.BUS_OWNER``, the angle
held at the last angle actually sent).

A decided command goes out ACTIVE only when all of these hold (else the inactive command):

- **fresh**: decided at most ``fresh_ns`` (one period) before now, on the owner's clock;
  :meth:`sent` checks it again once the send returned, and asks for an inactive command at once
  when an ACTIVE one went out late (a send that blocked);
- **continuous**: the previous command arrived at most ``gap_ns`` before this one and no
  heartbeat, failed send or late send came between; after a break, one inactive command
  first (the command that ends the gap is sent inactive), then a ramp:
- **within the rate**: from the last angle actually sent, the angle moves at most
  ``max_rate_deg_per_s`` (the envelope's rate times its margin for receiver jitter) times the
  time since the previous frame was *sent* (the owner's own send times, from :meth:`sent`),
  that time capped at one period: between any two frames on the bus the angle changed by at
  most the rate times the time between their sends (the model's envelope limits the same
  way, on the send times the owner reports, so it asks for no more than this);
- **not stopped**.

Heartbeat: ``heartbeat_ns`` (1.5 periods) after the frame that answered a command (forwarded
or not), one period after a heartbeat, an inactive command is due. :meth:`stop`: STOPPED, inactive.

Nothing here reads a clock, sleeps or does I/O: the unit tests drive it with made-up times, and
a replay can drive it with the logged ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntFlag

from ..core.config import EnvelopeConfig
from ..envelope import Command, Fault, State, effective_rate_deg_per_s

RATE_TOLERANCE_DEG = 1e-9  # float rounding between the model's limiter and the owner's


class Reason(IntFlag):
    """Why the owner sent a frame of its own instead of the decided command."""

    NONE = 0
    STALE = 1  # decided more than one period before the send
    GAP = 2  # the command stream broke (a gap, a heartbeat, a failed or late send): inactive first
    RATE = 4  # the step exceeds the rate limit on the owner's send times
    HEARTBEAT = 8  # no command by the deadline
    LATE_SEND = 16  # the previous send returned more than one period after its decision
    STOPPED = 32  # the owner is stopping (channel closed, a signal, its own exit)


def reason_names(reason: Reason) -> list[str]:
    return [bit.name for bit in Reason if bit and bit.name and reason & bit]


@dataclass(frozen=True)
class OwnerConfig:
    """The owner's limits, in monotonic nanoseconds and the bus's degrees."""

    period_ns: int
    max_rate_deg_per_s: float  # already times the margin (effective_rate_deg_per_s)
    fresh_ns: int
    gap_ns: int
    heartbeat_ns: int
    start_angle_deg: float = 0.0
    stop_commands: int = 2

    @classmethod
    def for_envelope(
        cls, envelope: EnvelopeConfig, period_s: float, gap_periods: float = 1.5
    ) -> OwnerConfig:
        """The owner of a loop with ``envelope`` and frame period ``period_s``: fresh within
        one period, heartbeat at 1.5 periods, a break after ``gap_periods`` (1.5: the
        heartbeat's; the stream breaks where the owner would have had to fill in, not at
        the jitter of a camera's frames and their inference), the envelope's rate."""
        period_ns = int(period_s * 1e9)
        return cls(
            period_ns=period_ns,
            max_rate_deg_per_s=effective_rate_deg_per_s(envelope),
            fresh_ns=period_ns,
            gap_ns=int(gap_periods * period_ns),
            heartbeat_ns=int(1.5 * period_ns),
            start_angle_deg=envelope.start_angle_deg,
        )


@dataclass(frozen=True)
class Incoming:
    """A command decided in the model process (what the channel carries)."""

    seq: int
    decided_ns: int
    command: Command
    latency_ms: float = 0.0
    dropped: int = 0


@dataclass(frozen=True)
class Verdict:
    """What to put on the bus. ``seq``: the command it answers (-1: the owner's own)."""

    command: Command
    forwarded: bool
    reason: Reason
    seq: int
    decided_ns: int
    latency_ms: float = 0.0
    dropped: int = 0


class OwnerSafety:
    """Freshness, continuity, rate and heartbeat on the owner's clock (see the module doc)."""

    def __init__(self, config: OwnerConfig) -> None:
        self.config = config
        self.angle_deg = config.start_angle_deg  # the last angle actually sent
        self.last_rx_ns: int | None = None  # when the last command arrived
        self.last_tx_ns: int | None = None  # when the last frame was sent
        self.last_answered = False  # the last frame sent answered a command (not a heartbeat)
        self.broken = True  # an inactive command must go out first (at start, after a break)
        self.stopped = False
        self.state = State.INIT  # the last state sent (for the owner's own frames)
        self.faults = Fault.NONE

    # ------------------------------------------------------------------ decisions

    def on_command(self, inc: Incoming, now_ns: int) -> Verdict:
        """The frame for a decided command that arrived at ``now_ns``."""
        cmd = inc.command
        gap = self.last_rx_ns is None or now_ns - self.last_rx_ns > self.config.gap_ns
        self.last_rx_ns = now_ns
        if gap:
            self.broken = True
        reason = Reason.NONE
        if self.stopped:
            reason |= Reason.STOPPED
        if cmd.active:
            if now_ns - inc.decided_ns > self.config.fresh_ns:
                reason |= Reason.STALE
            if self.broken:
                reason |= Reason.GAP
        if not math.isfinite(cmd.angle_deg) or not self._within_rate(cmd.angle_deg, now_ns):
            reason |= Reason.RATE
        if reason:
            return self._own(reason, inc)
        return Verdict(cmd, True, Reason.NONE, inc.seq, inc.decided_ns, inc.latency_ms, inc.dropped)

    def due_ns(self) -> int | None:
        """When the heartbeat is due (None: nothing sent yet: due at once)."""
        if self.last_tx_ns is None:
            return None
        wait = self.config.heartbeat_ns if self.last_answered else self.config.period_ns
        return self.last_tx_ns + wait

    def on_deadline(self, now_ns: int) -> Verdict:
        """No command by :meth:`due_ns`: the inactive command, and the stream is broken."""
        self.broken = True
        return self._own(Reason.HEARTBEAT | (Reason.STOPPED if self.stopped else Reason.NONE), None)

    def stop(self) -> Verdict:
        """The owner is stopping: an inactive STOPPED command (send it ``stop_commands`` times,
        a period apart); every later verdict is inactive too."""
        self.stopped = True
        return self._own(Reason.STOPPED, None)

    def sent(self, verdict: Verdict, ok: bool, sent_ns: int) -> Verdict | None:
        """What became of ``verdict``'s frame (``sent_ns``: after the send returned). Returns
        the inactive command to send at once when an ACTIVE command went out late."""
        if not ok:
            self.broken = True  # a failed send: the receiver may have missed frames
            return None
        cmd = verdict.command
        self.angle_deg = cmd.angle_deg
        self.last_tx_ns = sent_ns
        self.last_answered = verdict.seq >= 0
        self.state, self.faults = cmd.state, cmd.faults
        late = verdict.decided_ns and sent_ns - verdict.decided_ns > self.config.fresh_ns
        if late:
            self.broken = True
            if cmd.active:
                return self._own(Reason.LATE_SEND, None)
            return None
        if not cmd.active and verdict.seq >= 0 and not verdict.reason & Reason.HEARTBEAT:
            self.broken = False  # an inactive command went out at a command: the ramp may start
        return None

    # ------------------------------------------------------------------ helpers

    def _within_rate(self, angle_deg: float, now_ns: int) -> bool:
        if self.last_tx_ns is None:
            dt_ns = self.config.period_ns
        else:
            dt_ns = min(max(now_ns - self.last_tx_ns, 0), self.config.period_ns)
        step = abs(angle_deg - self.angle_deg)
        return step <= self.config.max_rate_deg_per_s * dt_ns * 1e-9 + RATE_TOLERANCE_DEG

    def _own(self, reason: Reason, inc: Incoming | None) -> Verdict:
        """The owner's own inactive command: the angle held, state STOPPED when stopping (or
        the decided command was STOPPED), else FAULT; the decided command's faults kept, and
        ``Fault.BUS_OWNER``."""
        faults = Fault.BUS_OWNER | (inc.command.faults if inc is not None else Fault.NONE)
        stopping = self.stopped or (inc is not None and inc.command.state == State.STOPPED)
        state = State.STOPPED if stopping else State.FAULT
        return Verdict(
            Command(self.angle_deg, False, state, faults),
            False,
            reason,
            inc.seq if inc is not None else -1,
            inc.decided_ns if inc is not None else 0,
            inc.latency_ms if inc is not None else 0.0,
            inc.dropped if inc is not None else 0,
        )

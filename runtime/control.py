"""Control: one command decided and put on the bus, on the control path's own clock.

:class:`Controller` owns the safety envelope, the CAN sender and the status message, and
decides each command from a :class:`Tick`: plain data saying why the command is due now (a
fresh result, a deadline with no result, a source error, the end of the run), when (its
monotonic time: the rate limit's bus time), and with what (the model's output, when its frame
was captured, the faults perception saw). ``stlstm-replay`` rebuilds the same ticks from the
log and calls the same :meth:`Controller.decide` / :meth:`Controller.sent`.

The policy, in one place:

- A result whose frame was captured more than ``max_latency_periods`` frame periods before its
  command is decided is **late**: ``LATE_RESULT``, inactive. A late result is never sent
  active.
- A **deadline** (``stale_after_periods`` frame periods after the previous command) with no
  result gives an inactive command: ``STALE_INPUT`` when the source delivered no frame,
  ``DEADLINE_MISSED`` when a frame was being worked on; before the first frame (camera
  start-up, ``first_frame_timeout_s``) an inactive INIT command without a fault.
- A failed send (command or status) is reported with the next command (``CAN_TX_ERROR``); a
  command that did not reach the bus is taken back from the rate limiter. A command with the
  bus owner whose report is late (``TxResult.pending``) counts as sent; a late report showing
  the owner did not send it as decided is a ``CAN_TX_ERROR`` of the next command
  (:meth:`Controller.late`).
- The end of the run, whatever ends it: inactive commands, state STOPPED.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .can_tx import CanSender, LateNews, TxResult
from .core.angle import BusConversion
from .core.config import LoopConfig
from .envelope import Command, EnvelopeInput, Fault, SafetyEnvelope

if TYPE_CHECKING:
    from .owner.link import OwnerLink

TICK_FRAME = "frame"  # a fresh result
TICK_DEADLINE = "deadline"  # the deadline passed without one
TICK_ERROR = "error"  # the source failed (corrupt or wrong-size frame): the run ends
TICK_END = "end"  # the run ends (end of source, limits, a signal, an error)


@dataclass(frozen=True)
class Tick:
    """What one command is decided on (logged with it; replay rebuilds it).

    ``t_ns``: monotonic time of the decision (just before the send). ``angle_deg``: the model's
    valid output (None: none). ``capture_ns``: the frame's capture (monotonic; 0 without a
    frame). ``faults``: from perception, the deadline or the source.
    """

    kind: str
    t_ns: int
    angle_deg: float | None = None
    capture_ns: int = 0
    faults: Fault = Fault.NONE


@dataclass(frozen=True)
class Decision:
    """The command and what the envelope was given (the log's replay record)."""

    command: Command
    input_deg: float | None
    input_faults: Fault


class Controller:
    """Decides commands from ticks (pure) and sends them (``send``: the only bus access)."""

    def __init__(
        self,
        config: LoopConfig,
        period_s: float,
        can_tx: CanSender | OwnerLink | None = None,
        to_bus: BusConversion | None = None,
    ) -> None:
        self.config = config
        self.to_bus = to_bus  # the model's output -> the bus's angle (None: the same quantity)
        self.period_s = period_s
        self.period_ns = int(period_s * 1e9)
        self.envelope = SafetyEnvelope(config.envelope, period_s)
        self.can_tx = can_tx
        self.deadline_ns = int(config.envelope.stale_after_periods * period_s * 1e9)
        self.max_latency_ns = int(config.max_latency_periods * period_s * 1e9)
        self.first_frame_ns = max(self.deadline_ns, int(config.first_frame_timeout_s * 1e9))
        self._pending = Fault.NONE

    def snapshot(self) -> dict:
        """The state a decision depends on (logged before each; replay resumes from it)."""
        return {**self.envelope.snapshot(), "pending": int(self._pending)}

    def restore(self, snap: dict) -> None:
        self.envelope.restore(snap)
        self._pending = Fault(int(snap.get("pending", 0)))

    def deadline_faults(self, busy: bool, frames_seen: int, since_start_ns: int) -> Fault:
        """The faults of a deadline tick: perception ``busy`` with a frame, or no frame yet."""
        if frames_seen == 0 and since_start_ns < self.first_frame_ns:
            return Fault.NONE  # still starting up (camera, first inference): INIT, no fault
        return Fault.DEADLINE_MISSED if busy else Fault.STALE_INPUT

    def decide(self, tick: Tick) -> Decision:
        """The command for ``tick`` (pure but for the envelope's state)."""
        faults = Fault(tick.faults) | self._pending
        self._pending = Fault.NONE
        angle = tick.angle_deg
        if angle is not None and self.to_bus is not None:
            angle = self.to_bus.to_bus(angle)
        if tick.kind == TICK_FRAME and tick.t_ns - tick.capture_ns > self.max_latency_ns:
            faults |= Fault.LATE_RESULT
            angle = None
        if tick.kind == TICK_END:
            return Decision(self.envelope.stop(faults), None, faults)
        command = self.envelope.step(EnvelopeInput(tick.t_ns, angle, faults))
        return Decision(command, angle, faults)

    def sent(self, command_ok: bool, status_ok: bool, sent_ns: int) -> None:
        """What became of the decided command's frames (sent, or with the bus owner;
        ``sent_ns``: monotonic, after the command's send returned, or when the wait for a late
        report ended); replay passes the logged outcome."""
        self.envelope.sent(command_ok, sent_ns)
        if not (command_ok and status_ok):
            self._pending |= Fault.CAN_TX_ERROR

    def late(self, news: LateNews) -> None:
        """What a bus owner's late reports showed, before the next decision (replay applies
        what the log says): the time the last command went out (the rate limit's time base,
        in place of the end of the wait); an earlier command not sent as decided: the next
        command's ``CAN_TX_ERROR``, and the limiter goes on from the angle the owner last sent
        (else the owner would refuse every command after it by the rate, inactive ones too)."""
        if news.reported_ns:
            self.envelope.reported(news.reported_ns)
        if news.refused:
            self._pending |= Fault.CAN_TX_ERROR
            if news.bus_angle_deg is not None:
                self.envelope.rebase(news.bus_angle_deg, news.bus_t_ns)

    def send(
        self,
        command: Command,
        latency_ms: float,
        dropped_total: int,
        seq: int = -1,
        decided_ns: int = 0,
    ) -> tuple[TxResult, TxResult]:
        """The command, then its status at once; records the outcome (see :meth:`sent`).
        ``seq``, ``decided_ns``: the command's sequence number and decision time (monotonic),
        which a bus owner checks (``owner.link.OwnerLink``: the frames it reports)."""
        if self.can_tx is None:
            raise RuntimeError("Controller.send without a CAN sender (a replay only decides)")
        command_tx, status_tx = self.can_tx.send_decided(
            command, latency_ms, dropped_total, seq, decided_ns or now_ns()
        )
        self.sent(command_tx.delivered, status_tx.delivered, tx_time_ns(command_tx))
        return command_tx, status_tx

    def retry_at_ns(self) -> int | None:
        """When the CAN sender will try its bus again after an error (None: it is open)."""
        return self.can_tx.retry_at_ns() if self.can_tx is not None else None


def tx_time_ns(tx: TxResult) -> int:
    """The time the envelope counts a send at: its frame's, else the end of the wait for a
    late report (0: not sent)."""
    return tx.frame.t_ns if tx.frame is not None else tx.pending_ns


def now_ns() -> int:
    """The control path's clock."""
    return time.monotonic_ns()

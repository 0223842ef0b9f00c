"""The messages between the model process and the bus owner (a SOCK_SEQPACKET socketpair).

One datagram per message, fixed little-endian layouts (``struct``), the first byte its kind:

- model -> owner :data:`COMMAND`: a decided command: ``seq``, ``decided_ns`` (monotonic, the
  same clock in both processes: ``CLOCK_MONOTONIC`` is system-wide), angle (deg, the bus's
  quantity), active, state, faults, and the status message's latency and drop count;
- model -> owner :data:`BYE`: the run is over: send STOPPED, report, and exit;
- owner -> model :data:`REPORT`: one frame the owner put on the bus, or tried to: the command
  it answers (``seq``, -1: the owner's own), its origin (:data:`ORIGIN_FORWARDED`: the decided
  command as decided; :data:`ORIGIN_OWNER`: the owner's own inactive command, ``reason`` says
  why), the frame (ID, bytes), ``sent_ns`` (monotonic, after the send returned) and the error
  (empty: sent); ``seq`` :data:`SEQ_READY`: the owner opened its bus (or says why not);
- owner -> model :data:`STATS`: at the end, the owner's scheduling (heartbeat lateness, the hop
  from decision to send) and the reports it could not deliver.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from ..envelope import Command, Fault, State

KIND_COMMAND, KIND_BYE, KIND_REPORT, KIND_STATS = 1, 2, 3, 4
ORIGIN_FORWARDED, ORIGIN_OWNER = 0, 1
ORIGIN_NAMES = {ORIGIN_FORWARDED: "command", ORIGIN_OWNER: "owner"}

COMMAND = struct.Struct("<BqqdBBHfI")
BYE = struct.Struct("<B")
REPORT = struct.Struct("<BqBHB8sqH256s")
STATS = struct.Struct("<BIIfffffffI")
MAX_MESSAGE = max(COMMAND.size, REPORT.size, STATS.size)
MAX_ERROR = 256
SEQ_READY = -2  # the REPORT that says the owner is up (error empty) or could not start


@dataclass(frozen=True)
class CommandMessage:
    seq: int
    decided_ns: int
    command: Command
    latency_ms: float
    dropped: int


@dataclass(frozen=True)
class Report:
    seq: int
    origin: int
    frame_id: int
    data: bytes
    sent_ns: int
    reason: int
    error: str

    @property
    def ok(self) -> bool:
        return not self.error


@dataclass(frozen=True)
class Stats:
    """The owner's measurements: ``heartbeats`` sent on its own deadline, how late each woke
    (ms: p50, p99, max), the hop of forwarded commands (decision in the model process to the
    frame sent, ms: p50, p99, max), and the reports it could not deliver."""

    heartbeats: int
    forwarded: int
    late_p50_ms: float
    late_p99_ms: float
    late_max_ms: float
    hop_p50_ms: float
    hop_p99_ms: float
    hop_max_ms: float
    max_gap_ms: float  # the longest time between two command frames it sent
    lost_reports: int


def pack_command(msg: CommandMessage) -> bytes:
    c = msg.command
    return COMMAND.pack(
        KIND_COMMAND,
        msg.seq,
        msg.decided_ns,
        c.angle_deg,
        int(c.active),
        int(c.state),
        int(c.faults) & 0xFFFF,
        msg.latency_ms,
        max(0, min(int(msg.dropped), 2**32 - 1)),
    )


def pack_report(r: Report) -> bytes:
    return REPORT.pack(
        KIND_REPORT,
        r.seq,
        r.origin,
        r.frame_id,
        len(r.data),
        r.data.ljust(8, b"\0"),
        r.sent_ns,
        r.reason,
        r.error.encode()[:MAX_ERROR],
    )


def pack_stats(s: Stats) -> bytes:
    return STATS.pack(
        KIND_STATS,
        s.heartbeats,
        s.forwarded,
        s.late_p50_ms,
        s.late_p99_ms,
        s.late_max_ms,
        s.hop_p50_ms,
        s.hop_p99_ms,
        s.hop_max_ms,
        s.max_gap_ms,
        s.lost_reports,
    )


def unpack(data: bytes) -> CommandMessage | Report | Stats | None:
    """The message in ``data``; None for a BYE. Raises ValueError for anything else."""
    if not data:
        raise ValueError("empty message")
    kind = data[0]
    if kind == KIND_COMMAND and len(data) == COMMAND.size:
        _, seq, decided, angle, active, state, faults, latency, dropped = COMMAND.unpack(data)
        return CommandMessage(
            seq,
            decided,
            Command(angle, bool(active), State(state), Fault(faults)),
            latency,
            dropped,
        )
    if kind == KIND_BYE and len(data) == BYE.size:
        return None
    if kind == KIND_REPORT and len(data) == REPORT.size:
        _, seq, origin, frame_id, length, raw, sent, reason, error = REPORT.unpack(data)
        return Report(
            seq,
            origin,
            frame_id,
            raw[:length],
            sent,
            reason,
            error.rstrip(b"\0").decode(errors="replace"),
        )
    if kind == KIND_STATS and len(data) == STATS.size:
        return Stats(*STATS.unpack(data)[1:])
    raise ValueError(f"unknown message (kind {kind}, {len(data)} bytes)")

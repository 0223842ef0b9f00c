"""The bus owner: the one process that holds the CAN bus.

Run as ``python -m stlstm.runtime.owner.process``.

``stlstm-run`` starts it (``link.spawn_owner``) with one end of a SOCK_SEQPACKET socketpair
(``--fd``). It imports python-can, the DBC codec (``can_tx``) and the safety state machine
(``safety``), nothing else: no onnxruntime, OpenCV or MCAP, so nothing that stalls the model
process stalls it. Its loop, on its own clock:

- a decided command arrives: :class:`~stlstm.runtime.owner.safety.OwnerSafety` says what goes
  out (the command, or the inactive one), the frame goes on the bus at once, then the status;
  a command that went out ACTIVE but late (a send that blocked) is followed at once by the
  inactive command. Each frame is reported back (``wire.REPORT``) so the model process logs
  what really went out;
- no command by the heartbeat deadline (1.5 periods after the frame that answered the last
  command, one period after a heartbeat): the inactive command, on time;
- the channel closes (the model process killed, OOM, crashed), a BYE, or a signal (INT, TERM,
  HUP, QUIT, USR1, USR2, PIPE): STOPPED x2, one period apart, then it exits. Commands it gets
  while stopping go out as STOPPED too.

A send that raises anything (python-can's errors, OSError, or any other exception from a
backend) is a CAN fault: ``CanSender`` counts it and reopens the bus with backoff; the owner
goes on with its deadline.

:class:`BusOwner` is the loop itself, also run in a thread of the calling process
(``link.InProcessOwner``: python-can's ``virtual`` bus connects buses of one process only).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import select
import signal
import socket
import sys
import time
from collections.abc import Callable

from ..can_tx import CanSender, SteeringDbc, TxResult, open_bus
from ..core.config import CanConfig, EnvelopeConfig
from ..realtime import set_thread_priority
from . import wire
from .safety import Incoming, OwnerConfig, OwnerSafety, Verdict

STOP_SIGNALS = (
    signal.SIGINT,
    signal.SIGTERM,
    signal.SIGHUP,
    signal.SIGQUIT,
    signal.SIGUSR1,
    signal.SIGUSR2,
    signal.SIGPIPE,
)
KEPT = 4096  # measurements kept for the percentiles (the most recent)


def _percentiles(values: list[float]) -> tuple[float, float, float]:
    if not values:
        return 0.0, 0.0, 0.0
    s = sorted(values)
    return s[len(s) // 2], s[min(len(s) - 1, int(len(s) * 0.99))], s[-1]


def _keep(values: list[float], value: float) -> None:
    values.append(value)
    if len(values) > 2 * KEPT:
        del values[:KEPT]


class BusOwner:
    """The owner's loop over one channel end and one CAN sender (see the module doc)."""

    def __init__(
        self,
        sock: socket.socket,
        can_tx: CanSender,
        config: OwnerConfig,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.sock = sock
        self.can_tx = can_tx
        self.safety = OwnerSafety(config)
        self.config = config
        self.clock_ns = clock_ns
        self.late_ms: list[float] = []
        self.hop_ms: list[float] = []
        self.heartbeats = 0
        self.forwarded = 0
        self.lost_reports = 0
        self.max_gap_ms = 0.0
        self._last_cmd_frame_ns: int | None = None
        self._peer_gone = False

    def run(
        self, wake_fd: int | None = None, should_stop: Callable[[], bool] = lambda: False
    ) -> str:
        """Serve until the channel closes, a BYE, or ``should_stop()`` (checked whenever
        ``wake_fd`` is readable, and at each deadline); then STOPPED x2. Returns why."""
        self.sock.setblocking(False)
        fds = [self.sock.fileno()] + ([wake_fd] if wake_fd is not None else [])
        why = "stopped"
        try:
            while not should_stop():
                now = self.clock_ns()
                due = self.safety.due_ns()
                due = now if due is None else due
                if now >= due:
                    self._heartbeat(due)
                    continue
                readable, _, _ = select.select(fds, [], [], (due - now) / 1e9)
                if wake_fd is not None and wake_fd in readable:
                    with contextlib.suppress(OSError):
                        os.read(wake_fd, 512)
                if self.sock.fileno() in readable:
                    ended = self._receive()
                    if ended is not None:
                        why = ended
                        break
        finally:
            self.finish()
        return why

    def finish(self) -> None:
        """STOPPED x2, one period apart (whatever ended the loop), then the stats."""
        for i in range(self.config.stop_commands):
            if i:
                time.sleep(self.config.period_ns / 1e9)
            self._send(self.safety.stop())
        self._report_bytes(wire.pack_stats(self.stats()))

    def stats(self) -> wire.Stats:
        late, hop = _percentiles(self.late_ms), _percentiles(self.hop_ms)
        return wire.Stats(
            self.heartbeats, self.forwarded, *late, *hop, self.max_gap_ms, self.lost_reports
        )

    # ------------------------------------------------------------------ the loop's parts

    def _receive(self) -> str | None:
        """Read what is waiting; the newest command is served, older ones (queued while the
        owner could not run) are answered as not sent. Returns why to stop, or None."""
        commands: list[wire.CommandMessage] = []
        ended = None
        while True:
            try:
                data = self.sock.recv(wire.MAX_MESSAGE)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                ended = "channel error"
                break
            if not data:
                ended = "channel closed"
                break
            try:
                msg = wire.unpack(data)
            except ValueError:
                continue  # not ours: ignored (nothing in it can make a frame go out)
            if msg is None:
                ended = "bye"
                break
            if isinstance(msg, wire.CommandMessage):
                commands.append(msg)
        for old in commands[:-1]:
            self._report(
                wire.Report(
                    old.seq,
                    wire.ORIGIN_FORWARDED,
                    0,
                    b"",
                    0,
                    0,
                    "superseded by a newer command before it could be sent",
                )
            )
        if commands:
            msg = commands[-1]
            inc = Incoming(msg.seq, msg.decided_ns, msg.command, msg.latency_ms, msg.dropped)
            self._send(self.safety.on_command(inc, self.clock_ns()))
        if self._peer_gone and ended is None:
            ended = "channel closed"
        return ended

    def _heartbeat(self, due_ns: int) -> None:
        now = self.clock_ns()
        if self.safety.last_tx_ns is not None:
            _keep(self.late_ms, (now - due_ns) / 1e6)
        self.heartbeats += 1
        self._send(self.safety.on_deadline(now))

    def _send(self, verdict: Verdict) -> None:
        """The verdict's command frame, a follow-up inactive one if it went out late, then the
        status of the last command sent; every frame reported (the status under the first
        verdict's ``seq``: the model process waits for it)."""
        seq = verdict.seq
        while True:
            tx = self._command_tx(verdict)
            sent_ns = tx.frame.t_ns if tx.frame is not None else self.clock_ns()
            follow = self.safety.sent(verdict, tx.ok, sent_ns)
            if tx.frame is not None:
                if self._last_cmd_frame_ns is not None:
                    self.max_gap_ms = max(
                        self.max_gap_ms, (sent_ns - self._last_cmd_frame_ns) / 1e6
                    )
                self._last_cmd_frame_ns = sent_ns
                if verdict.forwarded:
                    self.forwarded += 1
                    _keep(self.hop_ms, (sent_ns - verdict.decided_ns) / 1e6)
            self._report_tx(verdict, tx)
            if follow is None:
                break
            verdict = follow
        cmd = verdict.command
        status = self._guarded(
            lambda: self.can_tx.send_status(
                cmd.state, cmd.faults, verdict.latency_ms, verdict.dropped
            )
        )
        self._report_tx(dataclasses.replace(verdict, seq=seq), status)

    def _command_tx(self, verdict: Verdict) -> TxResult:
        return self._guarded(lambda: self.can_tx.send_command(verdict.command))

    def _guarded(self, send: Callable[[], TxResult]) -> TxResult:
        try:
            return send()
        except Exception as exc:
            return TxResult(None, f"send raised {type(exc).__name__}: {exc}")

    def _report_tx(self, verdict: Verdict, tx: TxResult) -> None:
        frame = tx.frame
        origin = wire.ORIGIN_FORWARDED if verdict.forwarded else wire.ORIGIN_OWNER
        self._report(
            wire.Report(
                verdict.seq,
                origin,
                frame.arbitration_id if frame is not None else 0,
                frame.data if frame is not None else b"",
                frame.t_ns if frame is not None else 0,
                int(verdict.reason),
                "" if tx.ok else (tx.error or "not sent"),
            )
        )

    def _report(self, report: wire.Report) -> None:
        self._report_bytes(wire.pack_report(report))

    def _report_bytes(self, data: bytes) -> None:
        if self._peer_gone:
            return
        try:
            self.sock.send(data, socket.MSG_NOSIGNAL)  # gone: EPIPE, not a signal
        except (BlockingIOError, InterruptedError):
            self.lost_reports += 1  # the model process is not reading (frozen): never wait
        except OSError:
            self._peer_gone = True  # it is gone: the loop stops at its next look


# ---------------------------------------------------------------------------- the process


def owner_config_from(args: argparse.Namespace) -> OwnerConfig:
    envelope = EnvelopeConfig(**json.loads(args.envelope))
    return OwnerConfig.for_envelope(envelope, args.period_ns / 1e9)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="stlstm-bus-owner", description=__doc__.split("\n")[0])
    p.add_argument("--fd", type=int, required=True, help="the channel (a SOCK_SEQPACKET end)")
    p.add_argument("--dbc", required=True)
    p.add_argument("--bus", required=True, help="python-can bus arguments (JSON)")
    p.add_argument("--can", default="{}", help="CanConfig fields (JSON)")
    p.add_argument("--envelope", default="{}", help="EnvelopeConfig fields (JSON)")
    p.add_argument("--period-ns", type=int, required=True)
    p.add_argument("--rt-priority", type=int)
    p.add_argument(
        "--cpu", type=int, action="append", default=[], help="pin to this CPU (repeatable)"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    stopping: list[int] = []
    rfd, wfd = os.pipe()
    os.set_blocking(wfd, False)
    signal.set_wakeup_fd(wfd, warn_on_full_buffer=False)
    for s in STOP_SIGNALS:
        signal.signal(s, lambda signum, _frame: stopping.append(signum))
    sock = socket.socket(fileno=args.fd)
    notes = []
    if args.cpu:
        try:
            os.sched_setaffinity(0, set(args.cpu))
        except OSError as exc:
            notes.append(f"CPU pinning {args.cpu} refused ({exc})")
    refused = set_thread_priority(args.rt_priority, 0)
    if refused is not None:
        notes.append(refused)
    for note in notes:
        print(f"stlstm-bus-owner: warning: {note}", file=sys.stderr, flush=True)
    try:
        dbc = SteeringDbc(args.dbc)
        bus = json.loads(args.bus)
        can_tx = CanSender(dbc, lambda: open_bus(bus), CanConfig(**json.loads(args.can)))
    except Exception as exc:
        ready(sock, f"{type(exc).__name__}: {exc}" if not str(exc) else str(exc))
        return 1
    ready(sock, "")
    with can_tx:
        BusOwner(sock, can_tx, owner_config_from(args)).run(rfd, lambda: bool(stopping))
    sock.close()
    return 0


def ready(sock: socket.socket, error: str) -> None:
    """Say the owner is up (``error`` empty) or why it could not start."""
    with contextlib.suppress(OSError):
        sock.send(
            wire.pack_report(wire.Report(wire.SEQ_READY, wire.ORIGIN_OWNER, 0, b"", 0, 0, error)),
            socket.MSG_NOSIGNAL,
        )


if __name__ == "__main__":
    sys.exit(main())

"""The model process's side of the bus owner: :class:`OwnerLink`, a drop-in for ``CanSender``.

``run_loop`` sends each decided command through ``send_decided`` as it would to the bus: the
link puts it on the channel with its sequence number and decision time, and waits for the
owner's report of the frames that went out (at most ``reply_timeout_s``; the owner never waits
for the model process, the model process waits for the owner only this long). The reports of
frames the owner sent by itself (heartbeats, inactive commands in place of decided ones,
STOPPED at the end) and late reports are kept for the log (:meth:`OwnerLink.take_frames`), so
the MCAP records every frame that went out.

A report later than the wait is not a failed send: the command is with the owner, which
checks it on its own clock (fresh, continuous, within the rate) and sends it or its inactive
command. The result says so (``TxResult.pending``) and the envelope counts it as sent. What
the late report shows comes into the next decision (:meth:`OwnerLink.take_late`): the time the
command actually went out (the rate limit's time base), or that the owner did not send it as
decided (its inactive one instead, an error): a ``CAN_TX_ERROR`` then, and the limiter goes on
from the angle the owner last put on the bus (a refusal in time says the same). Only an owner silent
for ``silent_after_s`` (no report of any kind since a command was handed to it that long ago)
makes the send itself fail.

Two owners behind the same link, running the same ``BusOwner`` loop and ``OwnerSafety``:

- :func:`spawn_owner`: a process of its own (``stlstm-run``): what freezes or kills the model
  process does not reach it;
- :func:`start_in_process_owner`: a thread of this process (library use: python-can's
  ``virtual`` bus only connects buses within one process, so the bench and tests that listen
  in-process use this).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import can

from ..can_tx import CanSender, CanSetupError, LateNews, SentFrame, SteeringDbc, TxResult
from ..core.config import CanConfig, EnvelopeConfig
from ..core.dbc_names import ANGLE_SIGNAL
from ..envelope import Command
from . import wire
from .process import BusOwner
from .safety import OwnerConfig, Reason, reason_names

if TYPE_CHECKING:
    from typing_extensions import Self

REPLY_TIMEOUT_S = 0.02
# No report at all this long after a command was handed over: the owner is not working (stuck,
# starved), a CAN fault. Its reports come within a millisecond on a car computer, and within
# 120 ms at the 99th percentile on the HIL VM's emulated CPU.
SILENT_AFTER_S = 0.5
# Its start: a Python interpreter importing python-can and cantools, well under a second on a car
# computer but over 15 s on the HIL VM's emulated CPU. Nothing is sent before it answers (no one
# holds the bus yet), so waiting long at start-up costs nothing but the wait.
START_TIMEOUT_S = 120.0
CLOSE_TIMEOUT_S = 3.0
NOSIGNAL = socket.MSG_NOSIGNAL  # a peer gone is EPIPE here, never a SIGPIPE (a stop signal)
SOCKET_BUFFER = 1 << 20  # reports queue here while the model process cannot read (frozen)


class OwnerLink:
    """Commands to the bus owner, its reports back (see the module doc)."""

    def __init__(
        self,
        dbc: SteeringDbc,
        sock: socket.socket,
        process: subprocess.Popen | None = None,
        thread: threading.Thread | None = None,
        stop_thread: Callable[[], None] | None = None,
        reply_timeout_s: float = REPLY_TIMEOUT_S,
        silent_after_s: float = SILENT_AFTER_S,
    ) -> None:
        self.dbc = dbc
        self.sock = sock
        self.process = process
        self._thread, self._stop_thread = thread, stop_thread
        self.reply_timeout_s = reply_timeout_s
        self.silent_after_ns = int(silent_after_s * 1e9)
        self.errors = 0
        self.reopens = 0
        self.sent = 0
        self.late_reports = 0  # frames whose report came after the wait (pending results)
        self.stats: wire.Stats | None = None
        self.gone: str | None = None  # why the owner no longer answers
        self._frames: list[SentFrame] = []  # frames of the owner's own, and late ones
        self._unanswered_since_ns: int | None = None  # handed over, no report of any kind since
        self._refused = False  # a late report showed a command not sent as decided
        self._late_seq: int | None = None  # the last command sent, when its result was pending
        self._reported_ns = 0  # when that one went out, once its late report came
        self._bus_angle: tuple[float, int] | None = None  # the last command frame reported sent
        self._finished = False
        self._closed = False

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ CanSender's face

    def send_decided(
        self, command: Command, latency_ms: float, dropped: int, seq: int, decided_ns: int
    ) -> tuple[TxResult, TxResult]:
        """The decided command to the owner; what it sent for it (command, status)."""
        if self.gone is not None:
            return self._fail(f"bus owner: {self.gone}")
        try:
            self.sock.send(
                wire.pack_command(
                    wire.CommandMessage(seq, decided_ns, command, latency_ms, dropped)
                ),
                NOSIGNAL,
            )
        except OSError as exc:
            self.gone = f"channel closed ({exc.strerror or exc})"
            return self._fail(f"bus owner: {self.gone}")
        command_tx, status_tx = self._await(seq, time.monotonic_ns())
        self._late_seq = seq if command_tx.pending else None
        self._reported_ns = 0
        for tx in (command_tx, status_tx):
            if tx.ok:
                self.sent += 1
            elif tx.pending:
                self.late_reports += 1
            else:
                self.errors += 1
        return command_tx, status_tx

    def send_command(self, command: Command) -> TxResult:  # for callers of CanSender's API
        return self.send_decided(command, 0.0, 0, -1, time.monotonic_ns())[0]

    def retry_at_ns(self) -> int | None:
        return None  # the owner keeps its own deadline; the loop's stays as it is

    def take_late(self) -> LateNews:
        """What the reports since the last call showed, for the next decision: a command not
        sent as decided (a late report of the owner's own command or of an error, or a
        refusal in time), with the angle and time of the last command frame the owner reported
        sending; when the last command sent went out, once its late report came. Call after
        :meth:`take_frames`, which reads what has come."""
        angle, t_ns = self._bus_angle if self._bus_angle is not None else (None, 0)
        news = LateNews(self._refused, self._reported_ns, angle, t_ns)
        self._refused, self._reported_ns = False, 0
        if news.reported_ns:
            self._late_seq = None
        return news

    def take_frames(self) -> list[SentFrame]:
        """The frames the owner sent that no command's result carried (its own, late ones),
        in the order they went out; the loop logs them with the next step."""
        self._drain(0.0)
        frames, self._frames = self._frames, []
        return frames

    def finish(self) -> list[SentFrame]:
        """BYE: the owner sends STOPPED x2 and its stats (kept in ``stats``); returns the
        frames not yet taken, the STOPPED ones last."""
        if not self._finished:
            self._finished = True
            if self.gone is None:
                with contextlib.suppress(OSError):
                    self.sock.send(wire.BYE.pack(wire.KIND_BYE), NOSIGNAL)
                end = time.monotonic() + CLOSE_TIMEOUT_S
                while self.stats is None and self.gone is None and time.monotonic() < end:
                    self._drain(end - time.monotonic())
        frames, self._frames = self._frames, []
        return frames

    def close(self) -> None:
        """:meth:`finish` if not yet, then the process or thread is waited for."""
        if self._closed:
            return
        self.finish()
        self._closed = True
        self.sock.close()
        if self._stop_thread is not None:
            self._stop_thread()
        if self._thread is not None:
            self._thread.join(CLOSE_TIMEOUT_S)
        if self.process is not None:
            try:
                self.process.wait(CLOSE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()

    # ------------------------------------------------------------------ reports

    def _fail(self, error: str) -> tuple[TxResult, TxResult]:
        self.errors += 2
        return TxResult(None, error), TxResult(None, error)

    def _await(self, seq: int, handed_ns: int) -> tuple[TxResult, TxResult]:
        """The reports for ``seq`` (handed over at ``handed_ns``), until the status frame's
        or the timeout: then pending, or failed when the owner has been silent too long."""
        end = handed_ns + int(self.reply_timeout_s * 1e9)
        command_tx: TxResult | None = None
        status_tx: TxResult | None = None
        while status_tx is None and self.gone is None:
            left = max(end - time.monotonic_ns(), 0)  # read once even when the wait is over
            for report in self._read(left / 1e9):
                if report.seq != seq:
                    self._keep_other(report)
                elif not report.frame_id or report.frame_id == self.dbc.command.frame_id:
                    if command_tx is not None or report.origin != wire.ORIGIN_FORWARDED:
                        self._keep(report, "owner")  # its own in place of this one, or after
                        if command_tx is None:
                            why = ", ".join(reason_names(Reason(report.reason))) or "?"
                            command_tx = TxResult(
                                None, f"bus owner sent the inactive command instead ({why})"
                            )
                    else:
                        command_tx = _tx(report, self.dbc, "command")
                    if not report.frame_id:  # nothing sent (superseded): no status follows
                        status_tx = TxResult(None, report.error or "not sent")
                else:
                    status_tx = _tx(report, self.dbc, "command")
            if left == 0:
                break
        if command_tx is not None and command_tx.error:
            self._refused = True  # not sent as decided: the next decision goes on from the bus
        if self.gone is not None:
            gone = TxResult(None, f"bus owner: {self.gone}")
            return command_tx or gone, status_tx or gone
        if status_tx is not None and command_tx is not None:
            return command_tx, status_tx
        now = time.monotonic_ns()
        if self._unanswered_since_ns is None:  # from the handover, or its command's report
            self._unanswered_since_ns = handed_ns if command_tx is None else now
        silent_ns = now - self._unanswered_since_ns
        if silent_ns > self.silent_after_ns:
            late = TxResult(None, f"bus owner: no report for {silent_ns / 1e6:.0f} ms")
        else:
            late = TxResult(None, None, pending_ns=now)
        return command_tx or late, status_tx or late

    def _read(self, timeout_s: float) -> list[wire.Report]:
        """Reports waiting (waits up to ``timeout_s`` for the first)."""
        reports: list[wire.Report] = []
        try:
            readable, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
        except (OSError, ValueError):
            self.gone = "channel closed"
            return reports
        if not readable:
            return reports
        while True:
            try:
                data = self.sock.recv(wire.MAX_MESSAGE, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self.gone = f"channel error ({exc.strerror or exc})"
                break
            if not data:
                self.gone = "the bus owner exited"
                break
            try:
                msg = wire.unpack(data)
            except ValueError:
                continue
            self._unanswered_since_ns = None  # the owner is working
            if isinstance(msg, wire.Stats):
                self.stats = msg
            elif isinstance(msg, wire.Report):
                self._note_bus_angle(msg)
                reports.append(msg)
        return reports

    def _note_bus_angle(self, report: wire.Report) -> None:
        """The angle of each command frame the owner reports sending: where it is."""
        if report.frame_id != self.dbc.command.frame_id or report.error:
            return
        try:
            angle = float(self.dbc.decode(report.frame_id, report.data)[ANGLE_SIGNAL])
        except Exception:  # not a frame the owner encoded (cannot be: it uses the same DBC)
            return
        self._bus_angle = (angle, report.sent_ns)

    def _drain(self, timeout_s: float) -> None:
        for report in self._read(timeout_s):
            self._keep_other(report)

    def _keep_other(self, report: wire.Report) -> None:
        """A report of no command being waited for: the owner's own frame, or a late report
        of a decided command's (which may show it was not sent as decided)."""
        late = report.seq >= 0
        if late and (report.error or report.origin == wire.ORIGIN_OWNER):
            self._refused = True
        elif (
            report.seq == self._late_seq
            and report.origin == wire.ORIGIN_FORWARDED
            and report.frame_id == self.dbc.command.frame_id
        ):
            self._reported_ns = report.sent_ns
        origin = "late" if late and report.origin == wire.ORIGIN_FORWARDED else "owner"
        self._keep(report, origin)

    def _keep(self, report: wire.Report, origin: str) -> None:
        if report.frame_id and report.seq != wire.SEQ_READY:
            self._frames.append(_frame(report, self.dbc, origin))


def _frame(report: wire.Report, dbc: SteeringDbc, origin: str) -> SentFrame:
    try:
        name = dbc.db.get_message_by_frame_id(report.frame_id).name
    except KeyError:
        name = ""
    return SentFrame(report.sent_ns, report.frame_id, report.data, name, origin)


def _tx(report: wire.Report, dbc: SteeringDbc, origin: str) -> TxResult:
    frame = _frame(report, dbc, origin) if report.frame_id else None
    return TxResult(frame, report.error or None)


# ---------------------------------------------------------------------------- starting one


def _pair() -> tuple[socket.socket, socket.socket]:
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    for s in (ours, theirs):
        with contextlib.suppress(OSError):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)
    return ours, theirs


def _wait_ready(link: OwnerLink, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        ready = None
        for report in link._read(end - time.monotonic()):
            if report.seq == wire.SEQ_READY:
                ready = report
            else:
                link._keep(report, "owner")  # its first heartbeat: in the log too
        if ready is not None:
            if ready.error:
                link.gone = "could not start"
                link._finished = True
                link.close()
                raise CanSetupError(ready.error)
            return
        if link.gone is not None:
            break
    code = link.process.poll() if link.process is not None else None
    link.gone = link.gone or "did not start"
    link._finished = True
    link.close()
    raise CanSetupError(
        f"the bus owner {link.gone}"
        + (f" (exit status {code})" if code is not None else f" within {timeout_s:.0f} s")
    )


def owner_command(
    fd: int,
    dbc_path: str,
    bus_config: dict,
    can_config: CanConfig,
    envelope: EnvelopeConfig,
    period_s: float,
    rt_priority: int | None = None,
    cpus: tuple[int, ...] = (),
) -> list[str]:
    """The bus owner's command line."""
    can_fields = {
        k: getattr(can_config, k)
        for k in ("send_timeout_s", "reopen_backoff_initial_s", "reopen_backoff_max_s")
    }
    cmd = [
        sys.executable,
        "-m",
        "stlstm.runtime.owner.process",
        "--fd",
        str(fd),
        "--dbc",
        str(dbc_path),
        "--bus",
        json.dumps(bus_config, default=str),
        "--can",
        json.dumps(can_fields),
        "--envelope",
        json.dumps(dataclasses.asdict(envelope)),
        "--period-ns",
        str(int(period_s * 1e9)),
    ]
    if rt_priority is not None:
        cmd += ["--rt-priority", str(rt_priority)]
    for cpu in cpus:
        cmd += ["--cpu", str(cpu)]
    return cmd


def spawn_owner(
    dbc: SteeringDbc,
    bus_config: dict,
    can_config: CanConfig,
    envelope: EnvelopeConfig,
    period_s: float,
    rt_priority: int | None = None,
    cpus: tuple[int, ...] = (),
    start_timeout_s: float = START_TIMEOUT_S,
) -> OwnerLink:
    """Start the bus owner process (its own session: a Ctrl-C in the terminal stops the model
    process, whose end closes the channel); returns once it has opened the bus. Raises
    CanSetupError when it cannot (the owner's own one-line reason)."""
    ours, theirs = _pair()
    cmd = owner_command(
        theirs.fileno(),
        str(dbc.path),
        bus_config,
        can_config,
        envelope,
        period_s,
        rt_priority,
        cpus,
    )
    process = subprocess.Popen(
        cmd, pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, start_new_session=True
    )
    theirs.close()
    link = OwnerLink(dbc, ours, process=process)
    _wait_ready(link, start_timeout_s)
    return link


def start_in_process_owner(
    dbc: SteeringDbc,
    opener: Callable[[], can.BusABC],
    can_config: CanConfig,
    envelope: EnvelopeConfig,
    period_s: float,
) -> OwnerLink:
    """The same owner in a thread of this process (a ``virtual`` bus shared in-process)."""
    ours, theirs = _pair()
    can_tx = CanSender(dbc, opener, can_config)
    owner = BusOwner(theirs, can_tx, OwnerConfig.for_envelope(envelope, period_s))
    wake_r, wake_w = socket.socketpair()  # a socket, not a pipe: no SIGPIPE once it is gone
    stop = threading.Event()

    def serve() -> None:
        try:
            owner.run(wake_r.fileno(), stop.is_set)
        finally:
            can_tx.close()
            theirs.close()
            wake_r.close()

    def stop_thread() -> None:
        stop.set()
        with contextlib.suppress(OSError):
            wake_w.send(b"x", NOSIGNAL)
        wake_w.close()

    thread = threading.Thread(target=serve, name="stlstm-bus-owner", daemon=True)
    link = OwnerLink(dbc, ours, thread=thread, stop_thread=stop_thread)
    with contextlib.suppress(OSError):
        theirs.send(
            wire.pack_report(wire.Report(wire.SEQ_READY, wire.ORIGIN_OWNER, 0, b"", 0, 0, "")),
            NOSIGNAL,
        )
    thread.start()
    _wait_ready(link, START_TIMEOUT_S)
    return link

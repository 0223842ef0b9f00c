"""CAN output: encode the steering command and status with the DBC, send them with python-can.

``steering.dbc`` is the contract (cantools encodes and decodes it). Every message carries a
4-bit rolling COUNTER (+1 mod 16 per frame actually put on the bus, per message ID) and a
CHECKSUM byte: **CRC-8/SAE-J1850** (polynomial 0x1D, initial value 0xFF, final XOR 0xFF, not
reflected; check value 0x4B for b"123456789") over all the message's data bytes with the
CHECKSUM byte set to 0x00 — :func:`crc8_j1850` (``crccheck``'s ``Crc8SaeJ1850``), documented
in the DBC's comments too. A DBC given with ``--dbc`` must have both messages with every signal
the runtime sets or reads (:class:`SteeringDbc` checks names and layout, one line naming what is
wrong).

:class:`CanSender` only ever sends IDs defined in the DBC (anything else raises), and bus
trouble (``can.CanOperationError``, ``OSError``: interface down, buffer full; any other
exception a backend's ``send`` raises is bus trouble too) never escapes it:
the failure is counted, the bus is closed and reopened with exponential backoff capped at
``CanConfig.reopen_backoff_max_s`` (100 ms: commands are back that soon after the bus is usable
again; the control loop tries at ``retry_at_ns``), and the send result says what happened so
the loop can report the fault. :func:`open_bus` turns a missing
interface or a kernel without CAN into one clear error (:class:`CanSetupError`).
"""

from __future__ import annotations

import contextlib
import errno
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import cantools
from crccheck.crc import Crc8SaeJ1850

from .core.config import (
    DEFAULT_CAN_CHANNEL,
    DEFAULT_CAN_INTERFACE,
    CanConfig,
)
from .core.dbc_names import (  # the DBC's names, written once (re-exported here)
    ACTIVE_SIGNAL,
    ANGLE_SIGNAL,
    CHECKSUM_SIGNAL,
    COMMAND_MESSAGE,
    COUNTER_SIGNAL,
    DROPPED_SIGNAL,
    FAULTS_EXT_SIGNAL,
    FAULTS_SIGNAL,
    LATENCY_SIGNAL,
    STATE_SIGNAL,
    STATUS_MESSAGE,
)
from .core.errors import StlstmError, not_a_regular_file
from .envelope import Command, Fault, State

if TYPE_CHECKING:
    from typing_extensions import Self

COUNTER_MODULO = 16

VCAN_SETUP = (
    "sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0"
)


class CanSetupError(StlstmError, RuntimeError):
    """The CAN bus cannot be opened at start (no interface, no kernel support, bad name)."""


class ChecksumError(StlstmError, ValueError):
    """A received frame whose CHECKSUM does not match its payload."""


def crc8_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, xorout 0xFF, MSB first. 0x4B for b"123456789"
    (crccheck's implementation: about the cost of the bit loop it replaced, ~12 us a frame,
    ``tools/experiments/log_cost.py``)."""
    return int(Crc8SaeJ1850.calc(data))


class SteeringDbc:
    """The steering DBC: encode / decode its two messages, with counter and checksum."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if (why := not_a_regular_file(self.path)) is not None:
            raise CanSetupError(f"{self.path}: {why}; the DBC is a text file")
        with contextlib.suppress(OSError):
            if self.path.stat().st_size == 0:
                raise CanSetupError(f"{self.path}: an empty file, not a DBC")
        try:
            db = cantools.database.load_file(str(self.path), database_format="dbc")
        except OSError as exc:
            raise CanSetupError(
                f"{self.path}: cannot read the DBC: {exc.strerror or exc}"
            ) from None
        except Exception as exc:
            raise CanSetupError(f"{self.path}: not a DBC file ({_one_line(exc)})") from None
        if not isinstance(db, cantools.database.can.Database):
            raise CanSetupError(f"{self.path}: not a CAN database (found {type(db).__name__})")
        if not db.messages:
            raise CanSetupError(
                f"{self.path}: not a DBC file (it defines no message; the "
                f"runtime needs {COMMAND_MESSAGE} and {STATUS_MESSAGE})"
            )
        self.db = db
        self.command = _needed_message(self.path, db, COMMAND_MESSAGE)
        self.status = _needed_message(self.path, db, STATUS_MESSAGE)
        if self.command.frame_id == self.status.frame_id:
            raise CanSetupError(
                f"{self.path}: {COMMAND_MESSAGE} and {STATUS_MESSAGE} share "
                f"the ID 0x{self.command.frame_id:X}"
            )
        # The commanded angle: its quantity, unit and sign are the DBC's (runtime/core/angle.py).
        self.angle_signal = self.command.get_signal_by_name(ANGLE_SIGNAL)
        self.allowed_ids = frozenset(m.frame_id for m in db.messages)
        self.checksum_byte = {m.frame_id: _checksum_byte(m) for m in db.messages}
        self._angle_range_deg = _signal_range(self.command, ANGLE_SIGNAL)
        self._latency_max_ms = _signal_range(self.status, LATENCY_SIGNAL)[1]
        self._dropped_max = int(_signal_range(self.status, DROPPED_SIGNAL)[1])
        self._check_extremes()

    def _check_extremes(self) -> None:
        """Every value the runtime may send must encode: each signal at both ends of what the
        runtime puts in it (the declared angle range, saturated to; active and inactive; every
        counter, state and fault bit; latency and drops from 0 to their maxima), so that a DBC
        whose bits cannot hold its own [min|max] is refused here, before anything is sent, and
        never in the middle of a drive. Each signal is tried with the others at their least
        values, which are tried first. Raises CanSetupError naming the signal."""
        least = Command(0.0, False, State.INIT, Fault.NONE)
        self._try_encode(self.command, None, 0, partial(self.encode_command, least, 0))
        low, high = self._angle_range_deg
        for angle in (low, high):
            self._try_encode(
                self.command,
                ANGLE_SIGNAL,
                angle,
                partial(self.encode_command, Command(angle, False, State.INIT, Fault.NONE), 0),
            )
        self._try_encode(
            self.command,
            ACTIVE_SIGNAL,
            1,
            partial(self.encode_command, Command(0.0, True, State.ACTIVE, Fault.NONE), 0),
        )
        self._try_encode(
            self.command,
            COUNTER_SIGNAL,
            COUNTER_MODULO - 1,
            partial(self.encode_command, least, COUNTER_MODULO - 1),
        )
        base: dict[str, Any] = {
            "state": State.INIT,
            "faults": Fault.NONE,
            "latency_ms": 0.0,
            "dropped": 0,
            "counter": 0,
        }
        self._try_encode(self.status, None, 0, partial(self.encode_status, **base))
        every_fault = Fault(sum(f.value for f in Fault))
        for name, key, values in (
            (STATE_SIGNAL, "state", list(State)),
            (FAULTS_SIGNAL, "faults", [every_fault]),
            (LATENCY_SIGNAL, "latency_ms", [self._latency_max_ms]),
            (DROPPED_SIGNAL, "dropped", [self._dropped_max]),
            (COUNTER_SIGNAL, "counter", [COUNTER_MODULO - 1]),
        ):
            for value in values:
                self._try_encode(
                    self.status, name, value, partial(self.encode_status, **{**base, key: value})
                )

    def _try_encode(
        self,
        message: cantools.database.Message,
        name: str | None,
        value: float,
        encode: Callable[[], bytes],
    ) -> None:
        """``encode()``, or CanSetupError naming signal ``name`` (None: the message with every
        signal at its least value)."""
        try:
            encode()
        except Exception as exc:
            why = " ".join(str(exc).split())
            if name is None:
                raise CanSetupError(
                    f"{self.path}: {message.name} cannot encode its signals' "
                    f"least values (angle 0, inactive, state INIT, no fault, "
                    f"latency 0, counter 0): {why}"
                ) from None
            sig = message.get_signal_by_name(name)
            raise CanSetupError(
                f"{self.path}: {message.name}.{name} cannot encode {value:g} (its {sig.length} "
                f"{'signed' if sig.is_signed else 'unsigned'} bits, scale {sig.scale:g}, offset "
                f"{sig.offset:g}, declared [{sig.minimum}|{sig.maximum}]): {why}"
            ) from None

    def encode_command(self, command: Command, counter: int) -> bytes:
        """Payload of STEERING_CMD for ``command`` (angle saturated to the signal's range)."""
        low, high = self._angle_range_deg
        angle = min(max(command.angle_deg, low), high)
        return self._encode(
            self.command,
            {
                ANGLE_SIGNAL: angle,  # cantools rounds to the 0.01 deg scale
                ACTIVE_SIGNAL: int(command.active),
                COUNTER_SIGNAL: counter,
            },
        )

    def encode_status(
        self, state: State, faults: Fault, latency_ms: float, dropped: int, counter: int
    ) -> bytes:
        """Payload of STEERING_STATUS (latency and drops saturate at the signals' maxima)."""
        return self._encode(
            self.status,
            {
                STATE_SIGNAL: int(state),
                FAULTS_SIGNAL: int(faults) & 0xFF,
                FAULTS_EXT_SIGNAL: (int(faults) >> 8) & 0xFF,
                LATENCY_SIGNAL: min(max(latency_ms, 0.0), self._latency_max_ms),
                DROPPED_SIGNAL: min(int(dropped), self._dropped_max),
                COUNTER_SIGNAL: counter,
            },
        )

    def decode(self, frame_id: int, data: bytes | bytearray) -> dict[str, float]:
        """Signals of a received frame; raises ChecksumError or KeyError (unknown ID)."""
        message = self.db.get_message_by_frame_id(frame_id)
        expected = self.checksum(frame_id, data)
        found = data[self.checksum_byte[frame_id]]
        if found != expected:
            raise ChecksumError(
                f"{message.name} 0x{frame_id:X}: checksum 0x{found:02X}, "
                f"expected 0x{expected:02X} for payload {bytes(data).hex()}"
            )
        signals = message.decode(bytes(data), decode_choices=False)
        if not isinstance(signals, dict):  # a container message: none in this DBC
            raise KeyError(f"{message.name} 0x{frame_id:X}: a container message")
        return {k: v for k, v in signals.items() if isinstance(v, (int, float))}

    def checksum(self, frame_id: int, data: bytes | bytearray) -> int:
        """The CRC of ``data`` with the CHECKSUM byte zeroed."""
        zeroed = bytearray(data)
        zeroed[self.checksum_byte[frame_id]] = 0
        return crc8_j1850(bytes(zeroed))

    def _encode(self, message: cantools.database.Message, signals: dict[str, float]) -> bytes:
        data = bytearray(message.encode({**signals, CHECKSUM_SIGNAL: 0}))
        data[self.checksum_byte[message.frame_id]] = crc8_j1850(bytes(data))
        return bytes(data)


def _one_line(exc: Exception, limit: int = 120) -> str:
    """An exception's text on one printable line, cut at ``limit`` characters (a parser's
    message may quote the file's bytes)."""
    text = " ".join(str(exc).split())
    text = (
        "".join(c if c.isascii() and c.isprintable() else "?" for c in text) or type(exc).__name__
    )
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _signal_range(message: cantools.database.Message, name: str) -> tuple[float, float]:
    """(minimum, maximum) of a signal, in its unit; raises CanSetupError if the DBC gives none."""
    sig = message.get_signal_by_name(name)
    if sig.minimum is None or sig.maximum is None:
        raise CanSetupError(f"{message.name}.{name}: the DBC must give its range [min|max]")
    return float(sig.minimum), float(sig.maximum)


# What the runtime sets or reads in each message: signal -> its bit length (None: any).
NEEDED_SIGNALS: dict[str, dict[str, int | None]] = {
    COMMAND_MESSAGE: {
        ANGLE_SIGNAL: None,
        ACTIVE_SIGNAL: None,
        COUNTER_SIGNAL: 4,
        CHECKSUM_SIGNAL: 8,
    },
    STATUS_MESSAGE: {
        STATE_SIGNAL: None,
        FAULTS_SIGNAL: 8,
        FAULTS_EXT_SIGNAL: 8,
        LATENCY_SIGNAL: None,
        DROPPED_SIGNAL: None,
        COUNTER_SIGNAL: 4,
        CHECKSUM_SIGNAL: 8,
    },
}


def _needed_message(
    path: Path, db: cantools.database.Database, name: str
) -> cantools.database.Message:
    """Message ``name`` of the DBC, with the signals and layout the runtime needs."""
    try:
        message = db.get_message_by_name(name)
    except KeyError:
        found = ", ".join(m.name for m in db.messages) or "none"
        raise CanSetupError(
            f"{path}: no message {name} (the runtime sends it; found: {found})"
        ) from None
    where = f"{path}: {name} (0x{message.frame_id:X})"
    if message.is_extended_frame or message.frame_id > 0x7FF:
        raise CanSetupError(
            f"{where}: must be a standard 11-bit ID (the runtime sends standard frames)"
        )
    signals = {s.name: s for s in message.signals}
    missing = [n for n in NEEDED_SIGNALS[name] if n not in signals]
    if missing:
        raise CanSetupError(
            f"{where}: missing signals {', '.join(missing)} (needed: "
            f"{', '.join(NEEDED_SIGNALS[name])})"
        )
    for signal_name, bits in NEEDED_SIGNALS[name].items():
        if bits is not None and signals[signal_name].length != bits:
            raise CanSetupError(
                f"{where}: {signal_name} is {signals[signal_name].length} bits, "
                f"the runtime needs {bits}"
            )
    return message


def _checksum_byte(message: cantools.database.Message) -> int:
    sig = message.get_signal_by_name(CHECKSUM_SIGNAL)
    if sig.length != 8 or sig.start % 8 != 0 or sig.byte_order != "little_endian":
        raise CanSetupError(f"{message.name}: CHECKSUM must be one whole byte")
    return sig.start // 8


def resolve_bus_config(
    interface: str | None,
    channel: str | None,
    *,
    context: str | None = None,
    bitrate: int | None = None,
    fd: bool = False,
    data_bitrate: int | None = None,
    bus_args: tuple[tuple[str, str], ...] = (),
) -> dict:
    """python-can bus arguments: the flags given, else python-can's configuration, else the
    defaults (socketcan, vcan0). python-can's ``load_config`` reads ``CAN_INTERFACE`` /
    ``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG`` and its config files (the section
    ``context``, and ``CAN_CONFIG_<context>``, when given); given flags win over them.
    ``bus_args``: backend options, each value cast as python-can's own CLI casts
    ``--bus-kwargs`` (``can.util.cast_from_string``: ``1`` an int, ``true`` a bool...)."""
    given: dict[str, object] = {
        k: v
        for k, v in (
            ("interface", interface),
            ("channel", channel),
            ("bitrate", bitrate),
            ("data_bitrate", data_bitrate),
        )
        if v is not None
    }
    if fd:
        given["fd"] = True
    given.update({key: can.util.cast_from_string(value) for key, value in bus_args})
    try:
        config = dict(can.util.load_config(config=given, context=context))
    except can.CanInterfaceNotImplementedError:  # no interface configured anywhere
        config = dict(
            can.util.load_config(
                config={"interface": DEFAULT_CAN_INTERFACE, **given}, context=context
            )
        )
    if config.get("channel") is None:
        config["channel"] = DEFAULT_CAN_CHANNEL
    return config


def bus_config_for(can_config: CanConfig) -> dict:
    """:func:`resolve_bus_config` for a :class:`CanConfig`."""
    return resolve_bus_config(
        can_config.interface,
        can_config.channel,
        context=can_config.context,
        bitrate=can_config.bitrate,
        fd=can_config.fd,
        data_bitrate=can_config.data_bitrate,
        bus_args=can_config.bus_args,
    )


def open_bus(bus_config: dict) -> can.BusABC:
    """Open the bus; raises CanSetupError with what to do when it cannot be opened."""
    interface, channel = bus_config.get("interface"), bus_config.get("channel")
    where = f"CAN {interface}:{channel}"
    try:
        return can.Bus(**bus_config)
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            raise CanSetupError(
                f"{where}: this kernel has no CAN support (AF_CAN: {exc.strerror}); use "
                f"--can-interface virtual (in-process bus), or a real vcan in the repo's VM "
                f"(tools/vcan_vm.py)"
            ) from None
        if exc.errno == errno.ENODEV:
            raise CanSetupError(
                f"{where}: no such CAN interface; create a virtual one with: {VCAN_SETUP}"
            ) from None
        raise CanSetupError(f"{where}: cannot open: {exc}") from None
    except (can.CanError, ValueError, ImportError) as exc:
        raise CanSetupError(f"{where}: cannot open: {exc}") from None


@dataclass(frozen=True)
class SentFrame:
    """A frame put on the bus: ``t_ns`` is ``time.monotonic_ns()`` right after ``send``.
    ``origin``: "command" (a decided command's frame), "owner" (the bus owner's own: a
    heartbeat, the inactive command in place of a decided one, STOPPED), "late" (a decided
    command's frame whose report came after the model process stopped waiting)."""

    t_ns: int
    arbitration_id: int
    data: bytes
    name: str
    origin: str = "command"


@dataclass(frozen=True)
class TxResult:
    """One send attempt: the frame when it went out, else the error (the loop's fault), else
    ``pending_ns``: handed to a bus owner, whose report had not come when the wait for it ended
    at ``pending_ns`` (monotonic). The owner has the command and keeps its own safety; its
    report goes into the log when it comes (``origin`` "late")."""

    frame: SentFrame | None
    error: str | None = None
    pending_ns: int = 0

    @property
    def ok(self) -> bool:
        """Sent as asked (a frame can be on the bus with an error: a stand-in for a command
        that could not be encoded)."""
        return self.frame is not None and self.error is None

    @property
    def pending(self) -> bool:
        """With the bus owner, its report not in yet: no frame known, no error."""
        return self.frame is None and self.error is None and self.pending_ns > 0

    @property
    def delivered(self) -> bool:
        """Sent, or with the bus owner: what the envelope counts as sent."""
        return self.ok or self.pending


@dataclass(frozen=True)
class LateNews:
    """What a bus owner's late reports showed, for the next decision (``OwnerLink.take_late``).

    ``refused``: a command was not sent as decided (the owner's own inactive command instead,
    an error): a ``CAN_TX_ERROR``, and the limiter goes on from ``bus_angle_deg``, the angle of
    the last command frame the owner reported sending, at ``bus_t_ns`` (None: none reported
    yet). ``reported_ns``: when the last command sent went out, once its late report came
    (0: not reported late)."""

    refused: bool = False
    reported_ns: int = 0
    bus_angle_deg: float | None = None
    bus_t_ns: int = 0


class CanSender:
    """Sends DBC-defined frames; survives bus trouble by closing and reopening with backoff.

    ``opener`` returns a new open bus (``open_bus`` with a resolved config in the CLI, a
    python-can ``virtual`` bus in tests). A context manager: closing shuts the bus down.
    """

    def __init__(
        self,
        dbc: SteeringDbc,
        opener: Callable[[], can.BusABC],
        config: CanConfig,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.dbc = dbc
        self.config = config
        self._opener = opener
        self._clock_ns = clock_ns
        self._bus: can.BusABC | None = opener()
        self._counters = {frame_id: 0 for frame_id in dbc.allowed_ids}
        self._backoff_s = config.reopen_backoff_initial_s
        self._reopen_at_ns = 0
        self.sent = 0
        self.errors = 0
        self.reopens = 0
        self.late_reports = 0  # a bus owner's: reports after the wait (none here)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._bus is not None:
            bus, self._bus = self._bus, None
            with contextlib.suppress(Exception):  # a bus that fails to shut down is gone too
                bus.shutdown()

    def send_command(self, command: Command) -> TxResult:
        """Send ``command``; one that does not encode (the DBC is checked at start, so only a
        bug) goes out as an inactive command instead, reported as an error (the loop's
        CAN_TX_ERROR: the next commands are inactive too)."""
        frame_id = self.dbc.command.frame_id
        try:
            data = self.dbc.encode_command(command, self._counters[frame_id])
        except Exception as exc:
            why = f"cannot encode {command}: {' '.join(str(exc).split())}"
            state = State.STOPPED if command.state == State.STOPPED else State.FAULT
            inactive = Command(0.0, False, state, command.faults | Fault.CAN_TX_ERROR)
            try:
                data = self.dbc.encode_command(inactive, self._counters[frame_id])
            except Exception as again:
                return TxResult(None, f"{why}; nor inactive: {' '.join(str(again).split())}")
            sent = self.send(frame_id, data)
            return TxResult(
                sent.frame, f"{why}; sent inactive" + ("" if sent.ok else f", and {sent.error}")
            )
        return self.send(frame_id, data)

    def send_decided(
        self, command: Command, latency_ms: float, dropped: int, seq: int = -1, decided_ns: int = 0
    ) -> tuple[TxResult, TxResult]:
        """The command, then its status at once (``seq`` and ``decided_ns`` are for a bus
        owner, ``owner.link.OwnerLink``, which has the same method)."""
        del seq, decided_ns
        command_tx = self.send_command(command)
        return command_tx, self.send_status(command.state, command.faults, latency_ms, dropped)

    def take_frames(self) -> list[SentFrame]:
        """Frames sent other than by ``send_decided`` (none here; a bus owner's own)."""
        return []

    def take_late(self) -> LateNews:
        """What late reports showed (nothing here: every send's outcome is known when it
        returns; a bus owner's can come late, ``OwnerLink.take_late``)."""
        return LateNews()

    def finish(self) -> list[SentFrame]:
        """The run is over (a bus owner sends its STOPPED frames and returns them; none here)."""
        return []

    def send_status(self, state: State, faults: Fault, latency_ms: float, dropped: int) -> TxResult:
        frame_id = self.dbc.status.frame_id
        data = self.dbc.encode_status(state, faults, latency_ms, dropped, self._counters[frame_id])
        return self.send(frame_id, data)

    def send(self, frame_id: int, data: bytes) -> TxResult:
        """Send one frame of a DBC-defined ID; never raises for bus trouble.

        Raises ValueError for an ID the DBC does not define (a programming error).
        """
        if frame_id not in self.dbc.allowed_ids:
            raise ValueError(f"CAN ID 0x{frame_id:X} is not defined in {self.dbc.path}")
        bus = self._bus if self._bus is not None else self._reopen()
        if isinstance(bus, str):
            return TxResult(None, bus)
        msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
        try:
            bus.send(msg, timeout=self.config.send_timeout_s)
        except (can.CanError, OSError) as exc:
            return self._failed(f"send 0x{frame_id:X} failed: {exc}")
        except Exception as exc:
            return self._failed(f"send 0x{frame_id:X} raised {type(exc).__name__}: {exc}")
        self._counters[frame_id] = (self._counters[frame_id] + 1) % COUNTER_MODULO
        self._backoff_s = self.config.reopen_backoff_initial_s
        self.sent += 1
        name = self.dbc.db.get_message_by_frame_id(frame_id).name
        return TxResult(SentFrame(self._clock_ns(), frame_id, data, name))

    def _failed(self, error: str) -> TxResult:
        self.errors += 1
        self.close()
        self._reopen_at_ns = self._clock_ns() + int(self._backoff_s * 1e9)
        self._backoff_s = min(self._backoff_s * 2, self.config.reopen_backoff_max_s)
        return TxResult(None, error)

    def retry_at_ns(self) -> int | None:
        """When a send will try to reopen the bus (after an error); None while it is open."""
        return self._reopen_at_ns if self._bus is None else None

    def _reopen(self) -> can.BusABC | str:
        """Reopen the bus when the backoff allows; returns it, or why not."""
        wait_ns = self._reopen_at_ns - self._clock_ns()
        if wait_ns > 0:
            return f"bus closed after an error, reopening in {wait_ns / 1e6:.0f} ms"
        try:
            self._bus = self._opener()
        except Exception as exc:
            error = f"reopen failed: {exc}"
            self._failed(error)
            return error
        self.reopens += 1
        return self._bus

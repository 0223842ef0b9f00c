"""CAN in the run log: every frame sent, raw and decoded by the DBC, and back out for a bus.

Two kinds of topic, written by the recorder (``mcap_log``) for every frame put on the bus:

- ``/can/tx`` (schema ``stlstm.CanFrame``): the raw frame -- ID, DLC, data bytes, the channel it
  went out on, its wall-clock send time (``timestamp``) and the monotonic one (``t_mono_ns``).
- ``/can/<MESSAGE>``, one topic per DBC message (``/can/STEERING_CMD``, ``/can/STEERING_STATUS``;
  schema ``stlstm.can.<MESSAGE>``, generated from the DBC): the same frame decoded, every signal
  by its DBC name in its DBC unit (the unit and the DBC's comment in the schema's description),
  a signal with value names also as ``<SIGNAL>_name`` (``STATE_name: "ACTIVE"``), plus the
  frame's ``timestamp``, ``channel`` and ``id``. What a Foxglove user plots:
  ``/can/STEERING_CMD.STEER_ANGLE_CMD``.

Both carry the frame's own send time as their MCAP log and publish time, so a command and its
status (sent a few hundred microseconds apart) are apart in the viewer too. The send time is
measured on the monotonic clock right after ``send`` (``SentFrame.t_ns``, nothing more on the
control path) and put on the wall clock with the recorder's one monotonic-to-epoch offset.

:func:`logged_frame_message` turns a logged ``/can/tx`` record back into a ``can.Message``
(python-can's conventions: ``timestamp`` in wall-clock seconds, ``channel``), which is how
``stlstm-log candump`` writes a drive for ``canplayer`` / ``python -m can.player``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, cast

import can
import cantools

from .schema import (
    TIME,
    Schema,
    array,
    boolean,
    enum_integer,
    integer,
    message_schema,
    nanoseconds,
    number,
    string,
    time_value,
)

if TYPE_CHECKING:
    from ..can_tx import SentFrame

TOPIC_CAN_TX = "/can/tx"
DECODED_TOPIC_PREFIX = "/can/"
RAW_SCHEMA_NAME = "stlstm.CanFrame"
DECODED_SCHEMA_PREFIX = "stlstm.can."

RAW_SCHEMA = message_schema(
    RAW_SCHEMA_NAME,
    "A CAN frame stlstm-run put on the bus.",
    {
        "timestamp": {**TIME, "description": "wall-clock send time (UNIX epoch)"},
        "t_mono_ns": nanoseconds("send time, time.monotonic_ns() of the runtime"),
        "channel": string("the bus channel it was sent on (python-can's channel, e.g. vcan0)"),
        "id": integer("arbitration ID (11-bit)"),
        "is_extended_id": boolean("29-bit ID (never, for the steering DBC)"),
        "name": string("the DBC message name"),
        "dlc": integer("data length (bytes)"),
        "data": array(integer("byte, 0..255"), "the data bytes"),
        "data_hex": string("the data bytes as hex"),
        "origin": string(
            "who put it there: command (a decided command's frame), owner (the bus "
            "owner's own: heartbeat, the inactive command in place of a decided one, "
            "STOPPED), late (a decided command's, reported after the runtime stopped "
            "waiting)"
        ),
    },
)


def decoded_topic(message_name: str) -> str:
    return f"{DECODED_TOPIC_PREFIX}{message_name}"


def _signal_schema(signal: cantools.database.Signal) -> Schema:
    unit = f" [{signal.unit}]" if signal.unit else ""
    comment = f": {signal.comment}" if signal.comment else ""
    text = f"{signal.name}{unit}{comment}"
    if signal.choices and _is_integral(signal):
        return enum_integer({int(k): str(v) for k, v in signal.choices.items()}, text)
    return integer(text) if _is_integral(signal) else number(text)


def _is_integral(signal: cantools.database.Signal) -> bool:
    return (
        not signal.is_float
        and float(signal.scale).is_integer()
        and float(signal.offset).is_integer()
    )


def decoded_schema(message: cantools.database.Message) -> Schema:
    """The schema of ``/can/<MESSAGE>``: every signal of the DBC message by name."""
    props: dict[str, Schema] = {
        "timestamp": {**TIME, "description": "wall-clock send time (UNIX epoch)"},
        "channel": string("the bus channel it was sent on"),
        "id": integer(f"arbitration ID (0x{message.frame_id:X})"),
    }
    optional = []
    for signal in message.signals:
        props[signal.name] = _signal_schema(signal)
        if signal.choices:
            names = ", ".join(f"{k} {v}" for k, v in sorted(signal.choices.items()))
            props[f"{signal.name}_name"] = string(f"{signal.name}'s value name ({names})")
            optional.append(f"{signal.name}_name")  # absent for a value without a name
    text = f"{message.name} (0x{message.frame_id:X}) decoded with the DBC"
    if message.comment:
        text += f": {message.comment}"
    return message_schema(f"{DECODED_SCHEMA_PREFIX}{message.name}", text, props, optional)


class CanTopics:
    """The CAN topics of one DBC: their schemas, and each sent frame as their message bodies."""

    def __init__(self, db: cantools.database.Database) -> None:
        self.db = db
        self._by_id = {m.frame_id: m for m in db.messages}
        self._integral = {
            m.frame_id: {s.name for s in m.signals if _is_integral(s)} for m in db.messages
        }
        self._choices = {
            m.frame_id: {s.name: s.choices for s in m.signals if s.choices} for m in db.messages
        }

    def schemas(self) -> dict[str, tuple[str, Schema]]:
        """topic -> (schema name, schema), the raw topic first."""
        out = {TOPIC_CAN_TX: (RAW_SCHEMA_NAME, RAW_SCHEMA)}
        for message in self.db.messages:
            schema = decoded_schema(message)
            out[decoded_topic(message.name)] = (schema["title"], schema)
        return out

    def raw(self, frame: SentFrame, wall_ns: int, channel: str) -> dict[str, Any]:
        return {
            "timestamp": time_value(wall_ns),
            "t_mono_ns": frame.t_ns,
            "channel": channel,
            "id": frame.arbitration_id,
            "is_extended_id": False,
            "name": frame.name,
            "dlc": len(frame.data),
            "data": list(frame.data),
            "data_hex": frame.data.hex(),
            "origin": frame.origin,
        }

    def decoded(
        self, frame: SentFrame, wall_ns: int, channel: str
    ) -> tuple[str, dict[str, Any]] | None:
        """(topic, body) of the frame decoded, None for an ID the DBC does not define."""
        message = self._by_id.get(frame.arbitration_id)
        if message is None:
            return None
        signals = cast("dict[str, Any]", message.decode(bytes(frame.data), decode_choices=False))
        return decoded_topic(message.name), self._body(
            frame.arbitration_id, signals, wall_ns, channel
        )

    def _body(
        self, frame_id: int, signals: Mapping[str, Any], wall_ns: int, channel: str
    ) -> dict[str, Any]:
        integral, choices = self._integral[frame_id], self._choices[frame_id]
        body: dict[str, Any] = {
            "timestamp": time_value(wall_ns),
            "channel": channel,
            "id": frame_id,
        }
        for name, value in signals.items():
            body[name] = int(value) if name in integral else float(value)
            if name in choices and int(value) in choices[name]:
                body[f"{name}_name"] = str(choices[name][int(value)])
        return body


def logged_frame_message(
    body: Mapping[str, Any], log_time_ns: int, default_channel: str
) -> can.Message:
    """A logged ``/can/tx`` record as a python-can message (``timestamp``: wall-clock seconds,
    the frame's send time; logs from before it was recorded use the record's log time)."""
    stamp = body.get("timestamp")
    t_ns = stamp["sec"] * 1_000_000_000 + stamp["nsec"] if isinstance(stamp, dict) else log_time_ns
    return can.Message(
        timestamp=t_ns / 1e9,
        arbitration_id=int(body["id"]),
        is_extended_id=bool(body.get("is_extended_id", False)),
        data=bytes(body["data"]),
        channel=body.get("channel") or default_channel,
        is_rx=False,
    )

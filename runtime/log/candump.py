"""A run's CAN frames as a candump log, for ``canplayer`` (can-utils) or ``python -m can.player``.

:func:`export_candump` streams ``/can/tx`` out of a run log (bounded memory: the reader skips
every other topic without decoding it) and writes each frame with python-can's
``CanutilsLogWriter``: the ``candump -L`` format, ``(1700000000.123456) vcan0 2E4#F401012A``,
one line per frame, at its wall-clock send time, on the channel it was sent on (or ``channel``).
python-can's ``LogReader`` and can-utils' ``canplayer``/``log2asc`` read it back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import can

from ..core.config import DEFAULT_CAN_CHANNEL
from ..core.errors import StlstmError
from .can_topics import TOPIC_CAN_TX, logged_frame_message
from .reader import LogReader
from .writer import METADATA_CONFIG, open_new_output


class CandumpError(StlstmError, OSError):
    """The candump file cannot be written (it exists, or its folder cannot be written)."""


@dataclass
class CandumpResult:
    output: str
    frames: int = 0
    first_s: float | None = None
    last_s: float | None = None
    channels: tuple[str, ...] = ()
    truncated: bool = False  # the log ended early (a killed run): every complete frame is in

    def format(self) -> str:
        span = 0.0 if self.first_s is None or self.last_s is None else self.last_s - self.first_s
        text = (
            f"{self.output}: {self.frames} frames over {span:.1f} s on "
            f"{', '.join(self.channels) or 'no channel'}"
        )
        return text + (
            "; the log was cut short (every complete frame is in)" if self.truncated else ""
        )


def logged_channel(metadata: dict[str, dict[str, str]]) -> str | None:
    """The CAN channel a run's configuration names (``stlstm.run_config``'s ``can.channel``)."""
    value = metadata.get(METADATA_CONFIG, {}).get("can.channel")
    try:
        channel = json.loads(value) if value is not None else None
    except ValueError:
        return None
    return str(channel) if channel else None


def export_candump(
    log_path: str | Path, output: str | Path, channel: str | None = None
) -> CandumpResult:
    """Write every ``/can/tx`` frame of ``log_path`` into a new candump file ``output``.

    ``channel``: write every frame on this channel instead of the one it was sent on.
    Raises LogReadError for a log that cannot be read, CandumpError for the output.
    """
    output = Path(output)
    result = CandumpResult(str(output))
    channels: dict[str, None] = {}
    open_new_output(output, CandumpError).close()  # python-can's writer then opens it
    writer = can.CanutilsLogWriter(str(output), channel=channel or DEFAULT_CAN_CHANNEL)
    done = False
    try:
        with LogReader(log_path, topics={TOPIC_CAN_TX}) as reader:
            fallback = None  # for frames logged without their channel: the run's
            for message in reader:
                if fallback is None:  # the metadata comes before the first message
                    fallback = logged_channel(reader.metadata) or DEFAULT_CAN_CHANNEL
                msg = logged_frame_message(message.value, message.log_time_ns, fallback)
                if channel is not None:
                    msg.channel = channel
                writer.on_message_received(msg)
                channels[str(msg.channel)] = None
                result.frames += 1
                result.first_s = msg.timestamp if result.first_s is None else result.first_s
                result.last_s = msg.timestamp
            result.truncated = reader.truncated
        done = True
    finally:
        writer.stop()
        if not done:  # the log could not be read: no half-written candump file left behind
            output.unlink(missing_ok=True)
    result.channels = tuple(channels)
    return result

"""The records of one step, plain data between the loop and the log: :class:`StepTimings` (a
frame's stage durations), :class:`TimingRing` (the recent frames' timings, preallocated) and
:class:`StepRecord` (one command and what led to it).

They sit below both ``loop`` (which makes them) and ``log.writer`` (which writes them), so
neither imports the other.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .can_tx import LateNews

if TYPE_CHECKING:
    from .can_tx import SentFrame, TxResult
    from .control import Decision, Tick
    from .envelope import Command
    from .perception import Percept

__all__ = ["TIMING_FIELDS", "StepRecord", "StepTimings", "TimingRing"]


@dataclass(frozen=True)
class StepTimings:
    """One frame's stage durations in ns (monotonic clock); ``latency_ns``: capture -> command
    sent. ``handoff_ns``: result ready -> the control thread deciding it. ``bus_ns``: the
    decision -> its command frame on the bus (sent here, or by the bus owner: its report; 0
    when no frame is known), the part of ``can_ns`` a receiver waits for."""

    frame_index: int = -1
    wait_ns: int = 0
    preprocess_ns: int = 0
    infer_ns: int = 0
    handoff_ns: int = 0
    envelope_ns: int = 0
    can_ns: int = 0
    post_ns: int = 0
    log_ns: int = 0
    latency_ns: int = 0
    bus_ns: int = 0

    def as_dict(self) -> dict[str, float]:
        # vars(), not dataclasses.asdict(): asdict deep-copies every field, on every logged step.
        return {**vars(self), "latency_ms": self.latency_ns / 1e6}


TIMING_FIELDS = tuple(f.name for f in dataclasses.fields(StepTimings))


class TimingRing:
    """The most recent ``capacity`` frames' :class:`StepTimings`, in one int64 array allocated
    (and touched) up front: a run on a car lasts hours, and a Python object per frame would make
    the process grow until the bound. Reads give StepTimings back (oldest first)."""

    def __init__(self, capacity: int) -> None:
        self._rows = np.full((capacity, len(TIMING_FIELDS)), -1, np.int64)
        self._count = 0  # appended in all

    def append(self, timings: StepTimings) -> None:
        self._rows[self._count % len(self._rows)] = [getattr(timings, f) for f in TIMING_FIELDS]
        self._count += 1

    def __len__(self) -> int:
        return min(self._count, len(self._rows))

    def _ordered(self) -> np.ndarray:
        n, cap = len(self), len(self._rows)
        if self._count <= cap:
            return self._rows[:n]
        start = self._count % cap
        return np.concatenate([self._rows[start:], self._rows[:start]])

    def column(self, name: str) -> np.ndarray:
        """One field over the kept frames (oldest first), e.g. ``latency_ns``."""
        return self._ordered()[:, TIMING_FIELDS.index(name)].copy()

    def __getitem__(self, index: int | slice) -> Any:
        rows = self._ordered()[index]
        if isinstance(index, slice):
            return [StepTimings(*row) for row in rows.tolist()]
        return StepTimings(*rows.tolist())

    def __iter__(self) -> Iterator[StepTimings]:
        return iter(self[:])


@dataclass
class StepRecord:
    """Plain data about one command, for the logger (and the tests)."""

    seq: int
    tick: Tick
    decision: Decision
    percept: Percept | None
    command_tx: TxResult
    status_tx: TxResult
    before: dict[str, Any]  # the controller's state before the decision (replay resumes here)
    color_order: str
    runner: str
    frames: int
    dropped_total: int
    can_errors: int
    can_reopens: int
    log_dropped: int
    latency_ns: int
    log_image: bool = True
    events: list[tuple[str, str]] = field(default_factory=list)
    # frames that went out before this step's, not as a decided command's (the bus owner's)
    owner_frames: list[SentFrame] = field(default_factory=list)
    # what the bus owner's late reports showed before the decision (Controller.late)
    late: LateNews = field(default_factory=LateNews)

    @property
    def command(self) -> Command:
        return self.decision.command

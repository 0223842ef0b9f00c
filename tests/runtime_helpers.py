"""Shared helpers of the runtime tests: in-memory drives, a virtual-bus receiver, offline inference.

Real components only: drives are ``stlstm.runtime.data.base.Drive`` objects over numpy frames,
the bus is python-can's ``virtual`` interface (a second bus on the same channel receives), and
offline inference runs the model's unrolled graph with onnxruntime on the same frames.
"""

from __future__ import annotations

import functools
import itertools
import os
import socket
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any
from unittest import mock

import can
import cv2
import numpy as np
import pytest

from stlstm.runtime.can_tx import CanSender, SteeringDbc
from stlstm.runtime.core.angle import STEERING_WHEEL
from stlstm.runtime.core.config import DEFAULT_DBC_PATH, CanConfig, SessionConfig
from stlstm.runtime.core.contract import ModelContract
from stlstm.runtime.core.preprocess import FrameGeometry, preprocess_frame
from stlstm.runtime.data.base import Drive
from stlstm.runtime.session import build_session
from stlstm.runtime.sources.files import Frame, FrameMailbox, FrameSource

if TYPE_CHECKING:
    from typing_extensions import Self

_channels = itertools.count()


def unique_channel(prefix: str = "test") -> str:
    """A fresh virtual-bus channel name (buses on other channels never see its frames)."""
    return f"{prefix}-{next(_channels)}"


def level_frames(
    levels: Sequence[int], height_px: int = 48, width_px: int = 64, seed: int = 0
) -> list[np.ndarray]:
    """RGB frames whose mean grey level follows ``levels`` (plus a little texture)."""
    rng = np.random.default_rng(seed)
    out = []
    for level in levels:
        noise = rng.integers(-8, 9, (height_px, width_px, 3))
        out.append(np.clip(level + noise, 0, 255).astype(np.uint8))
    return out


def ramp_levels(n: int) -> list[int]:
    """Grey levels that sweep up and down, so consecutive outputs differ."""
    return [int(40 + 80 * (1 + np.sin(i / 4.0))) for i in range(n)]


def write_video(path: Path, frames: Sequence[np.ndarray], fps: float = 20.0) -> None:
    """An MJPG AVI of RGB ``frames`` at ``fps`` (OpenCV's writer)."""
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()


def read_frame(source: FrameSource | FrameMailbox, timeout_s: float = 1.0) -> Frame:
    """The next frame, which must come within ``timeout_s`` (a test failure if it does not)."""
    frame = source.get(timeout_s) if isinstance(source, FrameMailbox) else source.read(timeout_s)
    assert frame is not None, f"no frame within {timeout_s} s"
    return frame


def make_drive(
    frames: Sequence[np.ndarray],
    rate_hz: float = 20.0,
    name: str = "fake",
    read: Callable[[int], np.ndarray] | None = None,
) -> Drive:
    """A Drive over in-memory frames (``read`` overrides frame access, e.g. to corrupt one)."""
    period_ns = int(1e9 / rate_hz)
    h, w = frames[0].shape[:2]
    return Drive(
        name=name,
        timestamps_ns=np.arange(len(frames), dtype=np.int64) * period_ns,
        steering_deg=np.zeros(len(frames), np.float32),
        frame_height_px=h,
        frame_width_px=w,
        rate_hz=rate_hz,
        read_frame=read or (lambda i: frames[i]),
        steering_quantity=STEERING_WHEEL,
        source=f"{name}.rec",
    )


def virtual_sender(
    channel: str,
    config: CanConfig | None = None,
    bus_factory: Callable[[], can.BusABC] | None = None,
) -> CanSender:
    """A CanSender on python-can's virtual bus ``channel``."""
    factory = bus_factory or (lambda: can.Bus(interface="virtual", channel=channel))
    return CanSender(SteeringDbc(DEFAULT_DBC_PATH), factory, config or CanConfig())


def drain(bus: can.BusABC) -> list[can.Message]:
    """Every frame waiting on ``bus``."""
    out = []
    while (msg := bus.recv(timeout=0)) is not None:
        out.append(msg)
    return out


def offline_outputs(
    model_path: Path, contract: ModelContract, frames: Sequence[np.ndarray]
) -> list[float]:
    """The unrolled graph's output for each window ending at frame ``clip_len - 1`` onward."""
    session = build_session(model_path, SessionConfig())
    geometry = FrameGeometry.from_contract(contract)
    pre = np.stack([preprocess_frame(f, geometry) for f in frames])
    t = contract.clip_len
    return [
        float(session.run(None, {contract.input_name: pre[None, i - t + 1 : i + 1]})[0][0, 0])
        for i in range(t - 1, len(frames))
    ]


class BusTracker:
    """Records every python-can bus created while it is active and tells which are still open.

    Any interface (``virtual`` here, ``socketcan`` in tests/hil): it wraps ``BusABC.__init__``.
    """

    def __init__(self) -> None:
        self._buses: list[can.BusABC] = []  # strong refs: a dropped bus still counts
        original = can.BusABC.__init__
        buses = self._buses

        @functools.wraps(original)
        def tracking_init(bus: can.BusABC, *args: Any, **kwargs: Any) -> None:
            buses.append(bus)
            original(bus, *args, **kwargs)

        self._patch = mock.patch.object(can.BusABC, "__init__", tracking_init)

    def __enter__(self) -> Self:
        self._patch.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._patch.stop()

    def open_buses(self) -> list[can.BusABC]:
        """Buses created while tracking that have not been shut down."""
        return [bus for bus in self._buses if not getattr(bus, "_is_shutdown", True)]


@contextmanager
def no_leaked_buses() -> Iterator[None]:
    """Fail when the body leaves a python-can bus open, and shut it down (python-can's own
    ``test/conftest.py`` habit). The runtime tests and tests/hil use it as an autouse fixture."""
    with BusTracker() as tracker:
        yield
    leaked = tracker.open_buses()
    for bus in leaked:
        bus.shutdown()
    if leaked:
        names = ", ".join(f"{type(bus).__name__}({bus.channel_info})" for bus in leaked)
        pytest.fail(f"test left {len(leaked)} CAN bus(es) open: {names}", pytrace=False)


def kernel_has_can() -> bool:
    """Whether this kernel opens an AF_CAN socket (the dev and CI machines' kernels do not)."""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except (OSError, AttributeError):
        return False


def can_use_realtime() -> bool:
    """Whether this process may put a thread under SCHED_FIFO (root or CAP_SYS_NICE)."""
    import threading

    result: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            result.append(True)
        except (OSError, AttributeError):
            result.append(False)

    thread = threading.Thread(target=probe)  # a throwaway thread: nothing else changes
    thread.start()
    thread.join()
    return result[0]

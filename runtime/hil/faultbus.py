"""A python-can interface with faults, for testing the bus owner from outside its process.

Registered with python-can as the interface ``stlstm_faulty`` (an entry point of group
``can.interface``), so the bus owner opens it like any bus, with its options as ``--can-arg``:

    stlstm-run --can-interface stlstm_faulty --can-channel 239.74.163.2 \\
        --can-arg inner=udp_multicast --can-arg block_at=60 --can-arg block_s=1.0

- ``inner``: the real interface underneath (``udp_multicast``, ``socketcan``...);
- ``block_at=N``, ``block_s=S``: the N-th frame's ``send`` (0-based, counting every frame
  sent) blocks S seconds, then the frame goes out (a driver that holds it);
- ``raise_at=N``: the N-th frame's ``send`` raises ``ValueError`` (not a CAN error);
- ``when=PATH``: in place of N, the first send once PATH exists (the caller creates it once
  the run steers; the bus removes it, so the fault happens once), blocking ``block_s``, or
  raising with ``raise_at=when``;
- ``record=PATH``: the fault's start (``time.monotonic_ns()``) is written there when it begins.

It imports python-can only (the bus owner process stays small).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import can


class FaultyBus(can.BusABC):
    """Delegates to a real bus; blocks or raises on one chosen send."""

    def __init__(
        self,
        channel: Any = None,
        inner: str = "udp_multicast",
        block_at: int = -1,
        block_s: float = 0.0,
        raise_at: int | str = -1,
        record: str = "",
        when: str = "",
        **kwargs: Any,
    ) -> None:
        self._inner = can.Bus(interface=inner, channel=channel, **kwargs)
        self._when = Path(when) if when else None
        self._raises = raise_at == "when"
        raise_n = -1 if self._raises else int(raise_at)
        self._block_at, self._block_s, self._raise_at = int(block_at), float(block_s), raise_n
        self._done = False
        self._record = Path(record) if record else None
        self._sends = 0
        self.channel_info = f"faulty over {inner}:{channel}"
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        n, self._sends = self._sends, self._sends + 1
        triggered = False
        if self._when is not None and not self._done and self._when.exists():
            self._done = triggered = True
            self._when.unlink(missing_ok=True)  # once: a bus reopened after the fault is clean
        if n == self._raise_at or (triggered and self._raises):
            self._began()
            raise ValueError(f"injected: send {n} raises")
        if n == self._block_at or (triggered and not self._raises):
            self._began()
            time.sleep(self._block_s)
        self._inner.send(msg, timeout)

    def _began(self) -> None:
        if self._record is not None:
            self._record.write_text(str(time.monotonic_ns()))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self._inner.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()
        self._inner.shutdown()

"""The owner loop and its link, in-process on python-can's virtual bus (a listener beside it):
what goes out for a fresh, a stale and a gapped command, the reports, and the end."""

from __future__ import annotations

import time

import can

from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.config import DEFAULT_DBC_PATH, CanConfig, EnvelopeConfig
from stlstm.runtime.envelope import Command, Fault, State
from stlstm.runtime.owner.link import start_in_process_owner
from tests.runtime_helpers import unique_channel

DBC = SteeringDbc(DEFAULT_DBC_PATH)
PERIOD_S = 0.05


def heard(rx: can.BusABC) -> list[tuple[dict, dict | None]]:
    """(STEERING_CMD, the STEERING_STATUS after it) as the listener got them."""
    out: list[tuple[dict, dict | None]] = []
    while (m := rx.recv(0.05)) is not None:
        signals = DBC.decode(m.arbitration_id, m.data)
        if m.arbitration_id == DBC.command.frame_id:
            out.append((signals, None))
        elif out:
            out[-1] = (out[-1][0], signals)
    return out


def test_fresh_commands_go_out_stale_ones_inactive_and_the_end_is_stopped_twice():
    channel = unique_channel("owner")
    rx = can.Bus(interface="virtual", channel=channel)
    config = CanConfig(interface="virtual", channel=channel)
    link = start_in_process_owner(
        DBC,
        lambda: can.Bus(interface="virtual", channel=channel),
        config,
        EnvelopeConfig(),
        PERIOD_S,
    )
    try:
        active = Command(0.5, True, State.ACTIVE, Fault.NONE)
        first, _ = link.send_decided(active, 1.0, 0, 0, time.monotonic_ns())
        assert not first.ok and "GAP" in (first.error or "")  # the first is never active
        results = []
        for seq in range(1, 5):
            time.sleep(PERIOD_S)
            results.append(link.send_decided(active, 1.0, 0, seq, time.monotonic_ns()))
        assert all(c.ok and s.ok and c.frame is not None for c, s in results), results
        time.sleep(PERIOD_S)
        stale, _ = link.send_decided(active, 1.0, 0, 5, time.monotonic_ns() - 80_000_000)
        assert not stale.ok and "STALE" in (stale.error or "")
        own = link.take_frames()
        assert own and all(f.origin == "owner" for f in own)
        link.finish()
        assert link.stats is not None and link.stats.forwarded >= 4
    finally:
        link.close()
    frames = heard(rx)
    rx.shutdown()
    actives = [int(c["STEER_ACTIVE"]) for c, _ in frames]
    assert actives[0] == 0 and sum(actives) >= 4  # its first heartbeat, then the fresh ones
    assert [c["COUNTER"] for c, _ in frames] == [i % 16 for i in range(len(frames))]
    last = frames[-2:]
    assert all(
        not c["STEER_ACTIVE"] and s is not None and s["STATE"] == State.STOPPED for c, s in last
    )
    stale_frame = next(
        s
        for c, s in frames
        if s is not None
        and s["FAULTS_EXT"] & 16
        and c["STEER_ANGLE_CMD"] == 0.5
        and not c["STEER_ACTIVE"]
    )
    assert stale_frame["STATE"] == State.FAULT

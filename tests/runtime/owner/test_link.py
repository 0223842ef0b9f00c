"""The owner loop and its link, in-process on python-can's virtual bus (a listener beside it):
what goes out for a fresh, a stale and a gapped command, the reports, and the end."""

from __future__ import annotations

import copy
import socket
import time

import can
import pytest

from stlstm.runtime.can_tx import LateNews, SteeringDbc
from stlstm.runtime.control import TICK_FRAME, Controller, Tick
from stlstm.runtime.core.config import DEFAULT_DBC_PATH, CanConfig, EnvelopeConfig, LoopConfig
from stlstm.runtime.envelope import Command, Fault, State
from stlstm.runtime.owner import wire
from stlstm.runtime.owner.link import OwnerLink, start_in_process_owner
from stlstm.runtime.owner.safety import Incoming, OwnerConfig, OwnerSafety, Reason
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


# ---------------------------------------------------------------------------- late reports
# The owner's end of the channel is the test's: each report arrives exactly when it says.


def scripted(silent_after_s: float = 0.5) -> tuple[OwnerLink, socket.socket]:
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    return OwnerLink(DBC, ours, reply_timeout_s=0.01, silent_after_s=silent_after_s), theirs


def report(
    theirs: socket.socket,
    seq: int,
    frame_id: int,
    origin: int = wire.ORIGIN_FORWARDED,
    error: str = "",
    sent_ns: int = 0,
    angle_deg: float = 0.0,
) -> None:
    """A report as the owner sends it (the frame its CanSender would have encoded)."""
    data = b""
    if frame_id == DBC.command.frame_id:
        data = DBC.encode_command(Command(angle_deg, False, State.FAULT, Fault.BUS_OWNER), 0)
    elif frame_id:
        data = DBC.encode_status(State.FAULT, Fault.BUS_OWNER, 0.0, 0, 0)
    theirs.send(
        wire.pack_report(
            wire.Report(seq, origin, frame_id, data, sent_ns or time.monotonic_ns(), 0, error)
        )
    )


ACTIVE = Command(0.5, True, State.ACTIVE, Fault.NONE)
CMD, STATUS = DBC.command.frame_id, DBC.status.frame_id


def test_a_report_after_the_wait_is_pending_not_a_failed_send():
    link, theirs = scripted()
    with link, theirs:
        command_tx, status_tx = link.send_decided(ACTIVE, 1.0, 0, 0, time.monotonic_ns())
        assert command_tx.pending and status_tx.pending and command_tx.error is None
        assert command_tx.delivered and not command_tx.ok
        assert (link.errors, link.late_reports) == (0, 2)
        sent_ns = time.monotonic_ns()
        report(theirs, 0, CMD, sent_ns=sent_ns)
        report(theirs, 0, STATUS)
        time.sleep(0.01)
        frames = link.take_frames()
        assert [(f.arbitration_id, f.origin) for f in frames] == [(CMD, "late"), (STATUS, "late")]
        late = link.take_late()
        assert (late.refused, late.reported_ns) == (False, sent_ns)  # when; sent as decided
        assert link.take_late().reported_ns == 0  # said once


def test_a_late_report_of_the_owners_own_command_or_an_error_is_a_refusal():
    link, theirs = scripted()
    with link, theirs:
        link.send_decided(ACTIVE, 1.0, 0, 0, time.monotonic_ns())
        own_ns = time.monotonic_ns()
        report(theirs, 0, CMD, origin=wire.ORIGIN_OWNER, sent_ns=own_ns, angle_deg=0.2)
        time.sleep(0.01)
        assert [f.origin for f in link.take_frames()] == ["owner"]
        late = link.take_late()  # its inactive one instead, where the bus is
        assert (late.refused, late.reported_ns, late.bus_t_ns) == (True, 0, own_ns)
        assert late.bus_angle_deg == pytest.approx(0.2)
        link.send_decided(ACTIVE, 1.0, 0, 1, time.monotonic_ns())
        report(theirs, 1, 0, error="superseded by a newer command before it could be sent")
        time.sleep(0.01)
        assert link.take_frames() == [] and link.take_late().refused


def test_a_refusal_in_time_says_where_the_bus_is_too():
    link, theirs = scripted()
    with link, theirs:
        own_ns = time.monotonic_ns()
        report(theirs, 0, CMD, origin=wire.ORIGIN_OWNER, sent_ns=own_ns, angle_deg=-0.4)
        report(theirs, 0, STATUS, origin=wire.ORIGIN_OWNER)  # queued: read within the wait
        command_tx, status_tx = link.send_decided(ACTIVE, 1.0, 0, 0, time.monotonic_ns())
        assert "inactive command instead" in (command_tx.error or "") and status_tx.ok
        late = link.take_late()
        assert late.refused and late.bus_angle_deg == pytest.approx(-0.4)
        assert late.bus_t_ns == own_ns


def test_after_a_refusal_the_model_goes_on_from_the_owners_angle_not_its_own():
    """Commands counted sent while their reports were late move the model's limiter where the
    owner never went (it refused them): without the re-base, every later command, inactive ones
    too, is further from the owner's angle than its rate allows, and it refuses them all."""
    envelope = EnvelopeConfig(max_rate_deg_per_s=10.0, rate_margin=1.0)  # 0.5 deg a period
    controller = Controller(LoopConfig(envelope=envelope), PERIOD_S)
    owner = OwnerSafety(OwnerConfig.for_envelope(envelope, PERIOD_S))
    period_ns = int(PERIOD_S * 1e9)
    t = 0
    for _ in range(8):  # ramping to 4 deg, every send pending; the owner stuck at 0 deg
        t += period_ns
        decision = controller.decide(Tick(TICK_FRAME, t, 10.0, t))
        controller.sent(True, True, t)
    assert decision.command.angle_deg == pytest.approx(4.0)
    owner.sent(owner.on_deadline(0), True, 0)  # its last frame: 0 deg
    news = LateNews(refused=True, bus_angle_deg=owner.angle_deg, bus_t_ns=0)
    for rebase in (False, True):
        c = copy.deepcopy(controller)
        c.late(news if rebase else LateNews(refused=True))  # a refusal either way: inactive
        t_next = t + period_ns
        command = c.decide(Tick(TICK_FRAME, t_next, 10.0, t_next)).command
        o = copy.deepcopy(owner)
        verdict = o.on_command(Incoming(9, t_next, command), t_next)
        assert not command.active
        assert bool(verdict.reason & Reason.RATE) is not rebase, (rebase, command)


def test_a_late_report_of_an_older_command_is_not_the_rate_limits_time():
    link, theirs = scripted()
    with link, theirs:
        link.send_decided(ACTIVE, 1.0, 0, 0, time.monotonic_ns())
        link.send_decided(ACTIVE, 1.0, 0, 1, time.monotonic_ns())
        report(theirs, 0, CMD)  # seq 0's: seq 1 went out after it
        time.sleep(0.01)
        link.take_frames()
        late = link.take_late()
        assert (late.refused, late.reported_ns) == (False, 0)


def test_an_owner_silent_too_long_makes_the_send_fail_until_it_reports_again():
    link, theirs = scripted(silent_after_s=0.05)
    with link, theirs:
        assert link.send_decided(ACTIVE, 1.0, 0, 0, time.monotonic_ns())[0].pending
        time.sleep(0.06)
        command_tx, status_tx = link.send_decided(ACTIVE, 1.0, 0, 1, time.monotonic_ns())
        assert not command_tx.delivered and "no report for" in (command_tx.error or "")
        assert not status_tx.delivered
        assert link.errors == 2
        report(theirs, -1, CMD, origin=wire.ORIGIN_OWNER)  # a heartbeat: it works again
        time.sleep(0.01)
        link.take_frames()
        assert link.send_decided(ACTIVE, 1.0, 0, 2, time.monotonic_ns())[0].pending

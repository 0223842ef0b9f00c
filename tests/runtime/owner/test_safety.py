"""The bus owner's state machine: freshness, continuity, rate, heartbeat, stop (made-up times)."""

from __future__ import annotations

import pytest

from stlstm.runtime.core.config import EnvelopeConfig
from stlstm.runtime.envelope import Command, Fault, State
from stlstm.runtime.owner.safety import Incoming, OwnerConfig, OwnerSafety, Reason, Verdict

P = 50_000_000  # 20 Hz
MS = 1_000_000


def owner(**env) -> OwnerSafety:
    return OwnerSafety(OwnerConfig.for_envelope(EnvelopeConfig(**env), P / 1e9))


def active(seq: int, t_ns: int, angle: float = 0.0) -> Incoming:
    return Incoming(seq, t_ns, Command(angle, True, State.ACTIVE, Fault.NONE))


def inactive(seq: int, t_ns: int, angle: float = 0.0) -> Incoming:
    return Incoming(seq, t_ns, Command(angle, False, State.FAULT, Fault.STALE_INPUT))


def send(o: OwnerSafety, inc: Incoming, now: int, sent: int | None = None) -> Verdict:
    v = o.on_command(inc, now)
    assert o.sent(v, True, now if sent is None else sent) is None
    return v


def started(o: OwnerSafety) -> int:
    """An inactive command, then one active: the stream is running at t = P."""
    send(o, inactive(0, 0), 0)
    v = send(o, active(1, P), P)
    assert v.forwarded and v.command.active
    return P


def test_the_first_command_is_never_active_then_forwarded_as_decided():
    o = owner()
    v = o.on_command(active(0, 0), 0)
    assert not v.forwarded and not v.command.active and v.reason & Reason.GAP
    assert v.command.faults & Fault.BUS_OWNER and v.command.state == State.FAULT
    o.sent(v, True, 0)
    v = o.on_command(active(1, P, 1.0), P)
    assert v.forwarded and v.command == active(1, P, 1.0).command


def test_a_command_decided_more_than_one_period_before_the_send_is_inactive():
    o = owner()
    t = started(o)
    v = o.on_command(active(2, t + P - 1, 0.0), t + P + P)  # decided 1 period + 1 ns ago
    assert not v.command.active and v.reason & Reason.STALE


def test_an_active_command_that_went_out_late_is_followed_by_an_inactive_one_at_once():
    o = owner()
    t = started(o)
    v = o.on_command(active(2, t + P), t + P)
    assert v.forwarded
    follow = o.sent(v, True, t + P + 1000 * MS)  # the send blocked 1 s
    assert follow is not None and not follow.command.active and follow.reason & Reason.LATE_SEND
    o.sent(follow, True, t + P + 1001 * MS)
    # and the next command starts over: inactive first
    nxt = o.on_command(active(3, t + 1002 * MS), t + 1002 * MS)
    assert not nxt.command.active and nxt.reason & Reason.GAP


def test_after_a_gap_one_inactive_command_first_then_a_ramp_from_the_last_angle_sent():
    o = owner(max_rate_deg_per_s=100.0, rate_margin=1.0)  # 5 deg a period
    t = started(o)
    # the model process froze 3 s; its first command after the gap is active, 60 deg away
    resume = t + 3000 * MS
    v = send(o, active(2, resume, 60.0), resume)
    assert not v.command.active and v.reason & Reason.GAP and v.command.angle_deg == 0.0
    # then active commands within the rate go out; one beyond it does not
    ok = send(o, active(3, resume + P, 5.0), resume + P)
    assert ok.forwarded and ok.command.active
    jump = o.on_command(active(4, resume + 2 * P, 60.0), resume + 2 * P)
    assert not jump.command.active and jump.reason & Reason.RATE and jump.command.angle_deg == 5.0


def test_a_gap_a_quarter_period_past_one_period_breaks_the_stream():
    o = owner()
    t = started(o)
    fine = send(o, active(2, t + P + P // 5, 0.0), t + P + P // 5)  # 1.2 periods: jitter
    assert fine.forwarded
    late = o.on_command(
        active(3, t + 2 * P + P // 5 + P * 13 // 10, 0.0), t + 2 * P + P // 5 + P * 13 // 10
    )  # 1.3 periods after the previous
    assert not late.command.active and late.reason & Reason.GAP


def test_the_rate_is_measured_on_the_owners_send_times_with_the_margin():
    o = owner(max_rate_deg_per_s=100.0)  # margin 0.8: 80 deg/s, 4 deg a 50 ms period
    t = started(o)
    # the previous frame went out at t; a command decided at once, sent 50 ms later
    assert send(o, active(2, t + P, 4.0), t + P).forwarded
    over = o.on_command(active(3, t + 2 * P, 8.0 + 0.01), t + 2 * P)
    assert over.reason & Reason.RATE and not over.command.active


def test_the_rate_counts_from_when_the_previous_frame_was_sent_not_decided():
    o = owner(max_rate_deg_per_s=100.0, rate_margin=1.0)
    t = started(o)
    v = o.on_command(active(2, t + P, 5.0), t + P)
    o.sent(v, True, t + P + 20 * MS)  # it reached the bus 20 ms after its decision
    # 40 ms after that send: at most 4 deg more
    assert not o.on_command(active(3, t + 2 * P + 10 * MS, 9.5), t + 2 * P + 10 * MS).command.active


def test_the_rate_step_is_capped_at_one_period():
    o = owner(max_rate_deg_per_s=100.0, rate_margin=1.0)  # 5 deg a period
    t = started(o)
    now = t + P * 6 // 5  # 1.2 periods after the previous frame (no gap yet)
    assert not o.on_command(active(2, now, 5.1), now).command.active
    assert o.on_command(active(3, now, 4.9), now).command.active


def test_after_an_inactive_answer_the_heartbeat_waits_1_5_periods_for_the_next_command():
    o = owner()
    v = send(o, active(0, 0), 0)  # the first: answered inactive (GAP)
    assert not v.forwarded and o.due_ns() == P * 3 // 2  # not one period: the next is due then
    assert send(o, active(1, P), P).forwarded


def test_heartbeat_one_and_a_half_periods_after_a_command_then_every_period():
    o = owner()
    t = started(o)
    assert o.due_ns() == t + P * 3 // 2
    hb = o.on_deadline(t + P * 3 // 2)
    assert not hb.command.active and hb.reason & Reason.HEARTBEAT and hb.seq == -1
    o.sent(hb, True, t + P * 3 // 2)
    assert o.due_ns() == t + P * 5 // 2
    # a fresh active command after a heartbeat is sent inactive first
    nxt = o.on_command(active(2, t + 2 * P), t + 2 * P)
    assert not nxt.command.active and nxt.reason & Reason.GAP


def test_a_failed_send_breaks_the_stream():
    o = owner()
    t = started(o)
    v = o.on_command(active(2, t + P), t + P)
    assert o.sent(v, False, t + P) is None
    assert not o.on_command(active(3, t + 2 * P), t + 2 * P).command.active


def test_stop_is_stopped_and_every_later_command_inactive():
    o = owner()
    t = started(o)
    s = o.stop()
    assert s.command.state == State.STOPPED and not s.command.active
    after = o.on_command(active(2, t + P), t + P)
    assert not after.command.active and after.command.state == State.STOPPED
    assert o.on_deadline(t + 2 * P).command.state == State.STOPPED


def test_inactive_commands_are_forwarded_as_decided():
    o = owner()
    v = o.on_command(inactive(0, 0, 0.0), 0)
    assert v.forwarded and v.command == inactive(0, 0).command


@pytest.mark.parametrize("angle", [float("nan"), float("inf")])
def test_a_non_finite_angle_is_never_sent(angle):
    o = owner()
    started(o)
    v = o.on_command(active(2, 2 * P, angle), 2 * P)
    assert not v.command.active and v.command.angle_deg == 0.0


def test_the_stream_breaks_after_the_heartbeats_one_and_a_half_periods_not_before():
    o = owner()
    t = started(o)
    late = t + 14 * P // 10  # a camera frame and its inference 0.4 periods late: continuous
    v = send(o, active(2, late), late)
    assert v.forwarded and v.command.active
    gap = late + 16 * P // 10  # 1.6 periods: broken, inactive first
    v = o.on_command(active(3, gap), gap)
    assert not v.command.active and v.reason & Reason.GAP

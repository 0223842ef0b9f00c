"""The model process <-> bus owner messages: every kind survives its fixed layout, the fields
that are clipped on the way are clipped as documented, and anything else is refused."""

from __future__ import annotations

import pytest

from stlstm.runtime.envelope import Command, Fault, State
from stlstm.runtime.owner import wire

COMMAND = wire.CommandMessage(
    seq=41,
    decided_ns=123_456_789_012,
    command=Command(-12.5, True, State.ACTIVE, Fault.RATE_LIMITED | Fault.ANGLE_CLAMPED),
    latency_ms=3.25,
    dropped=7,
)


def test_a_command_comes_back_as_it_was_sent():
    data = wire.pack_command(COMMAND)
    assert len(data) == wire.COMMAND.size and data[0] == wire.KIND_COMMAND
    assert wire.unpack(data) == COMMAND


def test_a_command_keeps_its_state_and_fault_types():
    got = wire.unpack(wire.pack_command(COMMAND))
    assert isinstance(got, wire.CommandMessage)
    assert isinstance(got.command.state, State) and isinstance(got.command.faults, Fault)
    assert got.command.faults & Fault.RATE_LIMITED


@pytest.mark.parametrize("dropped, sent", [(-3, 0), (2**40, 2**32 - 1)])
def test_a_drop_count_out_of_range_is_clamped_not_wrapped(dropped, sent):
    msg = wire.CommandMessage(1, 2, COMMAND.command, 0.0, dropped)
    got = wire.unpack(wire.pack_command(msg))
    assert isinstance(got, wire.CommandMessage) and got.dropped == sent


def test_a_report_keeps_its_frame_bytes_and_error():
    report = wire.Report(
        seq=wire.SEQ_READY,
        origin=wire.ORIGIN_OWNER,
        frame_id=0x2E4,
        data=b"\x01\x02\x00",  # a trailing zero byte is data, not padding
        sent_ns=99,
        reason=3,
        error="bus down: ENOBUFS",
    )
    data = wire.pack_report(report)
    assert len(data) == wire.REPORT.size
    got = wire.unpack(data)
    assert got == report and isinstance(got, wire.Report) and not got.ok


def test_a_long_error_is_cut_to_the_layout():
    report = wire.Report(1, wire.ORIGIN_FORWARDED, 0x100, b"", 0, 0, "x" * 1000)
    got = wire.unpack(wire.pack_report(report))
    assert isinstance(got, wire.Report) and got.error == "x" * wire.MAX_ERROR


def test_a_sent_report_is_ok():
    report = wire.Report(5, wire.ORIGIN_FORWARDED, 0x100, bytes(8), 1, 0, "")
    got = wire.unpack(wire.pack_report(report))
    assert isinstance(got, wire.Report) and got.ok and got.data == bytes(8)


def test_stats_come_back_as_sent():
    stats = wire.Stats(1000, 998, 0.25, 1.5, 4.0, 0.5, 2.0, 8.0, 55.0, 2)
    data = wire.pack_stats(stats)
    assert len(data) == wire.STATS.size
    assert wire.unpack(data) == stats  # every float here is exact in float32


def test_bye_is_none():
    assert wire.unpack(wire.BYE.pack(wire.KIND_BYE)) is None


@pytest.mark.parametrize(
    "data, message",
    [
        (b"", "empty message"),
        (bytes([9]) + bytes(10), r"unknown message \(kind 9, 11 bytes\)"),
        (wire.pack_command(COMMAND)[:-1], r"kind 1, \d+ bytes"),  # truncated
        (wire.BYE.pack(wire.KIND_BYE) + b"\0", r"kind 2, 2 bytes"),
    ],
)
def test_anything_else_is_refused(data, message):
    with pytest.raises(ValueError, match=message):
        wire.unpack(data)


def test_no_message_is_longer_than_the_receive_buffer():
    messages = [wire.pack_command(COMMAND), wire.BYE.pack(wire.KIND_BYE)]
    messages.append(wire.pack_report(wire.Report(0, 0, 0, b"", 0, 0, "e" * 2000)))
    messages.append(wire.pack_stats(wire.Stats(0, 0, 0, 0, 0, 0, 0, 0, 0, 0)))
    assert max(len(m) for m in messages) <= wire.MAX_MESSAGE

"""The faulty python-can interface: it delegates to the real bus, and raises or blocks on the
one send it was told to, recording when the fault began."""

from __future__ import annotations

import can
import pytest

from stlstm.runtime.hil.faultbus import FaultyBus


def _msg(i: int) -> can.Message:
    return can.Message(arbitration_id=0x100 + i, data=[i], is_extended_id=False)


def test_frames_pass_through_to_the_inner_bus_both_ways(tmp_path):
    with (
        FaultyBus("faultbus-pass", inner="virtual") as bus,
        can.Bus(interface="virtual", channel="faultbus-pass") as peer,
    ):
        for i in range(3):
            bus.send(_msg(i))
        heard = [peer.recv(1.0) for _ in range(3)]
        assert [m.arbitration_id for m in heard if m is not None] == [0x100, 0x101, 0x102]
        peer.send(_msg(9))
        back = bus.recv(1.0)
        assert back is not None and back.arbitration_id == 0x109
        assert "virtual" in bus.channel_info


def test_the_chosen_send_raises_and_only_that_one(tmp_path):
    record = tmp_path / "began"
    with (
        FaultyBus("faultbus-raise", inner="virtual", raise_at=2, record=str(record)) as bus,
        can.Bus(interface="virtual", channel="faultbus-raise") as peer,
    ):
        bus.send(_msg(0))
        bus.send(_msg(1))
        assert not record.exists()
        with pytest.raises(ValueError, match="injected: send 2 raises"):
            bus.send(_msg(2))
        assert int(record.read_text()) > 0
        bus.send(_msg(3))  # the next ones go out again
        heard = [peer.recv(1.0) for _ in range(3)]
        assert [m.arbitration_id for m in heard if m is not None] == [0x100, 0x101, 0x103]
        assert peer.recv(0.05) is None  # the raised one never reached the bus


def test_the_chosen_send_blocks_then_its_frame_goes_out(tmp_path):
    record = tmp_path / "began"
    with (
        FaultyBus(
            "faultbus-block", inner="virtual", block_at=1, block_s=0.01, record=str(record)
        ) as bus,
        can.Bus(interface="virtual", channel="faultbus-block") as peer,
    ):
        bus.send(_msg(0))
        assert not record.exists()
        bus.send(_msg(1))
        assert record.exists()
        heard = [peer.recv(1.0) for _ in range(2)]
        assert [m.arbitration_id for m in heard if m is not None] == [0x100, 0x101]


def test_python_can_opens_it_by_its_interface_name(tmp_path):
    """The entry point the bus owner relies on (``--can-interface stlstm_faulty``)."""
    with can.Bus(
        interface="stlstm_faulty", channel="faultbus-entry", inner="virtual", raise_at=0
    ) as bus:
        assert isinstance(bus, FaultyBus)
        with pytest.raises(ValueError, match="send 0"):
            bus.send(_msg(0))


def test_a_trigger_file_starts_the_fault_once_even_across_a_reopened_bus(tmp_path):
    """``when=PATH``: the first send after the file appears raises; the bus removes the file,
    so the bus the owner reopens after that fault sends normally."""
    go, record = tmp_path / "go", tmp_path / "began"

    def open_bus() -> FaultyBus:
        return FaultyBus(
            "faultbus-when", inner="virtual", raise_at="when", when=str(go), record=str(record)
        )

    with open_bus() as bus:
        bus.send(_msg(0))
        assert not record.exists()
        go.touch()
        with pytest.raises(ValueError, match="injected"):
            bus.send(_msg(1))
        assert record.exists() and not go.exists()
        bus.send(_msg(2))
    with open_bus() as reopened:
        reopened.send(_msg(3))  # no file: no fault

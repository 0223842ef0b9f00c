"""CAN: the DBC, CRC-8 checksum, counters, DBC-only IDs, bus trouble, bus set-up errors."""

from __future__ import annotations

import errno

import can
import pytest
from can.interfaces.virtual import VirtualBus

from stlstm.runtime import can_tx
from stlstm.runtime.can_tx import (
    VCAN_SETUP,
    CanSender,
    CanSetupError,
    ChecksumError,
    SteeringDbc,
    crc8_j1850,
    open_bus,
    resolve_bus_config,
)
from stlstm.runtime.core.config import DEFAULT_DBC_PATH, CanConfig
from stlstm.runtime.envelope import Command, Fault, State
from tests.runtime_helpers import (
    BusTracker,
    drain,
    kernel_has_can,
    no_leaked_buses,
    unique_channel,
    virtual_sender,
)


def test_leak_check_sees_an_open_bus_and_shuts_it():
    with BusTracker() as tracker:
        closed = can.Bus(interface="virtual", channel=unique_channel("leak"))
        closed.shutdown()
        leaked = can.Bus(interface="virtual", channel=unique_channel("leak"))
        try:
            assert tracker.open_buses() == [leaked]
        finally:
            leaked.shutdown()
        assert tracker.open_buses() == []
    with pytest.raises(pytest.fail.Exception, match="left 1 CAN bus"), no_leaked_buses():
        leaked = can.Bus(interface="virtual", channel=unique_channel("leak"))
    with pytest.raises(can.CanOperationError):
        leaked.send(can.Message(arbitration_id=1))  # shut down by the check


def cmd(angle: float, active: bool = True) -> Command:
    return Command(angle, active, State.ACTIVE if active else State.FAULT, Fault.NONE)


def test_crc8_sae_j1850_check_value():
    assert crc8_j1850(b"123456789") == 0x4B
    assert crc8_j1850(b"") == 0x00


def test_dbc_documents_the_checksum_and_defines_the_two_messages():
    text = DEFAULT_DBC_PATH.read_text()
    assert "CRC-8/SAE-J1850" in text and "0x1D" in text and "zeroed" in text
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    names = {s.name for s in dbc.command.signals}
    assert {"STEER_ANGLE_CMD", "STEER_ACTIVE", "COUNTER", "CHECKSUM"} <= names
    assert {"STATE", "FAULTS", "LATENCY_MS", "DROPPED_FRAMES"} <= {
        s.name for s in dbc.status.signals
    }
    assert dbc.command.get_signal_by_name("STEER_ANGLE_CMD").unit == "deg"


def test_command_round_trip_and_checksum():
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    data = dbc.encode_command(cmd(-12.345), counter=7)
    sig = dbc.decode(dbc.command.frame_id, data)
    assert sig["STEER_ANGLE_CMD"] == pytest.approx(-12.345, abs=0.005 + 1e-9)
    assert sig["STEER_ACTIVE"] == 1 and sig["COUNTER"] == 7
    assert data[3] == crc8_j1850(data[:3] + b"\x00")
    corrupt = bytes([data[0] ^ 0x01]) + data[1:]
    with pytest.raises(ChecksumError, match="STEERING_CMD"):
        dbc.decode(dbc.command.frame_id, corrupt)


def test_status_saturates_latency_and_drops():
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    data = dbc.encode_status(
        State.RECOVERING,
        Fault.STALE_INPUT | Fault.CAN_TX_ERROR,
        latency_ms=1e9,
        dropped=10**9,
        counter=15,
    )
    sig = dbc.decode(dbc.status.frame_id, data)
    assert sig["STATE"] == State.RECOVERING and sig["FAULTS"] == 9
    assert sig["LATENCY_MS"] == pytest.approx(6553.5) and sig["DROPPED_FRAMES"] == 65535


def test_sender_counters_roll_over_per_id_and_frames_arrive():
    channel = unique_channel()
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        with virtual_sender(channel) as tx:
            for i in range(20):
                assert tx.send_command(cmd(i * 0.5)).ok
            assert tx.send_status(State.ACTIVE, Fault.NONE, 1.0, 0).ok
        frames = drain(rx)
    finally:
        rx.shutdown()
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    steer = [
        dbc.decode(m.arbitration_id, m.data)
        for m in frames
        if m.arbitration_id == dbc.command.frame_id
    ]
    assert [int(s["COUNTER"]) for s in steer] == [i % 16 for i in range(20)]
    assert [s["STEER_ANGLE_CMD"] for s in steer] == pytest.approx([i * 0.5 for i in range(20)])
    status = [m for m in frames if m.arbitration_id == dbc.status.frame_id]
    assert len(status) == 1 and dbc.decode(status[0].arbitration_id, status[0].data)["COUNTER"] == 0


def test_only_dbc_ids_are_sent():
    with virtual_sender(unique_channel()) as tx:
        with pytest.raises(ValueError, match="not defined"):
            tx.send(0x123, b"\x00")
        assert tx.sent == 0


class FailingBus(VirtualBus):
    """A real virtual bus whose first ``fail`` sends raise like a full SocketCAN buffer."""

    def __init__(self, channel: str, plan: dict) -> None:
        super().__init__(channel=channel)
        self.plan = plan

    def send(self, msg, timeout=None):
        if self.plan["fail"] > 0:
            self.plan["fail"] -= 1
            raise can.CanOperationError("Transmit buffer full")
        super().send(msg, timeout)


def test_bus_errors_are_counted_and_the_bus_reopened_with_backoff():
    channel = unique_channel()
    plan = {"fail": 2, "opened": 0}
    now = [0]

    def opener():
        plan["opened"] += 1
        return FailingBus(channel, plan)

    rx = can.Bus(interface="virtual", channel=channel)
    config = CanConfig(reopen_backoff_initial_s=0.1, reopen_backoff_max_s=0.2)
    try:
        with CanSender(
            SteeringDbc(DEFAULT_DBC_PATH), opener, config, clock_ns=lambda: now[0]
        ) as tx:
            first = tx.send_command(cmd(1.0))
            assert not first.ok and "Transmit buffer full" in str(first.error)
            early = tx.send_command(cmd(1.0))  # within the backoff: not reopened yet
            assert not early.ok and "reopening" in str(early.error) and plan["opened"] == 1
            now[0] = int(0.1e9)
            second = tx.send_command(cmd(1.0))  # reopened, fails again: backoff doubles
            assert not second.ok and plan["opened"] == 2
            now[0] = int(0.25e9)
            assert not tx.send_command(cmd(1.0)).ok  # 0.2 s backoff not over yet
            now[0] = int(0.31e9)
            ok = tx.send_command(cmd(2.0))
            assert ok.ok and plan["opened"] == 3
            assert (tx.errors, tx.reopens, tx.sent) == (2, 2, 1)
        frames = drain(rx)
    finally:
        rx.shutdown()
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    assert len(frames) == 1
    assert dbc.decode(frames[0].arbitration_id, frames[0].data)["COUNTER"] == 0  # no gap


def test_resolve_bus_config_flags_env_and_defaults(monkeypatch):
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    monkeypatch.setattr(can.util, "CONFIG_FILES", [])
    assert resolve_bus_config(None, None)["interface"] == "socketcan"
    assert resolve_bus_config(None, None)["channel"] == "vcan0"
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    cfg = resolve_bus_config(None, None)
    assert (cfg["interface"], cfg["channel"]) == ("virtual", "from-env")
    cfg = resolve_bus_config("socketcan", "vcan7")
    assert (cfg["interface"], cfg["channel"]) == ("socketcan", "vcan7")


@pytest.mark.skipif(kernel_has_can(), reason="this kernel has CAN support")
def test_kernel_without_can_points_to_virtual_and_the_vm():
    with pytest.raises(CanSetupError) as err:
        open_bus({"interface": "socketcan", "channel": "vcan0"})
    text = str(err.value)
    assert "no CAN support" in text and "--can-interface virtual" in text
    assert "tools/vcan_vm.py" in text and "\n" not in text


def test_missing_interface_shows_the_three_vcan_commands(monkeypatch):
    def no_device(**kwargs):
        raise OSError(errno.ENODEV, "No such device")

    monkeypatch.setattr(can_tx.can, "Bus", no_device)
    with pytest.raises(CanSetupError) as err:
        open_bus({"interface": "socketcan", "channel": "vcan0"})
    for command in (
        "sudo modprobe vcan",
        "sudo ip link add dev vcan0 type vcan",
        "sudo ip link set up vcan0",
    ):
        assert command in str(err.value) and command in VCAN_SETUP


def test_unknown_interface_is_a_setup_error():
    with pytest.raises(CanSetupError, match="nosuchbus"):
        open_bus({"interface": "nosuchbus", "channel": "x"})


@pytest.mark.parametrize(
    "layout, why", [("0|12@1-", "12 signed bits"), ("0|16@1+", "16 unsigned bits")]
)
def test_a_dbc_whose_bits_cannot_hold_its_declared_angle_range_is_refused(tmp_path, layout, why):
    # the declared [-327.68|327.67] passes every range check, but 12 bits hold only +-20.47 deg
    # and unsigned bits no negative angle: found at start, not when a command first needs it
    text = DEFAULT_DBC_PATH.read_text()
    assert "0|16@1- (0.01,0)" in text
    path = tmp_path / "narrow.dbc"
    path.write_text(text.replace("0|16@1- (0.01,0)", f"{layout} (0.01,0)"))
    with pytest.raises(CanSetupError, match=f"STEER_ANGLE_CMD cannot encode .*{why}"):
        SteeringDbc(path)


def test_a_status_signal_too_narrow_for_the_states_is_refused(tmp_path):
    text = DEFAULT_DBC_PATH.read_text()
    line = next(t for t in text.splitlines() if "SG_ STATE " in t)
    start_len = line.split(":")[1].split("@")[0].strip()
    path = tmp_path / "state2.dbc"
    path.write_text(text.replace(line, line.replace(start_len, start_len.split("|")[0] + "|2")))
    with pytest.raises(CanSetupError, match=r"STEERING_STATUS.STATE cannot encode 4"):
        SteeringDbc(path)  # STOPPED = 4 needs 3 bits


def _dbc_with(tmp_path, old: str, new: str):
    text = DEFAULT_DBC_PATH.read_text()
    assert old in text
    path = tmp_path / "edited.dbc"
    path.write_text(text.replace(old, new))
    return path


def test_a_dbc_that_cannot_encode_the_inactive_command_is_refused(tmp_path):
    # an active bit with offset 1 accepted 1 (active) only: the inactive command, the one every
    # ending sends, would have raised instead
    line = next(t for t in DEFAULT_DBC_PATH.read_text().splitlines() if "SG_ STEER_ACTIVE" in t)
    layout = line.split(":")[1].split("[")[0]
    path = _dbc_with(
        tmp_path,
        line,
        line.replace(layout, layout.replace("(1,0)", "(1,1)")).replace("[0|1]", "[1|2]"),
    )
    with pytest.raises(
        CanSetupError, match=r"STEERING_CMD cannot encode its signals' least values .*STEER_ACTIVE"
    ):
        SteeringDbc(path)


def test_a_refused_status_signal_is_the_one_named(tmp_path):
    line = next(t for t in DEFAULT_DBC_PATH.read_text().splitlines() if "SG_ FAULTS " in t)
    path = _dbc_with(tmp_path, line, line.replace("@1+", "@1-"))  # signed: 0xFF does not fit
    with pytest.raises(CanSetupError, match=r"STEERING_STATUS\.FAULTS cannot encode"):
        SteeringDbc(path)


def test_a_command_that_does_not_encode_goes_out_inactive():
    channel = unique_channel()
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        with virtual_sender(channel) as tx:
            tx.dbc._angle_range_deg = (-1e6, 1e6)  # a bug past the start-up check
            result = tx.send_command(cmd(1e5))
            assert tx.send_command(cmd(3.0)).ok
        frames = drain(rx)
    finally:
        rx.shutdown()
    assert not result.ok and result.frame is not None and result.error is not None
    assert "cannot encode" in result.error and "sent inactive" in result.error
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    first, second = (dbc.decode(m.arbitration_id, m.data) for m in frames)
    assert first["STEER_ACTIVE"] == 0 and first["STEER_ANGLE_CMD"] == 0.0
    assert second["STEER_ACTIVE"] == 1 and second["COUNTER"] == first["COUNTER"] + 1


@pytest.mark.parametrize(
    "content", [b"", b"hello world\n", bytes(range(256)) * 4], ids=["empty", "text", "random bytes"]
)
def test_a_file_that_is_not_a_dbc_is_one_line(tmp_path, content):
    path = tmp_path / "steering.dbc"
    path.write_bytes(content)
    with pytest.raises(CanSetupError) as err:
        SteeringDbc(path)
    text = str(err.value)
    assert str(path) in text and "\n" not in text and len(text) < 300 and text.isascii()


def test_a_device_or_fifo_as_the_dbc_is_refused_without_opening_it(tmp_path):
    import os

    fifo = tmp_path / "fifo.dbc"
    os.mkfifo(fifo)
    for path, kind in ((fifo, "a FIFO"), ("/dev/null", "a character device")):
        with pytest.raises(CanSetupError, match=f"not a regular file \\({kind}\\)"):
            SteeringDbc(path)  # would wait forever for a writer if it were opened

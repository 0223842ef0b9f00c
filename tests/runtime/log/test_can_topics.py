"""CAN in the log: the decoded topics agree with the DBC (cantools), carry their own send time
and channel, and a logged frame goes back to python-can unchanged."""

from __future__ import annotations

from itertools import pairwise

import pytest

from stlstm.runtime.can_tx import SentFrame, SteeringDbc
from stlstm.runtime.core.config import DEFAULT_DBC_PATH
from stlstm.runtime.envelope import Command, Fault, State
from stlstm.runtime.log.can_topics import CanTopics, decoded_schema, logged_frame_message
from stlstm.runtime.log.reader import read_log
from tests.log_fixtures import write_run_log

DBC = SteeringDbc(DEFAULT_DBC_PATH)
TOPICS = CanTopics(DBC.db)


def test_the_decoded_schema_has_every_signal_with_its_unit():
    schema = decoded_schema(DBC.command)
    props = schema["properties"]
    assert {s.name for s in DBC.command.signals} <= set(props)
    assert props["STEER_ANGLE_CMD"]["type"] == "number"  # 0.01 deg scale
    assert "[deg]" in props["STEER_ANGLE_CMD"]["description"]
    assert props["COUNTER"]["type"] == "integer"
    status = decoded_schema(DBC.status)["properties"]
    assert "[ms]" in status["LATENCY_MS"]["description"]
    assert "ACTIVE" in status["STATE_name"]["description"]  # the DBC's value names


def test_a_frame_decoded_matches_the_dbc():
    data = DBC.encode_command(Command(-12.34, True, State.ACTIVE, Fault.NONE), counter=7)
    frame = SentFrame(5_000_000, DBC.command.frame_id, data, "STEERING_CMD")
    decoded = TOPICS.decoded(frame, 1_700_000_000_000_000_001, "can7")
    assert decoded is not None
    topic, body = decoded
    assert topic == "/can/STEERING_CMD"
    assert body["STEER_ANGLE_CMD"] == pytest.approx(-12.34)
    assert body["STEER_ACTIVE"] == 1 and body["COUNTER"] == 7
    assert body["CHECKSUM"] == DBC.checksum(DBC.command.frame_id, data)
    assert body["timestamp"] == {"sec": 1_700_000_000, "nsec": 1}
    assert body["channel"] == "can7" and body["id"] == 0x2E4
    status = DBC.encode_status(State.FAULT, Fault.CAN_TX_ERROR, 12.5, 3, counter=2)
    sdecoded = TOPICS.decoded(
        SentFrame(1, DBC.status.frame_id, status, "STEERING_STATUS"), 0, "can7"
    )
    assert sdecoded is not None
    sbody = sdecoded[1]
    assert sbody["STATE"] == 2 and sbody["STATE_name"] == "FAULT"
    assert sbody["LATENCY_MS"] == pytest.approx(12.5) and sbody["DROPPED_FRAMES"] == 3
    assert TOPICS.decoded(SentFrame(1, 0x123, b"\0", "X"), 0, "c") is None


def test_a_run_logs_each_frame_at_its_own_send_time_and_channel(tmp_path):
    log = read_log(write_run_log(tmp_path, frames=12))
    raw = log.topic("/can/tx")
    cmd, status = log.topic("/can/STEERING_CMD"), log.topic("/can/STEERING_STATUS")
    commands = log.topic("/control/command")
    assert len(commands) >= 12 and all(c["can_sent"] and c["status_sent"] for c in commands)
    # each command's two frames, and the bus owner's own (its heartbeats, STOPPED x2: a pair
    # each too)
    ours = [f for f in raw if f["origin"] == "command"]
    assert len(ours) == 2 * len(commands) and len(cmd) == len(status) == len(raw) // 2
    assert {f["origin"] for f in raw} <= {"command", "owner"}
    assert {f["channel"] for f in raw} == {cmd[0]["channel"]} and cmd[0]["channel"].startswith(
        "log"
    )
    stamps = [
        (m.value["timestamp"]["sec"] * 10**9 + m.value["timestamp"]["nsec"], m.log_time_ns)
        for m in log.records
        if m.topic == "/can/tx"
    ]
    assert all(stamp == log_time for stamp, log_time in stamps)  # log time = send time
    sends = [s for s, _ in stamps]
    assert sends == sorted(sends) and len(set(sends)) == len(sends)  # a command and its status
    mono = [f["t_mono_ns"] for f in raw]
    assert [b - a for a, b in pairwise(sends)] == [b - a for a, b in pairwise(mono)]
    for frame, decoded in zip([f for f in raw if f["id"] == 0x2E4], cmd, strict=False):
        signals = DBC.decode(frame["id"], bytes(frame["data"]))
        assert decoded["STEER_ANGLE_CMD"] == pytest.approx(signals["STEER_ANGLE_CMD"])
        assert decoded["COUNTER"] == signals["COUNTER"]


def test_a_logged_frame_back_to_python_can():
    body = {
        "timestamp": {"sec": 1_700_000_000, "nsec": 250_000_000},
        "id": 0x2E5,
        "data": [1, 2, 3, 4, 5, 6, 7, 8],
        "channel": "vcan0",
    }
    msg = logged_frame_message(body, 0, "other")
    assert msg.timestamp == pytest.approx(1_700_000_000.25)
    assert msg.arbitration_id == 0x2E5 and bytes(msg.data) == bytes(range(1, 9))
    assert msg.channel == "vcan0" and not msg.is_extended_id and not msg.is_rx
    old = logged_frame_message({"id": 1, "data": [0]}, 2_000_000_000, "can1")  # an older log
    assert old.timestamp == 2.0 and old.channel == "can1"

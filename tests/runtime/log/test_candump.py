"""candump export: read back with python-can's own LogReader, frame for frame against the log,
and played onto a bus with python-can's player (``python -m can.player``)."""

from __future__ import annotations

import shutil
import subprocess
import sys

import can
import can.player
import pytest

from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.config import DEFAULT_DBC_PATH
from stlstm.runtime.log import cli as log_cli
from stlstm.runtime.log.candump import CandumpError, export_candump
from stlstm.runtime.log.reader import read_log
from stlstm.runtime.replay import main as replay_main
from tests.log_fixtures import write_run_log
from tests.runtime_helpers import unique_channel

DBC = SteeringDbc(DEFAULT_DBC_PATH)


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    return write_run_log(tmp_path_factory.mktemp("candump"), frames=15)


def test_python_can_reads_back_every_frame_at_its_send_time(run_log, tmp_path):
    out = tmp_path / "drive.log"
    result = export_candump(run_log, out)
    logged = read_log(run_log).topic("/can/tx")
    frames = list(can.LogReader(str(out)))
    commands = read_log(run_log).topic("/control/command")
    decided = [f for f in logged if f["origin"] == "command"]  # the rest: the bus owner's own
    assert result.frames == len(frames) == len(logged) >= len(decided) == 2 * len(commands) >= 30
    for msg, rec in zip(frames, logged, strict=False):
        assert msg.arbitration_id == rec["id"] and bytes(msg.data) == bytes(rec["data"])
        assert not msg.is_extended_id and msg.dlc == rec["dlc"]
        sent_s = rec["timestamp"]["sec"] + rec["timestamp"]["nsec"] / 1e9
        assert msg.timestamp == pytest.approx(sent_s, abs=1e-6)  # candump keeps microseconds
        assert msg.channel == rec["channel"]
        DBC.decode(msg.arbitration_id, bytes(msg.data))  # checksums intact
    assert result.channels == (logged[0]["channel"],)
    line = out.read_text().splitlines()[0]
    assert line.startswith("(") and f" {logged[0]['channel']} 2E4#" in line


def test_another_channel_and_the_command(run_log, tmp_path, capsys):
    out = tmp_path / "can0.log"
    assert log_cli.main(["candump", str(run_log), str(out), "--channel", "can0"]) == 0
    frames = len(read_log(run_log).topic("/can/tx"))
    assert f" {frames} frames" in capsys.readouterr().out
    assert {m.channel for m in can.LogReader(str(out))} == {"can0"}
    assert log_cli.main(["candump", str(run_log), str(out)]) == 1  # never overwritten
    assert "exists" in capsys.readouterr().err
    with pytest.raises(CandumpError):
        export_candump(run_log, out)


def test_replay_writes_it_too(run_log, tmp_path, capsys):
    out = tmp_path / "replay.log"
    assert replay_main([str(run_log), "--candump", str(out)]) == 0
    assert "frames over" in capsys.readouterr().out
    assert [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(out))] == [
        (f["id"], bytes(f["data"])) for f in read_log(run_log).topic("/can/tx")
    ]
    assert replay_main([str(tmp_path / "none.mcap"), "--candump", str(tmp_path / "x.log")]) == 1
    assert not (tmp_path / "x.log").exists()


def test_python_can_player_puts_the_drive_on_a_bus(run_log, tmp_path, monkeypatch):
    """python-can's own player (``python -m can.player``: its ``main``) plays the file onto
    python-can's virtual bus; a receiver there gets every frame, in order."""
    out = tmp_path / "drive.log"
    export_candump(run_log, out)
    channel = unique_channel("player")
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        monkeypatch.setattr(
            sys,
            "argv",
            ["can.player", "-i", "virtual", "-c", channel, "--ignore-timestamps", str(out)],
        )
        can.player.main()
        received = []
        while (msg := rx.recv(timeout=0.2)) is not None:
            received.append(msg)
    finally:
        rx.shutdown()
    logged = read_log(run_log).topic("/can/tx")
    assert [(m.arbitration_id, bytes(m.data)) for m in received] == [
        (f["id"], bytes(f["data"])) for f in logged
    ]


@pytest.mark.skipif(
    shutil.which("log2asc") is None, reason="can-utils not installed (apt-get install can-utils)"
)
def test_can_utils_reads_it(run_log, tmp_path):
    out = tmp_path / "drive.log"
    export_candump(run_log, out)
    logged = read_log(run_log).topic("/can/tx")
    channel = logged[0]["channel"]
    done = subprocess.run(
        ["log2asc", "-I", str(out), channel],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert sum(
        " 2e4 " in line.lower() or " 2e5 " in line.lower() for line in done.stdout.splitlines()
    ) == len(logged)

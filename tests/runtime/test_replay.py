"""``stlstm-replay``: a golden replay of a run, and what it catches when the log disagrees."""

from __future__ import annotations

import copy

import pytest

from stlstm.runtime import cli
from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.config import DEFAULT_DBC_PATH, SessionConfig
from stlstm.runtime.log_reader import read_log
from stlstm.runtime.mcap_log import METADATA_LOOP, TOPIC_CAN_TX, TOPIC_COMMAND, TOPIC_MODEL_OUTPUT
from stlstm.runtime.model_file import load_model
from stlstm.runtime.replay import ReplayError, main, replay
from tests.onnx_fixtures import write_mean_model
from tests.runtime_helpers import unique_channel

DBC = SteeringDbc(DEFAULT_DBC_PATH)


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    """A 20-frame run over the synthetic drive with the default (limiting) envelope."""
    tmp = tmp_path_factory.mktemp("replay")
    model = write_mean_model(tmp / "model", stream=True)
    mcap = tmp / "run.mcap"
    rc = cli.main(["--model", str(model), "--synthetic-frames", "20", "--fast", "--mcap",
                   str(mcap), "--can-interface", "virtual", "--can-channel",
                   unique_channel("replay"), "--max-rate-deg-s", "20"])
    assert rc == 0
    return mcap, load_model(model, SessionConfig())


def test_golden_replay_reproduces_outputs_commands_and_can_frames(logged_run, capsys):
    mcap, model = logged_run
    log = read_log(mcap)
    result = replay(log, model, DBC)
    assert result.ok(1e-6) and result.frames == 20 and result.can_frames == 20
    assert any(c["faults"] & 64 for c in log.topic(TOPIC_COMMAND))  # the rate limit acted
    assert main([str(mcap)]) == 0
    assert "largest difference: model output 0 deg" in capsys.readouterr().out


def test_a_different_logged_output_is_found_and_judged_by_the_tolerance(logged_run):
    mcap, model = logged_run
    log = read_log(mcap)
    log.topic(TOPIC_MODEL_OUTPUT)[5]["steering_deg"] += 0.01
    result = replay(log, model, DBC)
    assert result.max_output_diff_deg == pytest.approx(0.01, abs=1e-6)
    assert not result.ok(1e-3) and result.ok(0.1)


def test_can_frames_are_checked_for_checksum_counter_and_value(logged_run):
    mcap, model = logged_run
    log = read_log(mcap)
    steer = [f for f in log.topic(TOPIC_CAN_TX) if f["id"] == DBC.command.frame_id]
    bad = copy.deepcopy(log)
    bad_steer = [f for f in bad.topic(TOPIC_CAN_TX) if f["id"] == DBC.command.frame_id]
    bad_steer[3]["data"][3] ^= 0xFF  # checksum
    bad_steer[7]["data"] = _with_counter(steer[7]["data"], 0)  # a counter gap
    result = replay(bad, model, DBC)
    text = "\n".join(result.mismatches)
    assert "checksum" in text and "counter 0 after" in text and not result.ok(1.0)


def _with_counter(data: list[int], counter: int) -> list[int]:
    signals = DBC.decode(DBC.command.frame_id, bytes(data))
    signals["COUNTER"] = counter
    raw = bytearray(DBC.command.encode({**signals, "CHECKSUM": 0}))
    raw[3] = DBC.checksum(DBC.command.frame_id, bytes(raw))
    return list(raw)


def test_missing_metadata_or_frames_is_a_clear_error(logged_run, tmp_path, capsys):
    mcap, model = logged_run
    log = read_log(mcap)
    del log.metadata[METADATA_LOOP]
    with pytest.raises(ReplayError, match="stlstm.loop_config"):
        replay(log, model, DBC)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"nope")
    assert main([str(junk)]) == 2
    assert "stlstm-replay: error: " in capsys.readouterr().err

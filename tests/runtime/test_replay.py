"""``stlstm-replay``: a golden replay of a run, and what it catches when the log disagrees."""

from __future__ import annotations

import copy
import tracemalloc

import pytest

from stlstm.runtime import cli
from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.config import DEFAULT_DBC_PATH, SessionConfig
from stlstm.runtime.log.reader import LogContents, LogReader, read_log, read_metadata
from stlstm.runtime.log.writer import (
    METADATA_LOOP,
    TOPIC_CAN_TX,
    TOPIC_COMMAND,
    TOPIC_IMAGE,
    TOPIC_MODEL_OUTPUT,
)
from stlstm.runtime.model_file import load_model
from stlstm.runtime.replay import ReplayError, dbc_path_from_log, main, replay
from tests.onnx_fixtures import write_mean_model
from tests.runtime_helpers import unique_channel

DBC = SteeringDbc(DEFAULT_DBC_PATH)


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    """A 20-frame run over the synthetic drive with the default (limiting) envelope."""
    tmp = tmp_path_factory.mktemp("replay")
    model = write_mean_model(tmp / "model", stream=True)
    mcap = tmp / "run.mcap"
    rc = cli.main(
        [
            "--model",
            str(model),
            "--synthetic-frames",
            "20",
            "--fast",
            "--mcap",
            str(mcap),
            "--can-interface",
            "virtual",
            "--can-channel",
            unique_channel("replay"),
            "--max-rate-deg-s",
            "20",
        ]
    )
    assert rc == 0
    return mcap, load_model(model, SessionConfig())


def test_golden_replay_reproduces_outputs_commands_and_can_frames(logged_run, capsys):
    mcap, model = logged_run
    log = read_log(mcap)
    result = replay(log, model, DBC)
    commands = log.topic(TOPIC_COMMAND)
    assert result.ok(1e-6) and result.frames == 20 and result.commands == len(commands)
    # the deadline's and the end's too; and the bus owner's own (checked inactive)
    assert result.can_frames - result.owner_frames == len(commands) > 20
    assert result.owner_frames >= 3  # its first heartbeat, its STOPPED x2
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
    with pytest.raises(ReplayError, match=r"stlstm.loop_config"):
        replay(log, model, DBC)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"nope")
    assert main([str(junk)]) == 1  # bad input
    assert "stlstm-replay: error: " in capsys.readouterr().err


def test_several_logs_are_each_replayed_and_the_worst_status_is_returned(
    logged_run, tmp_path, capsys
):
    # the README's `stlstm-replay logs/run-*.mcap` once logs/ holds more than one run
    mcap, _ = logged_run
    copy = tmp_path / "again.mcap"
    copy.write_bytes(mcap.read_bytes())
    assert main([str(mcap), str(copy)]) == 0
    out = capsys.readouterr().out
    assert out.count("OK within") == 2 and f"stlstm-replay: {copy}: OK within" in out
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"nope")
    assert main([str(mcap), str(junk)]) == 1  # the good one is still replayed
    captured = capsys.readouterr()
    assert f"stlstm-replay: {mcap}: OK within" in captured.out
    assert f"stlstm-replay: {junk}: error: " in captured.err
    assert main([str(mcap), str(copy), "--candump", str(tmp_path / "x.log")]) == 2
    assert "--candump writes one log's frames; 2 logs given" in capsys.readouterr().err


def test_a_truncated_log_is_replayed_as_far_as_it_goes_and_says_so(logged_run, tmp_path, capsys):
    mcap, _ = logged_run
    data = mcap.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])  # a killed run: no summary, a chunk cut
    assert main([str(cut)]) == 0
    out = capsys.readouterr().out
    assert "the log is truncated" in out and "OK within" in out


def test_a_damaged_chunk_is_one_line(logged_run, tmp_path, capsys):
    mcap, _ = logged_run
    data = bytearray(mcap.read_bytes())
    at = data.find(b"zstd", len(data) // 2)  # a chunk in the middle: its compressed data
    for i in range(at + 40, at + 140):
        data[i] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    assert main([str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("stlstm-replay: error: ") and err.count("\n") == 1
    assert "bad.mcap: damaged MCAP data between bytes" in err


def test_missing_steps_are_resumed_from_the_logged_controller_state(logged_run):
    mcap, model = logged_run
    log = read_log(mcap)
    seqs = [c["seq"] for c in log.topic(TOPIC_COMMAND)]
    # a step's messages share its log time, but for its CAN frames, logged at their own send
    # time: after the previous step was logged, before it was. Drop steps 8-10, as if the
    # writer had.
    logged = {m.value["seq"]: m.log_time_ns for m in log if m.topic == TOPIC_COMMAND}
    gone = {logged[seq] for seq in (8, 9, 10)}
    sent_gone = range(logged[7] + 1, logged[10] + 1)
    kept = LogContents(metadata=log.metadata)
    for message in log:
        on_can = message.topic.startswith("/can/")
        if not (message.log_time_ns in sent_gone if on_can else message.log_time_ns in gone):
            kept.add(message)
    result = replay(kept, model, DBC)
    assert result.resumed and result.resumed[0] == "seq 11 after 7"
    assert result.ok(1e-6), result.mismatches[:3]
    assert result.commands == len(seqs) - 3


def test_replay_uses_the_dbc_the_run_logged(logged_run, tmp_path, capsys):
    mcap, _ = logged_run
    metadata = read_metadata(mcap)
    assert dbc_path_from_log(metadata) == str(DEFAULT_DBC_PATH)
    other = tmp_path / "other.dbc"
    other.write_text(DEFAULT_DBC_PATH.read_text().replace("(0.01,0)", "(0.02,0)", 1))
    assert main([str(mcap), "--dbc", str(other)]) == 3  # another scale: differs, a failed check
    assert "FAIL" in capsys.readouterr().err


def test_replay_streams_a_log_in_bounded_memory(tmp_path_factory):
    """The memory replay needs does not grow with the log's length (one chunk at a time)."""
    tmp = tmp_path_factory.mktemp("long")
    model = write_mean_model(tmp / "model", stream=True, frame_rate_hz=2.0)
    peaks = []
    for frames in (60, 600):
        mcap = tmp / f"run{frames}.mcap"
        assert (
            cli.main(
                [
                    "--model",
                    str(model),
                    "--synthetic-frames",
                    str(frames),
                    "--fast",
                    "--mcap",
                    str(mcap),
                    "--can-interface",
                    "virtual",
                    "--can-channel",
                    unique_channel("long"),
                ]
            )
            == 0
        )
        loaded = load_model(model, SessionConfig())
        tracemalloc.start()
        with LogReader(mcap, skip_topics={TOPIC_IMAGE}) as reader:
            result = replay(reader, loaded, DBC, read_metadata(mcap))
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        assert result.ok(1e-6) and result.frames == frames
    # 540 more frames would hold > 3 MB of decoded messages if replay kept them
    assert peaks[1] - peaks[0] < 1_000_000, peaks


def test_plot_draws_live_against_replay(logged_run, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from matplotlib.image import imread

    mcap, _ = logged_run
    png = tmp_path / "replay.png"
    assert main([str(mcap), "--plot", str(png)]) == 0
    assert f"wrote {png}" in capsys.readouterr().out
    assert imread(png).shape[:2] == (600, 1000)
    assert main([str(mcap), str(mcap), "--plot", str(png)]) == 2  # one log only
    assert "--plot draws one log" in capsys.readouterr().err


def test_the_traces_hold_every_command_and_compared_frame(logged_run):
    mcap, model = logged_run
    log = read_log(mcap)
    result = replay(log, model, SteeringDbc(DEFAULT_DBC_PATH), log.metadata)
    commands = log.topic(TOPIC_COMMAND)
    assert [r[0] for r in result.command_trace] == [c["seq"] for c in commands]
    assert not result.resumed and len(result.output_trace) == result.frames > 0
    assert all(abs(live - again) <= 1e-3 for _, live, again in result.output_trace)

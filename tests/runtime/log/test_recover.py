"""Recovery of a killed run's log (a real SIGKILL of stlstm-run) into an indexed MCAP file that
mcap's own readers open; and what it says it kept."""

from __future__ import annotations

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from stlstm.runtime.log import cli as log_cli
from stlstm.runtime.log.reader import read_log
from stlstm.runtime.log.recover import RecoverError, recover
from tests.log_fixtures import killed_run_log, write_run_log


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    return killed_run_log(tmp_path_factory.mktemp("killed"))


def indexed_messages(path) -> dict[str, int]:
    """Every message through mcap's indexed reader (summary, chunk indexes, CRCs)."""
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None  # an indexed file
        for _, channel, _ in reader.iter_messages(log_time_order=True):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        assert summary.statistics.message_count == sum(counts.values())
        assert bool(summary.chunk_indexes) == bool(counts)  # messages in indexed chunks
        metadata = {m.name for m in reader.iter_metadata()}
    assert {"stlstm.model", "stlstm.loop_config", "stlstm.run_config"} <= metadata
    return counts


def test_a_killed_runs_log_is_refused_by_indexed_readers_then_recovered(killed, tmp_path):
    with open(killed, "rb") as f, pytest.raises(McapError):
        list(make_reader(f).iter_messages())  # what a viewer hits: no footer, no summary
    streamed = read_log(killed)
    assert streamed.truncated and len(streamed.topic("/control/command")) > 10

    out = tmp_path / "recovered.mcap"
    result = recover(killed, out)
    assert result.truncated and result.damage is None
    assert result.good_bytes <= result.source_bytes
    counts = indexed_messages(out)
    assert counts == dict(result.per_topic) and result.messages == sum(counts.values())
    # every complete record of the killed file is in, the same as a streaming read gives
    assert counts == {t: len(v) for t, v in streamed.messages.items()}
    assert 0 < result.seconds < 120
    first = read_log(out)
    assert not first.truncated and first.metadata == streamed.metadata
    assert [m.log_time_ns for m in first.records] == [m.log_time_ns for m in streamed.records]
    assert "kept" in result.format() and "no end" in result.format()


def test_the_command_says_what_it_kept_and_refuses_an_existing_output(killed, tmp_path, capsys):
    out = tmp_path / "r.mcap"
    assert log_cli.main(["recover", str(killed), str(out)]) == 0
    said = capsys.readouterr().out
    assert "kept" in said and " s " in said and "messages" in said
    assert log_cli.main(["recover", str(killed), str(out)]) == 1
    assert "exists" in capsys.readouterr().err


def test_a_finished_log_recovers_to_the_same_messages(tmp_path):
    path = write_run_log(tmp_path, frames=8)
    result = recover(path, tmp_path / "copy.mcap")
    assert not result.truncated and "complete" in result.format()
    assert indexed_messages(tmp_path / "copy.mcap") == indexed_messages(path)


def test_a_file_cut_before_its_first_chunk_keeps_the_metadata(tmp_path):
    path = write_run_log(tmp_path, frames=4)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    first_chunk = min(c.chunk_start_offset for c in summary.chunk_indexes)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: first_chunk + 10])
    result = recover(cut, tmp_path / "out.mcap")
    assert result.messages == 0 and result.metadata >= 3 and result.truncated
    assert indexed_messages(tmp_path / "out.mcap") == {}


def test_not_mcap_is_one_line(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecoverError, match="no MCAP magic"):
        recover(bad, tmp_path / "y.mcap")
    assert not (tmp_path / "y.mcap").exists()
    assert log_cli.main(["recover", str(tmp_path / "missing.mcap"), str(tmp_path / "z")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("stlstm-log: error:") and "\n" not in err


def messages_in_chunks_over(path, start: int, end: int) -> int:
    """Messages inside the chunks of ``path`` whose bytes overlap ``[start, end)``."""
    n = 0
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        for c in summary.chunk_indexes:
            if c.chunk_start_offset < end and start < c.chunk_start_offset + c.chunk_length:
                f.seek(c.chunk_start_offset)
                chunk = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
                assert isinstance(chunk, Chunk)
                n += sum(isinstance(r, Message) for r in breakup_chunk(chunk))
    return n


@pytest.fixture(scope="module")
def many_chunks(tmp_path_factory):
    """A real run's log rewritten into 8 KiB chunks (dozens of them)."""
    folder = tmp_path_factory.mktemp("chunks")
    path = write_run_log(folder, frames=40, extra=())
    out = folder / "chunked.mcap"
    recover(path, out, chunk_size_bytes=8 * 1024)
    return out


@pytest.mark.parametrize("where", [0.7, 0.3])
def test_64_flipped_bytes_deep_in_the_log_are_stepped_over(many_chunks, tmp_path, capsys, where):
    with open(many_chunks, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert len(summary.chunk_indexes) >= 20
    total = summary.statistics.message_count
    data = bytearray(many_chunks.read_bytes())
    at = int(len(data) * where)
    for i in range(at, at + 64):
        data[i] ^= 0xFF
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    intact = total - messages_in_chunks_over(many_chunks, at, at + 64)

    out = tmp_path / "out.mcap"
    result = recover(damaged, out)
    assert result.skips and not result.complete
    assert result.messages > 0.95 * intact  # the chunks after the damage are kept
    assert result.messages <= intact  # nothing invented
    kept = indexed_messages(out)
    assert sum(kept.values()) == result.messages
    assert result.lost_messages == total - result.messages
    skip = result.skips[0]
    assert skip.start_byte <= at < skip.end_byte and skip.chunks is not None
    said = result.format()
    assert f"kept {result.messages} messages" in said and "DAMAGE skipped" in said
    assert f"{result.lost_messages} of the source's {total} messages lost" in said
    # the command: exit 3 (written, data lost), the same line
    assert log_cli.main(["recover", str(damaged), str(tmp_path / "cli.mcap")]) == 3
    assert "DAMAGE skipped" in capsys.readouterr().out


def test_a_length_field_that_points_past_the_end_is_stepped_over(many_chunks, tmp_path):
    with open(many_chunks, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunk = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[10]
    data = bytearray(many_chunks.read_bytes())
    data[chunk.chunk_start_offset + 1 : chunk.chunk_start_offset + 9] = (10**9).to_bytes(
        8, "little"
    )
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    result = recover(damaged, tmp_path / "out.mcap")
    assert len(result.skips) == 1 and result.skips[0].start_byte == chunk.chunk_start_offset
    lost = messages_in_chunks_over(
        many_chunks, chunk.chunk_start_offset, chunk.chunk_start_offset + 1
    )
    assert result.lost_messages == lost


def test_a_damaged_last_chunk_is_skipped_and_said(tmp_path):
    path = write_run_log(tmp_path, frames=30, extra=())
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    if len(chunks) < 2:
        pytest.skip("the run fit one chunk")
    data = bytearray(path.read_bytes())
    last = chunks[-1]
    data[last.chunk_start_offset + last.chunk_length - 5] ^= 0xFF  # inside its compressed data
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    result = recover(damaged, tmp_path / "out.mcap")
    assert result.skips and "DAMAGE" in result.format() and not result.complete
    assert 0 < result.messages < sum(indexed_messages(path).values())
    indexed_messages(tmp_path / "out.mcap")

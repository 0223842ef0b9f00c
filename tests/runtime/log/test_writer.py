"""The MCAP recorder: topics and schemas, metadata, its writer thread (flush period, a stalled
or full disk, low free space), rotation, unique names, bad paths, reading back."""

from __future__ import annotations

import math
import os
import subprocess
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import DataEnd
from mcap.stream_reader import StreamReader

from stlstm.runtime.can_tx import SentFrame, TxResult
from stlstm.runtime.control import TICK_FRAME, Decision, Tick
from stlstm.runtime.core.config import LogConfig
from stlstm.runtime.envelope import Command, Fault, State
from stlstm.runtime.hil.faults import GatedFile
from stlstm.runtime.log.reader import LogReadError, raw_image_array, read_log, read_metadata
from stlstm.runtime.log.seal import seal
from stlstm.runtime.log.writer import (
    TOPIC_CAN_TX,
    TOPIC_COMMAND,
    TOPIC_IMAGE,
    TOPIC_LOG,
    TOPIC_MODEL_INPUT,
    TOPIC_MODEL_OUTPUT,
    TOPIC_STATUS,
    TOPIC_TIMING,
    LogSetupError,
    McapLogger,
    SpaceReserve,
)
from stlstm.runtime.perception import Percept
from stlstm.runtime.sources.files import Frame
from stlstm.runtime.steps import StepRecord, StepTimings


def record(seq: int, raw: float = 1.5) -> StepRecord:
    rng = np.random.default_rng(seq)
    frame = Frame(seq, seq * 50_000_000, rng.integers(0, 256, (40, 80, 3), dtype=np.uint8), 1)
    model_input = rng.integers(0, 256, (16, 32, 3), dtype=np.uint8)
    percept = Percept(
        seq,
        frame,
        model_input,
        raw,
        math.isfinite(raw),
        Fault.NONE,
        events=[("warning", "something happened")],
    )
    cmd = Command(1.25, True, State.ACTIVE, Fault.NONE)
    sent = TxResult(SentFrame(123, 0x2E4, b"\x01\x02\x03\x04", "STEERING_CMD"))
    return StepRecord(
        seq=seq,
        tick=Tick(TICK_FRAME, 1000 + seq, raw, 1, Fault.NONE),
        percept=percept,
        decision=Decision(cmd, raw, Fault.NONE),
        command_tx=sent,
        status_tx=TxResult(None, "bus down"),
        before={"state": 1},
        color_order="RGB",
        runner="unrolled",
        frames=seq + 1,
        dropped_total=0,
        can_errors=0,
        can_reopens=0,
        log_dropped=0,
        latency_ns=2_000_000,
        events=list(percept.events),
    )


def test_every_topic_with_its_schema_and_the_metadata(tmp_path):
    path = tmp_path / "run.mcap"
    with McapLogger(path, LogConfig(path=str(path))) as log:
        log.add_metadata("stlstm.model", {"sha256": "ab" * 32})
        for i in range(3):
            log.log_step(record(i, raw=float("nan") if i == 0 else 1.5))
            log.log_timing(i, StepTimings(i, latency_ns=2_000_000))
    contents = read_log(path)
    assert contents.metadata["stlstm.model"]["sha256"] == "ab" * 32
    counts = {
        t: len(contents.topic(t))
        for t in (
            TOPIC_IMAGE,
            TOPIC_MODEL_INPUT,
            TOPIC_MODEL_OUTPUT,
            TOPIC_COMMAND,
            TOPIC_CAN_TX,
            TOPIC_TIMING,
            TOPIC_STATUS,
            TOPIC_LOG,
        )
    }
    assert counts == {
        TOPIC_IMAGE: 3,
        TOPIC_MODEL_INPUT: 3,
        TOPIC_MODEL_OUTPUT: 3,
        TOPIC_COMMAND: 3,
        TOPIC_CAN_TX: 3,
        TOPIC_TIMING: 3,
        TOPIC_STATUS: 3,
        TOPIC_LOG: 3,
    }
    img = contents.topic(TOPIC_IMAGE)[1]
    assert img.format == "jpeg" and img.data[:2] == b"\xff\xd8"
    raw = contents.topic(TOPIC_MODEL_INPUT)[2]
    assert raw.encoding == "rgb8"
    percept = record(2).percept
    assert percept is not None
    assert np.array_equal(raw_image_array(raw), percept.model_input)  # lossless
    outputs = contents.topic(TOPIC_MODEL_OUTPUT)
    assert outputs[0]["steering_deg"] is None and outputs[1]["steering_deg"] == 1.5
    assert contents.topic(TOPIC_CAN_TX)[0]["data"] == [1, 2, 3, 4]
    assert contents.topic(TOPIC_TIMING)[0]["latency_ms"] == 2.0
    command = contents.topic(TOPIC_COMMAND)[1]
    assert command["kind"] == "frame" and command["can_sent"] and not command["status_sent"]
    assert command["t_mono_ns"] == 1001 and command["before"] == {"state": 1}
    assert contents.topic(TOPIC_STATUS)[2]["latency_ms"] == 2.0
    assert contents.topic(TOPIC_LOG)[0].message == "something happened"


def wait_until(predicate, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_a_flush_period_closes_a_chunk_so_a_killed_process_keeps_it(tmp_path):
    path = tmp_path / "killed.mcap"
    log = McapLogger(path, LogConfig(path=str(path), flush_period_s=0.05)).__enter__()
    for i in range(4):
        assert log.log_step(record(i))
    wait_until(lambda: log.stats.records == 4 and path.stat().st_size > 2000)
    time.sleep(0.2)  # the writer thread's flush period passes
    killed = tmp_path / "copy.mcap"
    killed.write_bytes(path.read_bytes())  # as if the process were killed here (no finish())
    partial = read_log(killed)
    assert partial.truncated and len(partial.topic(TOPIC_COMMAND)) == 4
    log.close()
    complete = read_log(path)
    assert not complete.truncated and len(complete.topic(TOPIC_COMMAND)) == 4


def test_a_stalled_disk_never_blocks_log_step_it_drops_and_counts(tmp_path):
    path, go = tmp_path / "stall.mcap", threading.Event()
    go.set()
    # chunks of 1 KiB: every step is a write, so a stalled disk holds the writer at once
    log = McapLogger(
        path,
        LogConfig(path=str(path), queue_records=5, chunk_size_bytes=1024),
        opener=lambda p: GatedFile.open(p, gate=go),
    )
    with log:
        go.clear()  # the disk stalls once the file is started
        start = time.monotonic()
        results = [log.log_step(record(i)) for i in range(30)]
        assert time.monotonic() - start < 5.0  # generous: 30 puts on a loaded machine
        assert not all(results) and log.stats.dropped == results.count(False) >= 20
        go.set()
    contents = read_log(path)
    assert not contents.truncated
    assert len(contents.topic(TOPIC_COMMAND)) == log.stats.records == 30 - log.stats.dropped
    assert "dropped" in log.stats.format()


def test_a_full_disk_stops_logging_once_and_keeps_the_file_readable(tmp_path):
    path, told = tmp_path / "full.mcap", list[str]()
    cfg = LogConfig(path=str(path), flush_period_s=0.02, chunk_size_bytes=4096)
    log = McapLogger(
        path, cfg, opener=lambda p: GatedFile.open(p, space=60_000), on_error=told.append
    )
    with log:
        for i in range(40):
            log.log_step(record(i))
            time.sleep(0.01)
        wait_until(lambda: log.stats.error is not None)
        assert not log.log_step(record(99))  # refused at once after the error
    assert len(told) == 1 and "No space left" in told[0] and str(path) in told[0]
    assert "finished in place after its last complete chunk" in told[0]
    assert log.stats.error == told[0] and log.stats.lost >= 1
    partial = read_log(path)
    assert not partial.truncated and 0 < len(partial.topic(TOPIC_COMMAND)) < 40
    # the standard readers open it: indexed (footer, summary, CRCs) and streaming
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        indexed = list(reader.iter_messages(log_time_order=False))
    with open(path, "rb") as f:
        streamed = list(NonSeekingReader(f, validate_crcs=True).iter_messages())
    assert len(indexed) == len(streamed) == summary.statistics.message_count
    assert len(indexed) == sum(len(v) for v in partial.messages.values())
    assert summary.statistics.chunk_count == len(summary.chunk_indexes) > 0


def test_a_cut_log_is_sealed_after_its_last_complete_chunk_wherever_the_cut(tmp_path):
    path = tmp_path / "whole.mcap"
    cfg = LogConfig(path=str(path), flush_period_s=0.02, chunk_size_bytes=2048)
    with McapLogger(path, cfg) as log:
        for i in range(12):
            log.log_step(record(i))
            log.wait_for_room(1.0)
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) >= 4
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    third = chunks[2]
    chunk_end = third.chunk_start_offset + third.chunk_length
    # inside a chunk, just after one (its message indexes cut), after its message indexes
    for cut in (
        third.chunk_start_offset + 30,
        chunk_end + 3,
        chunk_end + third.message_index_length,
    ):
        cut_path = tmp_path / f"cut-{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        result = seal(cut_path)
        expected_chunks = 2 if cut < chunk_end else 3
        assert result.chunks == expected_chunks and result.cut_bytes <= cut
        with open(cut_path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            sealed = reader.get_summary()
            assert sealed is not None and sealed.statistics is not None
            n = sum(1 for _ in reader.iter_messages())
        assert n == sealed.statistics.message_count == result.messages > 0
        assert len(sealed.schemas) == len(summary.schemas)
    assert seal(path).already_finished  # a finished file is left alone
    assert path.read_bytes() == data


def data_section_crc(path: Path) -> tuple[int, int]:
    """(the DataEnd record's CRC, the CRC of the bytes before it)."""
    data = path.read_bytes()
    with open(path, "rb") as f:
        records = StreamReader(f).records
        for record in records:
            if isinstance(record, DataEnd):
                end = f.tell() - (1 + 8 + 4)
                return record.data_section_crc, zlib.crc32(data[:end])
    raise AssertionError(f"{path}: no DataEnd")


def test_the_data_section_has_its_crc_and_a_sealed_file_too(tmp_path):
    path = tmp_path / "crc.mcap"
    with McapLogger(path, LogConfig(path=str(path), chunk_size_bytes=2048)) as log:
        for i in range(6):
            log.log_step(record(i))
    stored, computed = data_section_crc(path)
    assert stored == computed != 0
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    seal(cut)
    stored, computed = data_section_crc(cut)
    assert stored == computed != 0


def test_the_space_reserve_holds_disk_until_released(tmp_path):
    reserve = SpaceReserve(tmp_path, 1 << 20)
    if reserve.held == 0:
        pytest.skip("this file system has no O_TMPFILE")
    assert list(tmp_path.iterdir()) == []  # an unnamed file: nothing to clean up
    fd = reserve._fd
    assert fd is not None and os.fstat(fd).st_blocks * 512 >= 1 << 20
    reserve.release()
    reserve.release()
    assert reserve.held == 0
    with pytest.raises(OSError):
        os.fstat(fd)


def test_after_a_write_error_the_writer_thread_waits_instead_of_spinning(tmp_path):
    # it used to poll its queue with a flush time in the past: a core's worth of CPU taken from
    # the source and perception threads for the rest of the run (commands went STALE_INPUT)
    path = tmp_path / "full.mcap"
    cfg = LogConfig(path=str(path), flush_period_s=0.02, chunk_size_bytes=4096)
    log = McapLogger(path, cfg, opener=lambda p: GatedFile.open(p, space=20_000))
    polls = [0]
    get = log._queue.get

    def counted(timeout_s: float | None) -> object:
        polls[0] += 1
        return get(timeout_s)

    log._queue.get = counted  # type: ignore[method-assign]
    with log:
        for i in range(40):
            log.log_step(record(i))
            time.sleep(0.005)
        wait_until(lambda: log.stats.error is not None)
        before = polls[0]
        time.sleep(0.3)
        assert polls[0] - before <= 2  # woken by nothing: no item comes after the error
    assert log.stats.error is not None and "No space left" in log.stats.error


def test_low_free_space_finishes_the_file_cleanly_and_refuses_to_start(tmp_path):
    path, told, free = tmp_path / "low.mcap", list[str](), [10**12]
    cfg = LogConfig(path=str(path), flush_period_s=0.02, min_free_mb=100)
    with McapLogger(path, cfg, free_bytes=lambda _: free[0], on_error=told.append) as log:
        log.log_step(record(0))
        wait_until(lambda: log.stats.records == 1)
        free[0] = 50 * 10**6
        wait_until(lambda: log.stats.error is not None)
    assert len(told) == 1 and "50 MB free, below --min-free-mb 100" in told[0]
    contents = read_log(path)
    assert not contents.truncated and len(contents.topic(TOPIC_COMMAND)) == 1  # finished
    with pytest.raises(LogSetupError, match="50 MB free, below the 100 MB"):
        McapLogger(tmp_path / "other.mcap", cfg, free_bytes=lambda _: free[0]).__enter__()


def test_rotation_writes_numbered_files_that_each_stand_alone(tmp_path):
    first = tmp_path / "run-20260101-000000-000.mcap"
    cfg = LogConfig(path=str(first), max_file_mb=1.0, auto_name=True, compression="none")
    with McapLogger(first, cfg) as log:
        log.add_metadata("stlstm.model", {"sha256": "cd" * 32})
        for i in range(80):
            rec = record(i)
            assert rec.percept is not None
            rec.percept.frame.image_rgb = np.random.default_rng(i).integers(
                0, 256, (160, 320, 3), dtype=np.uint8
            )
            log.log_step(rec)
    names = [Path(f).name for f in log.stats.files]
    assert len(names) >= 3
    assert names == [f"run-20260101-000000-{k:03d}.mcap" for k in range(len(names))]
    seqs = []
    for f in log.stats.files:
        contents = read_log(f)
        assert not contents.truncated and contents.metadata["stlstm.model"]["sha256"] == "cd" * 32
        assert Path(f).stat().st_size < 1.6e6  # one record past the limit at most
        seqs += [c["seq"] for c in contents.topic(TOPIC_COMMAND)]
    assert seqs == list(range(80))


def test_file_names_are_unique_and_an_existing_log_is_never_overwritten(tmp_path):
    first = tmp_path / "logs" / "run-20260101-000000-000.mcap"
    cfg = LogConfig(path=str(first), auto_name=True)
    with McapLogger(first, cfg) as a, McapLogger(first, cfg) as b:  # the same second
        a.log_step(record(0))
        b.log_step(record(1))
    assert a.stats.files != b.stats.files
    assert Path(b.stats.files[0]).name == "run-20260101-000000_2-000.mcap"
    assert [c["seq"] for c in read_log(a.stats.files[0]).topic(TOPIC_COMMAND)] == [0]
    assert [c["seq"] for c in read_log(b.stats.files[0]).topic(TOPIC_COMMAND)] == [1]
    with pytest.raises(LogSetupError, match="exists; choose a new --mcap"):
        McapLogger(first, LogConfig(path=str(first))).__enter__()


@pytest.mark.parametrize("where", ["a folder", "under a file", "a device"])
def test_a_path_that_cannot_be_a_log_is_one_clear_error(tmp_path, where):
    (tmp_path / "file").write_text("x")
    path = {
        "a folder": tmp_path,
        "under a file": tmp_path / "file" / "run.mcap",
        "a device": Path("/dev/null"),
    }[where]
    with pytest.raises(LogSetupError) as info:
        McapLogger(path, LogConfig(path=str(path))).__enter__()
    text = str(info.value)
    assert text.startswith(str(path)) and "\n" not in text


def test_reading_a_damaged_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not an MCAP file")
    with pytest.raises(LogReadError, match=r"bad.mcap: not a readable MCAP file"):
        read_log(bad)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 10)
    assert read_log(cut).truncated and not read_log(cut).messages
    with pytest.raises(LogReadError, match="cannot read"):
        read_log(tmp_path / "none.mcap")


@pytest.mark.parametrize(
    "size, why", [(0, r"empty file \(0 bytes\)"), (5, "5 bytes, cut inside the MCAP magic")]
)
def test_a_file_with_no_log_in_it_is_refused_not_read_as_an_empty_log(tmp_path, size, why):
    # mcap's reader takes both for a log cut short: recover and candump said "0 messages"
    path = tmp_path / "nothing.mcap"
    path.write_bytes(b"\x89MCAP0\r\n"[:size])
    for read in (read_log, read_metadata):
        with pytest.raises(LogReadError, match=f"nothing.mcap: {why}"):
            read(path)


@pytest.fixture
def small_disk(tmp_path):
    """A real 1 MB file system (tmpfs; needs root, as CI runs): skipped where it cannot mount."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)],
        capture_output=True,
        check=False,
    )
    if done.returncode != 0:
        pytest.skip("cannot mount a tmpfs here (not root)")
    yield mount
    subprocess.run(["umount", str(mount)], check=False)


def test_a_real_full_disk_leaves_a_file_the_standard_readers_open(small_disk):
    path, told = small_disk / "run.mcap", list[str]()
    cfg = LogConfig(path=str(path), flush_period_s=0.05, chunk_size_bytes=8192, min_free_mb=0)
    with McapLogger(path, cfg, on_error=told.append) as log:
        for i in range(400):
            log.log_step(record(i))
            log.wait_for_room(1.0)
            if log.stats.error is not None:
                break
    assert len(told) == 1 and "No space left" in told[0], told
    assert "finished in place" in told[0]
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        n = sum(1 for _ in reader.iter_messages())
    with open(path, "rb") as f:
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == n
    assert n == summary.statistics.message_count > 100

"""The HIL bench (``stlstm-hil``) against the real ``stlstm-run`` on vcan0, and against a broken
runtime that the bench must fail.

The model is the tiny "mean" fixture (tests/onnx_fixtures.py) with its streaming split, at
5 Hz: cheap enough for the emulated CPU of tools/vcan_vm.py. The timing limits are loosened
here (no test asserts a speed); what the bench checks stays the same.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest
from onnx_fixtures import write_mean_model
from stlstm.runtime.hil import FAIL, PASS, SKIP, BenchConfig, run_bench

RATE_HZ = 5.0
LOOSE_TIMING = {"rate_tolerance": 0.5, "max_latency_ms": 1000.0, "slack_s": 1.0}
CANDUMP_LINE = re.compile(r"^\(\d+\.\d{6}\) vcan0 (2E4#[0-9A-F]{8}|2E5#[0-9A-F]{16}) R$")


@pytest.fixture
def mean_model(tmp_path: Path) -> Path:
    return write_mean_model(tmp_path / "model", stream=True, frame_rate_hz=RATE_HZ)


def test_bench_passes_the_runtime_through_every_fault(mean_model: Path, tmp_path: Path) -> None:
    out = tmp_path / "hil"
    notes: list[str] = []
    report = run_bench(BenchConfig(model_path=str(mean_model), out_dir=str(out), **LOOSE_TIMING),
                       note=notes.append)
    by_name = {c.name: c for c in report.checks}
    failed = {c.name: c.detail for c in report.checks if c.status == FAIL}
    assert not failed, failed
    assert report.passed
    for name in ("ids_and_checksums", "counters", "status_messages", "offline_inference",
                 "source_stall", "runtime_killed", "bus_equals_log", "frame_to_can"):
        assert by_name[name].status == PASS, by_name[name]
    assert by_name["bus_down_up"].status in (PASS, SKIP)  # SKIP: not root (natively)
    assert by_name["offline_inference"].values["compared"] > 20
    assert by_name["source_stall"].values["stale_commands"] >= 1
    assert by_name["runtime_killed"].values["rc"] == -9
    assert any("killed" in n for n in notes)

    written = json.loads((out / "report.json").read_text())
    assert written["passed"] is True
    assert [c["name"] for c in written["checks"]] == [c.name for c in report.checks]
    lines = (out / "bus.log").read_text().splitlines()
    assert len(lines) == by_name["ids_and_checksums"].values["frames"]
    assert all(CANDUMP_LINE.match(line) for line in lines), lines[:3]


BROKEN_RUNTIME = """
import sys, time, can
# Steering commands at 5 Hz with a wrong checksum and a stuck counter, no status, no log.
with can.Bus(interface="socketcan", channel="vcan0") as bus:
    for _ in range(40):
        bus.send(can.Message(arbitration_id=0x2E4, data=bytes([0, 0, 0x11, 0x00]),
                             is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x123, data=b"\\x00", is_extended_id=False))
        time.sleep(0.2)
"""


def test_bench_fails_a_broken_runtime(mean_model: Path, tmp_path: Path) -> None:
    script = tmp_path / "broken_runtime.py"
    script.write_text(BROKEN_RUNTIME)
    config = BenchConfig(
        model_path=str(mean_model), out_dir=str(tmp_path / "hil"), duration_s=3.0,
        bus_down_at_s=None, stall_at_s=None, kill_at_s=2.0,
        runtime_cmd=(sys.executable, str(script)), **LOOSE_TIMING,
    )
    report = run_bench(config)
    by_name = {c.name: c for c in report.checks}
    assert not report.passed
    assert by_name["startup"].status == PASS  # it did send something that looks like a command
    frames = by_name["ids_and_checksums"]
    assert frames.status == FAIL and frames.values["unknown_ids"] >= 1, frames
    assert frames.values["bad_checksums"] >= 1
    assert by_name["bus_equals_log"].status == FAIL  # no MCAP log at all
    assert by_name["runtime_killed"].status == PASS  # killed, and the silence was noticed
    assert by_name["source_stall"].status == SKIP and by_name["bus_down_up"].status == SKIP


def test_bench_reports_a_runtime_that_never_starts(mean_model: Path, tmp_path: Path) -> None:
    config = BenchConfig(
        model_path=str(mean_model), out_dir=str(tmp_path / "hil"), duration_s=2.0,
        bus_down_at_s=None, stall_at_s=None, kill_at_s=None, startup_timeout_s=30.0,
        runtime_cmd=(sys.executable, "-c", "import sys; sys.exit('boom: cannot start')"),
    )
    report = run_bench(config)
    assert [(c.name, c.status) for c in report.checks] == [("startup", FAIL)]
    assert "boom: cannot start" in report.checks[0].detail
    assert json.loads((tmp_path / "hil" / "report.json").read_text())["passed"] is False

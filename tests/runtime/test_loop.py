"""The streaming loop end to end on python-can's virtual bus, with fault injection.

A second virtual bus on the same channel receives what the loop sends. Checks: one command
per processed frame, continuous counters, valid checksums, values equal to offline inference
on the same frames, the MCAP topics and counts, replay matching, and each fault (frozen source,
NaN model, failing bus, inference error, slow inference, corrupt / wrong-size frame) giving
the inactive command and a logged fault, then recovery.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus

from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.config import (
    DEFAULT_DBC_PATH,
    EnvelopeConfig,
    LogConfig,
    LoopConfig,
    SessionConfig,
)
from stlstm.runtime.data.base import DataError
from stlstm.runtime.data.synthetic import SyntheticDrive
from stlstm.runtime.envelope import Fault, State
from stlstm.runtime.log_reader import LogContents, read_log
from stlstm.runtime.loop import RunSummary, run_loop
from stlstm.runtime.mcap_log import (
    TOPIC_CAN_TX,
    TOPIC_COMMAND,
    TOPIC_IMAGE,
    TOPIC_LOG,
    TOPIC_MODEL_INPUT,
    TOPIC_MODEL_OUTPUT,
    TOPIC_STATUS,
    TOPIC_TIMING,
    McapLogger,
)
from stlstm.runtime.model_file import LoadedModel, load_model
from stlstm.runtime.replay import replay
from stlstm.runtime.runner import InferenceError, StreamingRunner, UnrolledRunner
from stlstm.runtime.sources import DriveSource, FrameSource
from tests.onnx_fixtures import write_mean_model
from tests.runtime_helpers import (
    drain,
    level_frames,
    make_drive,
    offline_outputs,
    ramp_levels,
    unique_channel,
    virtual_sender,
)

DBC = SteeringDbc(DEFAULT_DBC_PATH)
PERMISSIVE = EnvelopeConfig(max_angle_deg=300.0, max_rate_deg_per_s=1e5,
                            stale_after_periods=100.0, recover_after_frames=3)
HALF_LSB = 0.005


@dataclass
class Run:
    summary: RunSummary
    steering: list[dict]  # decoded STEERING_CMD frames received, in order
    status: list[dict]
    log: LogContents
    model: LoadedModel


def run(tmp_path, model_path, source, *, stream: bool = True, envelope=PERMISSIVE,
        runner_cls=None, bus_factory=None, **loop_kw) -> Run:
    channel = unique_channel("loop")
    model = load_model(model_path, SessionConfig(), stream=stream)
    runner = runner_cls(model) if runner_cls else None
    rx = can.Bus(interface="virtual", channel=channel)
    mcap = tmp_path / f"{channel}.mcap"
    factory = bus_factory(channel) if bus_factory else None
    try:
        with virtual_sender(channel, bus_factory=factory) as tx, \
                McapLogger(mcap, LogConfig(path=str(mcap))) as logger, source:
            summary = run_loop(LoopConfig(envelope=envelope, **loop_kw), source, model, tx,
                               logger, runner=runner)
        frames = drain(rx)
    finally:
        rx.shutdown()
    steering = [DBC.decode(m.arbitration_id, m.data) for m in frames
                if m.arbitration_id == DBC.command.frame_id]  # raises on a bad checksum
    status = [DBC.decode(m.arbitration_id, m.data) for m in frames
              if m.arbitration_id == DBC.status.frame_id]
    assert {m.arbitration_id for m in frames} <= DBC.allowed_ids
    return Run(summary, steering, status, read_log(mcap), model)


def assert_counters_continuous(decoded: list[dict]) -> None:
    counters = [int(d["COUNTER"]) for d in decoded]
    assert counters == [(counters[0] + i) % 16 for i in range(len(counters))]


def assert_replay_matches(r: Run) -> None:
    result = replay(r.log, r.model, DBC)
    assert result.ok(1e-4), (result.format(), result.mismatches[:5])
    assert result.frames == r.summary.frames


def commands(r: Run) -> list[dict]:
    return r.log.topic(TOPIC_COMMAND)


def log_text(r: Run) -> str:
    return "\n".join(m.message for m in r.log.topic(TOPIC_LOG))


@pytest.mark.parametrize("stream", [True, False], ids=["streaming", "unrolled"])
def test_synthetic_drive_end_to_end(tmp_path, stream):
    n = 30
    drive = SyntheticDrive(n_frames=n, seed=3)
    frames = [drive.read_frame(i) for i in range(n)]
    path = write_mean_model(tmp_path / "m", stream=True)
    r = run(tmp_path, path, DriveSource([drive.as_drive()], rate_hz=0), stream=stream)

    assert r.summary.runner == ("streaming" if stream else "unrolled")
    assert (r.summary.frames, r.summary.commands, r.summary.dropped) == (n, n, 0)
    assert r.summary.end_reason == "end of source"
    assert len(r.steering) == n and len(r.status) == n  # one command per frame
    assert_counters_continuous(r.steering)
    assert_counters_continuous(r.status)
    assert [int(s["STEER_ACTIVE"]) for s in r.steering] == [0, 0] + [1] * (n - 2)
    offline = offline_outputs(path, r.model.contract, frames)
    got = [s["STEER_ANGLE_CMD"] for s in r.steering[2:]]
    assert got == pytest.approx(offline, abs=HALF_LSB + 1e-4)
    logged = [o["steering_deg"] for o in r.log.topic(TOPIC_MODEL_OUTPUT)[2:]]
    assert logged == pytest.approx(offline, abs=1e-4)
    assert max(offline) - min(offline) > 0.5  # the values really vary with the frames

    counts = {t: len(r.log.topic(t)) for t in (TOPIC_IMAGE, TOPIC_MODEL_INPUT,
              TOPIC_MODEL_OUTPUT, TOPIC_COMMAND, TOPIC_TIMING, TOPIC_STATUS, TOPIC_CAN_TX)}
    assert counts == {TOPIC_IMAGE: n, TOPIC_MODEL_INPUT: n, TOPIC_MODEL_OUTPUT: n,
                      TOPIC_COMMAND: n, TOPIC_TIMING: n, TOPIC_STATUS: n, TOPIC_CAN_TX: 2 * n}
    assert [c["state_name"] for c in commands(r)][1:3] == ["INIT", "ACTIVE"]
    assert_replay_matches(r)

    timings = r.summary.timings
    assert len(timings) == n and all(t.latency_ns > 0 and t.infer_ns > 0 for t in timings)
    assert r.summary.latency_ms(99) >= r.summary.latency_ms(50) > 0


class FreezingDrive(DriveSource):
    """Delivers nothing for ``freeze_s`` before frame ``at`` (a camera that hangs)."""

    def __init__(self, drive, at: int, freeze_s: float, rate_hz: float = 100.0) -> None:
        super().__init__([drive], rate_hz=rate_hz)
        self.at, self.freeze_s = at, freeze_s
        self._until: float | None = None

    def _read_internal(self, timeout_s):
        if self._i == self.at and self.freeze_s > 0:
            self._until = self._until or time.monotonic() + self.freeze_s
            if time.monotonic() < self._until:
                time.sleep(min(timeout_s, self._until - time.monotonic()))
                return None
            self.freeze_s = 0
        return super()._read_internal(timeout_s)


def test_frozen_source_goes_inactive_then_recovers(tmp_path):
    path = write_mean_model(tmp_path / "m", stream=True)
    drive = make_drive(level_frames(ramp_levels(20)))
    envelope = EnvelopeConfig(max_angle_deg=300.0, max_rate_deg_per_s=1e5,
                              stale_after_periods=3.0, recover_after_frames=3)
    r = run(tmp_path, path, FreezingDrive(drive, at=8, freeze_s=0.6), envelope=envelope)
    cmds = commands(r)
    stale = [c for c in cmds if c["kind"] == "stale"]
    assert r.summary.stale_commands == len(stale) >= 3
    assert all(c["active"] == 0 and c["faults"] & Fault.STALE_INPUT for c in stale)
    assert r.summary.frames + r.summary.dropped == 20
    assert len(r.steering) == r.summary.frames + len(stale)
    after = [c for c in cmds if c["kind"] == "frame" and c["frame_index"] >= 8]
    assert [c["state_name"] for c in after[:4]] == ["RECOVERING", "RECOVERING", "ACTIVE",
                                                    "ACTIVE"]
    assert r.steering[-1]["STEER_ACTIVE"] == 1
    assert any(s["FAULTS"] & Fault.STALE_INPUT and s["STATE"] == State.FAULT for s in r.status)
    assert "ACTIVE -> FAULT (faults: STALE_INPUT)" in log_text(r)
    assert "FAULT -> RECOVERING" in log_text(r) and "RECOVERING -> ACTIVE" in log_text(r)
    assert_replay_matches(r)


def test_repeated_timestamps_count_as_stale(tmp_path):
    path = write_mean_model(tmp_path / "m")
    drive = make_drive(level_frames(ramp_levels(10)))
    drive.timestamps_ns[6] = drive.timestamps_ns[5]  # the same frame time again
    r = run(tmp_path, path, DriveSource([drive], rate_hz=0), stream=False)
    cmds = commands(r)
    assert cmds[6]["faults"] & Fault.STALE_INPUT and cmds[6]["active"] == 0
    assert cmds[5]["active"] == 1


def test_nan_model_output_is_inactive_then_recovers(tmp_path):
    path = write_mean_model(tmp_path / "m", "nan.onnx", nan_above=0.6)
    levels = [70] * 10 + [220] * 3 + [70] * 10  # frames 10-12: mean > 0.6 -> NaN
    r = run(tmp_path, path, DriveSource([make_drive(level_frames(levels))], rate_hz=0),
            stream=False)
    cmds = commands(r)
    for c in cmds[10:13]:
        assert c["active"] == 0 and c["faults"] & Fault.NON_FINITE_OUTPUT
        assert c["angle_deg"] is not None  # the held angle, a number on the bus
    assert [o["steering_deg"] for o in r.log.topic(TOPIC_MODEL_OUTPUT)[10:13]] == [None] * 3
    assert [c["state_name"] for c in cmds[13:17]] == ["RECOVERING", "RECOVERING", "ACTIVE",
                                                      "ACTIVE"]
    assert [s["STEER_ACTIVE"] for s in r.steering[9:17]] == [1, 0, 0, 0, 0, 0, 1, 1]
    assert "NON_FINITE_OUTPUT" in log_text(r)
    assert r.summary.fault_steps["NON_FINITE_OUTPUT"] == 3
    assert_replay_matches(r)


class FailingBus(VirtualBus):
    """A real virtual bus whose sends number ``fail_from`` .. ``fail_from + count`` raise."""

    sends = 0

    def __init__(self, channel: str, plan: dict) -> None:
        super().__init__(channel=channel)
        self.plan = plan

    def send(self, msg, timeout=None):
        self.plan["sends"] += 1
        if self.plan["fail_from"] <= self.plan["sends"] < self.plan["fail_from"] + \
                self.plan["count"]:
            raise can.CanOperationError("Transmit buffer full")
        super().send(msg, timeout)


def test_bus_whose_send_raises_is_survived(tmp_path):
    path = write_mean_model(tmp_path / "m")
    plan = {"sends": 0, "fail_from": 11, "count": 2}

    def factory(channel):
        return lambda: FailingBus(channel, plan)

    drive = make_drive(level_frames(ramp_levels(40)), rate_hz=100.0)
    r = run(tmp_path, path, DriveSource([drive]), stream=False, bus_factory=factory)
    assert r.summary.frames + r.summary.dropped == 40  # realtime: drops possible under load
    assert r.summary.can_errors == 2 and r.summary.can_reopens >= 1
    cmds = commands(r)
    assert not all(c["can_sent"] for c in cmds)
    first_bad = next(i for i, c in enumerate(cmds) if c["input_faults"] & Fault.CAN_TX_ERROR)
    assert cmds[first_bad]["active"] == 0 and cmds[first_bad]["state_name"] == "FAULT"
    assert cmds[-1]["active"] == 1  # recovered
    assert_counters_continuous(r.steering)  # a failed send does not advance the counter
    assert len(r.steering) == sum(c["can_sent"] for c in cmds)
    assert "Transmit buffer full" in log_text(r)
    assert any(s["FAULTS"] & Fault.CAN_TX_ERROR for s in r.status)
    assert_replay_matches(r)


class FlakyRunner(StreamingRunner):
    """The real streaming runner, made to fail at chosen frames (head at 8, tail at 14)."""

    def __init__(self, model) -> None:
        super().__init__(model)
        self.calls = {"infer": 0, "after": 0}

    def infer(self, window):
        self.calls["infer"] += 1
        if self.calls["infer"] == 9:
            raise InferenceError("injected head failure")
        return super().infer(window)

    def after_send(self, window):
        self.calls["after"] += 1
        if self.calls["after"] == 14:
            raise InferenceError("injected tail failure")
        super().after_send(window)


def test_inference_errors_are_faults_and_replay_mirrors_the_reset(tmp_path):
    path = write_mean_model(tmp_path / "m", stream=True)
    r = run(tmp_path, path, DriveSource([make_drive(level_frames(ramp_levels(30)))],
                                        rate_hz=0), runner_cls=FlakyRunner)
    cmds = commands(r)
    assert cmds[8]["inference_error"] == "infer" and cmds[8]["active"] == 0
    assert cmds[8]["faults"] & Fault.INFERENCE_ERROR
    tail_failed = next(c for c in cmds if c["inference_error"] == "after_send")
    nxt = cmds[tail_failed["seq"] + 1]
    assert nxt["input_faults"] & Fault.INFERENCE_ERROR and nxt["active"] == 0
    assert cmds[-1]["active"] == 1
    text = log_text(r)
    assert "injected head failure" in text and "injected tail failure" in text
    assert_replay_matches(r)


class SlowRunner(UnrolledRunner):
    """The real unrolled runner, slowed down below the source's rate."""

    def infer(self, window):
        time.sleep(0.03)
        return super().infer(window)


def test_drops_are_counted_when_inference_is_slower_than_the_source(tmp_path):
    path = write_mean_model(tmp_path / "m")
    n = 30
    drive = make_drive(level_frames(ramp_levels(n)), rate_hz=100.0)  # 10 ms per frame
    r = run(tmp_path, path, DriveSource([drive]), stream=False, runner_cls=SlowRunner)
    s = r.summary
    assert s.dropped > 0 and s.frames + s.dropped == n
    statuses = r.log.topic(TOPIC_STATUS)
    assert sum(st["dropped_since_last"] for st in statuses) == s.dropped
    assert statuses[-1]["dropped_total"] == s.dropped == r.status[-1]["DROPPED_FRAMES"]
    assert any(st["faults"] & Fault.FRAMES_DROPPED for st in statuses)
    assert "dropped" in log_text(r)
    processed = [c["frame_index"] for c in commands(r)]
    assert processed == sorted(processed) and processed[-1] == n - 1  # latest frame wins
    assert_replay_matches(r)


@pytest.mark.parametrize("defect", ["corrupt", "wrong size"])
def test_bad_frame_ends_the_run_with_a_clear_error_and_keeps_the_log(tmp_path, defect):
    path = write_mean_model(tmp_path / "m")
    frames = level_frames(ramp_levels(20))

    def read(i):
        if i == 12 and defect == "corrupt":
            raise DataError("rec.h5: frame 12: decompression failed")
        if i == 12:
            return np.zeros((10, 10, 3), np.uint8)
        return frames[i]

    r = run(tmp_path, path, DriveSource([make_drive(frames, read=read)], rate_hz=0),
            stream=False)
    assert r.summary.end_reason == "error" and "frame 12" in str(r.summary.error)
    assert ("decompression failed" if defect == "corrupt" else "expected") in str(r.summary.error)
    assert r.summary.frames == 12
    assert len(r.log.topic(TOPIC_MODEL_INPUT)) == 12 and not r.log.truncated
    last = commands(r)[-1]
    assert last["kind"] == "error" and last["active"] == 0 and last["faults"] & Fault.SOURCE_ERROR
    assert r.steering[-1]["STEER_ACTIVE"] == 0
    assert "frame 12" in log_text(r)


def test_an_unpaced_offline_run_is_never_stale(tmp_path):
    path = write_mean_model(tmp_path / "m")
    envelope = EnvelopeConfig(stale_after_periods=0.01)  # 0.5 ms: any wait would be stale
    source = FreezingDrive(make_drive(level_frames(ramp_levels(6))), 3, 0.2, rate_hz=0)
    r = run(tmp_path, path, source, stream=False, envelope=envelope)
    assert r.summary.stale_commands == 0 and r.summary.frames == 6


class SilentCamera(FrameSource):
    """A live source that never delivers a frame (a camera that does not start)."""

    live = True

    def _read_internal(self, timeout_s):
        time.sleep(timeout_s)  # no frame: None


def test_a_source_that_never_starts_is_stale_after_the_first_frame_timeout(tmp_path):
    path = write_mean_model(tmp_path / "m")
    r = run(tmp_path, path, SilentCamera("silent"), stream=False, duration_s=0.6,
            first_frame_timeout_s=0.2, envelope=EnvelopeConfig(stale_after_periods=1.0))
    assert r.summary.frames == 0 and r.summary.stale_commands >= 3
    assert r.steering and not any(s["STEER_ACTIVE"] for s in r.steering)
    r = run(tmp_path, path, SilentCamera("silent"), stream=False, duration_s=0.3,
            first_frame_timeout_s=5.0, envelope=EnvelopeConfig(stale_after_periods=1.0))
    assert r.summary.stale_commands == 0 and not r.steering  # still starting up


def test_max_frames_and_duration_end_a_run(tmp_path):
    path = write_mean_model(tmp_path / "m")
    drive = make_drive(level_frames(ramp_levels(200), 8, 8), rate_hz=50.0)
    r = run(tmp_path, path, DriveSource([drive], rate_hz=0), stream=False, max_frames=7)
    assert (r.summary.frames, r.summary.end_reason) == (7, "max frames")
    start = time.monotonic()
    r = run(tmp_path, path, DriveSource([drive]), stream=False, duration_s=0.3)
    assert r.summary.end_reason == "duration" and 0 < r.summary.frames < 200
    assert time.monotonic() - start < 3.0


def test_kept_timings_are_bounded(tmp_path, monkeypatch):
    """A long run keeps only the most recent per-frame timings in memory (the MCAP has all)."""
    import stlstm.runtime.loop as loop_module

    monkeypatch.setattr(loop_module, "MAX_KEPT_TIMINGS", 8)
    n = 30
    drive = SyntheticDrive(n_frames=n, seed=5)
    path = write_mean_model(tmp_path / "m", stream=True)
    r = run(tmp_path, path, DriveSource([drive.as_drive()], rate_hz=0))

    assert r.summary.frames == n
    kept = [t.frame_index for t in r.summary.timings]
    assert 4 <= len(kept) <= 8
    assert kept == list(range(n - len(kept), n))  # the newest, in order
    assert len(r.log.topic(TOPIC_TIMING)) == n

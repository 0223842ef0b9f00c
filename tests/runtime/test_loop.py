"""The run end to end on python-can's virtual bus, with faults injected: what reaches the bus.

Every fault test judges the frames an **independent listener** received (a second virtual bus
on the same channel: their send times, taken by python-can when the frame went on the bus, and
their active bit), not the loop's own records; the log is checked beside it. Faults are
injected by wrapping the real components: the source (a stall), the runner (an inference or
tail stall, an error), the log file (a stalled or full disk), the bus (sends failing).

Timing: the test model runs at ``RATE_HZ`` = 2 Hz (a 500 ms period, so a 750 ms deadline at
the default 1.5 periods), and every bound checked is the feature's own bound in periods plus
``SLACK_S`` = 0.6 periods for a loaded machine's scheduling: the shared development VM loses
most of its CPU time to its host at times (steal), which delays any thread, even under
SCHED_FIFO, by up to a few hundred ms. The loop runs its threads under SCHED_FIFO when it may
(``LoopConfig.rt_priority``, as on the car; root here and in CI). Bound + slack stays below
what the faults gave before the control path kept its own clock (a 2.4-period stall was a
2.4-period silence), so each test still tells the two apart. The bounds scale with the
period; ``tools/fault_table.py`` measures the same faults at the shipped model's 20 Hz.
"""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass, field

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus

from stlstm.runtime import loop
from stlstm.runtime.can_tx import CanSender, SteeringDbc
from stlstm.runtime.core.config import (
    DEFAULT_DBC_PATH,
    CanConfig,
    EnvelopeConfig,
    LogConfig,
    LoopConfig,
    SessionConfig,
)
from stlstm.runtime.data.base import DataError
from stlstm.runtime.data.synthetic import SyntheticDrive
from stlstm.runtime.envelope import Fault, State
from stlstm.runtime.hil.faults import GatedFile, StallOnce
from stlstm.runtime.log.reader import LogContents, read_log
from stlstm.runtime.log.writer import (
    TOPIC_CAN_TX,
    TOPIC_COMMAND,
    TOPIC_LOG,
    TOPIC_MODEL_INPUT,
    TOPIC_MODEL_OUTPUT,
    TOPIC_STATUS,
    TOPIC_TIMING,
    McapLogger,
    open_new_file,
)
from stlstm.runtime.loop import RunSummary, run_loop
from stlstm.runtime.model_file import LoadedModel, load_model
from stlstm.runtime.owner.link import OwnerLink, start_in_process_owner
from stlstm.runtime.replay import replay
from stlstm.runtime.runner import InferenceError, StreamingRunner, UnrolledRunner
from stlstm.runtime.sources.files import DriveSource, FrameSource
from tests.onnx_fixtures import write_mean_model
from tests.runtime_helpers import (
    can_use_realtime,
    drain,
    level_frames,
    make_drive,
    offline_outputs,
    ramp_levels,
    unique_channel,
    virtual_sender,
)

DBC = SteeringDbc(DEFAULT_DBC_PATH)
RATE_HZ = 2.0
PERIOD_S = 1.0 / RATE_HZ
DEADLINE_S = 1.5 * PERIOD_S  # the default stale_after_periods
RT = 10 if can_use_realtime() else None
SLACK_S = 0.6 * PERIOD_S
PERMISSIVE = EnvelopeConfig(max_angle_deg=300.0, max_rate_deg_per_s=1e5, recover_after_frames=3)
HALF_LSB = 0.005


@dataclass(frozen=True)
class BusFrame:
    """A frame the listener received: python-can's send time (s, wall clock) and signals."""

    t_s: float
    signals: dict

    @property
    def active(self) -> bool:
        return bool(self.signals["STEER_ACTIVE"])


@dataclass
class Run:
    summary: RunSummary
    steering: list[BusFrame]  # STEERING_CMD frames received, in order
    status: list[BusFrame]
    log: LogContents
    model: LoadedModel
    started_s: float


def model_at(tmp_path, stream: bool = True, **kw):
    return write_mean_model(tmp_path / "m", stream=stream, frame_rate_hz=RATE_HZ, **kw)


def run(
    tmp_path,
    model_path,
    source,
    *,
    stream: bool = True,
    envelope=PERMISSIVE,
    runner_cls=None,
    bus_factory=None,
    opener=None,
    log_config=None,
    stop=None,
    owner_reply_timeout_s=None,
    **loop_kw,
) -> Run:
    channel = unique_channel("loop")
    model = load_model(model_path, SessionConfig(), stream=stream)
    runner = runner_cls(model) if runner_cls else None
    rx = can.Bus(interface="virtual", channel=channel)
    mcap = tmp_path / f"{channel}.mcap"
    factory = bus_factory(channel) if bus_factory else None
    cfg = log_config or LogConfig(path=str(mcap))
    sender: CanSender | OwnerLink
    if owner_reply_timeout_s is None:
        sender = virtual_sender(channel, bus_factory=factory)
    else:  # a bus owner (a thread) holds the bus; the model process waits this long for it
        link = start_in_process_owner(
            DBC,
            factory or (lambda: can.Bus(interface="virtual", channel=channel)),
            CanConfig(),
            envelope,
            1.0 / model.contract.frame_rate_hz,
        )
        link.reply_timeout_s = owner_reply_timeout_s
        sender = link
    try:
        started = time.time()
        with (
            sender as tx,
            McapLogger(
                mcap,
                cfg,
                opener=opener or open_new_file,
                on_error=(lambda m: stop.set()) if stop is not None else None,
            ) as logger,
            source,
        ):
            config = LoopConfig(envelope=envelope, rt_priority=RT, **loop_kw)
            summary = run_loop(config, source, model, tx, logger, stop=stop, runner=runner)
        frames = []
        while (msg := rx.recv(timeout=0)) is not None:
            frames.append(msg)
    finally:
        rx.shutdown()
    assert {m.arbitration_id for m in frames} <= DBC.allowed_ids
    decoded = [
        (m.arbitration_id, BusFrame(m.timestamp, DBC.decode(m.arbitration_id, m.data)))
        for m in frames
    ]  # decode raises on a bad checksum
    steering = [f for i, f in decoded if i == DBC.command.frame_id]
    status = [f for i, f in decoded if i == DBC.status.frame_id]
    return Run(summary, steering, status, read_log(mcap), model, started)


def commands(r: Run, kind: str | None = None) -> list[dict]:
    return [c for c in r.log.topic(TOPIC_COMMAND) if kind is None or c["kind"] == kind]


def log_text(r: Run) -> str:
    return "\n".join(m.message for m in r.log.topic(TOPIC_LOG))


def gaps_s(frames: list[BusFrame]) -> list[float]:
    return [b.t_s - a.t_s for a, b in itertools.pairwise(frames)]


def assert_counters_continuous(frames: list[BusFrame]) -> None:
    counters = [int(f.signals["COUNTER"]) for f in frames]
    assert counters == [(counters[0] + i) % 16 for i in range(len(counters))]


def assert_never_silent(r: Run, bound_s: float = DEADLINE_S + SLACK_S) -> None:
    worst = max(gaps_s(r.steering))
    assert worst <= bound_s, f"{worst * 1e3:.0f} ms without a command (bound {bound_s * 1e3:.0f})"


def assert_ends_disengaged(r: Run) -> None:
    last = r.steering[-2:]
    assert len(last) == 2 and not any(f.active for f in last)
    assert all(f.signals["STATE"] == State.STOPPED for f in r.status[-2:])


def assert_replay_matches(r: Run) -> None:
    result = replay(r.log, r.model, DBC)
    assert result.ok(1e-4), (result.format(), result.mismatches[:5])
    assert result.frames == r.summary.frames


def first_inactive_after(r: Run, t_s: float) -> BusFrame:
    return next(f for f in r.steering if f.t_s >= t_s and not f.active)


# ---------------------------------------------------------------------------- happy path


@pytest.mark.parametrize("stream", [True, False], ids=["streaming", "unrolled"])
def test_synthetic_drive_end_to_end(tmp_path, stream):
    n = 30
    drive = SyntheticDrive(n_frames=n, seed=3)
    frames = [drive.read_frame(i) for i in range(n)]
    path = model_at(tmp_path)
    r = run(tmp_path, path, DriveSource([drive.as_drive()], rate_hz=0), stream=stream)

    assert r.summary.runner == ("streaming" if stream else "unrolled")
    assert (r.summary.frames, r.summary.dropped) == (n, 0)
    assert r.summary.end_reason == "end of source"
    framed = commands(r, "frame")
    assert len(framed) == n and len(r.steering) == r.summary.commands == len(commands(r))
    assert_counters_continuous(r.steering)
    assert_counters_continuous(r.status)
    assert len(r.status) == len(r.steering)  # a status after every command
    assert [c["active"] for c in framed] == [0, 0] + [1] * (n - 2)
    offline = offline_outputs(path, r.model.contract, frames)
    sent = {c["seq"]: c for c in commands(r)}
    angles = [
        s.signals["STEER_ANGLE_CMD"]
        for s, c in zip(r.steering, commands(r), strict=False)
        if c["kind"] == "frame"
    ][2:]
    assert angles == pytest.approx(offline, abs=HALF_LSB + 1e-4)
    logged = [o["steering_deg"] for o in r.log.topic(TOPIC_MODEL_OUTPUT)[2:]]
    assert logged == pytest.approx(offline, abs=1e-4)
    assert max(offline) - min(offline) > 0.5  # the values really vary with the frames
    assert len(r.log.topic(TOPIC_MODEL_INPUT)) == n and len(r.log.topic(TOPIC_TIMING)) == n
    assert len(r.log.topic(TOPIC_CAN_TX)) == len(r.steering) + len(r.status)
    assert all(c["can_sent"] for c in sent.values())
    assert_ends_disengaged(r)
    assert_replay_matches(r)
    timings = r.summary.timings
    assert len(timings) == n and all(t.latency_ns > 0 and t.infer_ns > 0 for t in timings)
    assert r.summary.latency_ms(99) >= r.summary.latency_ms(50) > 0


def test_reports_the_bus_owner_sends_late_are_not_failed_sends_and_replay_agrees(tmp_path):
    """Every report after the model process stopped waiting (a wait of 0): each command is
    with the owner, counted sent; the late report's send time is the rate limit's time base
    before the next decision, so the owner, checking the rate on its own send times, forwards
    every ramp step; the log replays, the late frames matched to the commands they carry."""
    n = 16
    envelope = EnvelopeConfig(max_angle_deg=300.0, max_rate_deg_per_s=0.5, recover_after_frames=3)
    drive = SyntheticDrive(n_frames=n, seed=3)
    source = DriveSource([drive.as_drive()], rate_hz=20)
    r = run(
        tmp_path,
        model_at(tmp_path),
        source,
        envelope=envelope,
        owner_reply_timeout_s=0.0,
        bus_factory=lambda channel: lambda: SlowBus(channel),  # goes out well after the wait
    )

    decided = commands(r)
    assert r.summary.late_reports == 2 * len(decided) and r.summary.can_errors == 0
    assert all(c["can_pending"] and not c["can_sent"] for c in decided)
    # the last frame's command may be superseded at the owner by the end's, right behind it
    # (not waited for): a refusal, so the second end command carries CAN_TX_ERROR; no other
    # (one more tolerated: a report that misses the next decision on a loaded machine leaves
    # the end of the wait as the rate's time base, and the owner may refuse that step)
    running = [c for c in decided if c["kind"] != "end"]
    refused = [c["seq"] for c in running if c["faults"] & Fault.CAN_TX_ERROR]
    tx = r.log.topic(TOPIC_CAN_TX)
    own = [  # the owner's own command frames while the run steered (not its first, its last)
        f
        for f in tx
        if f["id"] == DBC.command.frame_id
        and f["origin"] == "owner"
        and running[0]["t_mono_ns"] < f["t_mono_ns"] < running[-1]["t_mono_ns"]
    ]
    assert len(refused) <= 1 and len(own) <= 1, (refused, len(own))
    assert any(c["faults"] & Fault.RATE_LIMITED for c in running)  # the ramp was limited
    assert sum(c["reported_mono_ns"] is not None for c in decided[1:]) >= len(decided) - 3
    heard_active = sum(f.active for f in r.steering)
    decided_active = sum(c["active"] for c in running)
    # the window filling, the end; and a tolerated refusal costs its recovery's frames
    floor = n - 3 - len(refused) * (envelope.recover_after_frames + 1)
    assert decided_active - 1 <= heard_active <= decided_active and heard_active >= floor
    late = [f for f in r.log.topic(TOPIC_CAN_TX) if f.get("origin") == "late"]
    # each command's frame and status, reported late; but the end's superseded command's and
    # a tolerated refusal's (the owner's own frames in their place)
    assert len(late) >= 2 * (len(decided) - 1 - len(refused))
    assert_ends_disengaged(r)
    assert_replay_matches(r)

    steer = [f for f in late if f["id"] == DBC.command.frame_id]
    steer[n // 2]["data"] = _with_angle(steer[n // 2]["data"], 5.0)
    result = replay(r.log, r.model, DBC)
    assert not result.ok(1.0) and "reported late, but no command" in "\n".join(result.mismatches)


class SlowBus(VirtualBus):
    """A real virtual bus whose command frames take ``DELAY_S`` to send."""

    DELAY_S = 0.005

    def send(self, msg, timeout=None):
        if msg.arbitration_id == DBC.command.frame_id:
            time.sleep(self.DELAY_S)
        super().send(msg, timeout)


def _with_angle(data: list[int], angle_deg: float) -> list[int]:
    signals = DBC.decode(DBC.command.frame_id, bytes(data))
    raw = bytearray(DBC.command.encode({**signals, "STEER_ANGLE_CMD": angle_deg, "CHECKSUM": 0}))
    raw[3] = DBC.checksum(DBC.command.frame_id, bytes(raw))
    return list(raw)


def test_a_source_that_never_starts_gets_inactive_commands_from_the_start(tmp_path):
    class SilentCamera(FrameSource):
        live = True

        def _read_internal(self, timeout_s):
            time.sleep(timeout_s)  # no frame

    path = model_at(tmp_path, stream=False)
    r = run(
        tmp_path,
        path,
        SilentCamera("silent"),
        stream=False,
        duration_s=6 * PERIOD_S,
        first_frame_timeout_s=3 * PERIOD_S,
    )
    assert r.summary.frames == 0 and not any(f.active for f in r.steering)
    assert commands(r)[0]["kind"] == "deadline"  # the bus hears the runtime before any frame
    assert_never_silent(r)
    states = [f.signals["STATE"] for f in r.status]
    assert State.INIT in states and State.FAULT in states  # start-up, then stale
    cmds = commands(r, "deadline")
    t0 = cmds[0]["t_mono_ns"]
    for c in cmds:  # no fault while the camera may still be starting, stale after
        since_s = (c["t_mono_ns"] - t0) / 1e9
        if since_s < 3 * PERIOD_S - SLACK_S:
            assert not c["tick_faults"] & Fault.STALE_INPUT
        elif since_s > 3 * PERIOD_S + DEADLINE_S + SLACK_S:
            assert c["tick_faults"] & Fault.STALE_INPUT
    assert cmds[0]["tick_faults"] == 0 and cmds[-1]["tick_faults"] & Fault.STALE_INPUT
    assert_ends_disengaged(r)


# ---------------------------------------------------------------------------- stalls


def stalling(stage: str, stall_s: float, at: int = 7):
    """The real streaming runner, stalled once (``hil.faults.StallOnce``): in ``stage``
    ("infer" or "tail") of frame ``at``, for ``stall_s``; its ``started``: when."""
    return lambda model: StallOnce(StreamingRunner(model), stage, at, stall_s)


def realtime_drive(n: int = 18) -> DriveSource:
    return DriveSource([make_drive(level_frames(ramp_levels(n)), rate_hz=RATE_HZ)])


@pytest.mark.parametrize("periods", [4.0, 2.4])
def test_an_inference_stall_gives_inactive_commands_on_time_and_never_the_late_result(
    tmp_path, periods
):
    runners = []

    def make(model):
        runners.append(stalling("infer", periods * PERIOD_S)(model))
        return runners[0]

    r = run(tmp_path, model_at(tmp_path), realtime_drive(), runner_cls=make)
    stall_at = runners[0].started
    assert stall_at is not None
    assert_never_silent(r)  # commands kept coming while inference stalled
    before = [f for f in r.steering if f.t_s < stall_at]
    assert before[-1].active  # steering when the stall began
    first = first_inactive_after(r, stall_at)
    assert first.t_s - before[-1].t_s <= DEADLINE_S + SLACK_S
    late = [c for c in commands(r) if c["input_faults"] & Fault.LATE_RESULT]
    assert late and all(c["active"] == 0 for c in late)  # the stalled frame's result
    stalled_until = stall_at + periods * PERIOD_S
    # the frames that came during the stall were dropped: the next window is not consecutive
    gap = [c for c in commands(r, "frame") if c["tick_faults"] & Fault.FRAME_GAP]
    assert gap and all(c["active"] == 0 for c in gap)
    resumed = [f for f in r.steering if f.t_s > stalled_until]
    # active again only after a full window (2 frames) and the recovery (3 good frames)
    assert not any(f.active for f in resumed[:4])
    assert any(f.active for f in resumed)
    assert_ends_disengaged(r)
    assert_replay_matches(r)


def test_a_streaming_tail_stall_gives_inactive_commands_on_time(tmp_path):
    runners = []

    def make(model):
        runners.append(stalling("tail", 4 * PERIOD_S)(model))
        return runners[0]

    r = run(tmp_path, model_at(tmp_path), realtime_drive(), runner_cls=make)
    stall_at = runners[0].started
    assert_never_silent(r)
    missed = [c for c in commands(r, "deadline") if c["tick_faults"] & Fault.DEADLINE_MISSED]
    assert missed and all(c["active"] == 0 for c in missed)
    before = [f for f in r.steering if f.t_s < stall_at]
    assert first_inactive_after(r, stall_at).t_s - before[-1].t_s <= DEADLINE_S + SLACK_S
    assert any(f.active for f in r.steering if f.t_s > stall_at + 4 * PERIOD_S)
    assert_replay_matches(r)


def test_a_slow_tail_waits_for_its_command_and_does_not_delay_the_next(tmp_path):
    """The streaming tail runs once its frame's command is on the bus, and a tail slower than
    usual but done before the next frame (0.6 periods) costs the next frame nothing: its command
    is a fresh, active result, its frame -> CAN far below a period (no wait behind the tail)."""
    stall_s = 0.6 * PERIOD_S
    starts: list[int] = []

    def make(model):
        return StallOnce(
            StreamingRunner(model),
            "tail",
            7,
            stall_s,
            on_start=lambda *_: starts.append(time.monotonic_ns()),
        )

    r = run(tmp_path, model_at(tmp_path), realtime_drive(), runner_cls=make)
    assert len(starts) == 1 and r.summary.dropped == 0
    timings = list(r.summary.timings)
    stalled = next(i for i, t in enumerate(timings) if t.post_ns >= stall_s * 1e9)
    frame_cmds = {c["frame_index"]: c for c in commands(r, "frame")}
    own = frame_cmds[timings[stalled].frame_index]
    assert own["active"] and own["sent_mono_ns"] <= starts[0]  # on the bus before the tail
    after = timings[stalled + 1]
    nxt = frame_cmds[after.frame_index]
    assert after.frame_index == timings[stalled].frame_index + 1
    assert nxt["active"] and not nxt["tick_faults"] and not nxt["input_faults"]
    assert after.latency_ns < 0.5 * PERIOD_S * 1e9  # generous: the frame did not wait a tail
    late = [c for c in commands(r, "deadline") if c["t_mono_ns"] > own["sent_mono_ns"]]
    assert not late[:-1]  # no deadline passed after the stalled frame (but at the very end)
    assert_replay_matches(r)


def test_a_log_write_stall_does_not_touch_the_commands(tmp_path):
    go = threading.Event()
    go.set()
    stalls = []

    class StallDisk(DriveSource):
        def _read_internal(self, timeout_s):
            if self._i == 8 and go.is_set():  # the disk stalls from frame 8, for 2.5 periods
                go.clear()
                stalls.append(time.time())
                threading.Timer(2.5 * PERIOD_S, go.set).start()
            return super()._read_internal(timeout_s)

    source = StallDisk([make_drive(level_frames(ramp_levels(16)), rate_hz=RATE_HZ)])
    r = run(tmp_path, model_at(tmp_path), source, opener=lambda p: GatedFile.open(p, gate=go))
    assert stalls
    assert_never_silent(r)
    during = [f for f in r.steering if stalls[0] <= f.t_s <= stalls[0] + 2.5 * PERIOD_S]
    assert during and all(f.active for f in during)  # steering went on, unaffected
    assert r.summary.log is not None
    assert r.summary.log.error is None and r.summary.log.records == len(commands(r))
    assert_replay_matches(r)


@pytest.mark.parametrize("stop_on_error", [False, True])
def test_a_full_disk_stops_logging_not_steering(tmp_path, stop_on_error):
    mcap = tmp_path / "full.mcap"
    stop = threading.Event() if stop_on_error else None
    cfg = LogConfig(
        path=str(mcap), flush_period_s=0.1, chunk_size_bytes=4096, stop_on_error=stop_on_error
    )
    source = (
        realtime_drive(16)
        if not stop_on_error
        else DriveSource([make_drive(level_frames(ramp_levels(40)))], rate_hz=0)
    )
    r = run(
        tmp_path,
        model_at(tmp_path),
        source,
        opener=lambda p: GatedFile.open(p, space=30_000),
        log_config=cfg,
        stop=stop,
    )
    assert r.summary.log is not None and r.summary.log.error is not None
    assert "No space left" in r.summary.log.error
    assert_never_silent(r)
    assert_ends_disengaged(r)
    assert "finished in place" in r.summary.log.error  # sealed: the standard readers open it
    assert not r.log.truncated and r.log.topic(TOPIC_COMMAND)  # what was written reads back
    if stop_on_error:
        assert r.summary.end_reason == "stopped" and r.summary.frames < 40
    else:
        assert r.summary.end_reason == "end of source"
        assert r.summary.frames + r.summary.dropped == 16
        assert any(f.active for f in r.steering[-10:-2])  # still steering after the error


@pytest.mark.parametrize("periods", [4.0, 1.6])
def test_a_source_stall_gives_an_inactive_command_within_the_deadline(tmp_path, periods):
    stalls: list[float] = []

    class FreezingDrive(DriveSource):
        def _read_internal(self, timeout_s):
            if self._i == 8 and not stalls:
                stalls.append(time.time())
                time.sleep(periods * PERIOD_S)
            return super()._read_internal(timeout_s)

    source = FreezingDrive([make_drive(level_frames(ramp_levels(18)), rate_hz=RATE_HZ)])
    r = run(tmp_path, model_at(tmp_path), source)
    assert_never_silent(r)
    # the source reads ahead: the stall began as frame 7 was handed over, so frame 7's command
    # is the last one of a fresh result
    first = first_inactive_after(r, stalls[0])
    last = r.steering[r.steering.index(first) - 1]
    assert last.active and first.t_s - last.t_s <= DEADLINE_S + SLACK_S
    stale = [c for c in commands(r, "deadline") if c["tick_faults"] & Fault.STALE_INPUT]
    assert stale and all(c["active"] == 0 for c in stale)
    assert any(f.active for f in r.steering if f.t_s > stalls[0] + periods * PERIOD_S)
    assert_replay_matches(r)


def test_a_source_stall_while_the_tail_runs_is_stale_input_not_a_missed_deadline(tmp_path):
    """The camera unplugged just as the last frame's tail (its post-send work) stalls: no frame
    is being worked on nor waiting, so the deadline's inactive commands say STALE_INPUT, not
    DEADLINE_MISSED (the VM's camera-unplug test saw the tail counted as busy)."""
    stalls: list[float] = []

    def make(model):
        return stalling("tail", 4 * PERIOD_S)(model)  # frame 7's tail

    class FreezingDrive(DriveSource):
        def _read_internal(self, timeout_s):
            if self._i == 8 and not stalls:  # read right after frame 7 was handed over
                stalls.append(time.time())
                time.sleep(6 * PERIOD_S)
            return super()._read_internal(timeout_s)

    source = FreezingDrive([make_drive(level_frames(ramp_levels(18)), rate_hz=RATE_HZ)])
    r = run(tmp_path, model_at(tmp_path), source, runner_cls=make)
    assert_never_silent(r)
    deadline = commands(r, "deadline")
    stale = [c for c in deadline if c["tick_faults"] & Fault.STALE_INPUT]
    assert stale and all(c["active"] == 0 for c in stale)
    assert not [c for c in deadline if c["tick_faults"] & Fault.DEADLINE_MISSED]
    assert_ends_disengaged(r)


# ---------------------------------------------------------------------------- exits


class ExplodingRunner(UnrolledRunner):
    """A bug (not an InferenceError) at frame 6."""

    calls = 0

    def infer(self, window):
        self.calls += 1
        if self.calls == 6:
            raise RuntimeError("a bug in the runner")
        return super().infer(window)


@pytest.mark.parametrize("how", ["end of source", "max frames", "duration", "stop", "bug"])
def test_every_way_out_leaves_the_bus_disengaged(tmp_path, how):
    path = model_at(tmp_path, stream=False)
    n = 40 if how in ("duration", "stop") else 12
    paced = how in ("duration", "stop")
    source = DriveSource(
        [make_drive(level_frames(ramp_levels(n)), rate_hz=RATE_HZ)], rate_hz=None if paced else 0
    )
    stop = threading.Event()
    kw = (
        {"max_frames": 8}
        if how == "max frames"
        else {"duration_s": 8 * PERIOD_S}
        if how == "duration"
        else {}
    )
    if how == "stop":
        threading.Timer(8 * PERIOD_S, stop.set).start()
    r = run(
        tmp_path,
        path,
        source,
        stream=False,
        stop=stop,
        runner_cls=ExplodingRunner if how == "bug" else None,
        **kw,
    )
    expected = {"bug": "error", "stop": "stopped"}.get(how, how)
    assert r.summary.end_reason == expected
    if how == "bug":
        assert "a bug in the runner" in str(r.summary.error) and "a bug in the runner" in log_text(
            r
        )
    else:
        assert any(f.active for f in r.steering)  # it was steering
    assert_ends_disengaged(r)
    ends = commands(r, "end")
    assert len(ends) == 2 and all(c["state_name"] == "STOPPED" for c in ends)


def test_a_second_ctrl_c_during_the_last_commands_does_not_cut_them_short(tmp_path, monkeypatch):
    # stlstm-run's second SIGINT raises KeyboardInterrupt in the control thread; arriving
    # between the two STOPPED commands it used to leave the bus with only one
    waits = []

    def interrupted_once(self: loop._ControlLoop) -> None:
        waits.append(1)
        if len(waits) == 1:
            raise KeyboardInterrupt
        time.sleep(self.period_s)

    monkeypatch.setattr(loop._ControlLoop, "_between_end_commands", interrupted_once)
    model = load_model(model_at(tmp_path, stream=False), SessionConfig(), stream=False)
    source = DriveSource([make_drive(level_frames(ramp_levels(12)), rate_hz=RATE_HZ)], rate_hz=0)
    channel = unique_channel("loop")
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        with virtual_sender(channel) as tx, source, pytest.raises(KeyboardInterrupt):
            run_loop(
                LoopConfig(envelope=PERMISSIVE, rt_priority=RT, max_frames=8), source, model, tx
            )
        frames = [(m.arbitration_id, DBC.decode(m.arbitration_id, m.data)) for m in drain(rx)]
    finally:
        rx.shutdown()
    steering = [f for i, f in frames if i == DBC.command.frame_id]
    status = [f for i, f in frames if i == DBC.status.frame_id]
    assert len(waits) == 2  # interrupted, then the period waited again
    assert any(f["STEER_ACTIVE"] for f in steering)  # it was steering
    assert [f["STEER_ACTIVE"] for f in steering[-2:]] == [0, 0]
    assert [f["STATE"] for f in status[-2:]] == [State.STOPPED, State.STOPPED]
    assert [f["STATE"] for f in status[-3:]].count(State.STOPPED) == 2


@pytest.mark.parametrize("defect", ["corrupt", "wrong size"])
def test_a_bad_frame_ends_the_run_disengaged_with_the_error_and_the_log(tmp_path, defect):
    frames = level_frames(ramp_levels(20))

    def read(i):
        if i == 12 and defect == "corrupt":
            raise DataError("rec.h5: frame 12: decompression failed")
        if i == 12:
            return np.zeros((10, 10, 3), np.uint8)
        return frames[i]

    source = DriveSource([make_drive(frames, read=read)], rate_hz=0)
    r = run(tmp_path, model_at(tmp_path, stream=False), source, stream=False)
    assert r.summary.end_reason == "error" and "frame 12" in str(r.summary.error)
    assert ("decompression failed" if defect == "corrupt" else "expected") in str(r.summary.error)
    assert r.summary.frames == 12 and len(r.log.topic(TOPIC_MODEL_INPUT)) == 12
    assert not r.log.truncated
    err = commands(r, "error")
    assert len(err) == 1 and err[0]["active"] == 0 and err[0]["faults"] & Fault.SOURCE_ERROR
    assert_ends_disengaged(r)
    assert "frame 12" in log_text(r)


# ---------------------------------------------------------------------------- the bus


@dataclass
class Outage:
    """When the bus is down (``down`` set) and when it came back (wall clock)."""

    down: threading.Event = field(default_factory=threading.Event)
    up_at: float | None = None


class FailingBus(VirtualBus):
    """A real virtual bus whose sends fail while ``plan.down`` is set (a bus outage)."""

    def __init__(self, channel: str, plan: Outage) -> None:
        super().__init__(channel=channel)
        self.plan = plan

    def send(self, msg, timeout=None):
        if self.plan.down.is_set():
            raise can.CanOperationError("Network is down")
        super().send(msg, timeout)


def test_a_can_outage_is_survived_and_commands_are_back_soon_after(tmp_path):
    plan = Outage()

    class OutageDrive(DriveSource):
        def _read_internal(self, timeout_s):
            if self._i == 8 and plan.up_at is None:
                plan.down.set()
                plan.up_at = -1.0

                def up():
                    plan.up_at = time.time()
                    plan.down.clear()

                threading.Timer(2.5 * PERIOD_S, up).start()
            return super()._read_internal(timeout_s)

    def factory(channel):
        return lambda: FailingBus(channel, plan)

    source = OutageDrive([make_drive(level_frames(ramp_levels(18)), rate_hz=RATE_HZ)])
    r = run(tmp_path, model_at(tmp_path), source, bus_factory=factory)
    assert r.summary.can_errors >= 1 and r.summary.can_reopens >= 1
    up_at = plan.up_at
    assert up_at is not None and up_at > 0
    back = next(f for f in r.steering if f.t_s >= up_at)
    # the reopen backoff is capped at 100 ms and a retry is a command of its own: back within
    # 200 ms of the bus being usable (whatever the frame rate), plus the scheduler's slack
    assert back.t_s - up_at <= 0.2 + SLACK_S
    assert not back.active and back.signals  # the first one back reports the fault, inactive
    assert any(s.signals["FAULTS"] & Fault.CAN_TX_ERROR for s in r.status)
    assert any(f.active for f in r.steering if f.t_s > up_at)  # recovered
    assert_counters_continuous(r.steering)  # a failed send does not advance the counter
    # a retry before the command deadline is the bus's fault, not the input's: CAN_TX_ERROR
    # (inactive), never STALE_INPUT
    cmds = commands(r)
    retries = [
        b
        for a, b in itertools.pairwise(cmds)
        if b["kind"] == "deadline" and b["t_mono_ns"] - a["t_mono_ns"] < 0.9 * DEADLINE_S * 1e9
    ]
    assert retries, [(c["kind"], c["t_mono_ns"]) for c in cmds]
    assert all(not c["tick_faults"] & Fault.STALE_INPUT for c in retries), retries
    assert all(c["faults"] & Fault.CAN_TX_ERROR and not c["active"] for c in retries), retries
    assert "Network is down" in log_text(r)
    assert_replay_matches(r)


def test_the_rate_limit_holds_in_bus_time_however_fast_the_source(tmp_path):
    levels = [60, 200] * 20  # the output jumps by ~37 deg every frame
    env = EnvelopeConfig(max_angle_deg=300.0, max_rate_deg_per_s=150.0, recover_after_frames=1)
    r = run(
        tmp_path,
        model_at(tmp_path),
        DriveSource([make_drive(level_frames(levels), rate_hz=RATE_HZ)], rate_hz=0),
        envelope=env,
    )
    active = [f for f in r.steering if f.active]
    assert len(active) > 10
    for a, b in itertools.pairwise(active):
        moved = abs(b.signals["STEER_ANGLE_CMD"] - a.signals["STEER_ANGLE_CMD"])
        # 150 deg/s against the bus times of the two frames; one LSB, and 2 ms of the gap
        # between deciding and sending, allowed
        assert moved <= 150.0 * (b.t_s - a.t_s + 0.002) + 2 * HALF_LSB, (moved, b.t_s - a.t_s)
    assert_replay_matches(r)


def test_a_recording_slower_than_the_model_is_never_run_as_consecutive(tmp_path):
    drive = make_drive(level_frames(ramp_levels(10)), rate_hz=1.0)  # 1 fps, played at 5 Hz
    r = run(tmp_path, model_at(tmp_path), DriveSource([drive], rate_hz=RATE_HZ))
    assert not any(f.active for f in r.steering)
    assert all(c["tick_faults"] & Fault.FRAME_GAP for c in commands(r, "frame")[1:])
    assert "not consecutive" in log_text(r)


# ---------------------------------------------------------------------------- model faults


def test_nan_model_output_is_inactive_then_recovers(tmp_path):
    path = model_at(tmp_path, stream=False, name="nan.onnx", nan_above=0.6)
    levels = [70] * 10 + [220] * 3 + [70] * 10  # frames 10-12: mean > 0.6 -> NaN
    r = run(
        tmp_path, path, DriveSource([make_drive(level_frames(levels))], rate_hz=0), stream=False
    )
    cmds = commands(r, "frame")
    for c in cmds[10:13]:
        assert c["active"] == 0 and c["faults"] & Fault.NON_FINITE_OUTPUT
        assert c["angle_deg"] is not None  # the held angle, a number on the bus
    assert [o["steering_deg"] for o in r.log.topic(TOPIC_MODEL_OUTPUT)[10:13]] == [None] * 3
    assert [c["state_name"] for c in cmds[13:17]] == [
        "RECOVERING",
        "RECOVERING",
        "ACTIVE",
        "ACTIVE",
    ]
    assert "NON_FINITE_OUTPUT" in log_text(r)
    assert r.summary.fault_steps["NON_FINITE_OUTPUT"] == 3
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
    r = run(
        tmp_path,
        model_at(tmp_path),
        DriveSource([make_drive(level_frames(ramp_levels(30)))], rate_hz=0),
        runner_cls=FlakyRunner,
    )
    cmds = commands(r, "frame")
    assert cmds[8]["inference_error"] == "infer" and cmds[8]["active"] == 0
    assert cmds[8]["faults"] & Fault.INFERENCE_ERROR
    after = next(c for c in cmds if c["tail_failed_before"])
    assert after["input_faults"] & Fault.INFERENCE_ERROR and after["active"] == 0
    assert cmds[-1]["active"] == 1
    text = log_text(r)
    assert "injected head failure" in text and "injected tail failure" in text
    assert_replay_matches(r)


class SlowRunner(UnrolledRunner):
    """The real unrolled runner, slower than the source's rate."""

    def infer(self, window):
        time.sleep(1.4 * PERIOD_S)
        return super().infer(window)


def test_dropped_frames_are_counted_and_never_run_as_a_window(tmp_path):
    n = 10
    r = run(
        tmp_path,
        model_at(tmp_path, stream=False),
        realtime_drive(n),
        stream=False,
        runner_cls=SlowRunner,
    )
    s = r.summary
    assert s.dropped > 0 and s.frames + s.dropped == n
    statuses = r.log.topic(TOPIC_STATUS)
    assert statuses[-1]["dropped_total"] == s.dropped
    assert any(st["faults"] & Fault.FRAMES_DROPPED for st in statuses)
    for c in commands(r, "frame"):  # a frame after a drop restarts the window: never active
        if c["dropped_since_last"]:
            assert c["tick_faults"] & Fault.FRAME_GAP and c["active"] == 0
    assert not any(f.active for f in r.steering)  # too slow for a consecutive window
    assert_never_silent(r)
    assert_replay_matches(r)


def test_repeated_timestamps_count_as_stale(tmp_path):
    drive = make_drive(level_frames(ramp_levels(10)))
    drive.timestamps_ns[6] = drive.timestamps_ns[5]  # the same frame time again
    r = run(
        tmp_path, model_at(tmp_path, stream=False), DriveSource([drive], rate_hz=0), stream=False
    )
    cmds = commands(r, "frame")
    assert cmds[6]["faults"] & Fault.STALE_INPUT and cmds[6]["active"] == 0
    assert cmds[5]["active"] == 1
    assert_replay_matches(r)


def test_the_timing_ring_keeps_the_newest_in_order_and_allocates_nothing_per_frame():
    import tracemalloc

    from stlstm.runtime.steps import StepTimings, TimingRing

    ring = TimingRing(5)
    for i in range(3):
        ring.append(StepTimings(frame_index=i, latency_ns=10 * i))
    assert [t.frame_index for t in ring] == [0, 1, 2] and len(ring) == 3
    for i in range(3, 12):
        ring.append(StepTimings(frame_index=i, latency_ns=10 * i))
    assert len(ring) == 5 and [t.frame_index for t in ring] == [7, 8, 9, 10, 11]
    assert ring.column("latency_ns").tolist() == [70, 80, 90, 100, 110]
    assert ring[-1] == StepTimings(frame_index=11, latency_ns=110)
    assert [t.frame_index for t in ring[2:]] == [9, 10, 11]

    big = TimingRing(1000)
    for i in range(1000):  # filled once: every later append reuses a row
        big.append(StepTimings(frame_index=i))
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for i in range(20_000):
            big.append(StepTimings(frame_index=i, latency_ns=i))
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert grown < 10_000, grown  # a list of StepTimings would hold ~3 MB more


def test_kept_timings_are_bounded(tmp_path, monkeypatch):
    """A long run keeps only the most recent per-frame timings in memory (the MCAP has all)."""
    import stlstm.runtime.loop as loop_module

    monkeypatch.setattr(loop_module, "MAX_KEPT_TIMINGS", 8)
    n = 30
    drive = SyntheticDrive(n_frames=n, seed=5)
    r = run(tmp_path, model_at(tmp_path), DriveSource([drive.as_drive()], rate_hz=0))
    assert r.summary.frames == n
    kept = [t.frame_index for t in r.summary.timings]
    assert 4 <= len(kept) <= 8
    assert kept == list(range(n - len(kept), n))  # the newest, in order
    assert len(r.log.topic(TOPIC_TIMING)) == n

"""The checks of ``stlstm-hil``: what the bench saw on the bus and in the run's log, judged.

Each ``check_*`` function reads one :class:`Analysis` (the bench configuration, its timeline of
faults, the frames received from the bus, the run's MCAP log) and returns one :class:`Check`
(PASS, FAIL or SKIP, a one-line detail, the numbers). :func:`analyse` decodes the bus frames
with the DBC once and runs them all. What they check: only DBC IDs on the bus; checksums;
counter continuity per ID; one status after each command, consistent with it; command rate;
frame→CAN time (frame capture in the runtime to reception by the bench); the bus frames equal
the logged ones; the model outputs equal offline inference (onnxruntime, the unrolled graph, on
the logged frames) and the commands equal the safety envelope replayed over them
(``stlstm-replay``'s machinery); the runtime survived the bus going down and resumed; the stall
gave inactive commands within the promised time (``stale_periods`` frame periods: the command
deadline) and the runtime recovered; inference and log stalls injected inside the runtime gave
inactive commands within the deadline (inference) or none at all (log); a SIGTERM or the end of
the recording ended with two inactive STOPPED commands; the bench noticed the silence after
the kill; the log lost no more than its flush period.

The bench itself (recording, bus monitor, fault scenario, report, CLI) is
``stlstm.runtime.hil``; times are monotonic ns, as there.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import signal
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ..can_tx import COUNTER_MODULO, ChecksumError, SteeringDbc
from ..core.config import CanConfig, LogConfig, SessionConfig
from ..core.contract import ContractError, ModelContract
from ..core.dbc_names import (
    ACTIVE_SIGNAL,
    ANGLE_SIGNAL,
    COMMAND_MESSAGE,
    COUNTER_SIGNAL,
    FAULTS_EXT_SIGNAL,
    FAULTS_SIGNAL,
    STATE_SIGNAL,
    STATUS_MESSAGE,
)
from ..envelope import HARD_FAULTS, Fault, State
from ..log.reader import LogContents, raw_image_array
from ..log.writer import (
    METADATA_MODEL,
    TOPIC_CAN_TX,
    TOPIC_COMMAND,
    TOPIC_MODEL_INPUT,
    TOPIC_MODEL_OUTPUT,
    TOPIC_TIMING,
)
from ..model_file import load_model
from ..replay import REPORTED_LATE_MATCH_DEG, ReplayError, replay
from ..session import ModelFileError, build_session

if TYPE_CHECKING:  # the bench's plain records (hil imports this module, not the reverse)
    from .harness import HilConfig, Recording, RxFrame, Silence, Timeline

PASS, FAIL, SKIP = "PASS", "FAIL", "SKIP"


@dataclass
class Check:
    """One line of the report."""

    name: str
    status: str  # PASS | FAIL | SKIP
    detail: str
    values: dict[str, Any] = field(default_factory=dict)


@dataclass
class BusStep:
    """A steering command seen on the bus, its decoded signals, and the status after it."""

    t_ns: int
    data: bytes
    signals: dict[str, float]
    status_t_ns: int | None = None
    status: dict[str, float] | None = None

    @property
    def active(self) -> bool:
        return bool(self.signals[ACTIVE_SIGNAL])

    @property
    def faults(self) -> Fault:
        if not self.status:
            return Fault.NONE
        return Fault(
            int(self.status[FAULTS_SIGNAL]) | int(self.status.get(FAULTS_EXT_SIGNAL, 0)) << 8
        )

    @property
    def state(self) -> int | None:
        return int(self.status[STATE_SIGNAL]) if self.status else None


@dataclass
class Analysis:
    """Everything the checks read, decoded once."""

    config: HilConfig
    contract: ModelContract
    dbc: SteeringDbc
    timeline: Timeline
    recording: Recording
    frames: list[RxFrame]  # every frame the bench received, in order
    silences: list[Silence]  # gaps without a steering command the bench noticed
    log: LogContents
    log_complete: bool
    steps: list[BusStep] = field(default_factory=list)
    bad_checksums: list[str] = field(default_factory=list)
    unknown_ids: list[int] = field(default_factory=list)
    orphan_statuses: int = 0
    runtime_log_tail: str = ""

    @property
    def period_s(self) -> float:
        return 1.0 / self.contract.frame_rate_hz

    def decode_bus(self) -> None:
        cmd_id, status_id = self.dbc.command.frame_id, self.dbc.status.frame_id
        for frame in self.frames:
            if frame.is_extended or frame.arbitration_id not in self.dbc.allowed_ids:
                self.unknown_ids.append(frame.arbitration_id)
                continue
            try:
                signals = self.dbc.decode(frame.arbitration_id, frame.data)
            except ChecksumError as exc:
                self.bad_checksums.append(str(exc))
                continue
            if frame.arbitration_id == cmd_id:
                self.steps.append(BusStep(frame.t_ns, frame.data, signals))
            elif frame.arbitration_id == status_id:
                if self.steps and self.steps[-1].status is None:
                    self.steps[-1].status, self.steps[-1].status_t_ns = signals, frame.t_ns
                else:
                    self.orphan_statuses += 1

    def between(self, start_ns: int | None, end_ns: int | None) -> list[BusStep]:
        return [
            s
            for s in self.steps
            if (start_ns is None or s.t_ns >= start_ns) and (end_ns is None or s.t_ns < end_ns)
        ]


def _nth(index: int | None) -> str:
    return "(never)" if index is None else str(index + 1)


def check_startup(a: Analysis) -> Check:
    t = a.timeline
    if t.first_command_ns is None:
        return Check(
            "startup",
            FAIL,
            f"no steering command within {a.config.startup_timeout_s:.0f}"
            f" s of starting stlstm-run (exit {t.runtime_rc}); runtime.log ends: "
            f"{a.runtime_log_tail or '(empty)'}",
        )
    s = (t.first_command_ns - t.spawn_ns) / 1e9
    return Check(
        "startup", PASS, f"first command {s:.1f} s after starting stlstm-run", {"startup_s": s}
    )


def check_frames(a: Analysis) -> Check:
    problems = []
    if a.unknown_ids:
        ids = ", ".join(sorted({f"0x{i:X}" for i in a.unknown_ids}))
        problems.append(f"{len(a.unknown_ids)} frames with IDs not in the DBC ({ids})")
    if a.bad_checksums:
        problems.append(f"{len(a.bad_checksums)} bad checksums (first: {a.bad_checksums[0]})")
    n = len(a.frames)
    values = {"frames": n, "unknown_ids": len(a.unknown_ids), "bad_checksums": len(a.bad_checksums)}
    if problems or not n:
        return Check("ids_and_checksums", FAIL, "; ".join(problems) or "no frame", values)
    return Check("ids_and_checksums", PASS, f"{n} frames, all DBC IDs, all CRC-8 valid", values)


def check_counters(a: Analysis) -> Check:
    breaks = []
    for name, seq in (
        (COMMAND_MESSAGE, [s.signals for s in a.steps]),
        (STATUS_MESSAGE, [s.status for s in a.steps if s.status]),
    ):
        counters = [int(sig[COUNTER_SIGNAL]) for sig in seq]
        for i in range(1, len(counters)):
            if counters[i] != (counters[i - 1] + 1) % COUNTER_MODULO:
                breaks.append(f"{name} #{i}: {counters[i]} after {counters[i - 1]}")
    values = {"commands": len(a.steps), "breaks": len(breaks)}
    if breaks or not a.steps:
        return Check("counters", FAIL, "; ".join(breaks[:3]) or "no command", values)
    return Check(
        "counters",
        PASS,
        f"continuous mod {COUNTER_MODULO} over {len(a.steps)} commands "
        "and their statuses, bus fault included",
        values,
    )


def check_status(a: Analysis) -> Check:
    """A status after every command (but where the bus went down between the two)."""
    t = a.timeline
    window = (
        (t.bus_down_ns - int(a.period_s * 1e9), t.bus_up_ns)
        if t.bus_down_ns is not None and t.bus_up_ns is not None
        else None
    )
    missing = sum(
        1
        for s in a.steps[:-1]
        if s.status is None and not (window and window[0] <= s.t_ns <= window[1])
    )
    inconsistent = [
        i
        for i, s in enumerate(a.steps)
        if s.status is not None and s.active != (int(s.status[STATE_SIGNAL]) == State.ACTIVE)
    ]
    states = sorted({State(int(s.status[STATE_SIGNAL])).name for s in a.steps if s.status})
    values = {
        "missing": missing,
        "orphans": a.orphan_statuses,
        "inconsistent": len(inconsistent),
        "states_seen": states,
    }
    if missing or a.orphan_statuses or inconsistent:
        return Check(
            "status_messages",
            FAIL,
            f"{missing} commands without a status, "
            f"{a.orphan_statuses} statuses without a command, {len(inconsistent)} with "
            f"STATE contradicting STEER_ACTIVE",
            values,
        )
    return Check(
        "status_messages",
        PASS,
        f"one status after every command, STATE agrees with "
        f"STEER_ACTIVE; states seen: {', '.join(states)}",
        values,
    )


def check_rate(a: Analysis) -> Check:
    def steady(step: BusStep) -> bool:
        return step.active and not step.faults & HARD_FAULTS

    gaps = [
        (b.t_ns - p.t_ns) / 1e9
        for p, b in zip(a.steps, a.steps[1:], strict=False)
        if steady(p) and steady(b)
    ]
    if len(gaps) < 5:
        return Check("command_rate", FAIL, f"only {len(gaps)} intervals between steady commands")
    rate = 1.0 / float(np.median(gaps))
    want = a.contract.frame_rate_hz
    ok = abs(rate / want - 1.0) <= a.config.rate_tolerance
    values = {
        "rate_hz": rate,
        "expected_hz": want,
        "intervals": len(gaps),
        "interval_p99_ms": float(np.percentile(gaps, 99)) * 1e3,
    }
    return Check(
        "command_rate",
        PASS if ok else FAIL,
        f"{rate:.2f} Hz (median of {len(gaps)} "
        f"intervals), model {want:g} Hz, tolerance {a.config.rate_tolerance:.0%}",
        values,
    )


def frame_commands(a: Analysis) -> list[tuple[BusStep, dict]]:
    """Each command frame heard on the bus with the decided command it carries, in order: the
    log's /can/tx command frames are the bus's (``check_bus_equals_log``); one of origin
    "command" carries the next command logged as sent, one reported "late" the next command
    not logged as sent that it matches (as ``stlstm-replay``), the bus owner's own none."""
    commands = a.log.topic(TOPIC_COMMAND)
    sent = iter([c for c in commands if c["can_sent"]])
    pending = [c for c in commands if not c["can_sent"]]
    tx = [f for f in a.log.topic(TOPIC_CAN_TX) if f["id"] == a.dbc.command.frame_id]
    out: list[tuple[BusStep, dict]] = []
    for step, frame in zip(a.steps, tx, strict=False):
        origin = frame.get("origin", "command")
        cmd: dict | None = None
        if origin == "command":
            cmd = next(sent, None)
        elif origin == "late":
            angle, active = step.signals[ANGLE_SIGNAL], int(step.signals[ACTIVE_SIGNAL])
            while pending and cmd is None:
                c = pending.pop(0)
                off = abs(c["angle_deg"] - angle) if c["angle_deg"] is not None else math.inf
                near = off <= REPORTED_LATE_MATCH_DEG
                cmd = c if near and int(c["active"]) == active else None
        if cmd is not None:
            out.append((step, cmd))
    return out


def check_latency(a: Analysis) -> Check:
    """Frame capture (runtime) -> bench reception, per frame command (the bus frame that
    carried it, ``frame_commands``), the capture time from the log.

    A result the runtime judged late (``LATE_RESULT``: older than its latency budget when its
    command was due, e.g. the injected inference stall's) was sent inactive by design: counted
    apart, not in the percentiles; an *active* command later than the budget fails."""
    timing = {t["seq"]: t for t in a.log.topic(TOPIC_TIMING)}
    latencies, reported, late, active_late = [], [], 0, []
    budget = a.config.max_latency_ms or a.period_s * 1e3
    for step, cmd in frame_commands(a):
        if cmd["kind"] != "frame" or cmd["seq"] not in timing or not cmd["capture_ns"]:
            continue
        latency_ms = (step.t_ns - cmd["capture_ns"]) / 1e6
        if cmd["input_faults"] & Fault.LATE_RESULT:
            late += 1
            continue
        if step.active and latency_ms > budget:
            active_late.append(latency_ms)
        latencies.append(latency_ms)
        reported.append(timing[cmd["seq"]]["latency_ms"])
    if not latencies:
        return Check("frame_to_can", FAIL, "no frame step both logged and seen on the bus")
    p50, p99, worst = (float(np.percentile(latencies, q)) for q in (50, 99, 100))
    values = {
        "p50_ms": p50,
        "p99_ms": p99,
        "max_ms": worst,
        "budget_ms": budget,
        "runtime_p50_ms": float(np.median(reported)),
        "frames": len(latencies),
        "late_results": late,
        "active_beyond_budget": len(active_late),
    }
    ok = p99 <= budget and not active_late
    return Check(
        "frame_to_can",
        PASS if ok else FAIL,
        f"p50 {p50:.1f} ms, p99 {p99:.1f} ms, max {worst:.1f} ms (budget {budget:.0f} "
        f"ms; runtime's own p50 {values['runtime_p50_ms']:.1f} ms); {late} late "
        f"results sent inactive, {len(active_late)} active beyond the budget",
        values,
    )


def _owner_frames_after_log(a: Analysis, extra: list[RxFrame]) -> int:
    """How many frames after the log's last are the bus owner's own goodbye, or 0: inactive
    commands, each status beside them saying STOPPED or ``Fault.BUS_OWNER`` (the owner's STOPPED
    x2 when the model process has closed the channel, so after the log is finished)."""
    for frame in extra:
        try:
            signals = a.dbc.decode(frame.arbitration_id, frame.data)
        except (ChecksumError, ValueError, KeyError):
            return 0
        if frame.arbitration_id == a.dbc.command.frame_id:
            if signals[ACTIVE_SIGNAL]:
                return 0
        elif frame.arbitration_id == a.dbc.status.frame_id:
            faults = int(signals[FAULTS_SIGNAL]) | int(signals.get(FAULTS_EXT_SIGNAL, 0)) << 8
            if int(signals[STATE_SIGNAL]) != State.STOPPED and not faults & Fault.BUS_OWNER:
                return 0
        else:
            return 0
    return len(extra)


def check_bus_equals_log(a: Analysis) -> Check:
    logged = [(f["id"], bytes(f["data"])) for f in a.log.topic(TOPIC_CAN_TX)]
    seen = [(f.arbitration_id, f.data) for f in a.frames]
    n = len(logged)
    values: dict[str, Any] = {"logged": n, "on_bus": len(seen), "log_complete": a.log_complete}
    if n == 0:
        return Check("bus_equals_log", FAIL, "the log has no /can/tx frame", values)
    if seen[:n] != logged:
        first = next(
            (i for i, (x, y) in enumerate(zip(seen, logged, strict=False)) if x != y), len(seen)
        )
        return Check(
            "bus_equals_log", FAIL, f"bus and /can/tx differ from frame {first} on", values
        )
    lost_s = 0.0
    if len(seen) > n:
        last_logged_ns = a.frames[n - 1].t_ns
        lost_s = (a.frames[-1].t_ns - last_logged_ns) / 1e9
    allowed_s = LogConfig().flush_period_s + 2 * a.period_s + a.config.slack_s
    values.update(lost_s=lost_s, allowed_lost_s=allowed_s)
    owner_tail = _owner_frames_after_log(a, a.frames[n:])
    values["owner_frames_after_log"] = owner_tail
    if a.log_complete and len(seen) != n + owner_tail:
        return Check(
            "bus_equals_log",
            FAIL,
            f"log complete but {len(seen) - n} bus frames are not in it",
            values,
        )
    ok = lost_s <= allowed_s
    tail = (
        "log finished"
        if a.log_complete
        else (
            f"log cut by the kill: last {len(seen) - n} frames ({lost_s:.2f} s) not logged, "
            f"allowed {allowed_s:.2f} s"
        )
    )
    return Check(
        "bus_equals_log",
        PASS if ok else FAIL,
        f"{n} frames byte-identical on the bus and in /can/tx; {tail}",
        values,
    )


def check_offline(a: Analysis) -> Check:
    """The logged outputs against onnxruntime on the logged frames, then the replay."""
    outputs = a.log.topic(TOPIC_MODEL_OUTPUT)
    frames = [raw_image_array(m) for m in a.log.topic(TOPIC_MODEL_INPUT)][: len(outputs)]
    c = a.contract
    session = build_session(a.config.model_path, SessionConfig(intra_op_threads=1))
    worst, compared = 0.0, 0
    for j in range(c.clip_len - 1, len(frames)):
        if not outputs[j]["valid"] or outputs[j]["steering_deg"] is None:
            continue
        clip = np.stack(frames[j - c.clip_len + 1 : j + 1])[None]
        ref = float(session.run([c.output_name], {c.input_name: clip})[0].reshape(-1)[0])
        worst = max(worst, abs(ref - outputs[j]["steering_deg"]))
        compared += 1
    runner = a.log.metadata.get(METADATA_MODEL, {}).get("runner", "unrolled")
    try:
        model = load_model(
            a.config.model_path, SessionConfig(intra_op_threads=1), stream=runner == "streaming"
        )
        result = replay(a.log, model, a.dbc)
    except (ReplayError, ContractError, ModelFileError) as exc:
        return Check(
            "offline_inference",
            FAIL,
            f"replay: {exc}",
            {"compared": compared, "max_diff_deg": worst},
        )
    values = {
        "compared": compared,
        "max_diff_deg": worst,
        "runner": runner,
        "replay": dataclasses.asdict(result),
    }
    ok = compared > 0 and worst <= a.config.tol_deg and result.ok(a.config.tol_deg)
    detail = (
        f"{compared} outputs ({runner}) vs the unrolled graph on the logged frames: max "
        f"{worst:.2g} deg; replayed envelope vs the commands: {result.format()}"
    )
    if result.mismatches:
        detail += f"; first mismatch: {result.mismatches[0]}"
    return Check("offline_inference", PASS if ok else FAIL, detail, values)


def check_bus_fault(a: Analysis) -> Check:
    t, cfg = a.timeline, a.config
    if cfg.bus_down_at_s is None:
        return Check("bus_down_up", SKIP, "turned off")
    if t.bus_down_ns is None or t.bus_up_ns is None:
        return Check(
            "bus_down_up",
            SKIP if t.bus_error else FAIL,
            t.bus_error or "the run ended before the bus fault",
        )
    if t.bus_error:
        return Check("bus_down_up", FAIL, f"ip link: {t.bus_error}")
    before = a.between(None, t.bus_down_ns)
    # the commands from when the link could be up again (``ip`` started), so that the first
    # ones, which report the failed sends, are not missed when ``ip`` itself is slow; the
    # resume time is measured from when it returned, as before
    after = a.between(t.bus_up_start_ns or t.bus_up_ns, t.kill_ns)
    values: dict[str, Any] = {"alive_after": t.runtime_alive_after_bus}
    if not t.runtime_alive_after_bus or not after or not before:
        return Check(
            "bus_down_up",
            FAIL,
            f"runtime alive after: {t.runtime_alive_after_bus}; "
            f"commands after the bus came back: {len(after)}",
            values,
        )
    resume_s = max((after[0].t_ns - t.bus_up_ns) / 1e9, 0.0)
    limit_s = 2 * CanConfig().reopen_backoff_max_s + cfg.slack_s  # 200 ms, and the slack
    reported = any(s.faults & Fault.CAN_TX_ERROR for s in after[:3])
    active_again = next((i for i, s in enumerate(after) if s.active), None)
    values.update(
        resume_s=resume_s,
        resume_limit_s=limit_s,
        fault_reported=reported,
        commands_to_active=active_again,
    )
    ok = (
        resume_s <= limit_s
        and reported
        and active_again is not None
        and active_again <= cfg.recover_frames + 2
    )
    return Check(
        "bus_down_up",
        PASS if ok else FAIL,
        f"down {cfg.bus_down_s:g} s: runtime alive, commands resumed {resume_s:.2f} s "
        f"after up (limit {limit_s:.2f} s), CAN_TX_ERROR reported: {reported}, active "
        f"again on command {_nth(active_again)} after it",
        values,
    )


def check_stall(a: Analysis) -> Check:
    cfg = a.config
    if a.recording.stall_after_index is None:
        return Check("source_stall", SKIP, "turned off")
    # from the command of the last frame before the gap (the log says when it was decided;
    # the bench and the runtime share the monotonic clock): a STALE_INPUT of another fault
    # (a CAN outage, the start-up) is not this one's
    last_frame = next(
        (
            c
            for c in a.log.topic(TOPIC_COMMAND)
            if c["kind"] == "frame" and c["frame_index"] == a.recording.stall_after_index
        ),
        None,
    )
    since_ns = last_frame["t_mono_ns"] if last_frame is not None else 0
    # the stall's inactive commands: the runtime's own (STALE_INPUT) or, when its deadline and
    # the bus owner's heartbeat race, the owner's (BUS_OWNER: it sends inactive by itself)
    stall_faults = Fault.STALE_INPUT | Fault.BUS_OWNER
    first = next(
        (
            i
            for i in range(1, len(a.steps))
            if a.steps[i].t_ns >= since_ns
            and a.steps[i].faults & stall_faults
            and not a.steps[i].active
        ),
        None,
    )
    if first is None or not a.steps[first - 1].active:  # while steering (not the start-up)
        return Check(
            "source_stall",
            FAIL,
            "no inactive STALE_INPUT command on the bus right "
            "after an active one"
            + (
                ""
                if last_frame is not None
                else " (the log has no command for the "
                f"frame before the gap, {a.recording.stall_after_index})"
            ),
        )
    end = next(
        (i for i in range(first, len(a.steps)) if not a.steps[i].faults & stall_faults),
        len(a.steps),
    )
    stale = a.steps[first:end]
    delay_s = (a.steps[first].t_ns - a.steps[first - 1].t_ns) / 1e9
    promised_s = cfg.stale_periods * a.period_s  # the command deadline
    limit_s = promised_s + cfg.slack_s
    all_inactive = all(not s.active for s in stale)
    after = a.steps[end:]
    active_again = next((i for i, s in enumerate(after) if s.active), None)
    values = {
        "delay_s": delay_s,
        "promised_s": promised_s,
        "limit_s": limit_s,
        "stale_commands": len(stale),
        "commands_to_active": active_again,
    }
    ok = (
        delay_s <= limit_s
        and all_inactive
        and active_again is not None
        and active_again <= cfg.recover_frames + 2
    )
    return Check(
        "source_stall",
        PASS if ok else FAIL,
        f"stall {cfg.stall_s:g} s: first inactive command {delay_s * 1e3:.0f} ms after "
        f"the last frame's (the deadline {promised_s * 1e3:.0f} ms; limit "
        f"{limit_s * 1e3:.0f} ms), {len(stale)} stale commands, active again on frame "
        f"{_nth(active_again)} after it",
        values,
    )


KILL_TO_INACTIVE_MS = 100.0  # the bus owner's answer to the model process's SIGKILL


def check_kill(a: Analysis) -> Check:
    t, cfg = a.timeline, a.config
    if cfg.kill_at_s is not None and cfg.end_signal == "term":
        return Check("runtime_killed", SKIP, "SIGTERM, not SIGKILL (see runtime_end)")
    if cfg.kill_at_s is None:
        ok = t.runtime_rc == 0
        return Check(
            "runtime_killed",
            SKIP if ok else FAIL,
            f"no kill; the runtime exited {t.runtime_rc} at the end of the recording",
        )
    if t.kill_ns is None:
        return Check(
            "runtime_killed",
            FAIL,
            f"the runtime ended (exit {t.runtime_rc}) before the kill at {cfg.kill_at_s:g} s",
        )
    # The model process is killed; its bus owner (a process of its own) sees the channel
    # close: the inactive command within 100 ms, STOPPED x2 last, no ACTIVE command a period
    # after the kill; then it exits and the bus goes silent.
    after = a.between(t.kill_ns, None)
    first = next((s for s in after if not s.active), None)
    first_ms = None if first is None else (first.t_ns - t.kill_ns) / 1e6
    active_late = [s for s in after if s.active and s.t_ns > t.kill_ns + int(a.period_s * 1e9)]
    stopped = len(after) >= 2 and all(s.state == State.STOPPED and not s.active for s in after[-2:])
    noticed = [s for s in a.silences if s.end_ns is None and s.detected_ns >= t.kill_ns]
    values = {
        "rc": t.runtime_rc,
        "first_inactive_ms": first_ms,
        "active_after_kill": len(active_late),
        "stopped_last": stopped,
        "commands_after_kill": len(after),
        "silence_after": bool(noticed),
    }
    ok = (
        t.runtime_rc == -signal.SIGKILL
        and first_ms is not None
        and first_ms <= KILL_TO_INACTIVE_MS + cfg.slack_s * 1e3
        and not active_late
        and stopped
        and bool(noticed)
    )
    return Check(
        "runtime_killed",
        PASS if ok else FAIL,
        f"SIGKILL (exit {t.runtime_rc}); the bus owner's first inactive command "
        f"{'never' if first_ms is None else f'{first_ms:.0f} ms'} after it, "
        f"{len(active_late)} ACTIVE a period after it, STOPPED x2 last: "
        f"{'yes' if stopped else 'no'}, then silent: {'yes' if noticed else 'no'}",
        values,
    )


def check_silences(a: Analysis) -> Check:
    t = a.timeline
    expected = []
    if t.bus_down_ns is not None and t.bus_up_ns is not None:
        limit = t.bus_up_ns + int((CanConfig().reopen_backoff_max_s + 1.0) * 1e9)
        expected.append((t.bus_down_ns - int(a.period_s * 2e9), limit))
    if t.kill_ns is not None:
        expected.append((t.kill_ns - int(a.period_s * 2e9), t.end_ns))
    if a.steps and a.steps[-1].state == State.STOPPED:  # it said it ended: silence follows
        expected.append((a.steps[-1].t_ns - int(a.period_s * 2e9), t.end_ns))
    unexpected = [s for s in a.silences if not any(lo <= s.last_ns <= hi for lo, hi in expected)]
    values = {"silences": len(a.silences), "unexpected": len(unexpected)}
    if unexpected:
        s = unexpected[0]
        gap = ((s.end_ns or t.end_ns) - s.last_ns) / 1e9
        return Check(
            "no_unexpected_silence",
            FAIL,
            f"{len(unexpected)} silences outside the faults; first: {gap:.2f} s without a command",
            values,
        )
    return Check(
        "no_unexpected_silence",
        PASS,
        f"{len(a.silences)} silences, all during the bus fault or after the kill",
        values,
    )


def _gaps_s(steps: list[BusStep]) -> list[float]:
    return [(b.t_ns - p.t_ns) / 1e9 for p, b in itertools.pairwise(steps)]


def _first_inactive_after(a: Analysis, t_ns: int) -> int | None:
    return next((i for i, s in enumerate(a.steps) if s.t_ns >= t_ns and not s.active), None)


def check_inference_stall(a: Analysis) -> Check:
    """An injected inference stall: inactive within the deadline, never silent, late result
    never active (the log says LATE_RESULT), steering again after."""
    cfg, t = a.config, a.timeline
    if cfg.infer_stall_at_s is None:
        return Check("inference_stall", SKIP, "turned off")
    if "infer_stall" not in t.injected:
        return Check(
            "inference_stall",
            FAIL if t.injection_used else SKIP,
            "the stall was not injected (another runtime, or the run ended first)",
        )
    start_ns, stall_s = t.injected["infer_stall"]
    limit_s = cfg.stale_periods * a.period_s + cfg.slack_s
    first = _first_inactive_after(a, start_ns)
    if first is None or first == 0:
        return Check("inference_stall", FAIL, "no inactive command after the stall began")
    delay_s = (a.steps[first].t_ns - a.steps[first - 1].t_ns) / 1e9
    around = a.between(
        start_ns - int(a.period_s * 1e9), start_ns + int(stall_s * 1e9) + int(a.period_s * 1e9)
    )
    worst_s = max(_gaps_s(around), default=0.0)
    late = [c for c in a.log.topic(TOPIC_COMMAND) if c["input_faults"] & Fault.LATE_RESULT]
    late_active = [c for c in late if c["active"]]
    active_again = any(s.active for s in a.between(start_ns + int(stall_s * 1e9), None))
    values = {
        "fault_to_inactive_s": (a.steps[first].t_ns - start_ns) / 1e9,
        "delay_s": delay_s,
        "max_gap_s": worst_s,
        "limit_s": limit_s,
        "late_results": len(late),
        "late_active": len(late_active),
        "active_again": active_again,
    }
    ok = (
        delay_s <= limit_s
        and worst_s <= limit_s
        and not late_active
        and active_again
        and a.steps[first - 1].active
    )
    return Check(
        "inference_stall",
        PASS if ok else FAIL,
        f"{stall_s:g} s stall: first inactive command {delay_s * 1e3:.0f} ms after the "
        f"last one (limit {limit_s * 1e3:.0f} ms), longest gap {worst_s * 1e3:.0f} ms, "
        f"{len(late)} late results logged, none active; steering again after: "
        f"{active_again}",
        values,
    )


def check_log_stall(a: Analysis) -> Check:
    """An injected disk stall under the log: the commands do not notice it."""
    cfg, t = a.config, a.timeline
    if cfg.log_stall_at_s is None:
        return Check("log_stall", SKIP, "turned off")
    if "log_stall" not in t.injected:
        return Check(
            "log_stall",
            FAIL if t.injection_used else SKIP,
            "the stall was not injected (another runtime, or the run ended first)",
        )
    start_ns, stall_s = t.injected["log_stall"]
    during = a.between(start_ns, start_ns + int(stall_s * 1e9))
    limit_s = cfg.stale_periods * a.period_s + cfg.slack_s
    worst_s = max(
        _gaps_s(a.between(start_ns - int(a.period_s * 1e9), start_ns + int(stall_s * 1e9))),
        default=0.0,
    )
    inactive = [s for s in during if not s.active]
    values = {
        "commands_during": len(during),
        "inactive_during": len(inactive),
        "max_gap_s": worst_s,
        "limit_s": limit_s,
    }
    ok = (
        len(during) >= max(1, int(stall_s / a.period_s) - 1) and not inactive and worst_s <= limit_s
    )
    return Check(
        "log_stall",
        PASS if ok else FAIL,
        f"{stall_s:g} s of blocked log writes: {len(during)} commands meanwhile, "
        f"{len(inactive)} inactive, longest gap {worst_s * 1e3:.0f} ms (limit "
        f"{limit_s * 1e3:.0f} ms)",
        values,
    )


def check_end(a: Analysis) -> Check:
    """SIGTERM or the end of the recording: the last commands inactive, STATE STOPPED."""
    cfg, t = a.config, a.timeline
    if cfg.kill_at_s is not None and cfg.end_signal == "kill":
        return Check("runtime_end", SKIP, "SIGKILL (see runtime_killed)")
    how = "SIGTERM" if cfg.kill_at_s is not None else "end of the recording"
    if cfg.kill_at_s is not None and t.kill_ns is None:
        return Check(
            "runtime_end",
            FAIL,
            f"the runtime ended (exit {t.runtime_rc}) before the SIGTERM at {cfg.kill_at_s:g} s",
        )
    last = a.steps[-2:]
    stopped = [s for s in last if not s.active and s.state == State.STOPPED]
    values: dict[str, Any] = {"rc": t.runtime_rc, "last_states": [s.state for s in last]}
    limit_s = cfg.stale_periods * a.period_s + cfg.slack_s
    if t.kill_ns is not None:
        first = next((s for s in a.steps if s.t_ns >= t.kill_ns and s.state == State.STOPPED), None)
        values["signal_to_stopped_s"] = None if first is None else (first.t_ns - t.kill_ns) / 1e9
        in_time = first is not None and values["signal_to_stopped_s"] <= limit_s
    else:
        in_time = True
    ok = t.runtime_rc == 0 and len(stopped) == 2 and in_time
    when = (
        f", {values['signal_to_stopped_s'] * 1e3:.0f} ms after the signal (limit "
        f"{limit_s * 1e3:.0f} ms)"
        if values.get("signal_to_stopped_s") is not None
        else ""
    )
    return Check(
        "runtime_end",
        PASS if ok else FAIL,
        f"{how}: exit {t.runtime_rc}, the last {len(stopped)} of 2 commands inactive "
        f"with STATE STOPPED{when}",
        values,
    )


def fault_table(a: Analysis) -> list[dict[str, Any]]:
    """Each fault that happened -> the first inactive command the bench saw (ms), or what
    stands for it (the bus coming back; the silence after a kill)."""
    t, rows = a.timeline, []
    for name in ("infer_stall", "log_stall"):
        if name in t.injected:
            start_ns, length_s = t.injected[name]
            first = _first_inactive_after(a, start_ns)
            inactive = None if first is None else (a.steps[first].t_ns - start_ns) / 1e6
            if (
                name == "log_stall"
                and first is not None
                and a.steps[first].t_ns > start_ns + int(length_s * 1e9)
            ):
                inactive = None  # none during the stall: the commands did not notice it
            rows.append({"fault": f"{name} {length_s:g} s", "first_inactive_ms": inactive})
    stall = next(
        (
            i
            for i in range(1, len(a.steps))
            if a.steps[i].faults & Fault.STALE_INPUT and a.steps[i - 1].active
        ),
        None,
    )
    if stall is not None and a.recording.stall_after_index is not None:
        rows.append(
            {
                "fault": "source stall (from the last frame's command)",
                "first_inactive_ms": (a.steps[stall].t_ns - a.steps[stall - 1].t_ns) / 1e6,
            }
        )
    if t.bus_up_ns is not None:
        back = a.between(t.bus_up_ns, None)
        rows.append(
            {
                "fault": "bus down, then up (bus up -> first command)",
                "first_inactive_ms": (back[0].t_ns - t.bus_up_ns) / 1e6 if back else None,
            }
        )
    if t.kill_ns is not None:
        if a.config.end_signal == "term":
            step = next((s for s in a.steps if s.t_ns >= t.kill_ns and not s.active), None)
            rows.append(
                {
                    "fault": "SIGTERM",
                    "first_inactive_ms": None if step is None else (step.t_ns - t.kill_ns) / 1e6,
                }
            )
        else:
            noticed = [s for s in a.silences if s.end_ns is None and s.last_ns <= t.kill_ns]
            rows.append(
                {
                    "fault": "SIGKILL (no command: the receiver's timeout)",
                    "first_inactive_ms": None,
                    "silence_noticed_ms": (noticed[-1].detected_ns - noticed[-1].last_ns) / 1e6
                    if noticed
                    else None,
                }
            )
    elif a.steps and a.steps[-1].state == State.STOPPED:
        last_active = max((i for i, s in enumerate(a.steps) if s.active), default=None)
        if last_active is not None and last_active + 1 < len(a.steps):
            rows.append(
                {
                    "fault": "end of the recording (last active -> inactive)",
                    "first_inactive_ms": (a.steps[last_active + 1].t_ns - a.steps[last_active].t_ns)
                    / 1e6,
                }
            )
    return rows


CHECKS = (
    check_startup,
    check_frames,
    check_counters,
    check_status,
    check_rate,
    check_latency,
    check_bus_equals_log,
    check_offline,
    check_bus_fault,
    check_inference_stall,
    check_stall,
    check_log_stall,
    check_kill,
    check_end,
    check_silences,
)


def analyse(analysis: Analysis) -> list[Check]:
    analysis.decode_bus()
    if analysis.timeline.first_command_ns is None:
        return [check_startup(analysis)]
    return [check(analysis) for check in CHECKS]

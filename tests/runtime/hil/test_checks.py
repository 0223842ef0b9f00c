"""The HIL bench's checks (``stlstm.runtime.hil.checks``) on bus traffic built here, no vcan0:
a clean run passes, and each kind of trouble on the bus fails the check that owns it.

The checks of the whole bench against the real ``stlstm-run`` are in tests/hil/test_hil_run.py.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from stlstm.runtime.can_tx import COUNTER_MODULO, SteeringDbc
from stlstm.runtime.core.config import DEFAULT_DBC_PATH
from stlstm.runtime.envelope import Command, Fault, State
from stlstm.runtime.hil.checks import (
    FAIL,
    PASS,
    Analysis,
    check_bus_fault,
    check_counters,
    check_frames,
    check_kill,
    check_latency,
    check_rate,
    check_silences,
    check_stall,
    check_status,
    frame_commands,
)
from stlstm.runtime.hil.harness import HilConfig, Recording, RxFrame, Silence, Timeline
from stlstm.runtime.log.reader import LogContents, LogMessage
from stlstm.runtime.log.writer import TOPIC_CAN_TX, TOPIC_COMMAND, TOPIC_TIMING
from tests.onnx_fixtures import tiny_contract

DBC = SteeringDbc(DEFAULT_DBC_PATH)
RATE_HZ = 20.0
PERIOD_NS = int(1e9 / RATE_HZ)
START_NS = 1_000_000_000


def bus_frames(n: int) -> list[RxFrame]:
    """``n`` active commands at the model's rate, each followed by its status, counters
    continuous."""
    frames = []
    for i in range(n):
        t_ns, counter = START_NS + i * PERIOD_NS, i % COUNTER_MODULO
        command = DBC.encode_command(Command(1.5, True, State.ACTIVE, Fault.NONE), counter)
        status = DBC.encode_status(State.ACTIVE, Fault.NONE, 3.0, 0, counter)
        frames.append(RxFrame(t_ns, DBC.command.frame_id, command, False))
        frames.append(RxFrame(t_ns + 100_000, DBC.status.frame_id, status, False))
    return frames


def analysis(frames: list[RxFrame], silences: list[Silence] | None = None) -> Analysis:
    a = Analysis(
        HilConfig(),
        tiny_contract(frame_rate_hz=RATE_HZ),
        DBC,
        Timeline(),
        Recording(Path("recording"), 0, RATE_HZ, None),
        frames,
        silences or [],
        LogContents(),
        log_complete=True,
    )
    a.decode_bus()
    return a


def test_clean_traffic_passes():
    a = analysis(bus_frames(40))
    assert len(a.steps) == 40 and all(s.status is not None for s in a.steps)
    for check in (check_frames, check_counters, check_status, check_rate, check_silences):
        result = check(a)
        assert result.status == PASS, (result.name, result.detail)
    assert check_rate(a).values["rate_hz"] == pytest.approx(RATE_HZ, rel=1e-6)
    assert check_counters(a).values["commands"] == 40


def test_bad_checksum_and_unknown_id_fail_the_frame_check():
    frames = bus_frames(20)
    bad = bytearray(frames[6].data)
    bad[DBC.checksum_byte[DBC.command.frame_id]] ^= 0xFF
    frames[6] = RxFrame(frames[6].t_ns, frames[6].arbitration_id, bytes(bad), False)
    frames.insert(3, RxFrame(frames[2].t_ns + 1, 0x123, b"\x00", False))
    a = analysis(frames)
    result = check_frames(a)
    assert result.status == FAIL
    assert result.values["unknown_ids"] == 1 and result.values["bad_checksums"] == 1
    assert "0x123" in result.detail and "checksum" in result.detail
    assert len(a.steps) == 19  # the corrupt command is not a step


def test_a_lost_step_breaks_both_counters():
    frames = bus_frames(20)
    del frames[10:12]  # the 6th command and its status
    result = check_counters(analysis(frames))
    assert result.status == FAIL and result.values["breaks"] == 2
    assert "STEERING_CMD #5: 6 after 4" in result.detail


def test_a_command_without_its_status_fails_the_status_check():
    frames = bus_frames(20)
    del frames[9]  # the 5th command's status
    result = check_status(analysis(frames))
    assert result.status == FAIL and result.values["missing"] == 1


def test_a_silence_outside_the_faults_fails():
    last_ns = START_NS + 10 * PERIOD_NS
    silence = Silence(last_ns, last_ns + 5 * PERIOD_NS, last_ns + 8 * PERIOD_NS)
    result = check_silences(analysis(bus_frames(20), [silence]))
    assert result.status == FAIL and result.values["unexpected"] == 1


def steps_frames(steps: list[tuple[int, bool, State, Fault]]) -> list[RxFrame]:
    """One command and its status per ``(t_ns, active, state, faults)``, counters continuous."""
    frames = []
    for i, (t_ns, active, state, faults) in enumerate(steps):
        counter = i % COUNTER_MODULO
        frames.append(
            RxFrame(
                t_ns,
                DBC.command.frame_id,
                DBC.encode_command(Command(1.5, active, state, faults), counter),
                False,
            )
        )
        frames.append(
            RxFrame(
                t_ns + 100_000,
                DBC.status.frame_id,
                DBC.encode_status(state, faults, 3.0, 0, counter),
                False,
            )
        )
    return frames


def test_the_source_stall_is_judged_from_the_frame_before_the_gap_not_an_earlier_fault():
    """A CAN outage's stale commands come first (as in the VM, where the bus came back with
    STALE_INPUT): the stall's own first inactive command is the one after the gap's frame."""
    on, stale = (True, State.ACTIVE, Fault.NONE), (False, State.FAULT, Fault.STALE_INPUT)
    plan = [on] * 5 + [stale] * 3 + [on] * 10  # steps 5-7: after an outage (gap before them)
    times = [START_NS + i * PERIOD_NS for i in range(len(plan))]
    times[5:] = [t + 40 * PERIOD_NS for t in times[5:]]  # 2 s without the bus
    stall_at = 12  # the frame before the gap: its command is step 12, then one deadline
    times[13:] = [t + PERIOD_NS for t in times[13:]]  # (deadline = 2 periods)
    plan[13] = stale
    a = analysis(steps_frames([(t, *p) for t, p in zip(times, plan, strict=True)]))
    a.recording = Recording(Path("recording"), len(plan), RATE_HZ, stall_after_index=stall_at)
    a.log.add(
        LogMessage(
            TOPIC_COMMAND,
            times[12] - 1_000_000,
            {"kind": "frame", "frame_index": stall_at, "t_mono_ns": times[12] - 1_000_000},
        )
    )
    result = check_stall(a)
    assert result.status == PASS, result.detail
    assert result.values["delay_s"] == pytest.approx(2 * PERIOD_NS / 1e9)
    assert result.values["stale_commands"] == 1

    a.log = LogContents()  # without the log's time of that frame: the outage's stale commands
    assert check_stall(a).status == FAIL


def test_the_bus_fault_counts_the_commands_sent_while_ip_link_up_was_still_running():
    """Under emulation ``ip link set up`` can return after the runtime already resumed: the
    first commands back (inactive, CAN_TX_ERROR) come before it returned, and they count."""
    on = (True, State.ACTIVE, Fault.NONE)
    tx_error = (False, State.FAULT, Fault.CAN_TX_ERROR)
    recovering = (False, State.RECOVERING, Fault.NONE)
    plan = [on] * 5 + [tx_error, recovering, recovering] + [on] * 6
    times = [START_NS + i * PERIOD_NS for i in range(len(plan))]
    times[5:] = [t + 30 * PERIOD_NS for t in times[5:]]  # 1.5 s down
    a = analysis(steps_frames([(t, *p) for t, p in zip(times, plan, strict=True)]))
    a.timeline.bus_down_ns = times[4] + PERIOD_NS // 2
    a.timeline.bus_up_start_ns = times[5] - PERIOD_NS // 2  # ip started: the link can be up
    a.timeline.bus_up_ns = times[8] + PERIOD_NS // 2  # ip returned after three commands
    a.timeline.runtime_alive_after_bus = True
    result = check_bus_fault(a)
    assert result.status == PASS, result.detail
    assert result.values["fault_reported"] and result.values["resume_s"] == 0.0

    a.timeline.bus_up_start_ns = None  # judged from ip's return only: the report is missed
    assert check_bus_fault(a).status == FAIL


def _frame_pair(t_ns: int, counter: int, active: bool, state: State) -> list[RxFrame]:
    command = DBC.encode_command(Command(1.5, active, state, Fault.NONE), counter)
    status = DBC.encode_status(state, Fault.NONE, 3.0, 0, counter)
    return [
        RxFrame(t_ns, DBC.command.frame_id, command, False),
        RxFrame(t_ns + 100_000, DBC.status.frame_id, status, False),
    ]


def killed(after: list[tuple[float, bool, State]]) -> Analysis:
    """20 active commands, SIGKILL of the model process at the 20th, then ``after``
    (ms after the kill, active, state), then silence."""
    frames = bus_frames(20)
    kill_ns = START_NS + 19 * PERIOD_NS + PERIOD_NS // 2
    for i, (ms, active, state) in enumerate(after):
        frames += _frame_pair(kill_ns + int(ms * 1e6), (20 + i) % COUNTER_MODULO, active, state)
    last = frames[-1].t_ns
    a = analysis(frames, [Silence(last, last + 4 * PERIOD_NS)])
    a.timeline.kill_ns, a.timeline.runtime_rc = kill_ns, -9
    a.config = HilConfig(kill_at_s=1.0)
    return a


def test_a_kill_passes_when_the_bus_owner_disengages_and_stops():
    check = check_kill(
        killed(
            [(20.0, False, State.FAULT), (45.0, False, State.STOPPED), (95.0, False, State.STOPPED)]
        )
    )
    assert check.status == PASS, check


@pytest.mark.parametrize(
    "after",
    [
        [],  # nothing after the kill: no bus owner
        [(400.0, False, State.STOPPED), (450.0, False, State.STOPPED)],  # late (beyond the slack)
        [
            (20.0, False, State.FAULT),
            (70.0, True, State.ACTIVE),
            (90.0, False, State.STOPPED),
            (140.0, False, State.STOPPED),
        ],  # an ACTIVE command after it
        [(20.0, False, State.FAULT), (70.0, False, State.FAULT)],  # no STOPPED at the end
    ],
    ids=["silent", "late", "active after", "no stopped"],
)
def test_a_kill_fails_without_the_bus_owners_answer(after):
    assert check_kill(killed(after)).status == FAIL


def test_latency_pairs_each_bus_frame_with_the_command_it_carries_owner_and_late_ones_too():
    """The owner's first heartbeat, a command sent, one whose report came late, the owner's
    own inactive one in place of a pending command, then a sent one: each latency is the bus
    time of the frame that carried the command minus its capture (none for the owner's)."""
    commands = [  # (seq, angle, active, can_sent, capture offset ms before its bus frame)
        (0, 1.0, True, True, 10),
        (1, 2.0, True, False, 20),  # pending: its frame reported late
        (2, 3.0, True, False, None),  # pending: the owner sent its own instead
        (3, 4.0, True, True, 30),
    ]
    frames, plan = [], [("owner", 0.0, False)]
    plan += [("command", 1.0, True), ("late", 2.0, True), ("owner", 2.0, False)]
    plan += [("command", 4.0, True)]
    log = LogContents()
    bus_ns = [START_NS + i * PERIOD_NS for i in range(len(plan))]
    for i, (origin, angle, active) in enumerate(plan):
        data = DBC.encode_command(Command(angle, active, State.ACTIVE, Fault.NONE), i)
        status = DBC.encode_status(State.ACTIVE, Fault.NONE, 3.0, 0, i)
        frames += [RxFrame(bus_ns[i], DBC.command.frame_id, data, False)]
        frames += [RxFrame(bus_ns[i] + 1, DBC.status.frame_id, status, False)]
        log.add(LogMessage(TOPIC_CAN_TX, bus_ns[i], {"id": DBC.command.frame_id, "origin": origin}))
    carried = {0: 1, 1: 2, 3: 4}  # seq -> the bus frame that carried it
    for seq, angle, active, sent, before_ms in commands:
        capture = bus_ns[carried[seq]] - before_ms * 1_000_000 if before_ms else bus_ns[0]
        record = {"seq": seq, "kind": "frame", "angle_deg": angle, "active": int(active)}
        record |= {"can_sent": sent, "capture_ns": capture, "input_faults": 0}
        log.add(LogMessage(TOPIC_COMMAND, capture, record))
        log.add(LogMessage(TOPIC_TIMING, capture, {"seq": seq, "latency_ms": 1.0}))
    a = analysis(frames)
    a.log = log
    assert [c["seq"] for _, c in frame_commands(a)] == [0, 1, 3]
    result = check_latency(a)
    assert result.values["frames"] == 3 and result.values["max_ms"] == pytest.approx(30.0)
    assert result.values["p50_ms"] == pytest.approx(20.0)

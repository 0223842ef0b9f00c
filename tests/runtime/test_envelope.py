"""Safety envelope: clamp, rate limit, inactive on faults, recovery by itself."""

from __future__ import annotations

import math

import pytest

from stlstm.runtime.core.config import EnvelopeConfig
from stlstm.runtime.envelope import EnvelopeInput, Fault, SafetyEnvelope, State

PERIOD_NS = 50_000_000  # 20 Hz


def envelope(**kw) -> SafetyEnvelope:
    return SafetyEnvelope(EnvelopeConfig(**kw), period_s=PERIOD_NS / 1e9)


def feed(env: SafetyEnvelope, angles, start: int = 0, faults=Fault.NONE):
    return [
        env.step(EnvelopeInput((start + i) * PERIOD_NS, a, faults)) for i, a in enumerate(angles)
    ]


def test_clamps_to_the_maximum_angle():
    env = envelope(max_angle_deg=10.0, max_rate_deg_per_s=1e5)
    cmds = feed(env, [50.0, -50.0, 5.0])
    assert [c.angle_deg for c in cmds] == [10.0, -10.0, 5.0]
    assert cmds[0].faults & Fault.ANGLE_CLAMPED and not cmds[2].faults & Fault.ANGLE_CLAMPED
    assert all(c.active for c in cmds)


def test_limits_the_rate_of_change_per_second_of_frame_time():
    env = envelope(max_angle_deg=90.0, max_rate_deg_per_s=20.0, rate_margin=1.0)  # 1 deg/frame
    cmds = feed(env, [10.0] * 5)
    assert [round(c.angle_deg, 9) for c in cmds] == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert all(c.faults & Fault.RATE_LIMITED for c in cmds)
    # a frame 0.5 s later moves one period's worth only: after a gap, a ramp (no jump)
    cmd = env.step(EnvelopeInput(14 * PERIOD_NS, 30.0))
    assert cmd.angle_deg == pytest.approx(6.0)


def test_the_rate_has_a_margin_for_the_receivers_jitter():
    env = envelope(max_angle_deg=90.0, max_rate_deg_per_s=20.0)  # margin 0.8: 0.8 deg/frame
    cmds = feed(env, [10.0] * 3)
    assert [round(c.angle_deg, 9) for c in cmds] == [0.8, 1.6, 2.4]


def test_init_until_the_first_valid_output_then_active():
    env = envelope(max_rate_deg_per_s=1e5)
    first = feed(env, [None, None])
    assert [c.state for c in first] == [State.INIT, State.INIT]
    assert not any(c.active for c in first)
    assert env.step(EnvelopeInput(2 * PERIOD_NS, 3.0)).state == State.ACTIVE


@pytest.mark.parametrize(
    "fault", [Fault.STALE_INPUT, Fault.INFERENCE_ERROR, Fault.CAN_TX_ERROR, Fault.SOURCE_ERROR]
)
def test_hard_fault_is_inactive_then_recovers_after_n_good_frames(fault):
    env = envelope(max_rate_deg_per_s=1e5, recover_after_frames=3)
    feed(env, [1.0, 2.0])
    bad = env.step(EnvelopeInput(2 * PERIOD_NS, 2.5, fault))
    assert not bad.active and bad.state == State.FAULT and bad.faults & fault
    assert bad.angle_deg == 2.0  # held
    after = feed(env, [3.0, 4.0, 5.0, 6.0], start=3)
    assert [c.state for c in after] == [
        State.RECOVERING,
        State.RECOVERING,
        State.ACTIVE,
        State.ACTIVE,
    ]
    assert [c.active for c in after] == [False, False, True, True]
    assert after[2].angle_deg == 5.0  # the limiter followed the model while recovering


def test_non_finite_output_is_a_fault():
    env = envelope(max_rate_deg_per_s=1e5, recover_after_frames=1)
    feed(env, [4.0])
    for bad in (math.nan, math.inf):
        cmd = env.step(EnvelopeInput(PERIOD_NS, bad))
        assert not cmd.active and cmd.faults & Fault.NON_FINITE_OUTPUT and cmd.angle_deg == 4.0
    assert env.step(EnvelopeInput(2 * PERIOD_NS, 4.5)).active


def test_informational_bits_do_not_deactivate():
    env = envelope(max_rate_deg_per_s=1e5)
    cmd = feed(env, [1.0], faults=Fault.FRAMES_DROPPED)[0]
    assert cmd.active and cmd.faults & Fault.FRAMES_DROPPED


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match="max_angle_deg"):
        EnvelopeConfig(max_angle_deg=0.0)
    with pytest.raises(ValueError, match="recover_after_frames"):
        EnvelopeConfig(recover_after_frames=0)


def test_the_rate_limit_counts_from_when_the_previous_command_reached_the_bus():
    env = envelope(max_rate_deg_per_s=100.0, rate_margin=1.0)  # 0.1 deg per ms
    first = env.step(EnvelopeInput(0, 50.0))  # the first step may move one period: 5 deg
    assert first.angle_deg == pytest.approx(5.0)
    env.sent(True, sent_ns=20_000_000)  # it went out 20 ms after it was decided
    second = env.step(EnvelopeInput(30_000_000, 50.0))  # decided 10 ms after that: 1 deg
    assert second.angle_deg == pytest.approx(6.0)
    env.sent(False, sent_ns=0)  # not sent: the limiter goes back
    assert env.angle_deg == pytest.approx(5.0)
    third = env.step(EnvelopeInput(40_000_000, 50.0))  # 20 ms after the last one sent: 2 deg
    assert third.angle_deg == pytest.approx(7.0)


def test_hard_faults_of_the_control_path_and_the_stop():
    env = envelope(max_rate_deg_per_s=1e5, recover_after_frames=1)
    feed(env, [3.0, 3.0])
    for fault in (Fault.DEADLINE_MISSED, Fault.LATE_RESULT, Fault.FRAME_GAP):
        cmd = env.step(EnvelopeInput(0, 3.0, fault))
        assert not cmd.active and cmd.state == State.FAULT
        assert env.step(EnvelopeInput(0, 3.0)).active  # recovers after one good frame
    cmd = env.step(EnvelopeInput(0, 3.0, Fault.LOG_ERROR))  # informational: still active
    assert cmd.active
    stop = env.stop()
    assert not stop.active and stop.state == State.STOPPED and stop.angle_deg == cmd.angle_deg

"""The step records (``runtime/steps.py``): a TimingRing keeps the most recent frames, oldest
first, in the memory it allocated at the start."""

from __future__ import annotations

from stlstm.runtime.steps import TIMING_FIELDS, StepTimings, TimingRing


def test_a_ring_keeps_the_latest_frames_oldest_first_after_wrapping():
    ring = TimingRing(capacity=4)
    rows_before = ring._rows  # the one allocation
    for i in range(10):
        ring.append(StepTimings(frame_index=i, latency_ns=1000 * i))
    assert len(ring) == 4
    assert [t.frame_index for t in ring] == [6, 7, 8, 9]
    assert list(ring.column("latency_ns")) == [6000, 7000, 8000, 9000]
    assert ring[0].frame_index == 6 and ring[-1].frame_index == 9
    assert ring._rows is rows_before


def test_a_ring_not_yet_full_gives_only_what_was_appended():
    ring = TimingRing(capacity=8)
    ring.append(StepTimings(frame_index=3, infer_ns=5))
    assert len(ring) == 1 and ring[0] == StepTimings(frame_index=3, infer_ns=5)
    assert len(TimingRing(capacity=2)) == 0


def test_timings_as_dict_carry_every_field_and_the_latency_in_ms():
    d = StepTimings(frame_index=1, latency_ns=2_500_000).as_dict()
    assert set(TIMING_FIELDS) <= set(d) and d["latency_ms"] == 2.5

"""Scheduling (``runtime/realtime.py``): nothing asked is nothing done; a refused SCHED_FIFO says
why and leaves the thread as it was; a granted one is undone when the block ends."""

from __future__ import annotations

import os

from stlstm.runtime.realtime import CONTROL, WRITER, set_thread_priority, thread_priority


def test_no_priority_asked_changes_nothing():
    before = os.sched_getscheduler(0)
    assert set_thread_priority(None, CONTROL) is None
    with thread_priority(None, WRITER) as refused:
        assert refused is None and os.sched_getscheduler(0) == before


def test_the_block_leaves_the_thread_under_the_scheduler_it_had():
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    with thread_priority(10, CONTROL) as refused:
        if refused is None:  # granted (root or CAP_SYS_NICE): SCHED_FIFO 10 while inside
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
            assert os.sched_getparam(0).sched_priority == 10
        else:  # refused: one line that says so, and nothing changed
            assert "SCHED_FIFO 10 refused" in refused and "\n" not in refused
            assert os.sched_getscheduler(0) == before[0]
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before

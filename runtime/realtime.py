"""Scheduling for the loop's threads: SCHED_FIFO on request, and back when the run ends.

A thread of a Python process needs the CPU and the GIL. On a dedicated car computer the loop
gets both; on a loaded machine another process can keep any of its threads off the CPU for
hundreds of milliseconds, and a thread of ours descheduled while it holds the GIL keeps the
control thread waiting too. ``LoopConfig.rt_priority`` puts every thread of the loop under
SCHED_FIFO (control at the priority given, perception and source one below, the log writer two
below; onnxruntime's own worker threads keep their normal priority), so that only the loop's
own work competes with the control thread. It needs CAP_SYS_NICE (root, or
``setcap cap_sys_nice``); without it the run goes on under the normal scheduler and says so.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

CONTROL, WORKER, WRITER = 0, 1, 2  # priority offsets below the configured one


def set_thread_priority(rt_priority: int | None, offset: int) -> str | None:
    """Put the calling thread under SCHED_FIFO at ``rt_priority - offset``; returns why not
    (None: done, or nothing asked)."""
    if rt_priority is None:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority - offset))
    except (OSError, AttributeError) as exc:
        return f"SCHED_FIFO {rt_priority - offset} refused ({exc}); normal scheduling"
    return None


def normal_priority() -> None:
    """Back to the normal scheduler (the calling thread)."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@contextlib.contextmanager
def thread_priority(rt_priority: int | None, offset: int) -> Iterator[str | None]:
    """``set_thread_priority`` for the calling thread while the block runs."""
    if rt_priority is None:
        yield None
        return
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    refused = set_thread_priority(rt_priority, offset)
    try:
        yield refused
    finally:
        if refused is None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, before[0], before[1])

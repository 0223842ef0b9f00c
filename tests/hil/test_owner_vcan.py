"""The bus owner on a real kernel ``vcan0``, observed by can-utils' ``candump`` in its own
process: the model process of ``stlstm-run`` frozen (SIGSTOP 1 s, SIGCONT), killed (SIGKILL) or
holding its GIL in one C call (6 periods) each leave ``vcan0`` with an inactive command within
the owner's heartbeat, no stale ACTIVE command, and the last frames STOPPED.

The same faults and judge as ``tests/runtime/hil/test_owner_faults.py`` (udp_multicast between
processes on one host, at 20 Hz: within 100 ms), here on SocketCAN with the kernel's receive
times as candump logs them (``stlstm.runtime.hil.owner_faults``, ``channel="vcan0"``). The VM's
emulated CPU does not keep 20 Hz (the synthetic drive, preprocessing and the log per frame: at
20 Hz every command was STALE_INPUT and none went active), so the mean model runs at 4 Hz, the
camera run's rate, and the bounds are in periods: the first inactive command within the
heartbeat (1.5 periods) plus half a period of slack. The other faults of that table (a blocked or
raising send, SIGHUP/SIGQUIT/SIGUSR1) run there only: each run here costs the VM minutes of
emulated start-up. stlstm-run and its owner run under SCHED_FIFO where allowed (root: the VM).
The longest silence is printed (pytest -s), not asserted.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from stlstm.runtime.hil.owner_faults import candump_missing, run_fault
from tests.onnx_fixtures import write_mean_model
from tests.runtime_helpers import can_use_realtime

CHANNEL = "vcan0"
PERIOD_MS = 250.0  # 4 Hz
BOUND_MS = 2.0 * PERIOD_MS  # the heartbeat's 1.5 periods + half a period
STARTUP_S = 300.0  # spawn -> first ACTIVE command: imports under emulation, a loaded host
ATTEMPTS = 3  # runs until one whose stream was ACTIVE when the fault began
RT = 10 if can_use_realtime() else None
REQUIRED = os.environ.get("STLSTM_HIL_REQUIRED") == "1"  # as tests/hil/conftest.py


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    why = candump_missing()
    if why:
        if REQUIRED:
            pytest.fail(f"STLSTM_HIL_REQUIRED=1 but {why}")
        pytest.skip(why)
    return write_mean_model(
        tmp_path_factory.mktemp("model"), stream=True, frame_rate_hz=1000.0 / PERIOD_MS
    )


@pytest.mark.parametrize("fault", ["freeze", "kill", "gil"])
def test_vcan0_is_disengaged_whatever_happens_to_the_model_process(
    fault: str, model: Path, tmp_path: Path
) -> None:
    """A run whose stream had already gone inactive when the fault began (the emulated guest
    misses a period now and then: a late result) tests nothing, so it is run again, up to
    ATTEMPTS times; what reaches the bus is judged on every run all the same."""
    for attempt in range(ATTEMPTS):
        work = tmp_path / f"run{attempt}"
        work.mkdir()
        r = run_fault(fault, model, work, 0, RT, CHANNEL, STARTUP_S, PERIOD_MS)
        print(r)
        assert r.frames >= 8, r  # candump heard the run: ACTIVE ones, the fault, the end
        assert r.stale_active == 0, r
        assert r.oldest_active_ms is None or r.oldest_active_ms <= PERIOD_MS, r
        assert r.late_active == 0, r
        assert r.stopped_last, r
        assert r.exit_status == (-9 if fault == "kill" else 0), r
        if r.active_before:
            break
    assert r.active_before, r  # the fault hit a steering stream
    assert r.first_inactive_ms <= BOUND_MS, r

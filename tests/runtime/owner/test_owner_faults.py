"""What reaches the bus when the model process is frozen, killed, starved or signalled, heard by
an independent listener in another process (python-can udp_multicast), with the real stlstm-run
and its bus owner process (``stlstm.runtime.hil.owner_faults``, the docs' table)."""

from __future__ import annotations

import os

import pytest

from stlstm.runtime.hil.owner_faults import PERIOD_MS, run_fault
from tests.onnx_fixtures import write_mean_model

pytest.importorskip("msgpack")  # python-can's udp_multicast needs it


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return write_mean_model(
        tmp_path_factory.mktemp("model"), stream=True, frame_rate_hz=1000.0 / PERIOD_MS
    )


@pytest.mark.parametrize("fault", ["freeze", "kill", "gil", "raise", "hup", "quit", "usr1"])
def test_the_bus_stays_disengaged_whatever_happens_to_the_model_process(fault, model, tmp_path):
    port = 41000 + (os.getpid() * 8 + len(fault) * 131) % 4000
    r = run_fault(fault, model, tmp_path, port)
    assert r.first_inactive_ms <= 100.0, r
    assert r.max_silence_ms <= 100.0, r
    assert r.stale_active == 0, r
    assert r.oldest_active_ms is None or r.oldest_active_ms <= PERIOD_MS, r
    assert r.late_active == 0, r
    assert r.stopped_last, r
    if fault != "kill":
        assert r.exit_status == 0, r


def test_a_send_that_blocks_1_s_is_followed_by_the_inactive_command_at_once(model, tmp_path):
    """The owner's send blocks 1 s in the driver, then its frame goes out: that frame is late
    (the driver held it: nothing in user space can take it back), and the bus is silent for
    the block (one bus, one sender); the command after it is inactive, at once."""
    r = run_fault("block", model, tmp_path, 45000 + os.getpid() % 4000)
    assert r.first_inactive_ms <= 100.0, r
    assert r.late_active <= 1, r  # the frame held in the blocked send, no other
    assert r.oldest_active_ms is None or r.oldest_active_ms <= PERIOD_MS, r
    assert r.stopped_last and r.exit_status == 0, r

"""What reaches the bus when the model process is frozen, killed, starved or signalled, heard by
an independent listener in another process (python-can udp_multicast), with the real stlstm-run
and its bus owner process (``stlstm.runtime.hil.owner_faults``, the docs' table).

Under SCHED_FIFO where this process may (``--rt-priority``, as on the car; root in CI): the
100 ms bound on silence leaves the owner 25 ms past its 75 ms heartbeat, which a loaded
machine's scheduler took from it without (a 100.1 ms silence in CI, the suite running beside)."""

from __future__ import annotations

import os

import pytest

from stlstm.runtime.hil.owner_faults import PERIOD_MS, run_fault
from tests.onnx_fixtures import write_mean_model
from tests.runtime_helpers import can_use_realtime

RT = 10 if can_use_realtime() else None

pytest.importorskip("msgpack")  # python-can's udp_multicast needs it


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return write_mean_model(
        tmp_path_factory.mktemp("model"), stream=True, frame_rate_hz=1000.0 / PERIOD_MS
    )


@pytest.mark.parametrize("fault", ["freeze", "kill", "gil", "raise", "hup", "quit", "usr1"])
def test_the_bus_stays_disengaged_whatever_happens_to_the_model_process(fault, model, tmp_path):
    port = 41000 + (os.getpid() * 8 + len(fault) * 131) % 4000
    r = run_fault(fault, model, tmp_path, port, RT)
    assert r.active_before, r  # the fault hit a steering stream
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
    r = run_fault("block", model, tmp_path, 45000 + os.getpid() % 4000, RT)
    assert r.active_before, r
    assert r.first_inactive_ms <= 100.0, r
    assert r.late_active <= 1, r  # the frame held in the blocked send, no other
    assert r.oldest_active_ms is None or r.oldest_active_ms <= PERIOD_MS, r
    assert r.stopped_last and r.exit_status == 0, r


def test_the_run_ends_with_one_line_when_its_bus_owner_is_killed(model, tmp_path):
    """Nothing the model process sends reaches the bus any more: it says so and exits 1."""
    import signal
    import subprocess
    import sys
    import time

    port = 47000 + os.getpid() % 2000
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "stlstm.runtime.cli",
            "--model",
            str(model),
            "--no-mcap",
            "--synthetic-frames",
            "4000",
            "--can-interface",
            "udp_multicast",
            "--can-channel",
            "239.74.163.2",
            "--can-arg",
            f"port={port}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        owner = None
        end = time.monotonic() + 60
        while owner is None and time.monotonic() < end:
            found = subprocess.run(
                ["pgrep", "-f", f"stlstm.runtime.owner.process.*{port}"],
                capture_output=True,
                text=True,
                check=False,
            ).stdout.split()
            owner = int(found[0]) if found else None
            time.sleep(0.1)
        assert owner is not None, proc.communicate(timeout=5)
        time.sleep(1.0)
        os.kill(owner, signal.SIGKILL)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, out + err
    assert "bus owner" in err and err.strip().count("\n") == 0, err


def test_a_run_that_ends_before_the_fault_is_reported_with_its_error_not_a_timeout(tmp_path):
    """stlstm-run refusing its model ends the measurement at once, naming why."""
    bad = tmp_path / "not-a-model.onnx"
    bad.write_bytes(b"not onnx")
    with pytest.raises(
        RuntimeError, match=r"freeze: stlstm-run exited 1 before the fault: .*not an ONNX model"
    ):
        run_fault("freeze", bad, tmp_path, 49000 + os.getpid() % 900, None, startup_s=60)


def test_candump_log_lines_are_read_on_the_monotonic_clock(tmp_path):
    """The vcan0 variant's observer: ``candump -L`` lines, wall clock -> monotonic; a line
    being written (the last, without its newline) is not read, wherever it was cut."""
    from stlstm.runtime.hil.owner_faults import _heard_candump

    path = tmp_path / "heard"
    path.write_text(
        "(1766534400.123456) vcan0 2E4#00112233\n(1766534400.173456) vcan0 2E5#\n"
        "(1766534400.223456) vcan0 2E4#0011"  # cut inside its data: not read
    )
    offset = 1766534000 * 1_000_000_000
    rows = _heard_candump(path, offset)
    assert rows == [
        (400_123_456_000, 0x2E4, bytes.fromhex("00112233")),
        (400_173_456_000, 0x2E5, b""),
    ]


@pytest.mark.parametrize("fast", [False, True], ids=["paced", "fast"])
def test_a_receiver_never_sees_the_angle_faster_than_the_limit_over_250_ms(fast, tmp_path):
    """The shipped model through its bus owner process, heard in a third process: over any
    250 ms span of ACTIVE frames, on the listener's arrival times, the angle moves at most
    ``--max-rate-deg-s`` (the owner's margin absorbs the arrival jitter), with the limiter
    binding (else the check would say nothing)."""
    from stlstm.runtime.hil.owner_faults import run_rate

    r = run_rate(fast, tmp_path, 49000 + os.getpid() % 500 + 500 * fast, RT, frames=200)
    assert r.exit_status == 0, r
    # enough ACTIVE spans to judge (a loaded machine's late results make fewer: the CI suite
    # gave 56 of 230), and the limiter binding, else the bound would say nothing
    assert r.active >= 20, r
    assert r.rate_limited > 0, r
    assert r.max_rate_deg_s <= r.limit_deg_s, r


def test_the_span_rate_is_the_largest_change_within_a_span_of_active_frames():
    from stlstm.runtime.hil.owner_faults import span_rate

    ms = 1_000_000
    cmds = [(0, True, 0.0), (100 * ms, True, 10.0), (250 * ms, True, 40.0), (260 * ms, True, 41.0)]
    assert span_rate(cmds) == pytest.approx(40.0 / 0.25)  # 0 -> 250 ms: 40 deg
    # 260 ms is past the first frame's span; an inactive frame ends the run
    assert span_rate([(0, True, 0.0), (260 * ms, True, 50.0)]) == 0.0
    assert span_rate([(0, True, 0.0), (10 * ms, False, 0.0), (20 * ms, True, 30.0)]) == 0.0

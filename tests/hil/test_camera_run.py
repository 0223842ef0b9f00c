"""``stlstm-run --camera /dev/videoN --can-channel vcan0``, a separate process, on the kernel's
vivid camera, with the HIL model, judged from an independent listener on vcan0.

The run: the real ST-LSTM tiny (tools/make_hil_model.py, 4 Hz in its contract) on vivid as a
webcam (YUYV, its test pattern moving), while the test makes the camera (1) stop delivering
while open (vivid's "Percentage of Dropped Buffers" at 100 for 4 s) and (2) disappear (vivid's
Disconnect, then the module unloaded for 3 s, then loaded again: a USB unplug and replug).
Then SIGTERM. The checks are the HIL bench's own (``stlstm.runtime.hil.checks``: DBC IDs and
checksums, counters, a status after every command, the command rate, the bus equal to the log,
the model outputs equal to offline inference on the logged frames and the commands to the
replayed envelope), plus the camera's: inactive commands within the fail-safe deadline of each
fault and none active until frames return, active again after, the faults and the reopens in
the log, the negotiated camera in the metadata and the start-up line, and the MCAP's camera
frames (JPEGs of the negotiated size, stamped with their capture times). The frame -> CAN
time is reported, not asserted (the CPU is emulated in the VM).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.config import DEFAULT_DBC_PATH
from stlstm.runtime.core.contract import GRAPH_UNROLLED
from stlstm.runtime.envelope import Fault, fault_names
from stlstm.runtime.hil.checks import (
    PASS,
    Analysis,
    check_bus_equals_log,
    check_counters,
    check_frames,
    check_latency,
    check_offline,
    check_rate,
    check_status,
)
from stlstm.runtime.hil.harness import (
    BusMonitor,
    HilConfig,
    Recording,
    Timeline,
    read_log_tolerant,
)
from stlstm.runtime.log.writer import (
    METADATA_SOURCE,
    TOPIC_COMMAND,
    TOPIC_IMAGE,
    TOPIC_MODEL_OUTPUT,
)
from stlstm.runtime.model_file import read_graph_file
from stlstm.runtime.sources.files import camera_request
from tests.hil import vivid

CHANNEL = "vcan0"
STARTUP_TIMEOUT_S = 300.0  # spawn -> first command (imports under emulation, a loaded host)
STALE_PERIODS = 2.0
RECOVER_FRAMES = 3
SLACK_S = 0.25  # the bench's allowance on promised times
STALL_S = 4.0
GONE_S = 3.0
BACK_TIMEOUT_S = 60.0  # a returned camera -> an active command (reopen backoff, recovery)


def wait_until(predicate, timeout_s: float, what: str, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert proc.poll() is None, f"stlstm-run ended (exit {proc.returncode}) while {what}"
        assert time.monotonic() < deadline, f"not within {timeout_s:.0f} s: {what}"
        time.sleep(0.02)


def active_after(monitor: BusMonitor, dbc: SteeringDbc, t_ns: int) -> bool:
    """An active steering command on the bus after ``t_ns``."""
    return any(
        f.arbitration_id == dbc.command.frame_id
        and f.t_ns > t_ns
        and dbc.decode(f.arbitration_id, f.data)["STEER_ACTIVE"]
        for f in monitor.frames
    )


def fault_window(a: Analysis, start_ns: int, restored_ns: int, period_s: float) -> dict:
    """How the commands went through one camera fault: the first inactive command after it
    began, how long after the last active one, whether the runtime saw the camera's silence
    before it was back, whether any went active before, and the first active one after.

    The first inactive command may carry another fault (a result that came late on the slow
    guest just as the camera stopped: ``LATE_RESULT``); the fail-safe time is still measured
    from the last active command, and the silence must be recognised before the camera is back:
    the runtime's own deadline (``STALE_INPUT``) or, sooner, the bus owner's heartbeat at 1.5
    periods (``BUS_OWNER``: inactive by itself), as the bench's source_stall check."""
    first = next((i for i, s in enumerate(a.steps) if s.t_ns >= start_ns and not s.active), None)
    assert first is not None and first > 0, "no inactive command after the fault began"
    delay_s = (a.steps[first].t_ns - a.steps[first - 1].t_ns) / 1e9
    during = [s for s in a.steps[first:] if s.t_ns < restored_ns]
    early = [s for s in during if s.active]
    stale = next((s for s in during if s.faults & (Fault.STALE_INPUT | Fault.BUS_OWNER)), None)
    back = next((s for s in a.steps[first:] if s.t_ns >= restored_ns and s.active), None)
    return {
        "delay_s": delay_s,
        "limit_s": (STALE_PERIODS + 1) * period_s + SLACK_S,
        "first_faults": fault_names(a.steps[first].faults),
        "stale": stale is not None,
        "stale_after_s": None if stale is None else (stale.t_ns - a.steps[first - 1].t_ns) / 1e9,
        "active_before_back": len(early),
        "back_s": None if back is None else (back.t_ns - restored_ns) / 1e9,
    }


@pytest.fixture
def camera_run(hil_model: Path, vivid_camera: str, tmp_path: Path):
    """Run stlstm-run on vivid through both faults; yield what the bench needs to judge it."""
    why = vivid.can_reload()
    if why:
        pytest.skip(why)
    out = tmp_path / "camera-run"
    out.mkdir()
    contract = read_graph_file(hil_model, GRAPH_UNROLLED).contract
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    period_s = 1.0 / contract.frame_rate_hz
    vivid.set_controls(vivid_camera, {vivid.MOVEMENT: vivid.MOVE_RIGHT})
    argv = [
        sys.executable,
        "-m",
        "stlstm.runtime.cli",
        "--model",
        str(hil_model),
        "--camera",
        vivid_camera,
        "--camera-format",
        "YUYV",
        "--can-interface",
        "socketcan",
        "--can-channel",
        CHANNEL,
        "--mcap",
        str(out / "run.mcap"),
        "--threads",
        "1",
        "--duration",
        "400",
        "--stale-periods",
        str(STALE_PERIODS),
        "--recover-frames",
        str(RECOVER_FRAMES),
    ]
    timeline, marks = Timeline(), {}
    with can.Bus(interface="socketcan", channel=CHANNEL) as bus:
        monitor = BusMonitor(
            bus, CHANNEL, out / "bus.log", dbc.command.frame_id, int(5 * period_s * 1e9)
        )
        monitor.start()
        try:
            with open(out / "runtime.log", "wb") as runtime_log:
                timeline.spawn_ns = time.monotonic_ns()
                proc = subprocess.Popen(
                    argv,
                    stdin=subprocess.DEVNULL,
                    stdout=runtime_log,
                    stderr=subprocess.STDOUT,
                    env={**os.environ, "PYTHONUNBUFFERED": "1"},
                )
                try:
                    wait_until(
                        monitor.first_command.is_set,
                        STARTUP_TIMEOUT_S,
                        "waiting for the first command",
                        proc,
                    )
                    timeline.first_command_ns = monitor.frames[0].t_ns
                    wait_until(
                        lambda: active_after(monitor, dbc, timeline.first_command_ns),
                        60,
                        "waiting for an active command",
                        proc,
                    )
                    time.sleep(6.0)  # steady
                    marks["stall_ns"] = time.monotonic_ns()
                    vivid.set_controls(vivid_camera, {vivid.DROPPED: 100})
                    time.sleep(STALL_S)
                    vivid.set_controls(vivid_camera, {vivid.DROPPED: 0})
                    marks["stall_end_ns"] = time.monotonic_ns()
                    wait_until(
                        lambda: active_after(monitor, dbc, marks["stall_end_ns"]),
                        BACK_TIMEOUT_S,
                        "active again after the stall",
                        proc,
                    )
                    time.sleep(3.0)
                    # from the Disconnect that took (a try the runtime outran may have left
                    # the camera delivering: frames, so active commands, are right until then)
                    marks["unplug_tries"], marks["unplug_ns"] = vivid.unplug(vivid_camera)
                    marks["unloaded_ns"] = time.monotonic_ns()
                    time.sleep(GONE_S)
                    vivid.load()
                    marks["loaded_ns"] = time.monotonic_ns()
                    vivid.set_controls(
                        vivid_camera,
                        {
                            vivid.MOVEMENT: vivid.MOVE_RIGHT,
                            vivid.TIMESTAMP_SOURCE: vivid.START_OF_EXPOSURE,
                        },
                    )
                    wait_until(
                        lambda: active_after(monitor, dbc, marks["loaded_ns"]),
                        BACK_TIMEOUT_S,
                        "active again after the replug",
                        proc,
                    )
                    time.sleep(3.0)
                    proc.send_signal(signal.SIGTERM)
                    timeline.runtime_rc = proc.wait(timeout=60)
                finally:
                    if proc.poll() is None:
                        proc.kill()
                        proc.wait()
        finally:
            timeline.end_ns = time.monotonic_ns()
            monitor.stop()
    log, complete, texts = read_log_tolerant(out / "run.mcap")
    config = HilConfig(
        model_path=str(hil_model),
        out_dir=str(out),
        bus_down_at_s=None,
        stall_at_s=None,
        kill_at_s=None,
        stale_periods=STALE_PERIODS,
        recover_frames=RECOVER_FRAMES,
        slack_s=SLACK_S,
    )
    recording = Recording(out, 0, contract.frame_rate_hz, None)
    analysis = Analysis(
        config, contract, dbc, timeline, recording, monitor.frames, monitor.silences, log, complete
    )
    analysis.decode_bus()
    return analysis, marks, texts, (out / "runtime.log").read_text(errors="replace")


def test_stlstm_run_on_a_real_v4l2_camera_onto_vcan0(camera_run, vivid_camera: str) -> None:
    a, marks, texts, runtime_log = camera_run
    period_s = a.period_s
    report: dict[str, object] = {}
    assert a.timeline.runtime_rc == 0, runtime_log[-2000:]
    assert a.log_complete  # SIGTERM: the file was finished

    # The bench's checks, unchanged.
    for check in (
        check_frames,
        check_counters,
        check_status,
        check_rate,
        check_bus_equals_log,
        check_offline,
    ):
        result = check(a)
        report[result.name] = result.detail
        assert result.status == PASS, (result.name, result.detail)
    latency = check_latency(a)
    report["frame_to_can (reported, not asserted)"] = latency.detail

    # What the camera negotiated, at start-up and in the metadata.
    source = a.log.metadata[METADATA_SOURCE]
    assert (source["kind"], source["driver"], source["card"], source["fourcc"]) == (
        "camera",
        "vivid",
        "vivid",
        "YUYV",
    )
    assert (source["width_px"], source["height_px"], float(source["rate_hz"])) == (
        "320",
        "180",
        1.0 / period_s,
    )
    assert source["timestamps"] == "driver (CLOCK_MONOTONIC)"
    c = a.contract
    asked_w, asked_h = camera_request(
        c.input_height_px, c.input_width_px, c.crop_top_frac, c.crop_bottom_frac
    )
    assert (
        f"stlstm-run: camera {vivid_camera}: vivid (driver vivid, platform:vivid-000): YUYV "
        f"320x180 at 4 Hz (asked for {asked_w}x{asked_h} at 4 Hz, format YUYV)" in runtime_log
    )

    # Each fault: inactive within the fail-safe deadline, never active before the camera is
    # back, active again after.
    for name, start, restored in (
        ("stall", "stall_ns", "stall_end_ns"),
        ("unplug", "unplug_ns", "loaded_ns"),
    ):
        w = fault_window(a, marks[start], marks[restored], period_s)
        report[name] = w
        assert w["delay_s"] <= w["limit_s"] and w["stale"], (name, w)
        # and recognised in time: the stale deadline counts from the command before it, at
        # most one period after the first inactive one
        assert w["stale_after_s"] <= w["limit_s"] + period_s, (name, w)
        assert w["active_before_back"] == 0, (name, w)
        assert w["back_s"] is not None and w["back_s"] <= BACK_TIMEOUT_S, (name, w)
    joined = "\n".join(texts)
    for needle in (
        f"camera {vivid_camera}: stalled: no frame for",
        f"camera {vivid_camera}: lost: gone (unplugged",
        f"failed: no such device {vivid_camera}",
        "reopened (attempt",
        "frames again",
    ):
        assert needle in joined, (needle, texts)
    waits = [
        float(t.rsplit("reopening in ", 1)[1].split(" s")[0]) for t in texts if "reopening in" in t
    ]
    assert waits and max(waits) <= 2.0, waits  # bounded backoff (CameraConfig's 2 s)

    # The MCAP's camera frames: one JPEG per frame step, the negotiated size, the pattern
    # moving, stamped with vivid's capture times (whole frame periods apart within a stream).
    images: list[CompressedImage] = list(a.log.topic(TOPIC_IMAGE))  # the reader decodes them
    outputs = a.log.topic(TOPIC_MODEL_OUTPUT)
    assert len(images) == len(outputs) > 40
    decoded = [cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_COLOR) for m in images]
    assert all(d is not None and d.shape == (180, 320, 3) for d in decoded)
    assert np.abs(decoded[0].astype(int) - decoded[10]).mean() > 1.0  # type: ignore[union-attr]
    stamps = np.array([m.timestamp.ToNanoseconds() for m in images])
    assert (np.diff(stamps) > 0).all()
    # Each image's time is its frame's capture time, the start of the logged frame -> CAN
    # latency (the frame command's capture_ns, monotonic), on the log's epoch clock: one offset.
    capture = [c["capture_ns"] for c in a.log.topic(TOPIC_COMMAND) if c["kind"] == "frame"]
    offsets = stamps - np.array(capture[: len(stamps)])
    assert len(capture) == len(stamps) and np.ptp(offsets) < 20e6, np.ptp(offsets)
    valid = [o["steering_deg"] for o in outputs if o["valid"]]
    assert np.ptp(valid) > 0.01, valid[:10]  # the comparison with offline inference bites
    report["unplug_tries"] = marks["unplug_tries"]
    print("camera run:", json.dumps(report, indent=1, default=str))

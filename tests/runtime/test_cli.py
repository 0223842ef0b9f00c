"""``stlstm-run`` end to end: video file and other sources, errors, SIGTERM in a subprocess."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import can
import cv2
import numpy as np
import pytest

from stlstm.runtime import cli
from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.config import DEFAULT_DBC_PATH, SessionConfig
from stlstm.runtime.data.synthetic import SyntheticDrive
from stlstm.runtime.log.reader import read_log
from stlstm.runtime.log.writer import (
    METADATA_CONFIG,
    METADATA_LOOP,
    METADATA_MODEL,
    TOPIC_CAN_TX,
    TOPIC_COMMAND,
    TOPIC_MODEL_INPUT,
)
from stlstm.runtime.replay import main as replay_main
from stlstm.runtime.sources.files import VideoSource
from tests.fixtures_data import (
    ch2_times_ns,
    write_ch2_fixture,
    write_comma_fixture,
    write_udacity_fixture,
)
from tests.onnx_fixtures import write_mean_model
from tests.runtime_helpers import (
    drain,
    kernel_has_can,
    level_frames,
    offline_outputs,
    ramp_levels,
    read_frame,
    unique_channel,
    write_video,
)

DBC = SteeringDbc(DEFAULT_DBC_PATH)
PERMISSIVE = ["--max-rate-deg-s", "100000", "--max-angle-deg", "300"]
RATE_HZ = 2.0  # the test model's: a 750 ms command deadline, which a loaded machine keeps


@pytest.fixture
def model(tmp_path):
    return write_mean_model(tmp_path / "model", stream=True, frame_rate_hz=RATE_HZ)


def run_cli(args, channel):
    """(exit status, the decoded STEERING_CMD frames a listener received)."""
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        rc = cli.main([*args, "--can-interface", "virtual", "--can-channel", channel])
        frames = drain(rx)
    finally:
        rx.shutdown()
    return rc, [
        DBC.decode(m.arbitration_id, m.data)
        for m in frames
        if m.arbitration_id == DBC.command.frame_id
    ]


def frame_commands(steering, log):
    """The bus frames of the commands that came from a frame (not a deadline, the end, or
    the bus owner's own frames: its first heartbeat, its STOPPED x2)."""
    tx = [f for f in log.topic(TOPIC_CAN_TX) if f["id"] == DBC.command.frame_id]
    # the log holds exactly the frames the listener heard, in order
    assert [DBC.decode(f["id"], bytes(f["data"])) for f in tx] == steering
    decided = [s for s, f in zip(steering, tx, strict=False) if f["origin"] == "command"]
    sent = [c for c in log.topic(TOPIC_COMMAND) if c["can_sent"]]
    assert len(sent) == len(decided)
    return [s for s, c in zip(decided, sent, strict=False) if c["kind"] == "frame"]


@pytest.mark.parametrize("tail_thread", [[], ["--tail-thread"]], ids=["inline", "tail-thread"])
def test_video_file_end_to_end_and_replay(tmp_path, model, capsys, tail_thread):
    video, mcap = tmp_path / "drive.avi", tmp_path / "run.mcap"
    write_video(video, level_frames(ramp_levels(24), 96, 128))
    rc, steering = run_cli(
        [
            "--model",
            str(model),
            "--video",
            str(video),
            "--fast",
            "--mcap",
            str(mcap),
            *PERMISSIVE,
            *tail_thread,
        ],
        unique_channel("cli"),
    )
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "frames 24, dropped 0" in out and "runner streaming" in out and str(mcap) in out
    assert ("tail thread: 24 parts" in out) == bool(tail_thread), out
    counters = [int(s["COUNTER"]) for s in steering]
    assert counters == [i % 16 for i in range(len(steering))]
    assert not any(s["STEER_ACTIVE"] for s in steering[-2:])  # the end: disengaged
    log = read_log(mcap)
    steering = frame_commands(steering, log)
    assert len(steering) == 24
    with VideoSource(video, rate_hz=0) as source:
        decoded = [read_frame(source).image_rgb for _ in range(24)]
    contract = cli.load_model(model, SessionConfig()).contract
    offline = offline_outputs(model, contract, decoded)
    assert [s["STEER_ANGLE_CMD"] for s in steering[2:]] == pytest.approx(offline, abs=0.0051)

    assert {METADATA_CONFIG, METADATA_LOOP, METADATA_MODEL} <= set(log.metadata)
    assert log.metadata[METADATA_CONFIG]["source.kind"] == '"video"'
    assert (
        log.metadata[METADATA_MODEL]["sha256"]
        == cli.load_model(model, SessionConfig()).unrolled.sha256
    )
    assert len([c for c in log.topic(TOPIC_COMMAND) if c["kind"] == "frame"]) == 24

    assert replay_main([str(mcap)]) == 0
    assert "OK within" in capsys.readouterr().out


def test_replay_fails_beyond_tolerance_with_another_model(tmp_path, model, capsys):
    mcap = tmp_path / "run.mcap"
    rc, _ = run_cli(
        [
            "--model",
            str(model),
            "--synthetic-frames",
            "12",
            "--fast",
            "--mcap",
            str(mcap),
            "--no-images",
        ],
        unique_channel("cli"),
    )
    assert rc == 0
    other = write_mean_model(tmp_path / "other", nan_above=0.0)  # NaN on every frame
    assert replay_main([str(mcap), "--model", str(other)]) == 3  # a check failed
    captured = capsys.readouterr()
    assert "is not the logged model" in captured.out and "FAIL" in captured.err
    assert "model output inf deg" in captured.out


@pytest.mark.parametrize("kind", ["images", "comma", "udacity", "udacity-ch2"])
def test_other_recorded_sources(tmp_path, model, kind, capsys):
    if kind == "images":
        folder = tmp_path / "imgs"
        folder.mkdir()
        for i, f in enumerate(level_frames(ramp_levels(6))):
            cv2.imwrite(str(folder / f"{i:04d}.png"), f)
        arg = str(folder)
    elif kind == "comma":
        arg = str(write_comma_fixture(tmp_path / "comma", n_frames=6))
    elif kind == "udacity-ch2":
        arg = str(write_ch2_fixture(tmp_path / "ch2", n_frames=6, size_wh=(640, 480)))
    else:
        arg = str(write_udacity_fixture(tmp_path / "udacity", n_frames=6))
    rc, steering = run_cli(
        ["--model", str(model), f"--{kind}", arg, "--fast", "--no-mcap"], unique_channel(kind)
    )
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "frames 6," in captured.out
    active = sum(s["STEER_ACTIVE"] for s in steering)
    assert active >= 1 and not steering[-1]["STEER_ACTIVE"], captured.out  # the run's summary


def test_udacity_ch2_plays_at_its_recorded_times(tmp_path, model, capsys):
    """--udacity-ch2: the frames' times are the recording's own (the pacing follows them:
    test_sources); --fast here, so that a loaded machine drops no frame."""
    root = write_ch2_fixture(tmp_path / "ch2", n_frames=8, gap_at=5, gap_s=0.3)
    mcap = tmp_path / "run.mcap"
    rc, steering = run_cli(
        [
            "--model",
            str(model),
            "--udacity-ch2",
            str(root),
            "--mcap",
            str(mcap),
            "--no-images",
            "--fast",
            *PERMISSIVE,
        ],
        unique_channel("ch2"),
    )
    assert rc == 0, capsys.readouterr().err
    assert len(frame_commands(steering, read_log(mcap))) == 8
    times = [c["frame_t_ns"] for c in read_log(mcap).topic(TOPIC_COMMAND) if c["kind"] == "frame"]
    recorded = np.array(ch2_times_ns(8, gap_at=5, gap_s=0.3))
    assert times == (recorded - recorded[0]).tolist()
    assert read_log(mcap).metadata[METADATA_CONFIG]["source.kind"] == '"udacity-ch2"'


def test_road_wheel_model_is_refused_without_a_steering_ratio(tmp_path, capsys):
    model = write_mean_model(tmp_path / "rw", stream=True, steering_quantity="road_wheel_angle")
    rc, steering = run_cli(
        ["--model", str(model), "--synthetic-frames", "6", "--fast", "--no-mcap"],
        unique_channel("rw"),
    )
    err = capsys.readouterr().err
    assert rc == 2 and steering == [] and err.count("\n") == 1
    assert err.startswith("stlstm-run: error: model ") and "road-wheel angle" in err
    assert "steering.dbc STEER_ANGLE_CMD) the steering-wheel angle" in err
    assert "--steering-ratio R" in err


def test_road_wheel_model_is_converted_with_the_steering_ratio(tmp_path, capsys):
    """On the bus: ratio x the model's road-wheel angle; the log replays with the same ratio."""
    model = write_mean_model(tmp_path / "rw", stream=True, steering_quantity="road_wheel_angle")
    n, mcap = 10, tmp_path / "run.mcap"
    drive = SyntheticDrive(n_frames=n, seed=5)
    contract = cli.load_model(model, SessionConfig(), stream=False).contract
    offline = offline_outputs(model, contract, [drive.read_frame(i) for i in range(n)])
    assert max(abs(x) for x in offline) > 1.0  # the check below can tell x1 from x4
    rc, steering = run_cli(
        [
            "--model",
            str(model),
            "--synthetic-frames",
            str(n),
            "--synthetic-seed",
            "5",
            "--fast",
            "--mcap",
            str(mcap),
            "--steering-ratio",
            "4",
            *PERMISSIVE,
        ],
        unique_channel("rw"),
    )
    assert rc == 0, capsys.readouterr().err
    got = [s["STEER_ANGLE_CMD"] for s in frame_commands(steering, read_log(mcap))[2:]]
    assert got == pytest.approx([4.0 * x for x in offline], abs=0.0051)
    outputs = [c["input_deg"] for c in read_log(mcap).topic(TOPIC_COMMAND) if c["kind"] == "frame"][
        2:
    ]
    assert outputs == pytest.approx([4.0 * x for x in offline], abs=1e-4)
    assert replay_main([str(mcap)]) == 0


def test_steering_ratio_and_max_angle_are_checked(model, capsys):
    for bad in ("-3", "0", "nan", "1e300"):
        assert (
            cli.main(
                [
                    "--model",
                    str(model),
                    "--steering-ratio",
                    bad,
                    "--no-mcap",
                    "--can-interface",
                    "virtual",
                ]
            )
            == 2
        )
        err = capsys.readouterr().err
        assert (
            err.count("\n") == 1 and f"--steering-ratio: {bad}: allowed a number in (0, 100]" in err
        )
    assert (
        cli.main(
            [
                "--model",
                str(model),
                "--max-angle-deg",
                "400",
                "--no-mcap",
                "--can-interface",
                "virtual",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "max angle 400 deg: beyond what" in err and "+-327.67 deg" in err


def test_corrupt_image_stops_with_a_clear_error_and_a_complete_log(tmp_path, model, capsys):
    folder, mcap = tmp_path / "imgs", tmp_path / "run.mcap"
    folder.mkdir()
    for i, f in enumerate(level_frames(ramp_levels(8))):
        cv2.imwrite(str(folder / f"{i:04d}.png"), f)
    (folder / "0005.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    rc, steering = run_cli(
        ["--model", str(model), "--images", str(folder), "--fast", "--mcap", str(mcap)],
        unique_channel("cli"),
    )
    err = capsys.readouterr().err
    assert rc == 1 and "stlstm-run: error:" in err and "0005.png: PNG cut short" in err
    log = read_log(mcap)
    assert not log.truncated and len(log.topic(TOPIC_MODEL_INPUT)) == 5
    assert steering[-1]["STEER_ACTIVE"] == 0


def test_missing_default_model_says_how_to_make_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli, "DEFAULT_MODEL_PATH", tmp_path / "assets" / "stlstm-edge.onnx")
    assert cli.main(["--no-mcap", "--can-interface", "virtual"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("stlstm-run: error:") and "stlstm-export" in err and "--model" in err
    assert err.count("\n") == 1


def test_corrupt_model_file_is_a_clear_error(tmp_path, model, capsys):
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(model.read_bytes()[:200])
    assert cli.main(["--model", str(broken), "--no-mcap", "--can-interface", "virtual"]) == 1
    assert "broken.onnx: ONNX file truncated or corrupt" in capsys.readouterr().err


def test_no_camera_is_a_clear_error(model, capsys):
    rc = cli.main(
        [
            "--model",
            str(model),
            "--camera",
            "/dev/video-none",
            "--no-mcap",
            "--can-interface",
            "virtual",
        ]
    )
    assert rc == 1 and "no such device /dev/video-none" in capsys.readouterr().err


@pytest.mark.skipif(kernel_has_can(), reason="this kernel has CAN support")
def test_default_socketcan_on_a_kernel_without_can(model, monkeypatch, capsys):
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    monkeypatch.setattr(can.util, "CONFIG_FILES", [])
    assert cli.main(["--model", str(model), "--no-mcap", "--max-frames", "1"]) == 1
    err = capsys.readouterr().err
    assert "socketcan:vcan0" in err and "--can-interface virtual" in err


@pytest.mark.parametrize(
    "flag, value",
    [
        ("--recover-frames", "0"),
        ("--stale-periods", "1e300"),
        ("--stale-periods", "inf"),
        ("--rate", "nan"),
        ("--rate", "-20"),
        ("--synthetic-seed", "-1"),
        ("--threads", "-2"),
        ("--max-rate-deg-s", "0"),
        ("--max-angle-deg", "nan"),
        ("--duration", "0"),
        ("--max-frames", "1.5"),
        ("--synthetic-frames", "0"),
        ("--max-log-mb", "0"),
        ("--min-free-mb", "-1"),
    ],
)
def test_a_bad_number_is_one_line_naming_the_flag_value_and_range(model, capsys, flag, value):
    assert cli.main(["--model", str(model), "--no-mcap", flag, value]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("stlstm-run: error: argument")
    assert flag in err and value in err and "allowed" in err


def test_an_angle_limit_beyond_the_dbc_is_refused(model, capsys):
    assert (
        cli.main(
            [
                "--model",
                str(model),
                "--no-mcap",
                "--max-angle-deg",
                "1000",
                "--can-interface",
                "virtual",
            ]
        )
        == 2
    )  # a usage error: beyond the DBC
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "max angle 1000 deg" in err and "327.67" in err


@pytest.mark.parametrize(
    "edit, why", [("sign", "steering sign must be"), ("no quantity", "states no SteeringQuantity")]
)
def test_a_dbc_that_does_not_state_this_runtimes_angle_cannot_start(
    tmp_path, model, capsys, edit, why
):
    # the DBC is not usable (exit 1, as the README says), not a usage error (exit 2)
    text = DEFAULT_DBC_PATH.read_text()
    sign = 'STEER_ANGLE_CMD "positive_left"'
    assert sign in text
    text = (
        text.replace(sign, 'STEER_ANGLE_CMD "positive_right"')
        if edit == "sign"
        else "\n".join(t for t in text.splitlines() if '"SteeringQuantity"' not in t) + "\n"
    )
    path = tmp_path / "other.dbc"
    path.write_text(text)
    rc, steering = run_cli(
        ["--model", str(model), "--no-mcap", "--dbc", str(path), "--max-frames", "3"],
        unique_channel("cli"),
    )
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and why in err and str(path) in err and not steering


@pytest.mark.parametrize("where", ["folder", "under a file", "exists"])
def test_an_unusable_log_path_is_one_line_before_the_run(tmp_path, model, capsys, where):
    (tmp_path / "file").write_text("x")
    path = {
        "folder": tmp_path,
        "under a file": tmp_path / "file" / "run.mcap",
        "exists": tmp_path / "file",
    }[where]
    rc, steering = run_cli(
        ["--model", str(model), "--mcap", str(path), "--max-frames", "3"], unique_channel("cli")
    )
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and str(path) in err and not steering


def test_two_runs_in_the_same_second_write_two_logs(tmp_path, model, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cli, "default_log_path", lambda: tmp_path / "logs" / "run-x-000.mcap")
    for _ in range(2):
        rc, _ = run_cli(
            ["--model", str(model), "--synthetic-frames", "5", "--fast"], unique_channel("cli")
        )
        assert rc == 0
    logs = sorted(p.name for p in (tmp_path / "logs").iterdir())
    assert logs == ["run-x-000.mcap", "run-x_2-000.mcap"]
    for name in logs:
        commands = read_log(tmp_path / "logs" / name).topic(TOPIC_COMMAND)
        assert [c["frame_index"] for c in commands if c["kind"] == "frame"] == list(range(5))
    assert "run-x_2-000.mcap" in capsys.readouterr().out


def _logged_a_frame(mcap) -> bool:
    """True once the (still open) log holds a model-input frame (the metadata before the first
    frame can be several kB: its size says nothing)."""
    if not mcap.exists() or mcap.stat().st_size < 1024:
        return False
    try:
        return len(read_log(mcap).topic(TOPIC_MODEL_INPUT)) > 0
    except Exception:
        return False


def _when_logging(mcap, action) -> threading.Thread:
    """Run ``action`` once ``mcap`` has its first chunk (the run is under way)."""

    def wait() -> None:
        deadline = time.monotonic() + 120
        while not (mcap.exists() and mcap.stat().st_size > 100_000):  # frames logged
            if time.monotonic() > deadline:
                return
            time.sleep(0.05)
        time.sleep(1.0)  # a few commands in
        action()

    thread = threading.Thread(target=wait, daemon=True)
    thread.start()
    return thread


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_ends_the_run_disengaged(tmp_path, model, capsys, sig):
    """The signal reaches this process (cli.main runs here), a listener sees the bus."""
    mcap = tmp_path / "sig.mcap"
    _when_logging(mcap, lambda: os.kill(os.getpid(), sig))
    rc, steering = run_cli(
        ["--model", str(model), "--synthetic-frames", "200", "--mcap", str(mcap), *PERMISSIVE],
        unique_channel("sig"),
    )
    out = capsys.readouterr().out
    assert rc == 0 and "ended: stopped" in out, out
    assert any(s["STEER_ACTIVE"] for s in steering)  # it was steering
    assert not any(s["STEER_ACTIVE"] for s in steering[-2:])  # and ends disengaged
    log = read_log(mcap)
    assert [c["state_name"] for c in log.topic(TOPIC_COMMAND)[-2:]] == ["STOPPED", "STOPPED"]


def test_sigterm_finishes_the_mcap_and_prints_the_summary(tmp_path, model):
    mcap = tmp_path / "term.mcap"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "stlstm.runtime.cli",
            "--model",
            str(model),
            "--can-interface",
            "virtual",
            "--can-channel",
            "term",
            "--synthetic-frames",
            "4000",
            "--mcap",
            str(mcap),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        deadline = time.monotonic() + 60
        while not _logged_a_frame(mcap):  # running: a first chunk with a frame is on disk
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "ended: stopped" in out and "latency p50" in out, out + err
    log = read_log(mcap)
    assert not log.truncated  # finished: summary and footer written
    frames = len(log.topic(TOPIC_MODEL_INPUT))
    assert frames > 0 and f"frames {frames}," in out
    assert np.all(np.diff([c["seq"] for c in log.topic(TOPIC_COMMAND)]) == 1)
    last = [f for f in log.topic(TOPIC_CAN_TX) if f["id"] == DBC.command.frame_id][-2:]
    assert not any(DBC.decode(f["id"], bytes(f["data"]))["STEER_ACTIVE"] for f in last)


@pytest.mark.torch  # the tiny ST-LSTM is exported from torch
def test_real_exported_tiny_stlstm_end_to_end(tmp_path, capsys):
    """stlstm-export a randomized tiny ST-LSTM, then stlstm-run it (split and unrolled)."""
    pytest.importorskip("torch")
    from stlstm.export.cli import main as export_main
    from tests.export_fixtures import make_checkpoint

    model = tmp_path / "stlstm-tiny.onnx"
    ckpt = make_checkpoint(tmp_path / "c.ckpt", frame_rate_hz=RATE_HZ)  # a deadline to keep
    assert (
        export_main(
            [
                str(ckpt),
                "-o",
                str(model),
                "--latency-runs",
                "2",
                "--parity-clips",
                "50",
                "--stream-frames",
                "100",
            ]
        )
        == 0
    )
    capsys.readouterr()
    n = 16
    drive = SyntheticDrive(n_frames=n, seed=5)
    contract = cli.load_model(model, SessionConfig(), stream=False).contract
    offline = offline_outputs(model, contract, [drive.read_frame(i) for i in range(n)])
    for extra in ([], ["--no-stream"]):
        mcap = tmp_path / f"run{len(extra)}.mcap"
        rc, steering = run_cli(
            [
                "--model",
                str(model),
                "--synthetic-frames",
                str(n),
                "--synthetic-seed",
                "5",
                "--fast",
                "--mcap",
                str(mcap),
                *PERMISSIVE,
                *extra,
            ],
            unique_channel("export"),
        )
        out = capsys.readouterr().out
        assert rc == 0 and ("runner unrolled" if extra else "runner streaming") in out
        steering = frame_commands(steering, read_log(mcap))
        assert len(steering) == n and [s["STEER_ACTIVE"] for s in steering[:3]] == [0, 0, 1]
        assert [s["STEER_ANGLE_CMD"] for s in steering[2:]] == pytest.approx(offline, abs=0.0051)
        assert replay_main([str(mcap)]) == 0


@pytest.mark.parametrize("rate", [-20.0, 1e9, 0.0, float("nan")])
def test_a_contract_frame_rate_out_of_range_is_refused(tmp_path, rate, capsys):
    model = write_mean_model(tmp_path / "m", frame_rate_hz=rate)
    assert cli.main(["--model", str(model), "--no-mcap", "--can-interface", "virtual"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "stlstm.frame_rate_hz" in err and "[0.1, 200] Hz" in err


def test_an_empty_model_path_is_a_usage_error_not_the_shipped_model(capsys):
    assert cli.main(["--model", "", "--no-mcap", "--can-interface", "virtual"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--model" in err and "empty" in err


def test_a_fifo_as_the_layout_file_is_refused_at_once(tmp_path, capsys):
    fifo = tmp_path / "layout.json"
    os.mkfifo(fifo)
    assert cli.main(["--write-layout", str(fifo)]) == 1  # (it waited for a reader before)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a regular file (a FIFO)" in err

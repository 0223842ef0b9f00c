"""The camera source on a real kernel V4L2 device: vivid (tests/hil/vivid.py).

Listing, negotiation (the model's size and rate asked for, what the driver gives taken), every
pixel format vivid offers that stlstm converts against vivid's own RGB picture, the driver's
timestamps, an unplug (vivid's Disconnect) ridden out by a reopen, and the start-up errors of
a busy camera and of one that is not there (the module unloaded). The end-to-end run of
``stlstm-run --camera`` onto vcan0 is test_camera_run.py.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stlstm.runtime import cli
from stlstm.runtime.sources import v4l2
from stlstm.runtime.sources.camera import (
    CONVERTERS,
    CameraConfig,
    CameraRequest,
    CameraSource,
    format_camera_list,
    list_cameras,
    negotiate,
)
from stlstm.runtime.sources.files import Frame, SourceError
from tests.hil import vivid
from tests.onnx_fixtures import write_mean_model


def frames_from(source: CameraSource, n: int, timeout_s: float = 30.0) -> list[Frame]:
    out: list[Frame] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        frame = source.read(0.05)
        if frame is not None:
            out.append(frame)
    assert len(out) == n, f"{len(out)} of {n} frames within {timeout_s} s"
    return out


def open_camera(path: str, request: CameraRequest, **config) -> CameraSource:
    return CameraSource(CameraConfig(device=path, request=request, **config))


def test_the_listing_shows_vivid_its_nodes_and_formats(vivid_camera: str, capsys) -> None:
    cams = {c.path: c for c in list_cameras()}
    cam = cams[vivid_camera]
    assert cam.caps is not None
    assert (cam.caps.driver, cam.caps.card, cam.caps.single_planar_capture) == (
        "vivid",
        "vivid",
        True,
    )
    fourccs = [f.fourcc for f in cam.formats]
    assert {"YUYV", "NV12", "RGB3", "BGR3", "GREY"} <= set(fourccs)
    yuyv = next(f for f in cam.formats if f.fourcc == "YUYV")
    assert yuyv.converted and ("320x180", 60.0) in yuyv.sizes and ("3840x2160", 2.0) in yuyv.sizes
    others = [
        c for p, c in cams.items() if p != vivid_camera and c.caps and c.caps.driver == "vivid"
    ]
    assert others and not any(
        c.caps and c.caps.single_planar_capture for c in others
    )  # the output node
    assert cli.main(["--list-cameras"]) == 0
    out = capsys.readouterr().out
    assert out == format_camera_list(list(cams.values())) + "\n"
    assert f"vivid ({cam.caps.bus_info}):" in out
    assert f"\t{vivid_camera}: video capture, driver vivid" in out
    assert "not a capture device" in out
    assert "* YUYV    YUYV 4:2:2" in out and "320x180@60 640x360@40" in out
    assert "also offered, not converted: VYUY, 422P, NV16" in out


def test_negotiation_asks_for_the_model_and_takes_what_vivid_gives(vivid_camera: str) -> None:
    def got(request: CameraRequest) -> tuple:
        with v4l2.V4l2Device(vivid_camera) as dev:
            n = negotiate(dev, request)
        assert (n.driver, n.card, n.bus_info) == ("vivid", "vivid", "platform:vivid-000")
        return n.fourcc, n.width_px, n.height_px, n.rate_hz

    assert got(CameraRequest(32, 21, 4.0)) == ("RGB3", 320, 180, 4.0)  # no conversion needed
    assert got(CameraRequest(32, 21, 4.0, "YUYV")) == ("YUYV", 320, 180, 4.0)
    assert got(CameraRequest(700, 400, 4.0, "YUYV")) == ("YUYV", 1280, 720, 4.0)  # covers it
    assert got(CameraRequest(32, 21, 3.0, "YUYV")) == ("YUYV", 320, 180, 4.0)  # next faster
    assert got(CameraRequest(32, 21, 100.0, "YUYV")) == ("YUYV", 320, 180, 60.0)  # fastest
    assert got(CameraRequest(5000, 5000, 1.0, "NV12")) == ("NV12", 3840, 2160, 1.0)  # largest
    with open_camera(vivid_camera, CameraRequest(32, 21, 10.0, "NV12")) as cam:
        frame = frames_from(cam, 1)[0]
        assert frame.image_rgb.shape == (180, 320, 3)
        line = cam.describe()
    assert line.startswith(
        f"{vivid_camera}: vivid (driver vivid, platform:vivid-000): NV12 "
        f"320x180 at 10 Hz (asked for 32x21 at 10 Hz, format NV12)"
    )


# What "the same picture" means per family: exact for RGB, a few levels for Y'CbCr (its
# rounding, chroma subsampling at the bars' edges), more for a Bayer mosaic's interpolation.
TOLERANCE = {0: 1.0, 1: 1.0, 2: 6.0, 3: 6.0, 4: 6.0, 5: 14.0, 6: 8.0, 9: 6.0}


def test_every_format_vivid_offers_converts_to_vivids_own_picture(vivid_camera: str) -> None:
    vivid.set_controls(vivid_camera, {vivid.OSD: vivid.OSD_NONE})  # colour bars, no text

    def picture(fmt: str) -> np.ndarray:
        with open_camera(vivid_camera, CameraRequest(320, 180, 30.0, fmt)) as cam:
            return frames_from(cam, 2)[-1].image_rgb

    reference = picture("RGB3")
    assert reference.std() > 20  # colour bars, not a blank frame
    with v4l2.V4l2Device(vivid_camera) as dev:
        offered = [f.fourcc for f in dev.formats()]
    tested, errors = [], {}
    for fmt in (f for f in offered if f in CONVERTERS and f not in ("MJPG", "JPEG")):
        got = picture(fmt)
        want = reference
        if fmt == "GREY":  # vivid's grey is full-range Rec. 709 luma (measured: its bars)
            luma = np.round(reference @ np.array([0.2126, 0.7152, 0.0722])).astype(np.uint8)
            want = np.repeat(luma[..., None], 3, axis=-1)
        diff = float(np.abs(got.astype(int) - want).mean())
        tested.append(fmt)
        if got.shape != reference.shape or diff > TOLERANCE[CONVERTERS[fmt].cost]:
            errors[fmt] = (got.shape, round(diff, 2))
    assert not errors, errors
    assert len(tested) >= 20, tested  # vivid offers 22 of them


def test_frames_carry_vivids_timestamps(vivid_camera: str) -> None:
    raws: list[v4l2.RawFrame] = []

    class Recording(v4l2.V4l2Device):
        def read(self, timeout_s: float) -> v4l2.RawFrame | None:
            raw = super().read(timeout_s)
            if raw is not None:
                raws.append(raw)
            return raw

    cam = CameraSource(
        CameraConfig(device=vivid_camera, request=CameraRequest(32, 21, 4.0, "YUYV")),
        open_device=Recording,
    )
    with cam:
        frames = frames_from(cam, 5)
        timestamps = cam.negotiated.timestamps
    assert timestamps == "driver (CLOCK_MONOTONIC)"
    assert len(raws) == 5 and all(r.monotonic and r.start_of_exposure for r in raws)
    # the frame's time is the buffer's timestamp (start of exposure), before it was dequeued
    assert [f.capture_ns for f in frames] == [r.timestamp_ns for r in raws]
    assert all(f.t_ns == f.capture_ns for f in frames)
    assert all(r.timestamp_ns < r.dequeued_ns for r in raws)


def test_an_unplugged_camera_is_reopened(vivid_camera: str) -> None:
    with open_camera(vivid_camera, CameraRequest(32, 21, 10.0, "YUYV")) as cam:
        frames_from(cam, 2)
        vivid.press_disconnect(vivid_camera)
        frames_from(cam, 2)
        texts = [text for _, text in cam.take_events()]
    assert any(f"camera {vivid_camera}: lost: gone (unplugged" in t for t in texts), texts
    assert any("reopened (attempt 1" in t for t in texts), texts
    assert any("frames again" in t for t in texts), texts


HOLDER = """
import sys, time
from stlstm.runtime.sources.v4l2 import V4l2Device
dev = V4l2Device(sys.argv[1])
dev.set_format("YUYV", 320, 180)
dev.start(2)
print("streaming", flush=True)
time.sleep(600)
"""


def test_a_busy_camera_is_one_clear_line(vivid_camera: str, tmp_path: Path, capsys) -> None:
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, vivid_camera], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None
        assert holder.stdout.readline().strip() == "streaming"
        with pytest.raises(
            SourceError,
            match=rf"camera {vivid_camera}: busy: another process "
            rf"is capturing from it \(fuser -v ",
        ):
            open_camera(vivid_camera, CameraRequest(32, 21, 4.0))
        model = write_mean_model(tmp_path / "m", frame_rate_hz=4.0)
        rc = cli.main(
            [
                "--model",
                str(model),
                "--camera",
                vivid_camera,
                "--no-mcap",
                "--can-interface",
                "virtual",
                "--can-channel",
                "busy",
            ]
        )
        err = capsys.readouterr().err
        assert rc == 1  # a run failure (README "Exit status")
        assert err.splitlines() == [
            (
                f"stlstm-run: error: camera {vivid_camera}: busy: another "
                f"process is capturing from it (fuser -v {vivid_camera} "
                f"names it)"
            )
        ]
    finally:
        holder.kill()
        holder.wait()


def test_a_camera_that_is_not_there_is_one_clear_line(
    vivid_camera: str, tmp_path: Path, capsys
) -> None:
    why = vivid.can_reload()
    if why:
        pytest.skip(why)
    assert vivid.unload()  # nobody holds it: the module goes, and its /dev nodes with it
    try:
        model = write_mean_model(tmp_path / "m", frame_rate_hz=4.0)
        rc = cli.main(
            [
                "--model",
                str(model),
                "--camera",
                vivid_camera,
                "--no-mcap",
                "--can-interface",
                "virtual",
                "--can-channel",
                "gone",
            ]
        )
        err = capsys.readouterr().err.splitlines()
        assert rc == 1 and len(err) == 1, err
        assert err[0].startswith(
            f"stlstm-run: error: camera {vivid_camera}: no such device {vivid_camera} ("
        )
        if not v4l2.video_nodes():
            assert "no /dev/video* device at all" in err[0]
            assert cli.main(["--list-cameras"]) == 1
            assert "no V4L2 camera" in capsys.readouterr().out
    finally:
        vivid.load()
    assert vivid.find_vivid() == vivid_camera

"""The V4L2 camera source over a fake device: negotiation, conversion, driver timestamps, the
reopen with backoff, the start-up errors, the listing, and the loop logging its events.

The fake (:class:`FakeDevice`) has V4l2Device's methods over an offer table and scripted
frames; the real kernel device (vivid) is exercised by tests/hil/test_camera_hil.py.
"""

from __future__ import annotations

import errno
import time
from dataclasses import dataclass, field

import can
import cv2
import numpy as np
import pytest

from stlstm.runtime import cli
from stlstm.runtime.core.config import LogConfig, LoopConfig, SessionConfig
from stlstm.runtime.log.reader import read_log
from stlstm.runtime.log.writer import TOPIC_IMAGE, TOPIC_LOG, TOPIC_TIMING, McapLogger
from stlstm.runtime.loop import run_loop
from stlstm.runtime.model_file import load_model
from stlstm.runtime.sources import v4l2
from stlstm.runtime.sources.camera import (
    CONVERTERS,
    CameraConfig,
    CameraListing,
    CameraRequest,
    CameraSource,
    ConversionError,
    convert_frame,
    format_camera_list,
    list_cameras,
    negotiate,
)
from stlstm.runtime.sources.files import SourceError
from tests.onnx_fixtures import write_mean_model
from tests.runtime_helpers import unique_channel, virtual_sender

# ---------------------------------------------------------------- the fake device

CAPTURE = v4l2.CAP_VIDEO_CAPTURE | v4l2.CAP_STREAMING
FLAGS_MONO = v4l2.BUF_FLAG_TIMESTAMP_MONOTONIC


def yuyv_bytes(rgb: np.ndarray) -> bytes:
    """RGB -> YUYV with BT.601 limited-range coefficients, written out independently of
    OpenCV (the inverse of what the camera module must undo)."""
    r, g, b = (rgb[..., i].astype(np.float64) for i in range(3))
    y = 16 + 0.257 * r + 0.504 * g + 0.098 * b
    u = 128 - 0.148 * r - 0.291 * g + 0.439 * b
    v = 128 + 0.439 * r - 0.368 * g - 0.071 * b
    u2 = (u[:, 0::2] + u[:, 1::2]) / 2
    v2 = (v[:, 0::2] + v[:, 1::2]) / 2
    out = np.empty((rgb.shape[0], rgb.shape[1] * 2), np.float64)
    out[:, 0::4], out[:, 2::4] = y[:, 0::2], y[:, 1::2]
    out[:, 1::4], out[:, 3::4] = u2, v2
    return np.clip(np.round(out), 0, 255).astype(np.uint8).tobytes()


def smooth_image(h: int = 24, w: int = 32) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return (
        np.stack([40 + 6 * xx, 60 + 5 * yy, 200 - 3 * xx - 2 * yy], -1)
        .clip(0, 255)
        .astype(np.uint8)
    )


@dataclass
class Offer:
    fourcc: str
    sizes: list[tuple[int, int]]
    rates_hz: list[int]


@dataclass
class FakeDevice:
    """V4l2Device's methods over ``offers``; ``frames`` is the script ``read`` plays: an
    image (delivered), None (nothing this poll) or an OSError (raised)."""

    path: str
    offers: list[Offer]
    frames: list = field(default_factory=list)
    card: str = "Fake Cam"
    caps: int = CAPTURE
    flags: int = FLAGS_MONO
    adjust_to: tuple[int, int] | None = None  # the driver's own size answer to S_FMT
    fail_set_format: int | None = None  # errno
    capture_delay_ns: int = 3_000_000  # driver timestamp this long before the dequeue
    calls: list = field(default_factory=list)
    stamps: list = field(default_factory=list)  # the driver timestamps handed out
    closed: bool = False

    def capabilities(self):
        return v4l2.DeviceCaps("fakedrv", self.card, "usb-0000:00:14.0-1", "6.1.0", self.caps)

    def formats(self):
        return [
            v4l2.FormatDesc(o.fourcc, f"{o.fourcc} desc", o.fourcc in ("MJPG", "JPEG"), False)
            for o in self.offers
        ]

    def _offer(self, fmt):
        return next(o for o in self.offers if o.fourcc == fmt)

    def frame_sizes(self, fmt):
        return [v4l2.SizeRange(w, h, w, h) for w, h in self._offer(fmt).sizes]

    def frame_intervals(self, fmt, w, h):
        return [v4l2.IntervalRange((1, r), (1, r)) for r in self._offer(fmt).rates_hz]

    def set_format(self, fmt, w, h):
        self.calls.append(("set_format", fmt, w, h))
        if self.fail_set_format:
            raise OSError(self.fail_set_format, "fake")
        w, h = self.adjust_to or (w, h)
        self.fmt = v4l2.PixelFormat(fmt, w, h, w * 2, w * h * 2, 1, 8, 0, 0)
        return self.fmt

    def get_rate(self):
        num, den = getattr(self, "rate", (1, 30))
        return v4l2.FrameRate(num, den, settable=True)

    def set_rate(self, num, den):
        self.calls.append(("set_rate", num, den))
        self.rate = (num, den)
        return self.get_rate()

    def start(self, buffers=4):
        self.calls.append(("start", buffers))
        self.sequence = 0

    def read(self, timeout_s):
        if not self.frames:
            time.sleep(min(timeout_s, 0.01))
            return None
        item = self.frames.pop(0)
        if isinstance(item, OSError):
            raise item
        if item is None:
            time.sleep(min(timeout_s, 0.01))
            return None
        now = time.monotonic_ns()
        self.sequence += 1
        data = yuyv_bytes(item) if self.fmt.fourcc == "YUYV" else item.tobytes()
        self.stamps.append(now - self.capture_delay_ns)
        return v4l2.RawFrame(data, self.sequence, self.stamps[-1], self.flags, now)

    def close(self):
        self.closed = True


WEBCAM = [
    Offer("YUYV", [(160, 120), (320, 240), (640, 480)], [30, 15, 5]),
    Offer("MJPG", [(320, 240), (1280, 720)], [30]),
]


def opener(*devices_or_errors):
    """An ``open_device`` that hands out these fakes (or raises these errors) in turn."""
    queue = list(devices_or_errors)

    def open_device(path):
        item = queue.pop(0) if len(queue) > 1 else queue[0]
        if isinstance(item, OSError):
            raise item
        item.path = path
        return item

    return open_device


REQUEST = CameraRequest(200, 66, 20.0)


def camera(device, request=REQUEST, **config) -> CameraSource:
    return CameraSource(
        CameraConfig(device="/dev/video3", request=request, **config),
        open_device=opener(device) if isinstance(device, FakeDevice) else device,
    )


def read_frames(source, n, timeout_s=5.0):
    out: list = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        frame = source.read(0.02)
        if frame is not None:
            out.append(frame)
    return out


# ---------------------------------------------------------------- negotiation


def test_negotiation_takes_the_smallest_size_that_covers_the_request_at_the_rate():
    dev = FakeDevice("", WEBCAM)
    got = negotiate(dev, CameraRequest(200, 66, 20.0))
    assert ("set_format", "YUYV", 320, 240) in dev.calls  # 160x120 is narrower than 200
    assert ("set_rate", 1, 30) in dev.calls  # 15 Hz would not reach 20 Hz
    assert (got.fourcc, got.width_px, got.height_px, got.rate_hz) == ("YUYV", 320, 240, 30.0)
    assert (got.card, got.driver, got.requested_rate_hz) == ("Fake Cam", "fakedrv", 20.0)


def test_negotiation_puts_the_frame_rate_before_the_format():
    dev = FakeDevice("", [Offer("YUYV", [(320, 240)], [5]), Offer("MJPG", [(320, 240)], [30])])
    assert negotiate(dev, CameraRequest(320, 240, 20.0)).fourcc == "MJPG"
    dev = FakeDevice("", [Offer("YUYV", [(320, 240)], [30]), Offer("MJPG", [(320, 240)], [30])])
    assert negotiate(dev, CameraRequest(320, 240, 20.0)).fourcc == "YUYV"  # cheaper


def test_the_slowest_rate_that_reaches_the_model_is_asked_for():
    dev = FakeDevice("", [Offer("YUYV", [(320, 240)], [60, 30, 25, 20, 10])])
    assert negotiate(dev, CameraRequest(320, 240, 20.0)).rate_hz == 20.0
    dev = FakeDevice("", [Offer("YUYV", [(320, 240)], [10, 5])])
    assert negotiate(dev, CameraRequest(320, 240, 20.0)).rate_hz == 10.0  # the best there is


def test_a_smaller_camera_is_taken_at_its_largest_size():
    dev = FakeDevice("", [Offer("YUYV", [(160, 120), (320, 240)], [30])])
    got = negotiate(dev, CameraRequest(640, 360, 20.0))
    assert (got.width_px, got.height_px) == (320, 240)


def test_what_the_driver_sets_is_what_counts():
    dev = FakeDevice("", WEBCAM, adjust_to=(352, 288))
    got = negotiate(dev, CameraRequest(200, 66, 20.0))
    assert (got.width_px, got.height_px) == (352, 288)
    assert "YUYV 352x288 at 30 Hz (asked for 200x66 at 20 Hz" in got.line()


def test_a_forced_format_is_used_or_named_as_missing():
    dev = FakeDevice("", WEBCAM)
    assert negotiate(dev, CameraRequest(200, 66, 20.0, "MJPG")).fourcc == "MJPG"
    with pytest.raises(
        SourceError,
        match=r"does not offer pixel format NV12 \(it offers: "
        r"YUYV, MJPG\)",
    ):
        negotiate(dev, CameraRequest(200, 66, 20.0, "NV12"))


def test_a_camera_without_a_convertible_format_is_a_clear_error():
    dev = FakeDevice("", [Offer("Y10B", [(320, 240)], [30]), Offer("H264", [(320, 240)], [30])])
    with pytest.raises(
        SourceError,
        match=r"none of its pixel formats \(Y10B, H264\) can be "
        r"converted \(stlstm converts: RGB3, ",
    ):
        negotiate(dev, CameraRequest(320, 240, 20.0))


# ---------------------------------------------------------------- conversion


def fmt_of(fourcc, w, h, bpl=0):
    return v4l2.PixelFormat(fourcc, w, h, bpl, 0, 1, 8, 0, 0)


def test_yuyv_and_its_byte_orders_convert_back_to_the_image():
    rgb = smooth_image()
    packed = np.frombuffer(yuyv_bytes(rgb), np.uint8).reshape(24, 16, 4)  # Y0 U Y1 V
    orders = {"YUYV": (0, 1, 2, 3), "UYVY": (1, 0, 3, 2), "YVYU": (0, 3, 2, 1)}
    for fourcc, order in orders.items():
        data = np.ascontiguousarray(packed[:, :, list(order)]).tobytes()
        got = convert_frame(data, fmt_of(fourcc, 32, 24))
        assert got.shape == (24, 32, 3) and got.dtype == np.uint8
        assert np.abs(got.astype(int) - rgb).mean() < 3.0, fourcc


def test_yuv420_formats_convert_back_to_the_image():
    rgb = smooth_image()
    i420 = cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_I420)  # (36, 32): Y, U, V planes
    y, u, v = i420[:24].reshape(-1), i420[24:30].reshape(-1), i420[30:].reshape(-1)
    uv = np.stack([u, v], -1).reshape(-1)
    vu = np.stack([v, u], -1).reshape(-1)
    layouts = {"YU12": [y, u, v], "YV12": [y, v, u], "NV12": [y, uv], "NV21": [y, vu]}
    for fourcc, planes in layouts.items():
        got = convert_frame(np.concatenate(planes).tobytes(), fmt_of(fourcc, 32, 24))
        assert np.abs(got.astype(int) - rgb).mean() < 3.0, fourcc


def test_packed_rgb_formats_are_exact_in_every_byte_order():
    rgb = smooth_image()
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    a = np.full_like(r, 7)
    memory = {
        "RGB3": (r, g, b),
        "BGR3": (b, g, r),
        "AR24": (b, g, r, a),
        "XR24": (b, g, r, a),
        "AB24": (r, g, b, a),
        "XB24": (r, g, b, a),
        "BA24": (a, r, g, b),
        "BX24": (a, r, g, b),
        "RA24": (a, b, g, r),
        "RX24": (a, b, g, r),
    }
    for fourcc, channels in memory.items():
        got = convert_frame(np.stack(channels, -1).tobytes(), fmt_of(fourcc, 32, 24))
        assert np.array_equal(got, rgb), fourcc


def test_padded_lines_are_skipped():
    rgb = smooth_image()
    padded = np.zeros((24, 32 * 3 + 16), np.uint8)
    padded[:, : 32 * 3] = rgb.reshape(24, -1)
    got = convert_frame(padded.tobytes(), fmt_of("RGB3", 32, 24, bpl=32 * 3 + 16))
    assert np.array_equal(got, rgb)


def test_bayer_grey_rgb565_and_jpeg():
    rgb = smooth_image()
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    bggr = np.empty_like(r)  # B G / G R
    bggr[0::2, 0::2], bggr[0::2, 1::2] = b[0::2, 0::2], g[0::2, 1::2]
    bggr[1::2, 0::2], bggr[1::2, 1::2] = g[1::2, 0::2], r[1::2, 1::2]
    got = convert_frame(bggr.tobytes(), fmt_of("BA81", 32, 24))
    inner = (slice(2, -2), slice(2, -2))
    assert np.abs(got[inner].astype(int) - rgb[inner]).mean() < 6.0
    grey = convert_frame(g.tobytes(), fmt_of("GREY", 32, 24))
    assert np.array_equal(grey, np.stack([g, g, g], -1))
    limited = (16 + g.astype(float) * 219 / 255).round().astype(np.uint8)
    said = v4l2.PixelFormat("GREY", 32, 24, 0, 0, 1, 8, 0, v4l2.QUANTIZATION_LIM_RANGE)
    grey = convert_frame(limited.tobytes(), said)
    assert np.abs(grey.astype(int) - np.stack([g, g, g], -1)).max() <= 1
    rgb565 = ((r.astype(np.uint16) >> 3) << 11) | ((g.astype(np.uint16) >> 2) << 5) | (b >> 3)
    got = convert_frame(rgb565.astype("<u2").tobytes(), fmt_of("RGBP", 32, 24))
    assert np.abs(got.astype(int) - rgb).max() <= 8
    _, jpeg = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95]
    )
    got = convert_frame(jpeg.tobytes(), fmt_of("MJPG", 32, 24))
    assert np.abs(got.astype(int) - rgb).mean() < 4.0


def test_short_or_corrupt_buffers_are_conversion_errors():
    with pytest.raises(ConversionError, match="a 32x24 YUYV frame needs 1536"):
        convert_frame(b"\0" * 1000, fmt_of("YUYV", 32, 24))
    with pytest.raises(ConversionError, match="do not decode as JPEG"):
        convert_frame(b"\xff\xd8 not a jpeg", fmt_of("MJPG", 32, 24))
    assert {"YUYV", "MJPG", "NV12", "RGB3", "BGR3"} <= set(CONVERTERS)


# ---------------------------------------------------------------- the source


def test_frames_carry_the_driver_timestamp_as_capture_time():
    img = smooth_image(240, 320)
    dev = FakeDevice("", WEBCAM, frames=[img, img, img])
    with camera(dev) as cam:
        frames = read_frames(cam, 3)
    assert len(frames) == 3
    for f in frames:
        assert f.capture_ns == f.t_ns and 0 < time.monotonic_ns() - f.capture_ns < 5e9
        assert f.image_rgb.shape == (240, 320, 3)
    assert dev.closed


def test_a_driver_timestamp_that_is_not_monotonic_falls_back_to_dequeue_time():
    img = smooth_image(240, 320)
    dev = FakeDevice("", WEBCAM, frames=[img, img], flags=0)
    with camera(dev) as cam:
        frames = read_frames(cam, 2)
        events = cam.take_events()
    assert len(frames) == 2
    assert (
        "dequeue time (the driver's timestamps are not CLOCK_MONOTONIC)"
        in cam.negotiated.timestamps
    )
    assert any("frame times are the dequeue time" in text for _, text in events)


def test_a_lost_camera_is_reopened_with_bounded_backoff_until_it_returns():
    img = smooth_image(240, 320)
    first = FakeDevice("", WEBCAM, frames=[img, OSError(errno.ENODEV, "gone")])
    gone = OSError(errno.ENOENT, "No such file or directory")
    back = FakeDevice("", WEBCAM, frames=[img, img])
    cam = CameraSource(
        CameraConfig(
            device="/dev/video3",
            request=CameraRequest(200, 66, 20.0),
            reopen_backoff_initial_s=0.02,
            reopen_backoff_max_s=0.08,
        ),
        open_device=opener(first, gone, gone, gone, gone, back),
    )
    with cam:
        frames = read_frames(cam, 3)
        texts = [text for _, text in cam.take_events()]
    assert len(frames) == 3 and first.closed
    assert "camera /dev/video3: lost: gone (unplugged, or its driver was unloaded)" in texts[0]
    failed = [t for t in texts if "reopen" in t and "failed" in t]
    assert len(failed) == 4 and all("no such device /dev/video3" in t for t in failed)
    waits = [
        float(t.rsplit("reopening in ", 1)[1].split(" s")[0]) for t in texts if "reopening in" in t
    ]
    assert waits == [0.02, 0.04, 0.08, 0.08, 0.08]  # doubling, bounded
    assert any("reopened (attempt 5" in t for t in texts)
    assert "frames again" in texts[-1]


def test_a_stalled_camera_is_closed_and_reopened():
    img = smooth_image(240, 320)
    stalled = FakeDevice("", WEBCAM, frames=[img] + [None] * 1000)
    fresh = FakeDevice("", WEBCAM, frames=[img])
    cam = CameraSource(
        CameraConfig(
            device="/dev/video3",
            request=CameraRequest(200, 66, 20.0),
            stall_timeout_s=0.15,
            reopen_backoff_initial_s=0.01,
        ),
        open_device=opener(stalled, fresh),
    )
    with cam:
        frames = read_frames(cam, 2)
        texts = [text for _, text in cam.take_events()]
    assert len(frames) == 2 and stalled.closed
    assert "stalled: no frame for" in texts[0]
    assert any("reopened" in t for t in texts)


@pytest.mark.parametrize(
    ("error", "expected"),
    [
        (
            OSError(errno.ENOENT, "x"),
            r"camera /dev/video7: no such device /dev/video7 \(no /dev/video\* device at all",
        ),
        (OSError(errno.EACCES, "x"), r"permission denied on /dev/video7 \(join the 'video' group"),
        (OSError(errno.EBUSY, "x"), r"/dev/video7: busy: another process is capturing from it"),
    ],
)
def test_start_up_errors_are_one_clear_line(error, expected, monkeypatch):
    monkeypatch.setattr(v4l2, "video_nodes", lambda dev_dir="/dev": [])
    with pytest.raises(SourceError, match=expected):
        CameraSource(CameraConfig(device="7"), open_device=opener(error))


def test_a_busy_camera_found_when_setting_the_format():
    dev = FakeDevice("", WEBCAM, fail_set_format=errno.EBUSY)
    with pytest.raises(
        SourceError,
        match=r"/dev/video3: busy: another process is capturing "
        r"from it \(fuser -v /dev/video3 names it\)",
    ):
        camera(dev)
    assert dev.closed


def test_a_node_that_is_not_a_camera_is_named():
    dev = FakeDevice("", WEBCAM, caps=0x2, card="Fake Out")
    with pytest.raises(SourceError, match=r"Fake Out \(fakedrv\) is not a video capture device"):
        camera(dev)


def test_a_real_missing_device_node():
    with pytest.raises(
        SourceError,
        match=r"camera /dev/video-none: no such device "
        r"/dev/video-none",
    ):
        CameraSource(CameraConfig(device="/dev/video-none"))


# ---------------------------------------------------------------- listing


def test_listing_groups_nodes_and_marks_converted_formats(tmp_path):
    for name in ("video0", "video1", "video10", "media0"):
        (tmp_path / name).touch()
    devices = {
        str(tmp_path / "video0"): FakeDevice("", [*WEBCAM, Offer("H264", [(1920, 1080)], [30])]),
        str(tmp_path / "video1"): FakeDevice("", [], caps=v4l2.CAP_STREAMING),  # metadata node
    }

    def open_device(path):
        if path not in devices:
            raise OSError(errno.EACCES, "Permission denied")
        devices[path].path = path
        return devices[path]

    cams = list_cameras(tmp_path, open_device)
    assert [c.path for c in cams] == [str(tmp_path / n) for n in ("video0", "video1", "video10")]
    text = format_camera_list(cams)
    assert "Fake Cam (usb-0000:00:14.0-1):" in text
    assert f"{tmp_path}/video0: video capture, driver fakedrv" in text
    assert f"{tmp_path}/video1: not a capture device" in text
    assert "permission denied" in text
    assert "* YUYV" in text and "160x120@30 320x240@30 640x480@30" in text
    assert "also offered, not converted: H264" in text and "* H264" not in text
    assert text.endswith(
        "1 capture device(s); * = a pixel format stlstm-run converts; sizes as WxH@fastest Hz"
    )


def test_list_cameras_with_none_says_so(monkeypatch, capsys):
    monkeypatch.setattr(cli, "list_cameras", list)
    assert cli.main(["--list-cameras"]) == 1
    assert "no V4L2 camera: there is no /dev/video* device" in capsys.readouterr().out
    monkeypatch.setattr(cli, "list_cameras", lambda: [CameraListing("/dev/video0", None, [], "x")])
    assert cli.main(["--list-cameras"]) == 0


# ---------------------------------------------------------------- in the loop


def test_the_loop_logs_camera_events_and_capture_times(tmp_path):
    model_path = write_mean_model(tmp_path / "m", frame_rate_hz=20.0)
    model = load_model(model_path, SessionConfig(), stream=False)
    img = smooth_image(240, 320)
    delay_ns = 40_000_000
    dev = FakeDevice(
        "", WEBCAM, frames=[img] * 4 + [OSError(errno.ENODEV, "gone")], capture_delay_ns=delay_ns
    )
    # More frames after the reopen than the run needs: the camera is a realtime source, so the
    # loop's one-slot mailbox may drop a frame when the machine is loaded (the run must still
    # reach max_frames, and ends after duration_s whatever happens).
    back = FakeDevice("", WEBCAM, frames=[img] * 40, capture_delay_ns=delay_ns)
    cam = CameraSource(
        CameraConfig(
            device="/dev/video3", request=CameraRequest(32, 16, 20.0), reopen_backoff_initial_s=0.05
        ),
        open_device=opener(dev, back),
    )
    channel = unique_channel("cam")
    mcap = tmp_path / "cam.mcap"
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        epoch = 1_700_000_000 * 10**9  # a fixed "wall clock": epoch + monotonic
        logger = McapLogger(
            mcap, LogConfig(path=str(mcap)), clock_ns=lambda: epoch + time.monotonic_ns()
        )
        with virtual_sender(channel) as tx, logger as log, cam:
            # the reopen's gap gives inactive deadline commands (the loop's own clock)
            summary = run_loop(LoopConfig(max_frames=8, duration_s=20.0), cam, model, tx, log)
    finally:
        rx.shutdown()
    assert summary.frames == 8
    contents = read_log(mcap)
    texts = [m.message for m in contents.topic(TOPIC_LOG)]
    assert any("/dev/video3: lost: gone" in t for t in texts)
    assert any("reopened" in t for t in texts)
    # The image time is the driver's capture time (40 ms before the dequeue), on the log's
    # epoch clock, and the frame's latency runs from it.
    images = contents.topic(TOPIC_IMAGE)
    stamps = np.array([m.timestamp.ToNanoseconds() - epoch for m in images])
    assert len(stamps) == 8
    # each logged image carries the capture time of one frame the device gave (those the
    # mailbox dropped under load are skipped), in order
    captured = np.array(dev.stamps + back.stamps)
    nearest = np.abs(stamps[:, None] - captured[None, :]).argmin(axis=1)
    assert np.abs(stamps - captured[nearest]).max() < 1e6
    assert (np.diff(nearest) > 0).all()
    latencies = [t["latency_ns"] for t in contents.topic(TOPIC_TIMING) if t["frame_index"] >= 0]
    assert len(latencies) == 8 and min(latencies) >= delay_ns

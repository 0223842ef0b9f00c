"""Tests of the synthetic drive renderer (stlstm.runtime.data.synthetic)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stlstm.runtime.core.angle import STEERING_WHEEL
from stlstm.runtime.data.base import DataError, Drive
from stlstm.runtime.data.synthetic import (
    MAX_ROAD_WHEEL_DEG,
    RATE_HZ,
    STEERING_RATIO,
    SyntheticDrive,
    SyntheticFrame,
    synthetic_drives,
)


@pytest.fixture(scope="module")
def drive() -> SyntheticDrive:
    return SyntheticDrive(400, seed=7)


def test_frame_shape_dtype(drive: SyntheticDrive) -> None:
    f = drive.read_frame(0)
    assert f.shape == (160, 320, 3)
    assert f.dtype == np.uint8
    assert 20 < f.mean() < 235  # neither black nor saturated
    assert f.std() > 10


def test_deterministic_by_seed(drive: SyntheticDrive) -> None:
    again = SyntheticDrive(400, seed=7)
    np.testing.assert_array_equal(drive.steering_deg, again.steering_deg)
    for i in (0, 123, 399):
        np.testing.assert_array_equal(drive.read_frame(i), again.read_frame(i))


def test_random_access_order_independent(drive: SyntheticDrive) -> None:
    late = drive.read_frame(300)
    drive.read_frame(5)
    np.testing.assert_array_equal(drive.read_frame(300), late)


def test_different_seeds_differ(drive: SyntheticDrive) -> None:
    other = SyntheticDrive(400, seed=8)
    assert not np.allclose(drive.steering_deg, other.steering_deg)
    assert np.abs(drive.read_frame(50).astype(int) - other.read_frame(50)).mean() > 5
    seg = SyntheticDrive(400, seed=7, segment=1)
    assert not np.allclose(drive.steering_deg, seg.steering_deg)


def test_labels_finite_nonconstant_bounded(drive: SyntheticDrive) -> None:
    st = drive.steering_deg
    assert st.dtype == np.float32 and st.shape == (400,)
    assert np.isfinite(st).all()
    assert st.std() > 0.5
    assert np.abs(st).max() <= STEERING_RATIO * MAX_ROAD_WHEEL_DEG + 1e-3
    np.testing.assert_array_equal(np.diff(drive.timestamps_ns), int(1e9 / RATE_HZ))


def test_label_is_the_steering_wheel_angle(drive: SyntheticDrive) -> None:
    """The stated ratio ties the label to the road-wheel angle the bicycle model steers with."""
    np.testing.assert_allclose(
        drive.steering_deg, STEERING_RATIO * drive.road_wheel_deg, rtol=1e-6, atol=1e-4
    )
    assert np.abs(drive.road_wheel_deg).max() <= MAX_ROAD_WHEEL_DEG + 1e-6
    assert drive.as_drive().steering_quantity == STEERING_WHEEL


def test_left_bend_is_positive() -> None:
    """Sign (ISO 8855): where the road bends left (positive curvature: the heading turns
    counter-clockwise), the label is positive, and the road in the image curves to the left."""
    d = SyntheticDrive(1500, seed=1)
    k = d.curvature_ahead_per_m
    left = np.nonzero(k > 0.02)[0]
    assert left.size > 20
    i = int(left[np.argmax(d.steering_deg[left])])
    assert d.steering_deg[i] > 30.0  # a bend's steering-wheel angle, tens of degrees
    assert np.mean(d.steering_deg[left] > 0) > 0.9
    # The image: far up the road (near the horizon) the asphalt lies left of where it is at the
    # bottom of the frame. Road pixels: darker and greyer than grass and sky.
    img = d.read_frame(i).astype(np.float32)
    grey = img.std(axis=2) < 12

    def road_centre(row: int) -> float:
        cols = np.nonzero(grey[row] & (img[row].mean(axis=1) < 150))[0]
        return float(np.median(cols))

    assert road_centre(80) < road_centre(140) - 10


def test_consecutive_frames_carry_motion(drive: SyntheticDrive) -> None:
    a, b = drive.read_frame(200).astype(np.float32), drive.read_frame(201).astype(np.float32)
    far = drive.read_frame(380).astype(np.float32)
    step = np.abs(a - b).mean()
    assert step > 0.5  # something moved (beyond the noise: checked on the road below)
    assert step < np.abs(a - far).mean()  # but neighbours are more alike than distant frames
    road_a, road_b = a[110:150], b[110:150]
    assert np.abs(cv2.blur(road_a, (5, 5)) - cv2.blur(road_b, (5, 5))).max() > 20


def test_label_follows_road_curvature() -> None:
    d = SyntheticDrive(1500, seed=1)
    k = d.curvature_ahead_per_m
    curve = np.abs(k) > 0.01
    assert curve.sum() > 100
    agree = np.sign(d.steering_deg[curve]) == np.sign(k[curve])
    assert agree.mean() > 0.85
    assert np.corrcoef(d.steering_deg, k)[0, 1] > 0.6


def test_label_visible_in_image() -> None:
    """A linear model on 16x32 grey frames beats the zero predictor on later, unseen frames."""
    feats, labels, held_out = [], [], []
    for seg in range(3):
        d = SyntheticDrive(200, seed=5, segment=seg)
        for i in range(200):
            small = cv2.resize(d.read_frame(i), (32, 16), interpolation=cv2.INTER_AREA)
            feats.append(small.astype(np.float32).ravel() / 255.0)
            labels.append(d.steering_deg[i])
            held_out.append(i >= 150)
    x, y, test = np.array(feats), np.array(labels), np.array(held_out)
    mu, y_mu = x[~test].mean(0), y[~test].mean()
    a = x[~test] - mu
    w = np.linalg.solve(a.T @ a + 0.1 * np.eye(a.shape[1]), a.T @ (y[~test] - y_mu))
    pred = (x[test] - mu) @ w + y_mu
    rmse = np.sqrt(np.mean((pred - y[test]) ** 2))
    rmse_zero = np.sqrt(np.mean(y[test] ** 2))
    assert rmse < 0.75 * rmse_zero, (rmse, rmse_zero)


def test_iterator_matches_random_access() -> None:
    d = SyntheticDrive(5, seed=2)
    got = list(d)
    assert [f.index for f in got] == [0, 1, 2, 3, 4]
    assert isinstance(got[0], SyntheticFrame)
    np.testing.assert_array_equal(got[3].frame_rgb, d.read_frame(3))
    assert got[3].steering_deg == pytest.approx(float(d.steering_deg[3]))
    assert got[3].t_ns == 3 * 50_000_000
    assert [f.index for f in d.frames(start=3)] == [3, 4]


def test_synthetic_drives_split() -> None:
    drives = synthetic_drives(n_frames=3500, seed=4, segment_frames=1500)
    assert [len(d) for d in drives] == [1500, 1500, 500]
    assert all(isinstance(d, Drive) for d in drives)
    assert len({d.name for d in drives}) == 3
    assert drives[2].rate_hz == RATE_HZ
    assert (drives[2].frame_height_px, drives[2].frame_width_px) == (160, 320)
    assert drives[1].read_frame(10).shape == (160, 320, 3)
    assert not np.allclose(drives[0].steering_deg[:500], drives[2].steering_deg)
    again = synthetic_drives(n_frames=3500, seed=4, segment_frames=1500)
    np.testing.assert_array_equal(drives[1].read_frame(77), again[1].read_frame(77))


def test_bad_arguments_raise() -> None:
    with pytest.raises(DataError, match="n_frames"):
        synthetic_drives(n_frames=0)
    with pytest.raises(DataError, match="n_frames"):
        SyntheticDrive(0)
    with pytest.raises(DataError, match="out of range"):
        SyntheticDrive(3).read_frame(3)

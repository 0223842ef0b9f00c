"""Synthetic drive: a procedural dashcam renderer of a continuous drive (the embedded default).

A car drives along a procedurally generated two-lane road and a pinhole dashcam renders it:
the road curves (clothoid-like sections of constant curvature joined smoothly), the lanes have
edge lines and a dashed or solid centre line, the scenery (sky, hills, grass, asphalt, shadows,
lighting, sensor noise) varies from drive to drive and along a drive. Nothing is downloaded.

The label comes from the geometry: a kinematic bicycle model follows the lane centre with a
pure-pursuit controller (look-ahead ``LOOKAHEAD_M``) while a smooth yaw disturbance (cross-wind,
camber) pushes it off the centre line. The controller sets the road-wheel angle (within
+-``MAX_ROAD_WHEEL_DEG``); the synthetic car has a stated overall steering ratio,
``STEERING_RATIO`` (15, a typical passenger car's), and the label is its **steering-wheel angle
in degrees, positive = left** (counter-clockwise, ISO 8855), = ratio x road-wheel angle: the
quantity the bus carries (``stlstm.runtime.core.angle``), as comma.ai's and Udacity CH2's labels.
``road_wheel_deg`` keeps the road-wheel angle. The label is a function of where the lane centre
lies ``LOOKAHEAD_M`` ahead of the car, which the image shows: road curvature ahead, lateral
offset and heading relative to the lane.

Everything is deterministic by seed. The whole trajectory is precomputed at construction (a short
scalar loop, 4 integration steps per frame); ``read_frame(i)`` renders frame ``i`` from its
pose, vectorised in numpy (a few ms per 320x160 frame), so random access by index is cheap and
gives the same pixels every time. Frames are 320x160 (W x H) RGB uint8 at 20 Hz.

API: ``synthetic_drives(n_frames, seed, segment_frames) -> list[Drive]`` (several continuous
drives, each with its own seed-derived scenery) and ``SyntheticDrive`` (one drive; iterate it for
a stream of ``SyntheticFrame`` in time order, as a camera source would).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..core.angle import STEERING_WHEEL
from .base import NATIVE_HEIGHT_PX, NATIVE_WIDTH_PX, DataError, Drive

RATE_HZ = 20.0
WHEELBASE_M = 2.7
LOOKAHEAD_M = 10.0
MAX_ROAD_WHEEL_DEG = 25.0  # the controller's road-wheel angle limit
STEERING_RATIO = 15.0  # steering-wheel angle / road-wheel angle of the synthetic car
LANE_WIDTH_M = 3.5
SHOULDER_M = 0.6
LINE_HALF_WIDTH_M = 0.075
CAMERA_HEIGHT_M = 1.25
FOCAL_PX = 230.0
HORIZON_ROW_PX = 70.0  # horizon row of the 160-row frame at zero pitch
ROAD_STEP_M = 0.5  # resolution of the precomputed road centre line
VIEW_BEHIND_M = 2.0
VIEW_AHEAD_M = 160.0
SUBSTEPS = 4  # integration steps per frame
DASH_PERIOD_M = 12.0
DASH_LENGTH_M = 4.0

# Centre-line styles, per road section.
_CENTRE_DASHED_WHITE, _CENTRE_SOLID_YELLOW, _CENTRE_DOUBLE_YELLOW, _CENTRE_NONE = range(4)
_WHITE = np.array([0.92, 0.92, 0.90], np.float32)
_YELLOW = np.array([0.93, 0.76, 0.22], np.float32)
_GRASS_BASES = np.array(
    [
        [0.24, 0.42, 0.16],
        [0.40, 0.45, 0.20],
        [0.58, 0.52, 0.30],
        [0.16, 0.30, 0.12],
        [0.62, 0.58, 0.48],
        [0.35, 0.33, 0.28],
    ],
    np.float32,
)


@dataclass(frozen=True)
class SyntheticFrame:
    """One frame of a synthetic stream: time (ns on the drive's clock), RGB image, label (the
    steering-wheel angle, deg, positive = left)."""

    index: int
    t_ns: int
    frame_rgb: np.ndarray  # (160, 320, 3) uint8
    steering_deg: float


@dataclass(frozen=True)
class _Scenery:
    """Per-drive palette and texture statistics (drawn from the drive's seed)."""

    sky_top: np.ndarray
    sky_horizon: np.ndarray
    hills: np.ndarray
    grass: np.ndarray
    asphalt: np.ndarray
    haze: np.ndarray
    hood: np.ndarray
    fog_dist_m: float
    asphalt_texture_amp: float
    grass_texture_amp: float
    shadow_strength: float
    noise_std: float
    hills_height_px: float


def _smooth_noise(rng: np.random.Generator, n: int, corr: float) -> np.ndarray:
    """(n,) float64 smooth random signal, zero mean, unit std, correlation length ~corr samples."""
    half = int(3 * corr) + 1
    white = rng.standard_normal(n + 2 * half)
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / max(corr, 1e-3)) ** 2)
    sig = np.convolve(white, k / k.sum(), mode="valid")[:n]
    return (sig - sig.mean()) / (sig.std() + 1e-12)


def _draw_scenery(rng: np.random.Generator) -> _Scenery:
    overcast = rng.random() < 0.3
    if overcast:
        g = rng.uniform(0.55, 0.8)
        sky_top = np.array([g, g, g + 0.03]) * rng.uniform(0.85, 1.0)
        sky_horizon = np.array([g, g, g]) * 1.1
    else:
        sky_top = np.array([0.22, 0.42, 0.78]) + rng.uniform(-0.08, 0.08, 3)
        sky_horizon = np.array([0.72, 0.80, 0.90]) + rng.uniform(-0.08, 0.06, 3)
    grass = (
        _GRASS_BASES[rng.integers(len(_GRASS_BASES))]
        * rng.uniform(0.92, 1.08, 3)
        * rng.uniform(0.85, 1.15)
    )
    asphalt = np.full(3, rng.uniform(0.22, 0.48)) * rng.uniform(0.94, 1.06, 3)
    hills = (grass * rng.uniform(0.4, 0.8) + sky_horizon * 0.3) * rng.uniform(0.7, 1.0)

    def f32(a: object) -> np.ndarray:
        return np.clip(np.asarray(a, np.float32), 0.0, 1.0)

    return _Scenery(
        sky_top=f32(sky_top),
        sky_horizon=f32(sky_horizon),
        hills=f32(hills),
        grass=f32(grass),
        asphalt=f32(asphalt),
        haze=f32(sky_horizon * 0.9 + 0.05),
        hood=f32(np.full(3, rng.uniform(0.05, 0.25)) * rng.uniform(0.8, 1.2, 3)),
        fog_dist_m=float(rng.uniform(120.0, 400.0) if not overcast else rng.uniform(70.0, 200.0)),
        asphalt_texture_amp=float(rng.uniform(0.04, 0.12)),
        grass_texture_amp=float(rng.uniform(0.10, 0.30)),
        shadow_strength=float(0.0 if overcast else rng.uniform(0.0, 0.55)),
        noise_std=float(rng.uniform(1.0, 6.0) / 255.0),
        hills_height_px=float(rng.uniform(2.0, 14.0)),
    )


def _road_curvature(rng: np.random.Generator, n_pts: int) -> np.ndarray:
    """(n_pts,) curvature per metre at ROAD_STEP_M spacing: straights and curves, smoothed."""
    kappa = np.empty(n_pts)
    i = 0
    while i < n_pts:
        length = int(rng.uniform(25.0, 140.0) / ROAD_STEP_M)
        k = 0.0 if rng.random() < 0.3 else rng.choice([-1.0, 1.0]) * rng.uniform(0.006, 0.055)
        kappa[i : i + length] = k
        i += length
    half = int(12.0 / ROAD_STEP_M)
    win = np.hanning(2 * half + 1)
    padded = np.pad(kappa, half, mode="edge")
    return np.convolve(padded, win / win.sum(), mode="valid")


def _texture(rng: np.random.Generator, shape: tuple[int, int], blur: int) -> np.ndarray:
    """Tileable-ish noise texture in [-1, 1], float32, blurred by a (2*blur+1) box."""
    t = rng.standard_normal(shape)
    for axis in (0, 1):
        acc = np.zeros_like(t)
        for d in range(-blur, blur + 1):
            acc += np.roll(t, d, axis=axis)
        t = acc
    t /= np.abs(t).max() + 1e-12
    return t.astype(np.float32)


class SyntheticDrive:
    """One continuous synthetic drive of ``n_frames`` frames at 20 Hz, deterministic by seed.

    ``segment`` selects an independent drive (its own road and scenery) for the same ``seed``.
    Attributes (per frame, float arrays of length n_frames): ``steering_deg`` (the label: the
    steering-wheel angle, deg, + = left), ``road_wheel_deg`` (= steering_deg / STEERING_RATIO),
    ``timestamps_ns`` (int64, from 0), ``curvature_per_m`` (road curvature at the car, + =
    turning left), ``curvature_ahead_per_m`` (at LOOKAHEAD_M ahead), ``lateral_offset_m`` (car
    left of lane centre), ``heading_error_rad`` (car heading minus road heading, + = left),
    ``speed_mps``. Iterating yields ``SyntheticFrame`` in time order. Raises DataError for a bad
    frame count.
    """

    def __init__(self, n_frames: int = 1500, seed: int = 0, segment: int = 0):
        if n_frames < 1:
            raise DataError(f"synthetic: n_frames must be >= 1, found {n_frames}")
        self.n_frames = int(n_frames)
        self.seed = int(seed)
        self.segment = int(segment)
        self.name = f"synthetic-s{self.seed}-d{self.segment}"
        self.rate_hz = RATE_HZ
        ss = np.random.SeedSequence([self.seed, self.segment, 0x57A7])
        road_ss, traj_ss, scene_ss = ss.spawn(3)
        self._build_trajectory_and_road(
            np.random.default_rng(road_ss), np.random.default_rng(traj_ss)
        )
        self._build_scenery(np.random.default_rng(scene_ss))
        self.timestamps_ns = np.arange(self.n_frames, dtype=np.int64) * int(1e9 / RATE_HZ)
        self._cols = np.arange(NATIVE_WIDTH_PX, dtype=np.float32) + 0.5

    # --- precomputation ------------------------------------------------------------------
    def _build_trajectory_and_road(
        self, rng_road: np.random.Generator, rng_traj: np.random.Generator
    ) -> None:
        n = self.n_frames
        dt = 1.0 / RATE_HZ
        speed = np.clip(11.0 + 3.0 * _smooth_noise(rng_traj, n, 120.0), 6.0, 18.0)
        total_m = float(speed.sum() * dt) + VIEW_AHEAD_M + LOOKAHEAD_M + 20.0
        n_pts = int(total_m / ROAD_STEP_M) + 8
        kappa = _road_curvature(rng_road, n_pts)
        phi = np.concatenate([[0.0], np.cumsum(kappa[:-1]) * ROAD_STEP_M])
        x = np.concatenate([[0.0], np.cumsum(np.cos(phi[:-1])) * ROAD_STEP_M])
        y = np.concatenate([[0.0], np.cumsum(np.sin(phi[:-1])) * ROAD_STEP_M])
        self._kappa, self._phi, self._x, self._y = kappa, phi, x, y
        # Yaw disturbance (rad/s) and camera pitch bumps (px), smooth in time.
        yaw_dist = 0.07 * _smooth_noise(rng_traj, n, 25.0) + 0.02 * _smooth_noise(rng_traj, n, 4.0)
        self._pitch_px = (0.8 * _smooth_noise(rng_traj, n, 6.0)).astype(np.float32)
        # Per-section marking styles along the road (~150-400 m each).
        n_sec = int(total_m / 150.0) + 2
        sec_len = rng_road.uniform(150.0, 400.0, n_sec)
        self._sec_end_m = np.cumsum(sec_len)
        self._sec_centre = rng_road.choice(4, n_sec, p=[0.5, 0.2, 0.2, 0.1])
        self._sec_edges = rng_road.random(n_sec) < 0.8
        self._asphalt_tone = (1.0 + 0.12 * _smooth_noise(rng_road, n_pts, 60.0)).astype(np.float32)
        self._simulate(speed, yaw_dist, e0=float(rng_traj.uniform(-0.5, 0.5)))

    def _road_at(self, arr: np.ndarray, s_m: float) -> float:
        f = s_m / ROAD_STEP_M
        i = min(max(int(f), 0), arr.shape[0] - 2)
        w = f - i
        return float(arr[i] * (1.0 - w) + arr[i + 1] * w)

    def _pose(self, s: float, e: float, psi: float) -> tuple[float, float, float]:
        phi = self._road_at(self._phi, s)
        x = self._road_at(self._x, s) - e * math.sin(phi)
        y = self._road_at(self._y, s) + e * math.cos(phi)
        return x, y, phi + psi

    def _pure_pursuit_rad(self, s: float, e: float, psi: float) -> float:
        x, y, theta = self._pose(s, e, psi)
        dx = self._road_at(self._x, s + LOOKAHEAD_M) - x
        dy = self._road_at(self._y, s + LOOKAHEAD_M) - y
        fwd = math.cos(theta) * dx + math.sin(theta) * dy
        lat = -math.sin(theta) * dx + math.cos(theta) * dy
        alpha = math.atan2(lat, fwd)
        delta = math.atan(2.0 * WHEELBASE_M * math.sin(alpha) / math.hypot(fwd, lat))
        lim = math.radians(MAX_ROAD_WHEEL_DEG)
        return min(max(delta, -lim), lim)

    def _simulate(self, speed: np.ndarray, yaw_dist: np.ndarray, e0: float) -> None:
        """Kinematic bicycle in Frenet coordinates (s along the road, e left offset, psi)."""
        n = self.n_frames
        h = 1.0 / RATE_HZ / SUBSTEPS
        out = np.zeros((n, 7))
        s, e, psi = 5.0, e0, 0.0
        for i in range(n):
            delta = self._pure_pursuit_rad(s, e, psi)
            x, y, theta = self._pose(s, e, psi)
            out[i] = (s, e, psi, x, y, theta, delta)
            v = float(speed[i])
            for _ in range(SUBSTEPS):
                k = self._road_at(self._kappa, s)
                s_dot = v * math.cos(psi) / max(1.0 - k * e, 0.2)
                e += v * math.sin(psi) * h
                psi += (v * math.tan(delta) / WHEELBASE_M + yaw_dist[i] - k * s_dot) * h
                s += s_dot * h
        self._s_m, self.lateral_offset_m, self.heading_error_rad = out[:, 0], out[:, 1], out[:, 2]
        self._car_x, self._car_y, self._car_theta = out[:, 3], out[:, 4], out[:, 5]
        self.road_wheel_deg = np.degrees(out[:, 6]).astype(np.float32)
        self.steering_deg = (self.road_wheel_deg * np.float32(STEERING_RATIO)).astype(np.float32)
        self.speed_mps = speed
        idx = np.clip(self._s_m / ROAD_STEP_M, 0, self._kappa.shape[0] - 1).astype(int)
        self.curvature_per_m = self._kappa[idx]
        idx_ahead = np.clip(
            (self._s_m + LOOKAHEAD_M) / ROAD_STEP_M, 0, self._kappa.shape[0] - 1
        ).astype(int)
        self.curvature_ahead_per_m = self._kappa[idx_ahead]

    def _build_scenery(self, rng: np.random.Generator) -> None:
        self._scene = _draw_scenery(rng)
        n = self.n_frames
        self._light_gain = (1.0 + 0.12 * _smooth_noise(rng, n, 80.0)).astype(np.float32)
        self._light_tint = (1.0 + 0.03 * rng.standard_normal(3)).astype(np.float32)
        self._tex_asphalt = _texture(rng, (256, 64), 1)  # cells 0.25 m (along) x 0.25 m (across)
        self._tex_grass = _texture(rng, (256, 128), 1)
        shadow = _texture(rng, (512, 64), 3)  # cells 1 m x 0.5 m
        thr = rng.uniform(0.0, 0.4)
        self._tex_shadow = np.clip((shadow - thr) * 4.0, 0.0, 1.0).astype(np.float32)
        self._hills_profile = (0.5 + 0.5 * _smooth_noise(rng, 1024, 18.0)).astype(np.float32)
        hood_w = rng.uniform(0.5, 0.9)
        u = (np.arange(NATIVE_WIDTH_PX) + 0.5) / NATIVE_WIDTH_PX * 2.0 - 1.0
        hood_top_row = NATIVE_HEIGHT_PX - rng.uniform(3, 10) * np.sqrt(
            np.clip(1.0 - (u / hood_w) ** 2, 0.0, 1.0)
        )
        rows = np.arange(NATIVE_HEIGHT_PX) + 0.5
        self._hood_mask = (rows[:, None] >= hood_top_row[None, :])[..., None]
        self._noise_pick = rng.integers(0, _NOISE_BANK_FRAMES, n)

    # --- access --------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.n_frames

    def __iter__(self) -> Iterator[SyntheticFrame]:
        return self.frames()

    def frames(self, start: int = 0) -> Iterator[SyntheticFrame]:
        """Frames ``start`` .. end in time order, rendered one at a time."""
        for i in range(start, self.n_frames):
            yield SyntheticFrame(
                i, int(self.timestamps_ns[i]), self.read_frame(i), float(self.steering_deg[i])
            )

    def as_drive(self) -> Drive:
        """This drive as a generic ``Drive`` (frames rendered lazily on read)."""
        return Drive(
            name=self.name,
            timestamps_ns=self.timestamps_ns,
            steering_deg=self.steering_deg,
            frame_height_px=NATIVE_HEIGHT_PX,
            frame_width_px=NATIVE_WIDTH_PX,
            rate_hz=RATE_HZ,
            read_frame=self.read_frame,
            steering_quantity=STEERING_WHEEL,
            source=f"synthetic:{self.n_frames}:{self.seed}#d{self.segment}",
        )

    # --- rendering -----------------------------------------------------------------------

    def read_frame(self, i: int) -> np.ndarray:
        """Render frame ``i`` as (160, 320, 3) uint8 RGB. Raises DataError if out of range."""
        if not 0 <= i < self.n_frames:
            raise DataError(f"{self.name}: frame index {i} out of range [0, {self.n_frames})")
        sc = self._scene
        h_px, w_px = NATIVE_HEIGHT_PX, NATIVE_WIDTH_PX
        horizon = HORIZON_ROW_PX + float(self._pitch_px[i])
        img = np.empty((h_px, w_px, 3), np.float32)
        first_ground = math.floor(horizon) + 1
        rows_sky = np.arange(first_ground, dtype=np.float32) + 0.5
        self._render_sky(img[:first_ground], rows_sky, horizon, i)
        rows = np.arange(first_ground, h_px, dtype=np.float32) + 0.5
        self._render_ground(img[first_ground:], rows, horizon, i)
        np.copyto(img, sc.hood, where=self._hood_mask)
        img *= self._light_gain[i] * self._light_tint * 255.0
        # Sensor noise: a frame of a fixed bank, picked per frame from the drive's seed.
        img += _noise_bank()[self._noise_pick[i]] * (sc.noise_std * 255.0)
        np.clip(img, 0.0, 255.0, out=img)
        return (img + 0.5).astype(np.uint8)

    def _render_sky(self, out: np.ndarray, rows: np.ndarray, horizon: float, i: int) -> None:
        sc = self._scene
        t = np.clip(rows / max(horizon, 1.0), 0.0, 1.0)[:, None, None]
        out[:] = sc.sky_top * (1.0 - t) + sc.sky_horizon * t
        az = self._car_theta[i] + np.arctan((NATIVE_WIDTH_PX / 2 - self._cols) / FOCAL_PX)
        pos = (az / (2 * math.pi) * 1024.0) % 1024.0
        hill_px = sc.hills_height_px * np.interp(pos, np.arange(1024), self._hills_profile)
        is_hill = rows[:, None] > (horizon - hill_px)[None, :]
        out[is_hill] = sc.hills

    def _centre_line_in_car_frame(self, i: int) -> tuple[np.ndarray, ...]:
        """Road centre line ahead of the car: forward d, lateral l (m), s (m), relative heading."""
        s0 = self._s_m[i]
        s_pts = s0 + np.arange(-VIEW_BEHIND_M, VIEW_AHEAD_M, ROAD_STEP_M)
        idx = np.clip(s_pts / ROAD_STEP_M, 0, self._x.shape[0] - 1)
        x = np.interp(idx, np.arange(self._x.shape[0]), self._x)
        y = np.interp(idx, np.arange(self._y.shape[0]), self._y)
        phi = np.interp(idx, np.arange(self._phi.shape[0]), self._phi)
        th = self._car_theta[i]
        dx, dy = x - self._car_x[i], y - self._car_y[i]
        d = math.cos(th) * dx + math.sin(th) * dy
        lat = -math.sin(th) * dx + math.cos(th) * dy
        dec = np.nonzero(np.diff(d) <= 0.0)[0]
        k = dec[0] + 1 if dec.size else d.shape[0]
        return d[:k], lat[:k], s_pts[:k], phi[:k] - th

    def _render_ground(self, out: np.ndarray, rows: np.ndarray, horizon: float, i: int) -> None:
        sc = self._scene
        z = (FOCAL_PX * CAMERA_HEIGHT_M / np.maximum(rows - horizon, 0.05)).astype(np.float32)
        d, lat, s_pts, phi_rel = self._centre_line_in_car_frame(i)
        in_view = z <= d[-1]
        lc = np.interp(z, d, lat).astype(np.float32)
        s_row = np.interp(z, d, s_pts).astype(np.float32)
        cos_rel = np.cos(np.interp(z, d, phi_rel)).astype(np.float32)
        m_per_px = z / FOCAL_PX
        # Lateral road coordinate of each pixel (m, + = left of the lane centre).
        l_pix = (NATIVE_WIDTH_PX / 2 - self._cols)[None, :] * m_per_px[:, None]
        r = (l_pix - lc[:, None]) * cos_rel[:, None]
        px = (m_per_px * cos_rel)[:, None]
        road_lo, road_hi = -LANE_WIDTH_M / 2 - SHOULDER_M, 1.5 * LANE_WIDTH_M + SHOULDER_M
        road_a = _coverage(r, px, road_lo, road_hi) * in_view[:, None]
        # Textures in road coordinates: move with the car, fade with distance (cheap mip).
        fade = (1.0 / (1.0 + 6.0 * m_per_px))[:, None]
        i_s = (np.floor(s_row * 4.0).astype(np.int64) % 256)[:, None]
        i_r = np.floor(r * 4.0).astype(np.int64)
        tone = self._asphalt_tone[
            np.clip((s_row / ROAD_STEP_M).astype(int), 0, self._asphalt_tone.shape[0] - 1)
        ][:, None]
        asphalt = tone + sc.asphalt_texture_amp * fade * self._tex_asphalt[i_s, i_r % 64]
        grass = 1.0 + sc.grass_texture_amp * fade * self._tex_grass[i_s, i_r % 128]
        np.multiply(grass[..., None], sc.grass, out=out)
        out += road_a[..., None] * (asphalt[..., None] * sc.asphalt - out)
        self._paint_lines(out, r, px, s_row, z, in_view)
        fog = (1.0 - np.exp(-z / sc.fog_dist_m))[:, None]
        shade = 1.0 - sc.shadow_strength * self._shadow(s_row, r)
        out *= (shade * (1.0 - fog))[..., None]
        out += sc.haze * fog[..., None]

    def _shadow(self, s_row: np.ndarray, r: np.ndarray) -> np.ndarray:
        fs = s_row[:, None] * 1.0
        fr = r * 2.0
        s0 = np.floor(fs)
        r0 = np.floor(fr)
        ws = fs - s0
        wr = fr - r0
        s0i = s0.astype(np.int64) % 512
        r0i = r0.astype(np.int64) % 64
        s1i = (s0i + 1) % 512
        r1i = (r0i + 1) % 64
        t = self._tex_shadow
        top = t[s0i, r0i] * (1.0 - wr) + t[s0i, r1i] * wr
        bot = t[s1i, r0i] * (1.0 - wr) + t[s1i, r1i] * wr
        return top * (1.0 - ws) + bot * ws

    def _paint_lines(
        self,
        out: np.ndarray,
        r: np.ndarray,
        px: np.ndarray,
        s_row: np.ndarray,
        z: np.ndarray,
        in_view: np.ndarray,
    ) -> None:
        sec = np.minimum(np.searchsorted(self._sec_end_m, s_row), self._sec_end_m.shape[0] - 1)
        style = self._sec_centre[sec]
        edges = self._sec_edges[sec] & in_view
        hw = LINE_HALF_WIDTH_M
        edge_a = _coverage(r, px, -LANE_WIDTH_M / 2 - hw, -LANE_WIDTH_M / 2 + hw) + _coverage(
            r, px, 1.5 * LANE_WIDTH_M - hw, 1.5 * LANE_WIDTH_M + hw
        )
        c = LANE_WIDTH_M / 2
        # Dashes: longitudinal coverage of each row's footprint over the dash pattern.
        dz = z * z / (FOCAL_PX * CAMERA_HEIGHT_M)
        dash = (_dash_integral(s_row + dz / 2) - _dash_integral(s_row - dz / 2)) / dz
        single = _coverage(r, px, c - hw, c + hw)
        dashed = np.where(style == _CENTRE_DASHED_WHITE, dash, 0.0).astype(np.float32)
        white = edge_a * edges[:, None] + (dashed * in_view)[:, None] * single
        _blend(out, white, _WHITE)
        solid = ((style == _CENTRE_SOLID_YELLOW) & in_view)[:, None]
        double = ((style == _CENTRE_DOUBLE_YELLOW) & in_view)[:, None]
        yellow = solid * single + double * (
            _coverage(r, px, c - 3 * hw, c - hw) + _coverage(r, px, c + hw, c + 3 * hw)
        )
        _blend(out, yellow, _YELLOW)


def _coverage(r: np.ndarray, px: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Fraction of each pixel's lateral footprint [r - px/2, r + px/2] inside [lo, hi]."""
    ov = np.minimum(hi, r + 0.5 * px) - np.maximum(lo, r - 0.5 * px)
    return np.clip(ov / px, 0.0, 1.0).astype(np.float32)


def _dash_integral(s: np.ndarray) -> np.ndarray:
    """Length of painted dash in [0, s] for dashes of DASH_LENGTH_M every DASH_PERIOD_M."""
    n = np.floor(s / DASH_PERIOD_M)
    return n * DASH_LENGTH_M + np.minimum(s - n * DASH_PERIOD_M, DASH_LENGTH_M)


def _blend(out: np.ndarray, alpha: np.ndarray, colour: np.ndarray) -> None:
    """out = out * (1 - alpha) + colour * alpha, in place."""
    where = np.nonzero(alpha > 0.0)  # lines are thin: touch only the pixels they cover
    a = np.minimum(alpha[where], 1.0)[:, None]
    px = out[where]
    out[where] = px + a * (colour - px)


_NOISE_BANK_FRAMES = 16
_noise_bank_cache: list[np.ndarray] = []


def _noise_bank() -> np.ndarray:
    """(16, 160, 320, 3) float32 unit Gaussian noise frames, fixed seed, built once."""
    if not _noise_bank_cache:
        rng = np.random.default_rng(0x5E1502)
        shape = (_NOISE_BANK_FRAMES, NATIVE_HEIGHT_PX, NATIVE_WIDTH_PX, 3)
        _noise_bank_cache.append(rng.standard_normal(shape, dtype=np.float32))
    return _noise_bank_cache[0]


# --- public API --------------------------------------------------------------------------
def synthetic_drives(
    n_frames: int = 6000, seed: int = 0, segment_frames: int = 1500
) -> list[Drive]:
    """``n_frames`` synthetic frames split into continuous drives of <= ``segment_frames`` each.

    Drive k has its own road and scenery (derived from ``seed`` and k); frames are rendered on
    demand. Raises DataError for n_frames < 1 or segment_frames < 1.
    """
    if n_frames < 1 or segment_frames < 1:
        raise DataError(
            f"synthetic: n_frames and segment_frames must be >= 1, found {n_frames}, "
            f"{segment_frames}"
        )
    drives = []
    for k, start in enumerate(range(0, n_frames, segment_frames)):
        count = min(segment_frames, n_frames - start)
        drives.append(SyntheticDrive(count, seed=seed, segment=k).as_drive())
    return drives

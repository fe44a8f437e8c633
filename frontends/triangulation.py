"""Camera + line-laser triangulation on a turntable (issue 6, the "Project 88" scanner).

Each image row crossed by the laser stripe gives one point; a 360 deg turn of the
turntable is a 3D scan. Two camera models:

* the seed's **angle-linear** model (`ScannerConfig`, `triangulate`), the contract
  other code is written against. Camera frame: y forward (optical axis), x along the
  baseline, z up; the laser sits at x = -a (boom a) and its sheet is the vertical
  plane through (-a, 0, 0) with horizontal direction (cos L, sin L, 0). Pixel
  (iu, iv) of a (pv, pu) = (1296, 972) portrait frame sees azimuth
  phi = pi/2 + (iu/pu - 1/2) qu (from +x) and elevation eps = (1/2 - iv/pv) qv, the
  ray (cos phi, sin phi, sin phi tan eps). The sine rule in the triangle camera,
  laser, point (seed 5.2.3, R = pi - phi) gives l = a sin L / sin(pi - R - L),
  x = -l cos R, y = l sin R, z = y tan eps.
* the general **calibrated** pinhole form (`CalibratedScanner`): camera matrix,
  distortion and the laser plane in the (OpenCV) camera frame; ray-plane intersection.

Frames: scanner S = base_link-aligned (x forward, y left, z up, origin on the floor
under the turntable axis), p_S = Rz(theta - pi/2) p_cam + (0, 0, h), so at theta = 0
the camera looks along +x; world = the robot's SE(2) pose applied to p_S.

The seed's snippet is not copied: its x lacks the factor l, its z needs a "flip hack"
and its y' has the wrong sign; its stripe finder took the red channel's argmax,
which white lamps and ambient light beat.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Literal, Optional, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "StripeSettings", "ScannerConfig", "Stripe", "laser_response", "extract_stripe",
    "triangulate", "project", "to_scanner_frame", "to_world", "stripe_image", "frame_points",
    "CalibratedScanner", "OPENCV_TO_CAMERA", "laser_twist",
]

_CHANNEL = {"red": 0, "green": 1, "blue": 2}


class StripeSettings(BaseModel):
    """How the laser stripe is found in an image (no geometry)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    threshold: float = Field(30.0, ge=0, le=255,
                             description="least laser response (0-255 brightness units) of a row's peak; below: no point")
    row_step: int = Field(8, ge=1, description="use every n-th image row (the seed's squash factor)")
    laser_colour: Literal["red", "green", "blue"] = Field("red", description="the laser's colour: the channel searched")
    selectivity: float = Field(1.0, ge=0, le=2,
                               description="response = laser channel - selectivity * mean(other channels), clipped at 0: "
                                           "1 cancels white/grey light, 0 is the plain laser channel (seed)")
    window: int = Field(0, ge=0, le=15,
                        description="half-width (px) of a box filter across the stripe before the peak search; >0 for "
                                    "overexposed stripes whose white core has no colour contrast (only the flanks do)")
    subpixel: Literal["gaussian", "parabolic", "centroid"] = Field(
        "gaussian", description="peak refinement: 3-point Gaussian or parabola fit (a flat top: its middle), or "
                                "centre of mass above the local minimum within +-max(window, 2) px")
    gate: int = Field(0, ge=0, le=30,
                      description="> 0: locate the stripe by brightness (sum of the channels) among pixels whose +-gate px "
                                  "neighbourhood has a mean colour response >= gate_level. An overexposed stripe has a "
                                  "white core in a laser-coloured halo (and JPEG blurs colour), a white lamp has no halo")
    gate_level: float = Field(15.0, ge=0, le=255, description="least mean colour response around a gated pixel")


class ScannerConfig(StripeSettings):
    """The seed's scanner (section 5.8 intrinsic parameters, 4.1.2 mounting height)."""

    pu: int = Field(972, ge=2, description="image columns (across the stripe; portrait frame)")
    pv: int = Field(1296, ge=2, description="image rows (along the stripe)")
    qu_deg: float = Field(47.0, gt=0, lt=180, description="field of view across the columns (deg)")
    qv_deg: float = Field(62.2, gt=0, lt=180, description="field of view along the rows (deg)")
    boom: float = Field(0.175, gt=0, description="boom length a: camera centre to laser along -x (m)")
    laser_angle_deg: float = Field(65.0, gt=0, lt=180, description="laser angle L between the baseline and the sheet (deg)")
    mount_height: float = Field(0.13, ge=0, description="camera-centre height h above the floor (m)")

    @property
    def qu(self) -> float:
        return float(np.radians(self.qu_deg))

    @property
    def qv(self) -> float:
        return float(np.radians(self.qv_deg))

    @property
    def laser_angle(self) -> float:
        return float(np.radians(self.laser_angle_deg))


@dataclass(frozen=True, eq=False)
class Stripe:
    """One sub-pixel stripe column per kept row (rows = 0, row_step, 2 row_step, ...)."""

    rows: np.ndarray  # (R,) int, image row index iv
    iu: np.ndarray    # (R,) float, sub-pixel column; NaN where the peak is below threshold
    peak: np.ndarray  # (R,) float, peak laser response (0-255 units)

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.iu)

    def __len__(self) -> int:
        return int(self.rows.shape[0])


# ---------------------------------------------------------------- stripe extraction

def _colour(sub: np.ndarray, cfg: StripeSettings) -> tuple[np.ndarray, float]:
    """Colour-selective response of RGB rows and its scale (true response = array / scale).

    The speed path: for uint8 and selectivity 1 the response stays in int16 as
    2 l - o1 - o2 (one cast, three in-place ops, no float image); clipping at 0 is
    left to the few gathered peak values since it cannot move a positive argmax.
    """
    c = _CHANNEL[cfg.laser_colour]
    o1, o2 = (k for k in range(3) if k != c)
    s = cfg.selectivity
    if s == 0.0:
        return sub[..., c], 1.0
    if s == 1.0 and sub.dtype == np.uint8:
        d = sub[..., c].astype(np.int16)
        d += d
        d -= sub[..., o1]
        d -= sub[..., o2]
        return d, 2.0
    d = sub[..., c].astype(np.float32)
    d -= (0.5 * s) * (sub[..., o1].astype(np.float32) + sub[..., o2])
    return d, 1.0


def _response(image: np.ndarray, cfg: StripeSettings) -> tuple[np.ndarray, float]:
    """(R, W) located signal of the kept rows and its scale: colour response, or gated brightness."""
    img = np.asarray(image)
    sub = img[::cfg.row_step]
    if img.ndim == 2:
        return sub, 1.0
    if img.ndim != 3 or img.shape[2] < 3:
        raise ValueError(f"image must be (H, W) or (H, W, 3), got {img.shape}")
    d, scale = _colour(sub, cfg)
    if not cfg.gate:
        return d, scale
    near = _box(d, cfg.gate) >= cfg.gate_level * scale * (2 * cfg.gate + 1)
    bright = sub[..., 0].astype(np.int16)      # channel by channel: a reduction over axis -1 is slow
    bright += sub[..., 1]
    bright += sub[..., 2]
    bright[~near] = 0
    return bright, 3.0


def _box(d: np.ndarray, w: int) -> np.ndarray:
    """Sum over columns j-w..j+w (truncated at the borders), from one cumulative sum per row."""
    acc = np.int32 if d.dtype.kind in "iub" else np.float64
    n = d.shape[1]
    cs = np.zeros((d.shape[0], n + 1), dtype=acc)
    np.cumsum(d, axis=1, dtype=acc, out=cs[:, 1:])
    out = np.empty((d.shape[0], n), dtype=acc)
    if n > 2 * w:
        np.subtract(cs[:, 2 * w + 1:], cs[:, : n - 2 * w], out=out[:, w: n - w])   # interior: slices, no gather
    edge = np.r_[0:min(w, n), max(n - w, 0):n]
    out[:, edge] = cs[:, np.minimum(edge + w + 1, n)] - cs[:, np.maximum(edge - w, 0)]
    return out


def laser_response(image: np.ndarray, config: StripeSettings) -> np.ndarray:
    """(R, W) float32 colour-selective laser response of the kept rows, clipped at 0."""
    d, scale = _response(image, config)
    return np.clip(d.astype(np.float32) / scale, 0.0, None)


def _fit3(a: np.ndarray, b: np.ndarray, c: np.ndarray, gaussian: bool) -> np.ndarray:
    """Offset of the vertex through (-1, a), (0, b), (1, c); Gaussian = parabola of the logs."""
    if gaussian:
        pos = (a > 0) & (b > 0) & (c > 0)
        la, lb, lc = (np.log(np.where(pos, v, 1.0)) for v in (a, b, c))
        a, b, c = np.where(pos, la, a), np.where(pos, lb, b), np.where(pos, lc, c)
    den = a - 2.0 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(den < 0, 0.5 * (a - c) / den, 0.0)
    return np.clip(delta, -1.0, 1.0)


def _refine(f: np.ndarray, inside: np.ndarray, half: int, method: str) -> np.ndarray:
    """Sub-pixel offset from the window centre of the peak of f (R, 2 half + 1).

    A flat top (a saturated core) gives its middle, not its first pixel.
    """
    offs = np.arange(-half, half + 1, dtype=np.float64)
    if method == "centroid":
        wts = np.where(inside, f - np.where(inside, f, np.inf).min(axis=1, keepdims=True), 0.0)
        tot = wts.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(tot > 0, (wts * offs).sum(axis=1) / tot, 0.0)
    f = np.where(inside, f, -np.inf)
    n = f.shape[1]
    first = f.argmax(axis=1)
    r = np.arange(f.shape[0])
    jj = np.arange(n)
    below = (f < f[r, first][:, None]) & (jj > first[:, None])   # end of the flat top that starts at `first`
    last = np.where(below, jj, n).min(axis=1) - 1
    j = np.clip(first, 1, n - 2)
    a, b, c = (np.clip(f[r, j + k], 0, None) for k in (-1, 0, 1))
    delta = _fit3(a, b, c, method == "gaussian")
    at_edge = (first == 0) | (first == n - 1) | ~np.isfinite(f[r, j - 1]) | ~np.isfinite(f[r, j + 1])
    delta = np.where(at_edge, 0.0, delta)
    return np.where(last > first, 0.5 * (first + last), first + delta) - half


def extract_stripe(image: np.ndarray, config: StripeSettings) -> Stripe:
    """Sub-pixel stripe column of every kept row, all rows at once.

    `image`: uint8 RGB (H, W, 3) or a single-channel (H, W) laser-response image.
    The column is the argmax of the (box-smoothed, or gated) response; the sub-pixel
    fit runs on the unsmoothed response around it.
    """
    d, scale = _response(image, config)
    n_rows, width = d.shape
    rows = np.arange(n_rows)
    w = config.window
    col = (_box(d, w) if w else d).argmax(axis=1)
    half = max(w, 2)
    cols = col[:, None] + np.arange(-half, half + 1)
    inside = (cols >= 0) & (cols < width)
    idx = (rows[:, None], np.clip(cols, 0, width - 1))
    raw = np.clip(d[idx], 0, None).astype(np.float64)
    peak = np.where(inside, raw, 0.0).max(axis=1) / scale
    iu = np.where(peak > config.threshold, col + _refine(raw, inside, half, config.subpixel), np.nan)
    return Stripe(rows=rows * config.row_step, iu=iu, peak=peak)


# ---------------------------------------------------------------- angle-linear geometry

def triangulate(iu, iv, config: ScannerConfig, keep_nan: bool = False) -> np.ndarray:
    """Camera-frame points (N, 3) of stripe pixels (iu, iv) on the laser sheet.

    Rows with NaN iu or beyond the geometry (R + L >= pi: the ray never meets the
    sheet in front) are dropped, or left as NaN rows aligned with the input when
    `keep_nan`.
    """
    iu = np.asarray(iu, dtype=np.float64)
    iv = np.asarray(iv, dtype=np.float64)
    phi = np.pi / 2 + (iu / config.pu - 0.5) * config.qu
    eps = (0.5 - iv / config.pv) * config.qv
    sin_a = np.sin(phi - config.laser_angle)          # sin(pi - R - L) with R = pi - phi
    ok = sin_a > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        l = np.where(ok, config.boom * np.sin(config.laser_angle) / sin_a, np.nan)
    y = l * np.sin(phi)
    pts = np.stack(np.broadcast_arrays(l * np.cos(phi), y, y * np.tan(eps)), axis=-1)
    return pts if keep_nan else pts[np.isfinite(pts).all(axis=1)]


def project(points_cam, config: ScannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """(iu, iv) of camera-frame points: the inverse of the pixel model (any point, on the sheet or not)."""
    p = np.asarray(points_cam, dtype=np.float64)
    phi = np.arctan2(p[..., 1], p[..., 0])
    eps = np.arctan2(p[..., 2], p[..., 1])
    iu = ((phi - np.pi / 2) / config.qu + 0.5) * config.pu
    iv = (0.5 - eps / config.qv) * config.pv
    return iu, iv


def to_scanner_frame(points_cam, theta, config: ScannerConfig) -> np.ndarray:
    """Camera -> scanner frame S: Rz(theta - pi/2) p + (0, 0, h); theta scalar or one per point."""
    p = np.asarray(points_cam, dtype=np.float64)
    c, s = np.cos(theta), np.sin(theta)  # Rz(theta - pi/2) = [[s, c], [-c, s]]
    return np.stack(np.broadcast_arrays(s * p[:, 0] + c * p[:, 1], s * p[:, 1] - c * p[:, 0],
                                        p[:, 2] + config.mount_height), axis=-1)


def _pose_array(pose) -> np.ndarray:
    if hasattr(pose, "theta"):
        return np.array([pose.x, pose.y, pose.theta], dtype=np.float64)
    return np.asarray(pose, dtype=np.float64)


def to_world(points_S, pose_se2) -> np.ndarray:
    """Scanner-frame points into the world by the robot's SE(2) pose (x, y, heading), or a Pose2D.

    `pose_se2` may also be (N, 3), one pose per point (a scan taken while moving).
    """
    p = np.asarray(points_S, dtype=np.float64)
    q = _pose_array(pose_se2)
    c, s = np.cos(q[..., 2]), np.sin(q[..., 2])
    return np.stack(np.broadcast_arrays(q[..., 0] + c * p[:, 0] - s * p[:, 1],
                                        q[..., 1] + s * p[:, 0] + c * p[:, 1], p[:, 2]), axis=-1)


@lru_cache(maxsize=16)
def _tan_eps(config: ScannerConfig, n_rows: int) -> np.ndarray:
    """tan(eps) of every kept row, cached per (frozen, hashable) config."""
    iv = np.arange(n_rows) * config.row_step
    t = np.tan((0.5 - iv / config.pv) * config.qv)
    t.setflags(write=False)
    return t


def stripe_image(image: np.ndarray, config: ScannerConfig) -> np.ndarray:
    """Speed path: image -> camera-frame points (N, 3) in one call (the benchmarked one).

    Same result as triangulate(*extract_stripe(image, config)...) with the row
    elevations from a per-config table.
    """
    st = extract_stripe(image, config)
    tan_eps = _tan_eps(config, len(st))
    k = np.flatnonzero(st.valid)
    phi = np.pi / 2 + (st.iu[k] / config.pu - 0.5) * config.qu
    sin_a = np.sin(phi - config.laser_angle)
    ok = sin_a > 1e-12
    k, phi, sin_a = k[ok], phi[ok], sin_a[ok]
    l = config.boom * np.sin(config.laser_angle) / sin_a
    out = np.empty((k.size, 3))
    out[:, 0] = l * np.cos(phi)
    out[:, 1] = l * np.sin(phi)
    out[:, 2] = out[:, 1] * tan_eps[k]
    return out


def frame_points(image_or_stripe: Union[np.ndarray, Stripe], theta: float, config: ScannerConfig) -> np.ndarray:
    """One frame's points in the scanner frame S at turntable angle theta (rad)."""
    if isinstance(image_or_stripe, Stripe):
        st = image_or_stripe
        pts = triangulate(st.iu, st.rows, config)
    else:
        shape = np.shape(image_or_stripe)[:2]
        if shape != (config.pv, config.pu):
            raise ValueError(f"image is {shape}, the config expects (pv, pu) = {(config.pv, config.pu)} (portrait)")
        pts = stripe_image(image_or_stripe, config)
    return to_scanner_frame(pts, theta, config)


def laser_twist(stripe: Stripe) -> float:
    """Stripe slope d iu / d iv (px per row) on a flat wall: 0 for a vertical laser sheet (seed 5.2.5).

    In the angle-linear model a vertical sheet meets a vertical wall in a vertical
    line, one column for every row, whatever the wall's distance and angle.
    """
    ok = stripe.valid
    if ok.sum() < 2:
        return float("nan")
    return float(np.polyfit(stripe.rows[ok].astype(np.float64), stripe.iu[ok], 1)[0])


# ---------------------------------------------------------------- calibrated pinhole form

# OpenCV camera (x right, y down, z forward) -> the seed's camera frame (x right, y forward, z up).
OPENCV_TO_CAMERA = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


class CalibratedScanner:
    """Pinhole camera (K, OpenCV distortion k1 k2 p1 p2 k3) + laser plane a x + b y + c z + d = 0.

    Everything in the OpenCV camera frame (x right, y down, z forward, metres);
    OPENCV_TO_CAMERA @ p takes a point to the seed's camera frame.
    """

    def __init__(self, camera_matrix, dist_coeffs, laser_plane, stripe: Optional[StripeSettings] = None,
                 iterations: int = 20):
        self.K = np.asarray(camera_matrix, dtype=np.float64).reshape(3, 3)
        dist = np.zeros(5)
        dc = np.asarray(dist_coeffs, dtype=np.float64).ravel()[:5]
        dist[: dc.size] = dc
        self.dist = dist
        plane = np.asarray(laser_plane, dtype=np.float64).ravel()
        self.plane = plane / np.linalg.norm(plane[:3])
        self.stripe = stripe or StripeSettings()
        self.iterations = iterations

    def distort(self, xn, yn) -> tuple[np.ndarray, np.ndarray]:
        """Ideal normalized coordinates -> distorted normalized coordinates (OpenCV model)."""
        k1, k2, p1, p2, k3 = self.dist
        r2 = xn * xn + yn * yn
        rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        return (xn * rad + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn),
                yn * rad + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn)

    def undistort(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        """Pixels -> ideal normalized coordinates, by fixed-point iteration (as cv2.undistortPoints)."""
        K = self.K
        yd = (np.asarray(v, dtype=np.float64) - K[1, 2]) / K[1, 1]
        xd = (np.asarray(u, dtype=np.float64) - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        k1, k2, p1, p2, k3 = self.dist
        x, y = xd.copy(), yd.copy()
        for _ in range(self.iterations):
            r2 = x * x + y * y
            rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            x = (xd - 2 * p1 * x * y - p2 * (r2 + 2 * x * x)) / rad
            y = (yd - p1 * (r2 + 2 * y * y) - 2 * p2 * x * y) / rad
        return x, y

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) pixels of camera-frame points (with distortion)."""
        p = np.asarray(points, dtype=np.float64)
        xd, yd = self.distort(p[:, 0] / p[:, 2], p[:, 1] / p[:, 2])
        K = self.K
        return K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]

    def triangulate(self, u, v, keep_nan: bool = False) -> np.ndarray:
        """Camera-frame points (N, 3) where the pixels' rays meet the laser plane in front of the camera."""
        x, y = self.undistort(u, v)
        rays = np.stack(np.broadcast_arrays(x, y, np.ones_like(x)), axis=-1)
        n, d = self.plane[:3], self.plane[3]
        den = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(np.abs(den) > 1e-12, -d / den, np.nan)
        t = np.where(t > 0, t, np.nan)
        pts = rays * t[:, None]
        return pts if keep_nan else pts[np.isfinite(pts).all(axis=1)]

    def points(self, image: np.ndarray) -> np.ndarray:
        """Stripe of an image -> camera-frame points (N, 3)."""
        st = extract_stripe(image, self.stripe)
        ok = st.valid
        return self.triangulate(st.iu[ok], st.rows[ok].astype(np.float64))

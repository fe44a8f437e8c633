"""Extended cross-correlation matcher (Gutmann et al., AMOS, sec 3.2).

1. The heading: circular cross-correlation of the two scans' angle histograms,
   built from their LINE SEGMENTS (direction mod pi, weighted by length), so
   short walls close to the sensor do not make the peaks.
2. Two main directions, the highest peak of the reference's angle histogram
   and another high one not parallel to it (so a non-perpendicular building works).
3. Along each main direction's normal: cross-correlation of the histograms of the
   line points' coordinates across that direction (only points of segments
   along it, which make the sharp peaks), searched within a window around the
   guess.
4. The two shifts along two non-parallel normals give (x, y).

The paper's ccf is exact only to its bins (280 mm for 282). Here the histograms
are fine, filled by linear interpolation, smoothed by a Gaussian kernel (in the
Fourier domain) and each peak refined by a Gaussian (log-parabola) fit, so the
estimate is a continuous one. The covariance comes from what the peaks are made
of: the line fits of the segments (and points) under each peak, plus what an
error in the heading does to the shifts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import fft as sfft

from frontends.cox import SegmentModel
from frontends.lines import LineConfig, Lines, concat_lines, extract_lines, transform_lines
from frontends.matching import MatchNoise, MatchResult, UNINFORMATIVE, failed_match, hessian_covariance, is_degenerate, tangent_covariance
from proto.se2 import rotate_vectors, transform_points, wrap


class CCFConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    angle_bin: float = Field(np.radians(0.1), gt=0, description="angle histogram bin (rad)")
    angle_kernel: float = Field(np.radians(1.0), gt=0, description="Gaussian smoothing of the angle correlation (rad)")
    max_rotation: float = Field(np.radians(30.0), gt=0, lt=np.pi / 2, description="heading search around the guess")
    min_separation: float = Field(np.radians(20.0), gt=0, description="least angle between the two main directions")
    second_peak: float = Field(0.15, gt=0, le=1, description="second main direction: at least this share of the first")
    direction_tolerance: float = Field(np.radians(5.0), gt=0, description="segments counted along a main direction")
    shift_bin: float = Field(0.01, gt=0, description="coordinate histogram bin (m)")
    shift_kernel: float = Field(0.02, gt=0, description="Gaussian smoothing of the shift correlation (m)")
    window: float = Field(1.0, gt=0, description="shift search around the guess (m)")
    min_points: int = Field(20, ge=3, description="fewer line points (either scan, per direction): no match")
    min_correlation: float = Field(0.2, ge=0, le=1, description="normalized correlation peak below this: no match")
    inlier_distance: float = Field(0.1, gt=0, description="point-to-segment distance counted as inlier (m)")
    min_inlier_ratio: float = Field(0.45, ge=0, le=1, description="share of the scan's points the pose must explain")
    # The residual model on the peaks' own line-fit covariance; effective_points fitted on
    # Intel's relation pairs (benchmarks/bench_covariance.py --calibrate intel).
    noise: MatchNoise = MatchNoise(model="residual", effective_points=3.25)
    lines: LineConfig = LineConfig()


@dataclass(frozen=True)
class CCFFeatures:
    """A scan's segments and its line points with the direction (mod pi) of their segment."""

    lines: Lines
    points: np.ndarray      # (K, 2) points on segments
    direction: np.ndarray   # (K,) their segment's direction mod pi
    segment: np.ndarray     # (K,) their segment index


@dataclass(frozen=True)
class CCFReference:
    features: CCFFeatures   # all placed scans in the reference frame
    segments: SegmentModel  # for the residuals of the result


def _features(lines: Lines, points: np.ndarray) -> CCFFeatures:
    on = lines.point_segment >= 0
    seg = lines.point_segment[on]
    return CCFFeatures(lines, points[on], np.mod(lines.angle[seg], np.pi), seg)


def _histogram(values, weights, lo, step, bins, circular=False):
    """Histogram filled by linear interpolation between bin centres (no quantization of the mean)."""
    x = (values - lo) / step
    i = np.floor(x).astype(int)
    f = x - i
    j = i + 1
    if circular:
        i, j = i % bins, j % bins
    return np.bincount(np.concatenate([i, j]), np.concatenate([weights * (1 - f), weights * f]),
                       minlength=bins)[:bins]


def _smoothing(n, step, sigma):
    """Fourier transform of a Gaussian of sigma on an n-bin grid (for rfft output)."""
    f = np.fft.rfftfreq(n, d=step)
    return np.exp(-2.0 * (np.pi * f * sigma) ** 2)


def _refine(c, k):
    """Sub-bin peak of c at k: a Gaussian through three bins (a parabola of log c)."""
    a, b, d = c[k - 1], c[k], c[k + 1]
    if min(a, b, d) <= 0:
        den = a - 2 * b + d
        return 0.0 if den >= 0 else float(np.clip(0.5 * (a - d) / den, -0.5, 0.5))
    la, lb, ld = np.log(a), np.log(b), np.log(d)
    den = la - 2 * lb + ld
    return 0.0 if den >= 0 else float(np.clip(0.5 * (la - ld) / den, -0.5, 0.5))


class ExtendedCCF:
    name = "ccf"

    def __init__(self, config: CCFConfig | None = None):
        self.config = config or CCFConfig()
        cfg = self.config
        self._abins = int(round(np.pi / cfg.angle_bin))
        self._astep = np.pi / self._abins
        self._asmooth = _smoothing(self._abins, self._astep, cfg.angle_kernel)

    def describe(self, points: np.ndarray) -> CCFFeatures:
        points = np.asarray(points, float)
        return _features(extract_lines(points, self.config.lines), points)

    def build_reference(self, placed) -> CCFReference:
        lines = concat_lines([transform_lines(p, f.lines) for p, f in placed])
        offsets = np.cumsum([0] + [len(f.lines) for _, f in placed])[:-1]
        pts = [transform_points(p, f.points) for p, f in placed]
        feats = CCFFeatures(lines,
                            np.concatenate(pts) if pts else np.zeros((0, 2)),
                            np.concatenate([np.mod(f.direction + p[2], np.pi) for p, f in placed]) if placed else np.zeros(0),
                            np.concatenate([f.segment + o for (_, f), o in zip(placed, offsets)]).astype(int)
                            if placed else np.zeros(0, int))
        return CCFReference(feats, SegmentModel.build(lines))

    # -- step 1: the heading ---------------------------------------------------------------
    def _angle_hist(self, lines: Lines):
        return _histogram(np.mod(lines.angle, np.pi), lines.length, 0.0, self._astep, self._abins, circular=True)

    def _heading(self, ref: Lines, cur: Lines, guess_theta):
        """theta with cur's directions + theta = ref's directions, nearest the guess; and the NCC."""
        cfg = self.config
        F_ref, F_cur = np.fft.rfft(self._angle_hist(ref)), np.fft.rfft(self._angle_hist(cur))
        corr = np.fft.irfft(F_ref * np.conj(F_cur) * self._asmooth, n=self._abins)  # corr[k]: lag k*step
        auto = np.sqrt(np.fft.irfft(np.abs(F_ref) ** 2 * self._asmooth, n=self._abins)[0]
                       * np.fft.irfft(np.abs(F_cur) ** 2 * self._asmooth, n=self._abins)[0])
        # Lags within the search window around the guess, mod pi.
        g = int(round(np.mod(guess_theta, np.pi) / self._astep))
        w = int(np.ceil(cfg.max_rotation / self._astep))
        lags = np.arange(g - w, g + w + 1)
        k = lags[np.argmax(corr[lags % self._abins])]
        delta = (k + _refine(corr[np.array([k - 1, k, k + 1]) % self._abins], 1)) * self._astep
        theta = float(guess_theta + (np.mod(delta - guess_theta + np.pi / 2, np.pi) - np.pi / 2))
        return theta, float(corr[k % self._abins] / max(auto, 1e-12))

    def _main_directions(self, ref: Lines):
        """Highest peak of the smoothed angle histogram and another high one, not parallel to it."""
        cfg = self.config
        h = np.fft.irfft(np.fft.rfft(self._angle_hist(ref)) * np.sqrt(self._asmooth), n=self._abins)
        k1 = int(np.argmax(h))
        dist = np.abs(wrap(2 * (np.arange(self._abins) - k1) * self._astep)) / 2  # circular, mod pi
        h2 = np.where(dist >= cfg.min_separation, h, -np.inf)
        k2 = int(np.argmax(h2))
        a1 = k1 * self._astep
        if not np.isfinite(h2[k2]) or h2[k2] < cfg.second_peak * h[k1]:
            return a1, None
        return a1, k2 * self._astep

    # -- step 3: a shift along one normal -------------------------------------------------
    def _shift(self, u_ref, u_cur):
        """s maximizing the correlation of u_cur + s with u_ref, |s| <= window; its NCC."""
        cfg = self.config
        step = cfg.shift_bin
        lo = min(u_ref.min(), u_cur.min()) - cfg.window - 4 * step
        hi = max(u_ref.max(), u_cur.max()) + cfg.window + 4 * step
        n = sfft.next_fast_len(int(np.ceil((hi - lo) / step)) + 2, real=True)
        h_ref = _histogram(u_ref, np.ones(len(u_ref)), lo, step, n)
        h_cur = _histogram(u_cur, np.ones(len(u_cur)), lo, step, n)
        F_ref, F_cur = sfft.rfft(h_ref), sfft.rfft(h_cur)
        sm = _smoothing(n, step, cfg.shift_kernel)
        corr = sfft.irfft(F_ref * np.conj(F_cur) * sm, n=n)
        w = int(np.ceil(cfg.window / step))
        lags = np.arange(-w, w + 1)
        k = lags[np.argmax(corr[lags % n])]
        c3 = corr[(np.array([k - 1, k, k + 1])) % n]
        s = (k + _refine(c3, 1)) * step
        auto = np.sqrt(sfft.irfft(np.abs(F_ref) ** 2 * sm, n=n)[0] * sfft.irfft(np.abs(F_cur) ** 2 * sm, n=n)[0])
        return float(s), float(corr[k % n] / max(auto, 1e-12))

    def match(self, reference: CCFReference, points: np.ndarray, guess, prior_covariance=None) -> MatchResult:
        """Place beam-ordered points (scan frame) in the reference frame, from guess.

        prior_covariance is accepted for the contract; the correlation searches a
        window around the guess and does not use it.
        """
        cfg = self.config
        points = np.asarray(points, float)
        n = len(points)
        guess = np.asarray(guess, float)
        R = reference.features
        if n < cfg.min_points or len(R.points) < cfg.min_points or len(R.lines) == 0:
            return failed_match(guess, n, self.name)
        C = self.describe(points)
        if len(C.points) < cfg.min_points:
            return failed_match(guess, n, self.name)
        theta, ncc_angle = self._heading(R.lines, C.lines, guess[2])
        if ncc_angle < cfg.min_correlation:
            return failed_match(guess, n, self.name)
        a1, a2 = self._main_directions(R.lines)
        cur_pts = rotate_vectors(theta, C.points)                       # scan points, reference axes
        cur_dir = np.mod(C.direction + theta, np.pi)
        axes = [a1] if a2 is None else [a1, a2]
        rows, t, var, abar, used = [], [], [], [], 0
        for a in axes:
            nrm = np.array([-np.sin(a), np.cos(a)])
            on_ref = np.abs(wrap(2 * (R.direction - a))) / 2 < cfg.direction_tolerance
            on_cur = np.abs(wrap(2 * (cur_dir - a))) / 2 < cfg.direction_tolerance
            if on_ref.sum() < cfg.min_points or on_cur.sum() < cfg.min_points:
                continue
            u_ref = R.points[on_ref] @ nrm
            u_cur = cur_pts[on_cur] @ nrm + guess[:2] @ nrm
            s, ncc = self._shift(u_ref, u_cur)
            if ncc < cfg.min_correlation:
                continue
            rows.append(nrm)
            t.append(guess[:2] @ nrm + s)
            # A peak's position is a mean of points around their walls: each scan's line noise over its count.
            var.append(_pooled(R.lines, R.segment[on_ref]) + _pooled(C.lines, C.segment[on_cur]))
            # A heading error d theta moves a scan point across the direction by its along-coordinate.
            abar.append(float(np.mean(cur_pts[on_cur] @ np.array([np.cos(a), np.sin(a)]))))
            used += int(on_cur.sum())
        if not rows:
            return failed_match(guess, n, self.name)
        var_theta = self._heading_variance(R.lines, C.lines, theta, axes)
        single = len(rows) == 1
        if single:
            # One main direction (a corridor): the shift along it is unobservable, keep the guess there.
            d = np.array([-rows[0][1], rows[0][0]])
            rows.append(d)
            t.append(guess[:2] @ d)
            var.append(UNINFORMATIVE[0, 0])
            abar.append(0.0)
        N = np.array(rows)
        Ni = np.linalg.inv(N)
        xy = Ni @ np.array(t)
        pose = np.array([xy[0], xy[1], wrap(theta)])
        M = np.zeros((3, 3))
        M[:2, :2] = Ni
        M[:2, 2] = -Ni @ np.array(abar)
        M[2, 2] = 1.0
        cov0 = M @ np.diag([var[0], var[1], var_theta]) @ M.T
        # The shared scale rule: sigma^2 H^-1, widened by the noise model.
        cov = hessian_covariance(np.linalg.inv(cov0), 1.0, used, cfg.noise)
        cov = tangent_covariance(cov, pose[2], cfg.noise.floor)
        inliers, rmse = _residuals(reference.segments, C.points, pose, cfg.inlier_distance)
        # A correlation peak is a pose, not yet a match: it must explain the scan
        # (on the real logs, ccf's wrong peaks explain under 45 % of it, its right ones more).
        stands = inliers >= cfg.min_inlier_ratio * n
        return MatchResult(pose, cov, inliers, n, rmse, 1, bool(stands), self.name, single or is_degenerate(cov))

    def _heading_variance(self, ref: Lines, cur: Lines, theta, axes):
        """Variance of the heading as the correlation makes it: per main direction, the difference
        of the length-weighted mean directions of the two scans' segments under the peak, the
        directions combined by the product of their masses."""
        cfg = self.config
        num, den = 0.0, 0.0
        for a in axes:
            masses, v = [], 0.0
            for lines, rot in ((ref, 0.0), (cur, theta)):
                on = np.abs(wrap(2 * (lines.angle + rot - a))) / 2 < cfg.direction_tolerance
                w = lines.length[on]
                W = w.sum()
                if W <= 0:
                    masses = None
                    break
                masses.append(W)
                v += float((w * w * lines.angle_variance[on]).sum()) / W ** 2
            if masses is None:
                continue
            m = masses[0] * masses[1]
            num += m * m * v
            den += m
        return num / den ** 2 if den > 0 else UNINFORMATIVE[2, 2]


def _pooled(lines: Lines, seg: np.ndarray) -> float:
    """Variance of the mean coordinate across the walls of these points: fit variance over count."""
    r2 = lines.rms[seg] ** 2
    return float(r2.mean()) / len(seg)


def _residuals(segments: SegmentModel, pts: np.ndarray, pose, gate: float):
    """Inliers and rms of the scan's line points against the reference segments at pose."""
    if len(segments) == 0 or len(pts) == 0:
        return 0, float("inf")
    q = transform_points(pose, pts)
    L = segments.lines
    w = q[:, None, :] - L.p0[None]
    t = np.clip((w * segments.d[None]).sum(2) * segments.inv_len2, 0.0, 1.0)
    e = w - t[..., None] * segments.d[None]
    d = np.sqrt((e * e).sum(2).min(1))
    ok = d <= gate
    return int(ok.sum()), float(np.sqrt((d[ok] ** 2).mean())) if ok.any() else float("inf")

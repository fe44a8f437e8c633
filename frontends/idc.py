"""Extended IDC: Lu & Milios' iterative dual correspondence with point reduction.

Each iteration pairs every (reduced) scan point twice with the reference:

* closest-point rule: the nearest point of the reference outline (consecutive
  reduced points joined by segments), which pins the translation down;
* matching-range rule: in polar coordinates about the reference origin, the
  reference point with the most similar range within a bearing window +-B
  around the point's bearing, which pins the rotation down (a rotation about
  the origin keeps ranges and moves bearings).

The rotation is taken from the matching-range pairs, the translation from the
closest-point pairs given that rotation; the window and the distance gate
shrink over the iterations. Both searches are bounded: a KD-tree for the
closest point, a searchsorted over the sorted reference bearings for the
matching range (at most ``max_window_points`` candidates per point).

The covariance is the least-squares one, sigma^2 H^-1 (Lu & Milios), with the
point-to-point residuals projected on the reference outline's normals: along a
corridor the interpolated closest point slides with the scan, so the bare
point-to-point Hessian (``covariance_model="point"``) claims the corridor's
length is known to millimetres (the AMOS paper's complaint); the projected one
leaves it open and the match is flagged degenerate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from frontends.matching import (MatchNoise, MatchResult, failed_match, hessian_covariance, is_degenerate,
                                scan_roughness, tangent_covariance)
from frontends.reduce import ReducedScan, reduce_points
from frontends.scan2d import estimate_normals
from proto.se2 import transform_points, wrap


class IDCConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    max_iterations: int = Field(40, ge=1)
    reduction_size: float = Field(0.1, ge=0, description="length of surface merged into one point (m); 0: off")
    max_gap: float = Field(0.5, gt=0, description="consecutive points farther apart are not one surface (m)")
    window: float = Field(np.radians(10.0), gt=0, description="initial matching-range bearing window B (rad)")
    min_window: float = Field(np.radians(0.5), gt=0, description="final bearing window (rad)")
    max_window_points: int = Field(12, ge=1, description="matching-range candidates per point, nearest in bearing")
    max_correspondence: float = Field(1.0, gt=0, description="initial distance gate (m)")
    min_correspondence: float = Field(0.15, gt=0, description="final distance gate (m)")
    shrink: float = Field(0.35, gt=0, lt=1, description="window and gate factor per iteration")
    huber: float = Field(0.05, gt=0, description="Huber threshold on pair distance (m)")
    polish_xy: float = Field(1e-3, gt=0, description="dual steps below this (at the final window) end the dual phase (m)")
    polish_theta: float = Field(2e-4, gt=0, description="(rad)")
    tolerance_xy: float = Field(1e-4, gt=0)
    tolerance_theta: float = Field(5e-5, gt=0)
    max_dual_at_floor: int = Field(1, ge=1, description="dual iterations at the final window before polishing")
    min_points: int = Field(12, ge=3, description="reduced points and final pairs needed for a match")
    covariance_model: Literal["projected", "point"] = "projected"
    normal_neighbours: int = Field(7, ge=3, description="line fit for the covariance's normals")
    normal_radius: float = Field(0.5, gt=0)
    # The roughness model (as ICP): the residual model's covariance halves with 4x the beams on
    # the same simulated walls (tests/test_covariance_model.py), on the real logs both carry
    # a fit on Intel to FR079 alike (NEES mean 4.7). effective_points fitted on Intel's
    # relation pairs (benchmarks/bench_covariance.py --calibrate intel).
    noise: MatchNoise = MatchNoise(effective_points=1.4)


@dataclass(frozen=True)
class IDCReference:
    """Reduced points of placed scans in one frame, their outline and their polar order."""

    points: np.ndarray     # (M, 2)
    nxt: np.ndarray        # (M,) next point on the same outline, or -1
    prv: np.ndarray        # (M,) previous point on the same outline, or -1
    tree: cKDTree
    rho: np.ndarray        # (M,) range about the reference origin
    bearing_ext: np.ndarray  # sorted bearings, repeated at -2pi and +2pi so windows need no wrapping
    order_ext: np.ndarray    # point index of each entry of bearing_ext
    # The two outline segments at each point (to the previous, to the next), so a
    # closest-point query is one gather: start, direction (0: none), 1/length^2, normal.
    seg_pack: np.ndarray   # (M, 18): per segment ax ay dx dy 1/l2, normals at a and b
    mr_pack: np.ndarray    # (M, 9): x y rho of the point, its previous, its next
    fit_normals: np.ndarray  # (M, 2) line-fit normals over neighbours (for the covariance)
    fit_weights: np.ndarray  # (M,) line-fit straightness in [0, 1]

    def __len__(self) -> int:
        return len(self.points)


def build_idc_reference(placed, normal_neighbours: int = 7, normal_radius: float = 0.5) -> IDCReference:
    pts, nxt = [], []
    base = 0
    for pose, scan in placed:
        m = len(scan)
        if m == 0:
            continue
        pts.append(transform_points(np.asarray(pose, float), scan.points))
        nxt.append(np.where(scan.linked, np.arange(m) + 1 + base, -1))
        base += m
    if not pts:
        return IDCReference(np.zeros((0, 2)), np.zeros(0, int), np.zeros(0, int), None,
                            np.zeros(0), np.zeros(0), np.zeros(0, int), np.zeros((0, 18)), np.zeros((0, 9)), np.zeros((0, 2)), np.zeros(0))
    p = np.concatenate(pts)
    nx = np.concatenate(nxt)
    pv = np.full(len(p), -1)
    pv[nx[nx >= 0]] = np.flatnonzero(nx >= 0)
    rho = np.hypot(p[:, 0], p[:, 1])
    phi = np.arctan2(p[:, 1], p[:, 0])
    order = np.argsort(phi)
    ps = phi[order]
    bearing_ext = np.concatenate([ps - 2 * np.pi, ps, ps + 2 * np.pi])
    idx = np.arange(len(p))
    a = np.stack([np.where(pv >= 0, pv, idx), idx], axis=1)       # segment starts (M, 2)
    b = np.stack([idx, np.where(nx >= 0, nx, idx)], axis=1)       # segment ends
    seg_a, seg_d = p[a], p[b] - p[a]
    l2 = (seg_d ** 2).sum(axis=2)
    il2 = np.where(l2 > 1e-18, 1.0 / np.maximum(l2, 1e-18), 0.0)
    seg_n = np.stack([-seg_d[..., 1], seg_d[..., 0]], axis=2) * np.sqrt(il2)[..., None]
    # Normals at the points (mean of the two segments'), interpolated along each
    # segment: the residual then varies continuously as the closest point moves
    # from one segment to the next, where segment normals would make Gauss-Newton
    # hop back and forth across a vertex.
    vn = seg_n.sum(axis=1)
    vn /= np.maximum(np.hypot(vn[:, 0], vn[:, 1]), 1e-12)[:, None]
    seg_pack = np.concatenate([seg_a[:, 0], seg_d[:, 0], il2[:, :1], vn[a[:, 0]], vn[b[:, 0]],
                               seg_a[:, 1], seg_d[:, 1], il2[:, 1:], vn[a[:, 1]], vn[b[:, 1]]], axis=1)
    prh = np.column_stack([p, rho])
    mr_pack = np.concatenate([prh, prh[a[:, 0]], prh[b[:, 1]]], axis=1)
    fn, fw = estimate_normals(p, normal_neighbours, normal_radius)
    return IDCReference(p, nx, pv, cKDTree(p), rho, bearing_ext, np.tile(order, 3), seg_pack, mr_pack, fn, fw)


class ExtendedIDC:
    name = "idc"

    def __init__(self, config: IDCConfig | None = None):
        self.config = config or IDCConfig()

    def describe(self, points: np.ndarray) -> ReducedScan:
        return reduce_points(points, self.config.reduction_size, self.config.max_gap)

    def build_reference(self, placed) -> IDCReference:
        return build_idc_reference(placed, self.config.normal_neighbours, self.config.normal_radius)

    def match(self, reference: IDCReference, points: np.ndarray, guess, prior_covariance=None) -> MatchResult:
        """Place beam-ordered points (scan frame) in the reference frame, from guess.

        prior_covariance (world-additive) makes the guess a soft prior, as in
        PointToLineICP; the returned covariance is the scan's own.
        """
        cfg = self.config
        guess = np.asarray(guess, float)
        try:
            pts = np.asarray(points, float).reshape(-1, 2)
        except ValueError:
            return failed_match(guess, 0, self.name)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        n = len(pts)
        if not np.all(np.isfinite(guess)) or guess.shape != (3,):
            return failed_match(np.zeros(3), n, self.name)
        cur = self.describe(pts).points
        if len(cur) < cfg.min_points or len(reference) < cfg.min_points:
            return failed_match(guess, n, self.name)
        # The scan's roughness on its own points (before the reduction), for the noise model.
        rough = scan_roughness(pts, cfg.normal_neighbours, cfg.normal_radius) if cfg.noise.needs_roughness else None
        prior_info = None
        if prior_covariance is not None:
            try:
                prior_info = np.linalg.inv(np.asarray(prior_covariance, float))
            except np.linalg.LinAlgError:
                prior_info = None
        pose = guess.copy()
        window, gate = cfg.window, cfg.max_correspondence
        converged = polish = False
        floor_its = 0
        prev = None
        damp = 1.0
        it = 0
        while it < cfg.max_iterations:
            it += 1
            c, s = np.cos(pose[2]), np.sin(pose[2])
            rot = cur @ np.array([[c, s], [-s, c]])          # scan points rotated, not translated
            q = rot + pose[:2]
            e_cp, nrm, ok_cp, v_cp = _closest_point(reference, q, gate)
            if ok_cp.sum() < cfg.min_points:
                break
            if polish:
                # Closest points on the outline are point-to-line pairs: their rotation
                # is less noisy than the matching-range one, and Gauss-Newton on the
                # projected residuals converges in a few steps (point-to-point crawls).
                H, g, info = _line_equations(rot[ok_cp], e_cp[ok_cp], nrm[ok_cp], cfg.huber)
            else:
                # Matching-range rule -> rotation; closest-point rule -> translation.
                e_mr, ok_mr = _matching_range(reference, q, window, gate, cfg.max_window_points)
                if ok_mr.sum() < 3:
                    break
                H_mr, g_mr, _ = _point_equations(rot[ok_mr], e_mr[ok_mr], cfg.huber)
                H, g, info = _point_equations(rot[ok_cp], e_cp[ok_cp], cfg.huber)
            if prior_info is not None:
                # In the units of the final covariance, as PointToLineICP does.
                scale = cfg.noise.variance(info, ok_cp.sum(), rough)
                off = pose - guess
                off[2] = wrap(off[2])
                H, g = H / scale + prior_info, g / scale + prior_info @ off
                if not polish:
                    H_mr, g_mr = H_mr / scale + prior_info, g_mr / scale + prior_info @ off
            try:
                if polish:
                    delta = -np.linalg.solve(H + 1e-9 * np.eye(3), g)
                    dt, dth = delta[:2], delta[2]
                else:
                    dth = -np.linalg.solve(H_mr + 1e-9 * np.eye(3), g_mr)[2]
                    # Translation from the closest points, the rotation held at dth.
                    dt = -np.linalg.solve(H[:2, :2] + 1e-9 * np.eye(2), g[:2] + H[:2, 2] * dth)
            except np.linalg.LinAlgError:
                break
            if not (np.all(np.isfinite(dt)) and np.isfinite(dth)):
                break
            step = np.array([dt[0], dt[1], dth])
            # Closest points hopping between segments (or across the gate) make
            # Gauss-Newton steps that undo each other: halve the step at every
            # reversal, which settles in the middle of the cycle (and double it back
            # while the steps agree, so a damped descent does not crawl).
            if polish and prev is not None:
                same = step[:2] @ prev[:2] + step[2] * prev[2] > 0.0
                damp = min(1.0, damp * 2.0) if same else damp * 0.5
            step *= damp if polish else 1.0
            prev = step
            pose[:2] += step[:2]
            pose[2] = wrap(pose[2] + step[2])
            dt, dth = step[:2], step[2]
            small = np.hypot(*dt) < cfg.tolerance_xy and abs(dth) < cfg.tolerance_theta
            at_floor = window <= cfg.min_window and gate <= cfg.min_correspondence
            if polish and small and gate <= cfg.min_correspondence:
                converged = True
                break
            if not polish:
                # The dual rules have done their part once their steps are small (or
                # the window is at its floor): the closest points take over.
                floor_its += at_floor
                polish = floor_its >= cfg.max_dual_at_floor or (
                    np.hypot(*dt) < cfg.polish_xy and abs(dth) < cfg.polish_theta)
            window = max(cfg.min_window, window * cfg.shrink)
            gate = max(cfg.min_correspondence, gate * cfg.shrink)
        # Converged: the last linearization is the final pose's to a step below
        # the tolerance, so the covariance need not query the reference again.
        last = (rot, e_cp, nrm, ok_cp, v_cp) if converged else None
        return self._result(reference, cur, pose, n, it, converged, last, rough)

    def _result(self, reference, cur, pose, n, it, converged, last=None, rough=None) -> MatchResult:
        cfg = self.config
        if last is None:
            c, s = np.cos(pose[2]), np.sin(pose[2])
            rot = cur @ np.array([[c, s], [-s, c]])
            e, nrm, ok, v = _closest_point(reference, rot + pose[:2], cfg.min_correspondence)
        else:
            rot, e, nrm, ok, v = last
        m = int(ok.sum())
        if m < cfg.min_points:
            return failed_match(pose, n, self.name, m, it)
        rot, e, nrm, v = rot[ok], e[ok], nrm[ok], v[ok]
        r = (e * nrm).sum(axis=1)                       # residual across the outline
        w = _huber(np.abs(r), cfg.huber)
        if cfg.covariance_model == "projected":
            # The Hessian's normals from a line fit over the reference point's
            # neighbours, weighted by its straightness: segment normals of noisy
            # points tilt at random, and along a corridor those tilts alone would
            # claim to fix the length.
            nrm = reference.fit_normals[v]
            w = w * reference.fit_weights[v]
            J = np.column_stack([nrm[:, 0], nrm[:, 1], -nrm[:, 0] * rot[:, 1] + nrm[:, 1] * rot[:, 0]])
            H = (J * w[:, None]).T @ J
            sigma2 = float((w * r * r).sum() / max(w.sum() - 3.0, 1.0))
        else:
            # Lu & Milios' point-to-point Hessian: blind to the outline sliding along itself.
            d2 = (e * e).sum(axis=1)
            wp = _huber(np.sqrt(d2), cfg.huber)
            H, _, _ = _point_equations(rot, np.zeros_like(rot), cfg.huber, wp)
            sigma2 = float((wp * d2).sum() / max(2.0 * wp.sum() - 3.0, 1.0))
        cov = tangent_covariance(hessian_covariance(H, sigma2, w.sum(), cfg.noise, rough), pose[2], cfg.noise.floor)
        rmse = float(np.sqrt((r * r).mean()))
        return MatchResult(pose.copy(), cov, m, n, rmse, it, converged, self.name, is_degenerate(cov))


def _huber(a, k):
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))


def _point_equations(rot, e, huber, w=None):
    """Point-to-point Gauss-Newton system for residuals e = (R p + t) - target, world-additive."""
    ex, ey = e[:, 0], e[:, 1]
    ee = ex * ex + ey * ey
    if w is None:
        w = _huber(np.sqrt(ee), huber)
    px, py = rot[:, 0], rot[:, 1]
    sw, swx, swy = w.sum(), w @ px, w @ py
    H = np.array([[sw, 0.0, -swy], [0.0, sw, swx], [-swy, swx, w @ (px * px + py * py)]])
    g = np.array([w @ ex, w @ ey, w @ (px * ey - py * ex)])
    info = float((w @ ee) / max(2.0 * sw - 3.0, 1.0))
    return H, g, max(info, 1e-6)


def _line_equations(rot, e, nrm, huber):
    """Gauss-Newton system of the residuals e projected on the outline normals."""
    r = (e * nrm).sum(axis=1)
    w = _huber(np.abs(r), huber)
    J = np.column_stack([nrm[:, 0], nrm[:, 1], -nrm[:, 0] * rot[:, 1] + nrm[:, 1] * rot[:, 0]])
    Jw = J * w[:, None]
    info = float((w * r * r).sum() / max(w.sum() - 3.0, 1.0))
    return Jw.T @ J, Jw.T @ r, max(info, 1e-6)


def _closest_point(ref: IDCReference, q, gate):
    """Nearest point of the reference outline: residuals q - c, outline normals, gate mask."""
    _, v = ref.tree.query(q, k=1)
    # The closest point of the outline lies on one of the two segments at the nearest
    # point; one gather of their packed columns, then 1D arithmetic (small arrays:
    # numpy's per-call cost dominates, axis sums and 3D indexing cost most).
    G = ref.seg_pack[v]
    qx, qy = q[:, 0], q[:, 1]
    ex, ey, d2, ts = [], [], [], []
    for o in (0, 9):
        rx, ry = qx - G[:, o], qy - G[:, o + 1]
        dx, dy = G[:, o + 2], G[:, o + 3]
        t = np.minimum(np.maximum((rx * dx + ry * dy) * G[:, o + 4], 0.0), 1.0)
        ex.append(rx - t * dx)
        ey.append(ry - t * dy)
        d2.append(ex[-1] * ex[-1] + ey[-1] * ey[-1])
        ts.append(t)
    k = d2[1] < d2[0]
    e = np.column_stack([np.where(k, ex[1], ex[0]), np.where(k, ey[1], ey[0])])
    dist2 = np.where(k, d2[1], d2[0])
    t0, t1 = 1.0 - ts[0], 1.0 - ts[1]
    nx = np.where(k, t1 * G[:, 14] + ts[1] * G[:, 16], t0 * G[:, 5] + ts[0] * G[:, 7])
    ny = np.where(k, t1 * G[:, 15] + ts[1] * G[:, 17], t0 * G[:, 6] + ts[0] * G[:, 8])
    nl = np.maximum(np.hypot(nx, ny), 1e-12)
    nrm = np.column_stack([nx / nl, ny / nl])
    # An isolated point has no outline: its normal is the pair's direction.
    lone = np.where(k, G[:, 13], G[:, 4]) == 0.0
    if lone.any():
        nrm[lone] = e[lone] / np.maximum(np.sqrt(dist2[lone]), 1e-12)[:, None]
    return e, nrm, dist2 <= gate * gate, v


def _matching_range(ref: IDCReference, q, window, gate, k):
    """Most similar range within +-window of each point's bearing (polar about the origin).

    The chosen reference point is then moved along its outline to the exact range
    (linear in range), as Lu & Milios interpolate the reference's range function.
    """
    r = np.hypot(q[:, 0], q[:, 1])
    phi = np.arctan2(q[:, 1], q[:, 0])
    be = ref.bearing_ext
    lo = np.searchsorted(be, phi - window)
    hi = np.searchsorted(be, phi + window)
    # At most k candidates, the nearest in bearing when the window holds more.
    mid = np.searchsorted(be, phi)
    start = np.minimum(np.maximum(mid - k // 2, lo), np.maximum(hi - k, lo))
    j = start[:, None] + np.arange(k)
    cand = ref.order_ext[np.minimum(j, len(be) - 1)]
    cost = np.abs(ref.rho[cand] - r[:, None])
    cost[j >= hi[:, None]] = np.inf
    pick = np.argmin(cost, axis=1)
    rows = np.arange(len(q))
    v = cand[rows, pick]
    ok = cost[rows, pick] <= gate
    # Packed: x, y, rho of the point, of its previous and of its next (itself if none).
    G = ref.mr_pack[v]
    tx, ty = G[:, 0].copy(), G[:, 1].copy()
    rv = G[:, 2]
    for o in (3, 6):
        den = G[:, o + 2] - rv
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (r - rv) / den
        use = (t > 0) & (t <= 1)
        t = np.where(use, t, 0.0)
        tx = np.where(use, G[:, 0] + t * (G[:, o] - G[:, 0]), tx)
        ty = np.where(use, G[:, 1] + t * (G[:, o + 1] - G[:, 1]), ty)
    return np.column_stack([q[:, 0] - tx, q[:, 1] - ty]), ok

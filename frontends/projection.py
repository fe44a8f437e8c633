"""Lu's projection filter: keep only the points two scans can both see.

Before matching scan B against scan A (placed at a guessed pose), B's points
that A could not have seen are dropped, and symmetrically A's: points behind
A's observed surface (occluded: farther than A's range at that bearing), out
of A's field of view or beyond its range, and surfaces facing away from A.
What is left is seen from both positions, so fewer false correspondences.

Each scan is a range profile over bearing about its own origin (the sensor;
points are assumed beam-ordered returns of a sensor at the frame origin). A
query bearing is looked up with searchsorted between its two neighbouring
returns; across a depth jump the nearer-in-bearing return decides.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.scan2d import estimate_normals
from proto.se2 import between, inverse, transform_points


class ProjectionConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    occlusion_tolerance: float = Field(0.1, ge=0, description="m beyond the viewer's surface still visible")
    occlusion_ratio: float = Field(0.02, ge=0, description="plus this fraction of the viewer's range")
    max_range: float = Field(40.0, gt=0, description="the viewer sees nothing farther (m)")
    # Bearings between returns farther apart than this are a gap: beams without
    # return (max range, dropped) see free space as far as max_range.
    max_gap_angle: float = Field(np.radians(3.0), gt=0)
    visible_in_gaps: bool = Field(True, description="a gap (no return) within max_range counts as seen")
    # The viewer's field of view (angle_min, angle_max) in its frame; None: the
    # widest gap between its returns is the sensor's blind back when it exceeds fov_gap.
    fov: tuple[float, float] | None = None
    fov_gap: float = Field(np.radians(30.0), gt=0)
    back_faces: bool = Field(True, description="drop surfaces facing away from the viewer")
    back_face_cos: float = Field(0.0, ge=-1, le=1, description="cos of the viewing angle below which a face is back")
    normal_neighbours: int = Field(7, ge=3)
    normal_radius: float = Field(0.5, gt=0)


def visible_from(viewer_points: np.ndarray, query_points: np.ndarray, config: ProjectionConfig | None = None,
                 query_origin=None) -> np.ndarray:
    """Mask of query points (in the viewer's frame) the viewer's sensor could see.

    query_origin: the query scan's own sensor position in the viewer's frame; with
    it (and config.back_faces), faces turned away from the viewer are dropped.
    """
    cfg = config or ProjectionConfig()
    vp = np.asarray(viewer_points, float).reshape(-1, 2)
    qp = np.asarray(query_points, float).reshape(-1, 2)
    if len(qp) == 0:
        return np.zeros(0, bool)
    if len(vp) < 2:
        return np.zeros(len(qp), bool)
    vphi = np.arctan2(vp[:, 1], vp[:, 0])
    vr = np.hypot(vp[:, 0], vp[:, 1])
    order = np.argsort(vphi)
    vphi, vr = vphi[order], vr[order]
    qphi = np.arctan2(qp[:, 1], qp[:, 0])
    qr = np.hypot(qp[:, 0], qp[:, 1])
    # One turn either side, so neighbours across +-pi need no special case.
    ephi = np.concatenate([vphi[-1:] - 2 * np.pi, vphi, vphi[:1] + 2 * np.pi])
    er = np.concatenate([vr[-1:], vr, vr[:1]])
    j = np.clip(np.searchsorted(ephi, qphi), 1, len(ephi) - 1)
    a0, a1 = ephi[j - 1], ephi[j]
    r0, r1 = er[j - 1], er[j]
    span = a1 - a0
    t = np.clip((qphi - a0) / np.maximum(span, 1e-12), 0.0, 1.0)
    # Across a depth jump interpolation would invent a surface: take the nearer beam.
    tol0 = cfg.occlusion_tolerance + cfg.occlusion_ratio * np.minimum(r0, r1)
    jump = np.abs(r1 - r0) > tol0
    prof = np.where(jump, np.where(t < 0.5, r0, r1), r0 + t * (r1 - r0))
    tol = cfg.occlusion_tolerance + cfg.occlusion_ratio * prof
    gap = span > cfg.max_gap_angle
    seen = np.where(gap, cfg.visible_in_gaps, qr <= prof + tol) & (qr <= cfg.max_range)
    seen &= _in_fov(qphi, vphi, cfg)
    if cfg.back_faces and query_origin is not None and len(qp) >= 3:
        n, w = estimate_normals(qp, cfg.normal_neighbours, cfg.normal_radius)
        # Normals point to the side the query's own sensor saw; facing away from the viewer is a back face.
        to_own = np.asarray(query_origin, float)[:2] - qp
        n = np.where(((n * to_own).sum(axis=1) < 0)[:, None], -n, n)
        to_viewer = -qp / np.maximum(qr, 1e-12)[:, None]
        back = ((n * to_viewer).sum(axis=1) < cfg.back_face_cos) & (w > 0)
        seen &= ~back
    return seen


def _in_fov(qphi, vphi_sorted, cfg: ProjectionConfig) -> np.ndarray:
    if cfg.fov is not None:
        lo, hi = cfg.fov
        d = (qphi - lo) % (2 * np.pi)
        return d <= (hi - lo) % (2 * np.pi) if hi - lo < 2 * np.pi else np.ones(len(qphi), bool)
    # The widest cyclic gap between returns, when wide, is the sensor's blind back.
    gaps = np.diff(np.append(vphi_sorted, vphi_sorted[0] + 2 * np.pi))
    k = int(np.argmax(gaps))
    if gaps[k] <= cfg.fov_gap:
        return np.ones(len(qphi), bool)
    start = vphi_sorted[k]                     # the blind sector runs from here for gaps[k]
    d = (qphi - start) % (2 * np.pi)
    return ~((d > 0) & (d < gaps[k]))


def projection_filter(ref_points: np.ndarray, cur_points: np.ndarray, guess,
                      config: ProjectionConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(ref_mask, cur_mask): each scan's points the other could see, cur at guess in ref's frame."""
    guess = np.asarray(guess, float)
    cur_in_ref = transform_points(guess, np.asarray(cur_points, float).reshape(-1, 2))
    cur_mask = visible_from(ref_points, cur_in_ref, config, query_origin=guess[:2])
    ref_in_cur = transform_points(inverse(guess), np.asarray(ref_points, float).reshape(-1, 2))
    ref_mask = visible_from(cur_points, ref_in_cur, config, query_origin=inverse(guess)[:2])
    return ref_mask, cur_mask


def projection_filter_placed(placed_points, cur_points: np.ndarray, guess,
                             config: ProjectionConfig | None = None) -> tuple[list[np.ndarray], np.ndarray]:
    """For a local map of several placed scans [(pose, points), ...] and a current scan at guess
    (all poses in one frame): a reference point is kept if the current scan can see it; a
    current point is kept if at least one reference scan can see it."""
    cur = np.asarray(cur_points, float).reshape(-1, 2)
    cur_mask = np.zeros(len(cur), bool)
    ref_masks = []
    for pose, pts in placed_points:
        rel = between(np.asarray(pose, float), np.asarray(guess, float))   # current scan in this scan's frame
        rm, cm = projection_filter(pts, cur, rel, config)
        ref_masks.append(rm)
        cur_mask |= cm
    return ref_masks, cur_mask

"""SE(2) algebra on (x, y, theta) arrays, vectorized over leading axes."""

from __future__ import annotations

import math

import numpy as np


def wrap(a):
    """Angle(s) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def compose(a, b) -> np.ndarray:
    """a ⊕ b: pose b expressed in a's frame, returned in a's parent frame."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([a[..., 0] + c * b[..., 0] - s * b[..., 1],
                     a[..., 1] + s * b[..., 0] + c * b[..., 1],
                     wrap(a[..., 2] + b[..., 2])], axis=-1)


def inverse(a) -> np.ndarray:
    a = np.asarray(a, float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([-c * a[..., 0] - s * a[..., 1],
                     s * a[..., 0] - c * a[..., 1],
                     wrap(-a[..., 2])], axis=-1)


def between(a, b) -> np.ndarray:
    """a⁻¹ ⊕ b: pose b in the frame of pose a."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap(b[..., 2] - a[..., 2])], axis=-1)


def transform_points(pose, points: np.ndarray) -> np.ndarray:
    """Points (N, 2) in the pose's frame, returned in its parent frame."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    rot = np.array([[c, -s], [s, c]])
    return points @ rot.T + np.asarray(pose[:2], float)


def rotate_vectors(theta: float, vectors: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return vectors @ np.array([[c, -s], [s, c]]).T


def tangent_to_world(theta: float) -> np.ndarray:
    """Maps a covariance in a pose's local tangent (gtsam Pose2 convention) to
    world-additive (x, y, theta) at heading theta: C_world = B C B^T (B.T goes back)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def adjoint(pose) -> np.ndarray:
    """Maps a tangent-space covariance at pose's child frame to its parent (x, y, theta)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.array([[c, -s, pose[1]], [s, c, -pose[0]], [0.0, 0.0, 1.0]])


def tangent_error(estimate, truth) -> np.ndarray:
    """estimate - truth expressed in the estimate's local tangent: the frame of a match covariance."""
    estimate = np.asarray(estimate, float)
    d = estimate - np.asarray(truth, float)
    d[2] = wrap(d[2])
    c, s = np.cos(estimate[2]), np.sin(estimate[2])
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])


def map_to_odom(base_in_map, base_in_odom) -> np.ndarray:
    """REP-105's map -> odom from the same instant's map -> base_link and odom -> base_link:
    T_map_odom = T_map_base * T_odom_base^-1, as (x, y, theta)."""
    mx, my, mt = (float(v) for v in base_in_map)
    ox, oy, ot = (float(v) for v in base_in_odom)
    t = mt - ot
    c, s = math.cos(t), math.sin(t)
    return np.array([mx - (c * ox - s * oy), my - (s * ox + c * oy), math.atan2(math.sin(t), math.cos(t))])

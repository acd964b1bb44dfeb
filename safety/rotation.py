"""Quaternion helpers (x, y, z, w), numpy only."""

from __future__ import annotations

import numpy as np


def quat_from_rotvec(rotvec) -> np.ndarray:
    r = np.asarray(rotvec, dtype=float)
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    axis = r / angle
    return np.r_[np.sin(angle / 2) * axis, np.cos(angle / 2)]


def quat_mul(a, b) -> np.ndarray:
    """a ⊗ b (apply b, then a)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def compose_rotvec(quat_xyzw, rotvec) -> np.ndarray:
    """`quat_xyzw` turned by `rotvec` (rad, base frame), normalised, w >= 0."""
    q = quat_mul(quat_from_rotvec(rotvec), np.asarray(quat_xyzw, dtype=float))
    q = q / np.linalg.norm(q)
    return -q if q[3] < 0 else q


def rotvec_between(q_from, q_to) -> np.ndarray:
    """The base-frame rotation vector taking `q_from` to `q_to`, angle in [0, pi]."""
    qf = np.asarray(q_from, dtype=float)
    inv = np.r_[-qf[:3], qf[3]]
    d = quat_mul(np.asarray(q_to, dtype=float), inv)
    if d[3] < 0:
        d = -d
    s = float(np.linalg.norm(d[:3]))
    if s < 1e-12:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(s, d[3])
    return d[:3] / s * angle

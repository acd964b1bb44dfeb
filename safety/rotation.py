"""Quaternion (x, y, z, w) and rotation-vector helpers, numpy only.

Conventions: rotation vectors are in the base frame and are applied on the left
(`q_new = exp(r) * q`); quaternions are returned normalised with w >= 0 (q and -q are the same
rotation, so every comparison here is sign-insensitive); rotation vectors are returned with angle
in [0, pi] (a turn by pi + e is the turn by pi - e about the opposite axis).
"""

from __future__ import annotations

import math

import numpy as np

_EPS = 1e-12


def quat_from_rotvec(rotvec) -> np.ndarray:
    r = np.asarray(rotvec, dtype=float)
    angle = float(np.linalg.norm(r))
    if angle < _EPS:
        return np.array([0.0, 0.0, 0.0, 1.0])
    return np.r_[math.sin(angle / 2) / angle * r, math.cos(angle / 2)]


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


def canonical_quat(quat_xyzw) -> np.ndarray:
    """`quat_xyzw` normalised, with w >= 0 (w == 0: first non-zero component positive).
    ValueError for a zero-length or non-finite quaternion."""
    q = np.asarray(quat_xyzw, dtype=float)
    n = float(np.linalg.norm(q))
    if q.shape != (4,) or not math.isfinite(n) or n < 1e-6:
        raise ValueError(f"not a quaternion: {quat_xyzw!r}")
    q = q / n
    if q[3] < 0 or (q[3] == 0 and q[np.flatnonzero(q)[0]] < 0):
        q = -q
    return q


def wrap_rotvec(rotvec) -> np.ndarray:
    """The same rotation with angle in [0, pi]: |r| = pi + e becomes pi - e, axis reversed."""
    r = np.asarray(rotvec, dtype=float)
    angle = float(np.linalg.norm(r))
    if angle <= math.pi or not math.isfinite(angle):
        return r.copy()
    wrapped = math.remainder(angle, 2 * math.pi)  # in [-pi, pi]
    return r * (wrapped / angle)


def compose_rotvec(quat_xyzw, rotvec) -> np.ndarray:
    """`quat_xyzw` turned by `rotvec` (rad, base frame), normalised, w >= 0."""
    q = quat_mul(quat_from_rotvec(rotvec), np.asarray(quat_xyzw, dtype=float))
    return canonical_quat(q)


def rotvec_between(q_from, q_to) -> np.ndarray:
    """The base-frame rotation vector taking `q_from` to `q_to`, angle in [0, pi]; either sign of
    either quaternion gives the same answer."""
    qf = np.asarray(q_from, dtype=float)
    qf = qf / np.linalg.norm(qf)
    qt = np.asarray(q_to, dtype=float)
    qt = qt / np.linalg.norm(qt)
    d = quat_mul(qt, np.r_[-qf[:3], qf[3]])
    if d[3] < 0:
        d = -d
    s = float(np.linalg.norm(d[:3]))
    if s < _EPS:
        return np.zeros(3)
    angle = 2.0 * math.atan2(s, float(d[3]))
    return d[:3] / s * angle


def quat_angle(a, b) -> float:
    """The angle (rad, [0, pi]) between two orientations, sign-insensitive."""
    return float(np.linalg.norm(rotvec_between(a, b)))

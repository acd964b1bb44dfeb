"""`SafetyFilter`: turns a requested 7-DoF end-effector delta into a safe absolute target.

Action layout: (dx, dy, dz) m, (droll, dpitch, dyaw) rad as a rotation vector in the base
frame, gripper in [0, 1] with 1 open. Every change made to a request is reported as a `Clamp`
with the requested and the sent value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .limits import SafetyLimits
from .rotation import compose_rotvec


@dataclass(frozen=True)
class Pose:
    position_m: np.ndarray  # (3,) base frame
    quat_xyzw: np.ndarray   # (4,) unit quaternion


@dataclass(frozen=True)
class Clamp:
    check: str        # which check changed the value
    reason: str       # why, in words
    requested: tuple  # the value before this check
    sent: tuple       # the value after it


@dataclass(frozen=True)
class FilterResult:
    ok: bool                      # False: rejected, nothing to apply (the executor holds)
    target: Pose | None           # the safe absolute TCP target
    gripper_open: bool | None     # the binarised gripper command
    delta_sent: np.ndarray | None  # (7,) the delta actually applied, gripper as 0/1
    clamps: tuple[Clamp, ...]
    reason: str = ""              # why it was rejected


def _t(a) -> tuple:
    return tuple(float(x) for x in np.asarray(a).ravel())


class SafetyFilter:
    """Stateless per call, except for counters: `counts[check]` clamps so far."""

    def __init__(self, limits: SafetyLimits):
        self.limits = limits
        self.counts: dict[str, int] = {}

    def _count(self, check: str) -> None:
        self.counts[check] = self.counts.get(check, 0) + 1

    def filter(self, delta, measured: Pose) -> FilterResult:
        """The safe target for `delta` (7,) applied to the `measured` pose."""
        raw = np.asarray(delta, dtype=float) if _is_numeric(delta) else None
        if raw is None or raw.shape != (7,):
            self._count("validate")
            shape = None if raw is None else raw.shape
            return FilterResult(False, None, None, None, (), f"action shape {shape}, expected (7,)")
        if not np.all(np.isfinite(raw)):
            self._count("validate")
            return FilterResult(False, None, None, None, (), "action has non-finite values")
        lim, clamps = self.limits, []
        d = raw.copy()
        norm = float(np.linalg.norm(d[:3]))
        if norm > lim.max_step_translation_m:
            before = d[:3].copy()
            d[:3] *= lim.max_step_translation_m / norm
            clamps.append(Clamp("step_translation", f"{norm:.4f} m > {lim.max_step_translation_m} m",
                                _t(before), _t(d[:3])))
        angle = float(np.linalg.norm(d[3:6]))
        if angle > lim.max_step_rotation_rad:
            before = d[3:6].copy()
            d[3:6] *= lim.max_step_rotation_rad / angle
            clamps.append(Clamp("step_rotation", f"{angle:.4f} rad > {lim.max_step_rotation_rad} rad",
                                _t(before), _t(d[3:6])))
        target = np.asarray(measured.position_m, dtype=float) + d[:3]
        boxed = np.clip(target, lim.workspace_min_m, lim.workspace_max_m)
        if not np.array_equal(boxed, target):
            clamps.append(Clamp("workspace", "target outside the workspace box", _t(target), _t(boxed)))
            d[:3] = boxed - np.asarray(measured.position_m, dtype=float)
        gripper_open = bool(d[6] > lim.gripper_open_threshold)
        d[6] = 1.0 if gripper_open else 0.0
        for c in clamps:
            self._count(c.check)
        quat = compose_rotvec(np.asarray(measured.quat_xyzw, dtype=float), d[3:6])
        return FilterResult(True, Pose(boxed, quat), gripper_open, d, tuple(clamps))


def _is_numeric(value) -> bool:
    try:
        np.asarray(value, dtype=float)
        return True
    except (TypeError, ValueError):
        return False

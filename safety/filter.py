"""`SafetyFilter`: turns a requested 7-DoF end-effector delta into a safe absolute target.

Action layout: (dx, dy, dz) m, (droll, dpitch, dyaw) rad as a rotation vector in the base
frame, gripper in [0, 1] with 1 open. The delta is applied to the MEASURED pose, never to the last
commanded one. Every change made to a request is reported as a `Clamp` with the requested and the
sent value, and counted per check in `counts`.

The filter is pure per call (only the counters change): the same delta, measured pose and
`MotionContext` always give the same result, and filtering the sent delta again changes nothing.
"""

from __future__ import annotations

import math

import numpy as np

from .checks import PIPELINE, Rejected, Step, ValidateAction, _t
from .limits import PANDA_MAX_ANGULAR_SPEED_RADPS, PANDA_MAX_SPEED_MPS, SafetyLimits
from .rotation import canonical_quat, compose_rotvec
from .types import Clamp, FilterResult, MotionContext, Pose

__all__ = ["Clamp", "FilterResult", "MotionContext", "Pose", "SafetyFilter", "measured_step"]

# A measured TCP farther than this from the base is a broken state, not a pose (reach 0.855 m).
PLAUSIBLE_M = 2.0


class SafetyFilter:
    """The checks of `checks.PIPELINE`, in order; `counts[check]`: clamps and rejections so far."""

    def __init__(self, limits: SafetyLimits):
        self.limits = limits
        self.checks = tuple(cls(limits) for cls in PIPELINE)
        self._validate: ValidateAction = self.checks[0]
        self.rejections: dict[str, int] = {}

    @property
    def counts(self) -> dict[str, int]:
        out = {c.name: c.count for c in self.checks if c.count}
        for name, n in self.rejections.items():
            out[f"{name}.rejected"] = n
        return out

    def filter(self, delta, measured: Pose, motion: MotionContext | None = None) -> FilterResult:
        """The safe target for `delta` (7,) applied to the `measured` pose. `motion`: the time the
        step is meant to take and the motion before it (default: at rest, 0.2 s)."""
        motion = motion or MotionContext()
        try:
            step = measured_step(measured, motion)
            d = self._validate.read(delta)
        except Rejected as e:
            return self._reject(e, ())
        requested = _t(d)
        clamps: list[Clamp] = []
        try:
            for check in self.checks:
                d = check.apply(d, step, clamps)
        except Rejected as e:
            return self._reject(e, requested)
        target = Pose(step.position_m + d[:3], compose_rotvec(step.quat_xyzw, d[3:6]))
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(target.position_m))):
            return self._reject(Rejected("output", f"non-finite output {d.tolist()}"), requested)
        return FilterResult(True, target, bool(d[6] > 0.5), d, tuple(clamps), requested=requested)

    def _reject(self, e: Rejected, requested: tuple) -> FilterResult:
        self.rejections[e.check] = self.rejections.get(e.check, 0) + 1
        return FilterResult(False, None, None, None, (), e.reason, e.check, requested)


def measured_step(measured: Pose, motion: MotionContext) -> Step:
    """The checked inputs of one filter call; `Rejected` if the measured pose or the motion
    context cannot be trusted (non-finite, not a unit quaternion, negative time)."""
    try:
        p = np.asarray(measured.position_m, dtype=float)
        q = np.asarray(measured.quat_xyzw, dtype=float)
    except (AttributeError, TypeError, ValueError):
        raise Rejected("measured", f"measured pose is not a pose: {measured!r}") from None
    if p.shape != (3,) or not np.all(np.isfinite(p)) or float(np.linalg.norm(p)) > PLAUSIBLE_M:
        raise Rejected("measured", f"measured position {p.tolist()} is not 3 finite numbers "
                       f"within {PLAUSIBLE_M} m of the base")
    if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(float(np.linalg.norm(q)) - 1) > 0.01:
        raise Rejected("measured", f"measured quaternion {q.tolist()} is not a unit quaternion")
    dt = motion.dt_s
    vel = np.r_[np.asarray(motion.velocity_mps, float), np.asarray(motion.angular_velocity_radps, float)]
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt >= 0) or vel.shape != (6,) \
            or not np.all(np.isfinite(vel)) \
            or float(np.linalg.norm(vel[:3])) > PANDA_MAX_SPEED_MPS \
            or float(np.linalg.norm(vel[3:])) > PANDA_MAX_ANGULAR_SPEED_RADPS:
        raise Rejected("context", f"motion context is not usable: {motion!r}")
    return Step(p, canonical_quat(q), motion)

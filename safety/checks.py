"""The filter's checks, in pipeline order. Each has a `name`, counts its clamps in `count`, and
either passes the working delta (7,) on, changed only by shrinking it, or raises `Rejected`.

After validation every check only scales motion down or zeroes a component, and every later check
is a uniform scaling of the translation or rotation part; scaling by [0, 1] keeps the box, reach
and speed constraints of the earlier checks, so the pipeline's output meets all of them at once
and filtering it again changes nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .limits import SafetyLimits
from .rotation import wrap_rotvec
from .types import Clamp, MotionContext

# Slack on every "is it within the cap" comparison (m, rad; 1 pm): a value a rounding error over
# its cap is not clamped again, which keeps the filter idempotent.
TOL = 1e-12


class Rejected(Exception):
    def __init__(self, check: str, reason: str):
        super().__init__(reason)
        self.check, self.reason = check, reason


@dataclass(frozen=True)
class Step:
    """One filter call's inputs, already checked: measured pose and the motion context."""
    position_m: np.ndarray
    quat_xyzw: np.ndarray
    motion: MotionContext


def _t(a) -> tuple:
    return tuple(float(x) for x in np.asarray(a, dtype=float).ravel())


class Check:
    name = ""

    def __init__(self, limits: SafetyLimits):
        self.limits = limits
        self.count = 0

    def clamp(self, out: list, reason: str, requested, sent) -> None:
        self.count += 1
        out.append(Clamp(self.name, reason, _t(requested), _t(sent)))

    def apply(self, d: np.ndarray, step: Step, out: list) -> np.ndarray:
        raise NotImplementedError


class ValidateAction(Check):
    """Finite real numbers, shape (7,); clipped to the normalised range, rejected beyond
    `reject_factor` times its half-width from its centre."""
    name = "validate"

    def __init__(self, limits):
        super().__init__(limits)
        lo, hi = (np.array(v) for v in limits.action_range())
        self.lo, self.hi = lo, hi
        self.centre, self.half = (lo + hi) / 2, (hi - lo) / 2

    def read(self, raw) -> np.ndarray:
        try:
            arr = np.asarray(raw)
        except (TypeError, ValueError) as e:
            raise Rejected(self.name, f"action is not an array: {e}") from None
        if arr.dtype.kind not in "iuf":
            raise Rejected(self.name, f"action dtype {arr.dtype}, expected real numbers")
        if arr.shape != (7,):
            raise Rejected(self.name, f"action shape {arr.shape}, expected (7,)")
        d = arr.astype(float)
        if not np.all(np.isfinite(d)):
            raise Rejected(self.name, f"action has non-finite values at {np.flatnonzero(~np.isfinite(d)).tolist()}")
        return d

    def apply(self, d, step, out):
        far = np.abs(d - self.centre) > self.limits.reject_factor * self.half + TOL
        if far.any():
            i = int(np.flatnonzero(far)[0])
            raise Rejected(self.name, f"action[{i}] = {d[i]:.4g} is more than "
                           f"{self.limits.reject_factor}x outside [{self.lo[i]:g}, {self.hi[i]:g}]")
        clipped = np.clip(d, self.lo, self.hi)
        if not np.array_equal(clipped, d):
            idx = np.flatnonzero(clipped != d).tolist()
            self.clamp(out, f"action{idx} outside the normalised range, clipped", d, clipped)
        return clipped


class _NormCap(Check):
    part: slice = slice(0, 3)
    unit = "m"

    def cap(self, step: Step) -> float:
        raise NotImplementedError

    def apply(self, d, step, out):
        cap = self.cap(step)
        v = d[self.part]
        n = float(np.linalg.norm(v))
        if n > cap + TOL:
            d = d.copy()
            d[self.part] = v * (cap / n)
            self.clamp(out, f"{n:.4g} {self.unit} > {cap:.4g} {self.unit}", v, d[self.part])
        return d


class StepTranslation(_NormCap):
    name = "step_translation"

    def cap(self, step):
        return self.limits.max_step_translation_m


class StepRotation(_NormCap):
    name = "step_rotation"
    part, unit = slice(3, 6), "rad"

    def cap(self, step):
        return self.limits.max_step_rotation_rad

    def apply(self, d, step, out):
        d = d.copy()
        d[3:6] = wrap_rotvec(d[3:6])  # never more than pi (a no-op for validated actions)
        return super().apply(d, step, out)


class Workspace(Check):
    """The box, with a soft margin: within `workspace_margin_m` of a wall, the step toward it is
    capped at max_step * (distance / margin)^2, and never beyond the wall. Moving away from a wall
    (or back in, from outside the box) is never limited here."""
    name = "workspace"

    def apply(self, d, step, out):
        lim, p = self.limits, step.position_m
        lo, hi = np.asarray(lim.workspace_min_m), np.asarray(lim.workspace_max_m)
        v = d[:3]
        dist = np.where(v > 0, hi - p, p - lo)  # to the wall the motion points at
        room = np.maximum(dist, 0.0)
        soft = lim.max_step_translation_m * np.minimum(1.0, room / lim.workspace_margin_m) ** 2
        cap = np.minimum(np.where(dist < lim.workspace_margin_m, soft, np.inf), room)
        over = np.abs(v) > cap + TOL
        if not over.any():
            return d
        d = d.copy()
        d[:3] = np.where(over, np.sign(v) * cap, v)
        axes = "".join("xyz"[i] for i in np.flatnonzero(over))
        inside = "at the wall" if (room[over] == 0).any() else "inside the soft margin"
        self.clamp(out, f"toward the {axes} wall(s) {inside}: "
                   f"{np.round(dist[over], 4).tolist()} m left", v, d[:3])
        return d


class Reach(Check):
    """The TCP stays within reach_m - reach_margin_m of the shoulder; from a measured pose beyond
    that, only motion that does not take it further away."""
    name = "reach"

    def apply(self, d, step, out):
        c = np.asarray(self.limits.reach_center_m)
        rel, v = step.position_m - c, d[:3]
        radius = max(self.limits.reach_limit_m, float(np.linalg.norm(rel)))
        if float(np.linalg.norm(rel + v)) <= radius + TOL:
            return d
        a, b, c0 = float(v @ v), float(v @ rel), float(rel @ rel) - radius ** 2
        s = (-b + math.sqrt(max(b * b - a * c0, 0.0))) / a if a > 0.0 else 0.0
        s = min(max(s, 0.0), 1.0)
        d = d.copy()
        d[:3] = v * s
        self.clamp(out, f"target {np.linalg.norm(rel + v):.4f} m from the shoulder > "
                   f"{radius:.4f} m", v, d[:3])
        return d


class Speed(Check):
    """|translation| <= max_speed * dt and |rotation| <= max_angular_speed * dt."""
    name = "speed"

    def apply(self, d, step, out):
        dt = step.motion.dt_s
        for part, rate, unit in ((slice(0, 3), self.limits.max_speed_mps, "m"),
                                 (slice(3, 6), self.limits.max_angular_speed_radps, "rad")):
            v, cap = d[part], rate * dt
            n = float(np.linalg.norm(v))
            if n > cap + TOL:
                d = d.copy()
                d[part] = v * (cap / n)
                self.clamp(out, f"{n:.4g} {unit} in {dt:.3f} s: over {rate:g} {unit}/s",
                           v, d[part])
        return d


class Acceleration(Check):
    """The commanded velocity changes by at most max_accel * dt from the last commanded one, by
    scaling the request down along its own direction; where no scale in [0, 1] can do that, the
    step is zero (stopping is always allowed: the arm's own controller brakes it).

    Worked in displacements (|s d - v_prev dt| <= a dt^2), so a tiny dt cannot overflow."""
    name = "acceleration"

    def apply(self, d, step, out):
        m, dt = step.motion, step.motion.dt_s
        for part, prev, acc, unit in (
                (slice(0, 3), m.velocity_mps, self.limits.max_accel_mps2, "m/s"),
                (slice(3, 6), m.angular_velocity_radps, self.limits.max_angular_accel_radps2,
                 "rad/s")):
            u, p, r = d[part], np.asarray(prev, dtype=float) * dt, acc * dt * dt
            if not u.any() or float(np.linalg.norm(u - p)) <= r + TOL:
                continue
            s = _largest_scale(u, p, r)
            d = d.copy()
            d[part] = u * s
            self.clamp(out, f"velocity change over {acc:g} {unit}/s^2 in {dt:.3f} s", u, d[part])
        return d


def _largest_scale(u: np.ndarray, p: np.ndarray, r: float) -> float:
    """The largest s in [0, 1] with |s u - p| <= r, or 0 if there is none."""
    a, b, c = float(u @ u), float(u @ p), float(p @ p) - r * r
    disc = b * b - a * c
    if a <= 0.0 or disc < 0:  # a: |u|^2 underflows for |u| < 1e-154
        return 0.0
    root = math.sqrt(disc)
    lo, hi = (b - root) / a, (b + root) / a
    if hi < 0 or lo > 1:
        return 0.0
    return min(hi, 1.0)


class Gripper(Check):
    """Binarise with hysteresis around the last command; at most one toggle per
    gripper_min_toggle_interval_s."""
    name = "gripper"

    def apply(self, d, step, out):
        lim, g, prior = self.limits, float(d[6]), step.motion.gripper_open
        plain = g > lim.gripper_open_threshold
        if prior is None:
            want = plain
        elif prior:
            want = not g < lim.gripper_close_below
        else:
            want = g > lim.gripper_open_above
        if want != plain:
            self.clamp(out, f"gripper {g:.3f} inside the hysteresis band "
                       f"[{lim.gripper_close_below:g}, {lim.gripper_open_above:g}]: stays "
                       f"{'open' if prior else 'closed'}", [g], [float(want)])
        if prior is not None and want != prior and \
                step.motion.since_gripper_toggle_s < lim.gripper_min_toggle_interval_s:
            self.clamp(out, f"gripper toggled {step.motion.since_gripper_toggle_s:.2f} s ago, "
                       f"less than {lim.gripper_min_toggle_interval_s} s", [float(want)],
                       [float(prior)])
            want = prior
        d = d.copy()
        d[6] = 1.0 if want else 0.0
        return d


PIPELINE = (ValidateAction, StepTranslation, StepRotation, Workspace, Reach, Speed, Acceleration,
            Gripper)

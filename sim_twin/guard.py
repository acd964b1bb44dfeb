"""The node's target gate, pure: the session's kind, from the lease holder, in order, finite,
a unit quaternion, small steps from the previous accepted target (or from the measured pose
with the anchor flag), no further than `max_lead` ahead of the arm, an optional workspace box,
the joint limits in a joints session, and a token bucket. A refusal changes nothing.

`check` returns None (accepted) or the refusal's text, the node's debug-log wording."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .wire import KIND_JOINTS, KIND_NAMES, TargetMsg

UNIT_QUATERNION_TOLERANCE = 1e-3
# The Panda's joint limits, rad (wire convention).
Q_MIN_RAD = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX_RAD = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
# Refusals that say nothing about the commander being alive (the stop watchdog ignores them).
NOT_THE_COMMANDER = ("unsupported kind", "target in", "is not the holder", "not after")


@dataclass(frozen=True)
class GuardOptions:
    max_step_m: float = 0.05
    max_step_rotation_rad: float = 0.26
    max_step_joint_rad: float = 0.2
    max_lead_m: float = 0.05  # 0 disables
    max_lead_rotation_rad: float = 0.26  # 0 disables
    workspace_min_m: tuple | None = None
    workspace_max_m: tuple | None = None
    rate_hz: float = 250.0  # sustained, per client; the bucket holds twice this
    joint_limit_inset_rad: float = 0.05

    @property
    def lead_bounded(self) -> bool:
        return self.max_lead_m > 0 and self.max_lead_rotation_rad > 0


def angle_between(a, b) -> float:
    """rad between two unit quaternions, sign-insensitive."""
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(a[:4], b[:4])))))


def from_the_commander(reason: str) -> bool:
    return not any(marker in reason for marker in NOT_THE_COMMANDER)


class Guard:
    def __init__(self, options: GuardOptions, kind: int, initial: np.ndarray):
        self.options, self.kind = options, kind
        self.holder, self.last_seq = 0, 0
        self.previous = np.array(initial, dtype=float)
        self.tokens, self.refilled_ns = 2.0 * options.rate_hz, 0

    def set_holder(self, client_id: int, now_ns: int) -> None:
        self.holder, self.last_seq = client_id, 0
        self.tokens, self.refilled_ns = 2.0 * self.options.rate_hz, now_ns

    def reseed(self, initial: np.ndarray) -> None:
        """The arm was moved under the session (the twin's reset): step from there."""
        self.previous = np.array(initial, dtype=float)

    def check(self, msg: TargetMsg, now_ns: int, measured: np.ndarray | None) -> str | None:
        reason = self._judge(msg, now_ns, measured)
        if reason is None:
            self.tokens -= 1.0
            self.last_seq = msg.seq
            self.previous = np.array(msg.data, dtype=float)
        return reason

    def _judge(self, msg, now_ns, measured):
        if msg.kind not in KIND_NAMES:
            return f"unsupported kind {msg.kind}"
        if msg.kind != self.kind:
            return f"{KIND_NAMES[msg.kind]} target in {KIND_NAMES[self.kind]} mode"
        if msg.client_id == 0 or msg.client_id != self.holder:
            return f"client {msg.client_id} is not the holder"
        if msg.seq <= self.last_seq:
            return f"seq {msg.seq} not after {self.last_seq}"
        data = np.array(msg.data, dtype=float)
        if self.kind == KIND_JOINTS:
            reason = self._joints(data)
        else:
            reason = self._cartesian(data, measured, msg.anchor)
        if reason is not None:
            return reason
        self._refill(now_ns)
        return "rate limit" if self.tokens < 1.0 else None

    def _refill(self, now_ns):
        rate = self.options.rate_hz
        elapsed_s = max(0, now_ns - self.refilled_ns) * 1e-9
        self.tokens = min(2.0 * rate, self.tokens + elapsed_s * rate)
        self.refilled_ns = now_ns

    def _cartesian(self, data, measured, anchored):
        o = self.options
        if not np.all(np.isfinite(data)):
            return "not finite"
        norm = float(np.linalg.norm(data[3:]))
        if abs(norm - 1.0) > UNIT_QUATERNION_TOLERANCE:
            return f"quaternion norm {norm:.4f} not unit"
        start = measured if (measured is not None and anchored and o.lead_bounded) else self.previous
        step = float(np.linalg.norm(data[:3] - start[:3]))
        if step > o.max_step_m:
            return f"step {step:.3f} m too large"
        angle = angle_between(start[3:], data[3:])
        if angle > o.max_step_rotation_rad:
            return f"rotation step {angle:.3f} rad too large"
        if measured is not None:
            lead = float(np.linalg.norm(data[:3] - measured[:3]))
            if o.max_lead_m > 0 and lead > o.max_lead_m:
                return f"lead {lead:.3f} m too large"
            lead = angle_between(measured[3:], data[3:])
            if o.max_lead_rotation_rad > 0 and lead > o.max_lead_rotation_rad:
                return f"lead rotation {lead:.3f} rad too large"
        if o.workspace_min_m is not None:
            for i, axis in enumerate("xyz"):
                if not o.workspace_min_m[i] <= data[i] <= o.workspace_max_m[i]:
                    return f"outside workspace on {axis}"
        return None

    def _joints(self, q):
        o = self.options
        if not np.all(np.isfinite(q)):
            return "not finite"
        steps = np.abs(q - self.previous)
        for i in range(7):
            if steps[i] > o.max_step_joint_rad:
                return f"joint {i + 1} step {steps[i]:.3f} rad too large"
        lo, hi = Q_MIN_RAD + o.joint_limit_inset_rad, Q_MAX_RAD - o.joint_limit_inset_rad
        for i in range(7):
            if not lo[i] <= q[i] <= hi[i]:
                return f"joint {i + 1} at {q[i]:.3f} rad outside limits"
        return None

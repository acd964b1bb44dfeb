"""The hand's orientation held for a position-only policy (`policy.rotation`).

A twin checkpoint trained on `--no-turn` demonstrations never saw the hand turn: the tool points
straight down (median tilt 0.3°) on its every training step. Its rotation outputs are still
decoded, and executed they are noise at the action bins' ends (0.02-0.03 rad a step low down),
so in closed loop the hand tilted step by step near the object (median 7°, p90 25-53°) and the
policy was then in states its data never had (docs/training.md, session 36). Holding the
orientation replaces the action's rotation by the step back to the ready pose's orientation,
capped, before the action leaves the reasoning worker: the safety filter clamps it as any other.

    rotation: auto    hold for a checkpoint whose config.json says "position_only" (default)
              policy  execute the policy's rotation as decoded
              hold    always hold

Numpy only (the robot side).
"""

from __future__ import annotations

import numpy as np

from safety.rotation import canonical_quat, rotvec_between

from .actions import as_delta7

ROTATION_MODES = ("auto", "policy", "hold")
# The ready pose's TCP orientation (x, y, z, w): pointing down, x forward. The Panda's ready
# joint configuration (q = 0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4) gives it, and the twin's
# READY_Q_RAD homes there (sim_twin.expert.DOWN_XYZW is this one).
READY_XYZW = (1.0, 0.0, 0.0, 0.0)
# At most this much turn a step back to it: the twin expert's cap (ExpertParams.max_step_rad),
# under the safety filter's 0.15 rad (safety.limits).
HOLD_MAX_STEP_RAD = 0.12


def holds(setting: str, position_only: bool) -> bool:
    """Whether `policy.rotation` = `setting` holds the orientation for this checkpoint."""
    if setting not in ROTATION_MODES:
        raise ValueError(f"policy.rotation {setting!r}: one of {', '.join(ROTATION_MODES)}")
    return setting == "hold" or (setting == "auto" and bool(position_only))


def hold_step(quat_xyzw, target_xyzw=READY_XYZW,
              max_step_rad: float = HOLD_MAX_STEP_RAD) -> np.ndarray:
    """The base-frame rotation vector (rad) from `quat_xyzw` toward `target_xyzw`, at most
    `max_step_rad` long: the executor turns the measured orientation by it (safety.filter)."""
    r = rotvec_between(quat_xyzw, target_xyzw)
    angle = float(np.linalg.norm(r))
    if angle > max_step_rad:
        r *= max_step_rad / angle
    return r


def held(delta, quat_xyzw) -> tuple[float, ...]:
    """`delta` (dx, dy, dz, rx, ry, rz, gripper) with its rotation replaced by the hold's step
    from the arm's orientation `quat_xyzw`; with no usable orientation (None, not finite), by
    no turn at all. Translation and gripper are the policy's."""
    d = as_delta7(delta)
    try:
        r = tuple(float(x) for x in hold_step(canonical_quat(quat_xyzw)))
    except (TypeError, ValueError):  # None, not 4 values, zero-length or not finite
        r = (0.0, 0.0, 0.0)
    return d[:3] + r + d[6:]

"""Plain data in and out of the safety layer: numpy arrays, floats, strings, frozen dataclasses."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Pose:
    position_m: np.ndarray  # (3,) base frame
    quat_xyzw: np.ndarray   # (4,) unit quaternion

    def as_tuple(self) -> tuple:
        """xyz m + quaternion xyzw, 7 floats."""
        return tuple(float(x) for x in np.r_[self.position_m, self.quat_xyzw])


@dataclass(frozen=True)
class Clamp:
    check: str        # which check changed the value
    reason: str       # why, in words
    requested: tuple  # the value before this check
    sent: tuple       # the value after it


@dataclass(frozen=True)
class SafetyDecisionEvent:
    """One safety decision, for the executor to publish as a `SafetyEvent`.

    kind: clamp | rejected | stale | hold | stop | disarm | arm | arm_refused | estop | warn |
    ignored. `check` names the check or rule that decided."""
    kind: str
    detail: str
    requested: tuple = ()
    sent: tuple = ()
    check: str = ""


@dataclass(frozen=True)
class ArmStateSummary:
    """What the safety layer needs from one franka-node state sample."""
    robot_mode: str       # franka's robot mode: idle, move, guiding, reflex, user_stopped, ...
    has_errors: bool      # any libfranka error flag set
    success_rate: float   # control_command_success_rate, [0, 1]
    phase: str            # franka-node's session phase: idle, acquired, active, stopping, ...
    age_s: float = 0.0    # now - the sample's receipt time, on the executor's monotonic clock
    # A stop verb is in flight: franka-node pauses its state for the library's settle, so the
    # sample may be up to `max_stop_settle_s` old; nothing moves meanwhile (a hold).
    settling: bool = False


@dataclass(frozen=True)
class ActionInput:
    """The newest policy action, as the executor hands it to `Safety.tick`.

    `stamp_ns`: the executor's monotonic time of the observation the action was computed from
    (the frame's capture time; when the reasoner is on another host, convert to this host's
    clock, or use the receipt time minus the reasoner's reported latency). The action's age is
    `now_ns - stamp_ns`. An action is evaluated once: only a stamp later than any seen before
    counts as a new action."""
    seq: int
    delta: object         # (7,) as sent by the policy: anything, validated here
    stamp_ns: int
    ttl_s: float


@dataclass(frozen=True)
class MotionContext:
    """What the filter needs beyond the action and the measured pose. The default: the arm at
    rest, one policy period of 0.2 s (5 Hz), no earlier gripper command."""
    dt_s: float = 0.2                          # time the step is meant to take
    velocity_mps: tuple = (0.0, 0.0, 0.0)      # commanded TCP velocity before this step
    angular_velocity_radps: tuple = (0.0, 0.0, 0.0)
    gripper_open: bool | None = None           # the last gripper command, None: none yet
    since_gripper_toggle_s: float = float("inf")


@dataclass(frozen=True)
class FilterResult:
    ok: bool                      # False: rejected, nothing to apply (the executor holds)
    target: Pose | None           # the safe absolute TCP target
    gripper_open: bool | None     # the binarised gripper command
    delta_sent: np.ndarray | None  # (7,) the delta actually applied, gripper as 0/1
    clamps: tuple[Clamp, ...]
    reason: str = ""              # why it was rejected
    rejected_by: str = ""         # the check that rejected it
    requested: tuple = field(default=())  # the request as floats, when it could be read

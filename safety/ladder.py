"""The safety state machine and the arm-state monitor: pure, driven by the caller's clock.

`SafetyLadder` states (the initial one is `disarmed`, so every start and restart comes up
disarmed):

    disarmed --arm(confirmed)--> armed --fresh action--> moving --older than its TTL--> holding
    holding --fresh action--> moving          armed | moving | holding --no valid action for
    stop_after_s, a fault, disarm()--> disarmed          any --estop()--> estop (latched)
    estop --arm(confirmed)--> armed           (disarm() leaves a latched estop latched)

Silence is time without a valid action; in `armed`, before the first one is applied, an on-time
action captured before the arm (never applied) also ends it (`heard`).

`ArmMonitor` turns franka-node's state into faults (stop and disarm), holds, and warnings.
"""

from __future__ import annotations

import math

import numpy as np

from .limits import SafetyLimits
from .types import ArmStateSummary, SafetyDecisionEvent

DISARMED, ESTOP, ARMED, MOVING, HOLDING = "disarmed", "estop", "armed", "moving", "holding"
ARMED_STATES = (ARMED, MOVING, HOLDING)

# franka robot modes (franka_node._wire.ROBOT_MODES). Moving is allowed in these only:
MOVE_MODES = ("idle", "move")
# These disarm: the robot stopped itself, a person stopped it or is guiding it by hand.
DISARM_MODES = ("reflex", "user_stopped", "automatic_error_recovery", "guiding")
# franka-node phases (franka_node._wire.PHASES). `faulted` disarms; these hold:
HOLD_PHASES = ("stopping", "homing")
KNOWN_PHASES = ("idle", "acquired", "active", "stopping", "faulted", "homing")


def _ev(kind: str, detail: str, check: str = "ladder") -> SafetyDecisionEvent:
    return SafetyDecisionEvent(kind, detail, check=check)


class SafetyLadder:
    """The armed/disarmed/e-stop state and the stale-action ladder. Every method returns the
    events of the transitions it made (none when nothing changed)."""

    def __init__(self, limits: SafetyLimits):
        self.limits = limits
        self.state = DISARMED
        self.reason = "came up disarmed: an operator must arm"
        self.armed_at_ns: int | None = None
        self._valid_at_ns: int | None = None    # last action applied, or the arm time
        self._expires_at_ns: int | None = None  # the current action's TTL deadline

    @property
    def armed(self) -> bool:
        return self.state in ARMED_STATES

    def _go(self, state: str, reason: str, kind: str) -> list[SafetyDecisionEvent]:
        before, self.state, self.reason = self.state, state, reason
        return [_ev(kind, f"{before} -> {state}: {reason}")]

    def estop(self, reason: str) -> list[SafetyDecisionEvent]:
        """Latch the e-stop, from any state."""
        self._expires_at_ns = None
        return self._go(ESTOP, reason or "e-stop", "estop")

    def disarm(self, reason: str) -> list[SafetyDecisionEvent]:
        """Stop and disarm; a latched e-stop stays latched."""
        self._expires_at_ns = None
        if not self.armed:
            return []
        return self._go(DISARMED, reason, "disarm")

    def arm(self, now_ns: int, confirmed: bool, blocker: str = "") -> list[SafetyDecisionEvent]:
        """Arm (and clear a latched e-stop) with the operator's confirmation, unless `blocker`
        says why the arm may not move now."""
        if confirmed is not True:
            return [_ev("arm_refused", "arming needs the operator's confirmation")]
        if self.armed:
            return []
        if blocker:
            return [_ev("arm_refused", f"cannot arm: {blocker}")]
        self.armed_at_ns = self._valid_at_ns = now_ns
        self._expires_at_ns = None
        return self._go(ARMED, "armed by the operator", "arm")

    def session_started(self, now_ns: int) -> None:
        """The arm's session is up (engaging blocks on the node: a second or more on a slow
        host): the silence before the first action counts from here, not from `arm`."""
        if self.armed and self._valid_at_ns is not None:
            self._valid_at_ns = max(self._valid_at_ns, now_ns)

    def heard(self, now_ns: int) -> None:
        """An on-time action that may not move the arm, because it was captured before the arm
        was armed: the policy is not silent. Counts only until the first action is applied, and
        such actions stop coming within their TTL of the arm, so the disarm for silence comes
        at most one TTL later; the arm holds meanwhile. Without it, a policy slower than
        `stop_after_s` / 2 is disarmed after every arm: its step in flight is ignored, and the
        next one lands after the silence limit."""
        if self.state == ARMED and self._valid_at_ns is not None:
            self._valid_at_ns = max(self._valid_at_ns, now_ns)

    def applied(self, now_ns: int, stamp_ns: int, ttl_s: float) -> list[SafetyDecisionEvent]:
        """A valid, fresh action was applied: move until it is `ttl_s` old."""
        assert self.armed, "apply actions only while armed"
        self._valid_at_ns = now_ns
        self._expires_at_ns = stamp_ns + int(ttl_s * 1e9)
        if self.state == MOVING:
            return []
        return self._go(MOVING, "fresh action", "move")

    def hold(self, reason: str) -> list[SafetyDecisionEvent]:
        """Drop the current action: decelerate and hold."""
        self._expires_at_ns = None
        if self.state != MOVING:
            return []
        return self._go(HOLDING, reason, "hold")

    def advance(self, now_ns: int) -> list[SafetyDecisionEvent]:
        """The transitions that time alone makes: stale action -> hold; silence -> disarm."""
        events = []
        if self.state == MOVING and now_ns > self._expires_at_ns:
            events += self.hold("action older than its TTL")
        if self.armed and now_ns - self._valid_at_ns > self.limits.stop_after_s * 1e9:
            events += self.disarm(f"no valid action for {self.limits.stop_after_s} s")
        return events


class ArmMonitor:
    """Checks each arm-state summary. `check` returns (fault, hold, events): a fault stops and
    disarms, a hold allows no new motion, events are warnings."""

    def __init__(self, limits: SafetyLimits):
        self.limits = limits
        self.fault = "no arm state seen yet"
        self._low_since_ns: int | None = None

    def check(self, now_ns: int, s: ArmStateSummary | None):
        fault, hold, events = self._classify(now_ns, s)
        self.fault = fault
        return fault, hold, events

    def _classify(self, now_ns, s):
        lim = self.limits
        if s is None:
            return "no arm state", "", []
        settling = s.settling is True
        max_age = lim.max_stop_settle_s if settling else lim.max_state_age_s
        if not (isinstance(s.age_s, (int, float)) and s.age_s <= max_age):
            what = "while franka-node stops the session" if settling else ""
            return f"arm state {s.age_s} s old > {max_age} s {what}".rstrip(), "", []
        if not isinstance(s.has_errors, (bool, np.bool_)) or s.has_errors:
            return f"robot reports errors (mode {s.robot_mode})", "", []
        if s.robot_mode in DISARM_MODES or s.robot_mode not in MOVE_MODES + ("other",):
            return f"robot mode {s.robot_mode!r}", "", []
        if s.phase == "faulted" or s.phase not in KNOWN_PHASES:
            return f"franka-node phase {s.phase!r}", "", []
        events, hold = [], ""
        if s.robot_mode == "other":
            hold = "robot mode 'other'"
        if s.phase in HOLD_PHASES:
            hold = f"franka-node phase {s.phase!r}"
        if settling:
            hold = "franka-node is stopping the session (its settle)"
        if s.phase != "active":  # the rate means nothing without a control loop
            self._low_since_ns = None
            return "", hold, events
        rate = s.success_rate
        if not (isinstance(rate, (int, float)) and math.isfinite(rate)):
            return f"control_command_success_rate {rate!r}", hold, events
        if rate < lim.success_rate_stop_below:
            return (f"control_command_success_rate {rate:.3f} < {lim.success_rate_stop_below}",
                    hold, events)
        if rate >= lim.success_rate_warn_below:
            self._low_since_ns = None
            return "", hold, events
        if self._low_since_ns is None:
            self._low_since_ns = now_ns
            events.append(_ev("warn", f"control_command_success_rate {rate:.3f} < "
                              f"{lim.success_rate_warn_below}", "success_rate"))
        low_s = (now_ns - self._low_since_ns) / 1e9
        if low_s > lim.success_rate_stop_after_s:
            return (f"control_command_success_rate below {lim.success_rate_warn_below} for "
                    f"{low_s:.2f} s", hold, events)
        return "", hold, events

"""`Safety`: the one object the executor calls each control tick.

    safety = Safety(limits, policy_period_s=1 / cfg.policy.rate_hz)
    d = safety.tick(now_ns, measured_pose, arm_state_summary, newest_action_or_None)
    # d.kind: move | hold -> stream d.target (send it when d.new_target); stop -> stream nothing,
    #         stop the arm's target session; d.gripper_open: None = leave the gripper alone.
    # publish every d.events item as a SafetyEvent; log d.requested / d.sent / d.clamps.
    safety.estop(reason) / safety.arm(confirmed=True) / safety.disarm(reason)  # any thread

Operator verbs take effect at once (under a lock); their events come out of the next `tick`, so
all events leave through one path. A new `Safety` is disarmed: a restart never resumes motion.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from .checks import Rejected, Reach, Workspace, _t
from .filter import SafetyFilter, measured_step
from .ladder import ARMED, DISARMED, ESTOP, HOLDING, MOVING, ArmMonitor, SafetyLadder
from .limits import SafetyLimits
from .rotation import compose_rotvec, rotvec_between
from .types import ActionInput, ArmStateSummary, Clamp, MotionContext, Pose, SafetyDecisionEvent

__all__ = ["Decision", "CommandResult", "Safety", "ARMED", "DISARMED", "ESTOP", "HOLDING", "MOVING"]


@dataclass(frozen=True)
class Decision:
    kind: str                        # move | hold | stop
    target: Pose | None              # the goal to stream (move, hold); None for stop
    gripper_open: bool | None        # the gripper command; None: leave the gripper alone
    clamps: tuple[Clamp, ...]        # this tick's clamps (the applied action, the hold's geometry)
    events: tuple[SafetyDecisionEvent, ...]  # to publish, oldest first
    armed: bool
    state_name: str                  # disarmed | estop | armed | moving | holding
    reason: str                      # why the state is what it is
    new_target: bool                 # target differs from the last tick's: send and log it
    action_seq: int = -1             # the action applied this tick, -1 if none
    requested: tuple = ()            # its delta as received (7,)
    sent: tuple = ()                 # the delta applied (7,), gripper as 0/1
    action_age_s: float = 0.0        # its age when applied
    fault: str = ""                  # what is wrong with the arm state or pose now ("" if nothing)


@dataclass(frozen=True)
class CommandResult:
    ok: bool
    state: str
    reason: str


@dataclass
class _Move:
    t_ns: int
    v: np.ndarray       # commanded TCP velocity, m/s
    w: np.ndarray       # commanded angular velocity, rad/s
    target: Pose


@dataclass
class _Hold:
    t_ns: int
    v0: np.ndarray
    w0: np.ndarray
    latched: Pose | None = None


class Safety:
    """Filter + ladder + arm monitor, with the motion state between ticks. Thread-safe."""

    def __init__(self, limits: SafetyLimits, policy_period_s: float = 0.2):
        if not (isinstance(policy_period_s, (int, float)) and 0.02 <= policy_period_s <= 2.0):
            raise ValueError(f"policy_period_s {policy_period_s!r} must be within [0.02, 2] s")
        self.limits, self.period_s = limits, float(policy_period_s)
        self.filter = SafetyFilter(limits)
        self.ladder, self.monitor = SafetyLadder(limits), ArmMonitor(limits)
        self._workspace, self._reach = Workspace(limits), Reach(limits)
        self._lock = threading.RLock()
        self._events = [SafetyDecisionEvent("disarm", "came up disarmed: an operator must arm",
                                            check="ladder")]
        self._last_stamp_ns: int | None = None
        self._move: _Move | None = None
        self._hold: _Hold | None = None
        self._gripper_open: bool | None = None
        self._toggle_ns: int | None = None
        self._last_target: Pose | None = None
        self._fault = "no arm state seen yet"
        self.event_counts: dict[str, int] = {}

    # -- operator verbs ----------------------------------------------------------------------

    def estop(self, reason: str, source: str = "") -> CommandResult:
        """Latch the e-stop (from any source, in any state); only `arm(confirmed=True)` clears it."""
        with self._lock:
            self._queue(self.ladder.estop(f"{reason} ({source})" if source else reason))
            return CommandResult(True, self.ladder.state, self.ladder.reason)

    def arm(self, confirmed: bool, now_ns: int | None = None) -> CommandResult:
        """Arm with the operator's confirmation; refused while the arm reports a fault (or before
        the first arm state). Actions captured before this moment are never applied."""
        with self._lock:
            now = time.monotonic_ns() if now_ns is None else now_ns
            events = self.ladder.arm(now, confirmed, self._fault)
            self._queue(events)
            ok = self.ladder.armed and not any(e.kind == "arm_refused" for e in events)
            return CommandResult(ok, self.ladder.state, self.ladder.reason if ok else
                                 (events[0].detail if events else self.ladder.reason))

    def session_started(self, now_ns: int | None = None) -> None:
        """The arm's session is up after `arm`: `stop_after_s` of silence counts from now."""
        with self._lock:
            self.ladder.session_started(time.monotonic_ns() if now_ns is None else now_ns)

    def hold(self, reason: str) -> CommandResult:
        """Drop the current action now (the policy is gone, say): decelerate and hold, armed."""
        with self._lock:
            self._queue(self.ladder.hold(reason))
            return CommandResult(True, self.ladder.state, self.ladder.reason)

    def disarm(self, reason: str = "operator") -> CommandResult:
        with self._lock:
            self._queue(self.ladder.disarm(reason))
            return CommandResult(True, self.ladder.state, self.ladder.reason)

    @property
    def state_name(self) -> str:
        return self.ladder.state

    @property
    def counts(self) -> dict[str, int]:
        """Clamps and rejections per check, and events per kind (`event.<kind>`)."""
        out = dict(self.filter.counts)
        out.update({f"event.{k}": n for k, n in self.event_counts.items()})
        return out

    # -- the control tick --------------------------------------------------------------------

    def tick(self, now_ns: int, measured: Pose | None, arm_state: ArmStateSummary | None,
             action: ActionInput | None = None) -> Decision:
        """One control tick: what to stream now. `measured`: the TCP pose of `arm_state`'s sample."""
        with self._lock:
            clamps: list[Clamp] = []
            fault, hold_reason, warnings = self.monitor.check(now_ns, arm_state)
            self._queue(warnings)
            step = None
            if not fault:
                try:
                    step = measured_step(measured, MotionContext())
                except Rejected as e:
                    fault = e.reason
            self._fault = fault
            if fault:
                self._queue(self.ladder.disarm(f"stop: {fault}"))
            self._queue(self.ladder.advance(now_ns))
            if hold_reason:
                self._queue(self.ladder.hold(hold_reason))
            applied = None
            if action is not None:
                applied = self._consider(now_ns, action, measured, hold_reason, clamps)
            return self._decide(now_ns, step, applied, clamps)

    def _queue(self, events) -> None:
        for e in events:
            self.event_counts[e.kind] = self.event_counts.get(e.kind, 0) + 1
            self._events.append(e)

    def _consider(self, now_ns, a: ActionInput, measured, hold_reason, clamps):
        """Apply `a` if it is new, fresh, valid and allowed; the (action, result, age) or None."""
        if not (isinstance(a.stamp_ns, (int, np.integer)) and isinstance(a.seq, (int, np.integer))):
            self._queue([SafetyDecisionEvent("rejected", f"action stamp {a.stamp_ns!r} / seq "
                                             f"{a.seq!r} are not integers", check="ttl")])
            self._queue(self.ladder.hold("rejected action"))
            return None
        stamp = int(a.stamp_ns)
        if self._last_stamp_ns is not None and stamp <= self._last_stamp_ns:
            return None  # seen already (the executor passes the newest action every tick)
        if stamp <= now_ns + 1_000_000:  # a stamp from the future is not remembered: it would
            self._last_stamp_ns = stamp  # hide every real action until the clock caught up
        ev = lambda kind, detail, check: self._queue([SafetyDecisionEvent(  # noqa: E731
            kind, f"action {a.seq}: {detail}", _safe_tuple(a.delta), (), check)])
        if not self.ladder.armed:
            self.event_counts["ignored"] = self.event_counts.get("ignored", 0) + 1
            return None
        age_s, ttl = (now_ns - stamp) / 1e9, a.ttl_s
        ttl_ok = isinstance(ttl, (int, float)) and np.isfinite(ttl) and ttl > 0
        if ttl_ok:
            ttl = min(float(ttl), self.limits.max_action_ttl_s)
        if stamp < self.ladder.armed_at_ns:
            ev("ignored", "captured before the arm was armed", "ladder")
            if ttl_ok and 0 <= age_s <= ttl:
                self.ladder.heard(now_ns)  # on time: the policy is alive, the arm holds
            return None
        if not ttl_ok:
            ev("rejected", f"ttl_s {ttl!r} is not a positive number", "ttl")
            self._queue(self.ladder.hold("rejected action"))
            return None
        if age_s < -0.001:
            ev("rejected", f"stamped {-age_s:.3f} s in the future", "ttl")
            self._queue(self.ladder.hold("rejected action"))
            return None
        if age_s > ttl:
            ev("stale", f"{age_s:.3f} s old > TTL {ttl} s: not applied", "ttl")
            self._queue(self.ladder.hold("stale action"))
            return None
        if hold_reason:
            ev("hold", f"not applied: {hold_reason}", "arm_state")
            return None
        motion = self._motion(now_ns)
        result = self.filter.filter(a.delta, measured, motion)
        if not result.ok:
            ev("rejected", result.reason, result.rejected_by)
            self._queue(self.ladder.hold(f"rejected action: {result.reason}"))
            return None
        self._record_move(now_ns, motion.dt_s, result)
        self._queue(SafetyDecisionEvent("clamp", f"action {a.seq}: {c.reason}", c.requested,
                                        c.sent, c.check) for c in result.clamps)
        clamps.extend(result.clamps)
        self._queue(self.ladder.applied(now_ns, stamp, ttl))
        return a, result, age_s

    def _motion(self, now_ns) -> MotionContext:
        dt = self.period_s if self._move is None else \
            min(self.period_s, (now_ns - self._move.t_ns) / 1e9)
        v, w = self._velocity(now_ns)
        since = float("inf") if self._toggle_ns is None else (now_ns - self._toggle_ns) / 1e9
        return MotionContext(max(dt, 0.0), _t(v), _t(w), self._gripper_open, since)

    def _velocity(self, now_ns):
        """The commanded TCP velocity now: the last step's while moving, braking while holding."""
        if self.ladder.state == MOVING and self._move is not None:
            return self._move.v, self._move.w
        if self.ladder.state in (ARMED, HOLDING) and self._hold is not None:
            el = (now_ns - self._hold.t_ns) / 1e9
            return (_braked(self._hold.v0, el, self.limits.max_accel_mps2),
                    _braked(self._hold.w0, el, self.limits.max_angular_accel_radps2))
        return np.zeros(3), np.zeros(3)

    def _record_move(self, now_ns, dt, result) -> None:
        d, lim = result.delta_sent, self.limits
        v, w = (d[:3] / dt, d[3:6] / dt) if dt > 1e-6 else (np.zeros(3), np.zeros(3))
        v, w = _toward(v, lim.max_speed_mps), _toward(w, lim.max_angular_speed_radps)
        self._move, self._hold = _Move(now_ns, v, w, result.target), None
        if result.gripper_open != self._gripper_open:
            self._toggle_ns = now_ns
        self._gripper_open = result.gripper_open

    def _decide(self, now_ns, step, applied, clamps) -> Decision:
        state = self.ladder.state
        if state in (DISARMED, ESTOP):
            self._move = self._hold = None
            kind, target, gripper = "stop", None, None
        elif state == MOVING:
            kind, target, gripper = "move", self._move.target, self._gripper_open
        else:
            kind, target, gripper = "hold", self._hold_pose(now_ns, step, clamps), self._gripper_open
        new = not _same(target, self._last_target)
        self._last_target = target
        events, self._events = tuple(self._events), []
        extra = {}
        if applied is not None:
            a, result, age_s = applied
            extra = dict(action_seq=int(a.seq), requested=result.requested,
                         sent=_t(result.delta_sent), action_age_s=age_s)
        return Decision(kind, target, gripper, tuple(clamps), events, self.ladder.armed, state,
                        self.ladder.reason, new, fault=self._fault, **extra)

    def _hold_pose(self, now_ns, step, clamps) -> Pose:
        """Decelerate at the acceleration limits, toward the last accepted target and never past
        it; once the commanded speed is zero, hold a latched pose."""
        if self._hold is None:
            m = self._move
            v0, w0 = (m.v, m.w) if m is not None else (np.zeros(3), np.zeros(3))
            self._hold = _Hold(now_ns, np.array(v0, float), np.array(w0, float))
        h, lim = self._hold, self.limits
        if h.latched is not None:
            return h.latched
        el = (now_ns - h.t_ns) / 1e9
        v = float(np.linalg.norm(_braked(h.v0, el, lim.max_accel_mps2)))
        w = float(np.linalg.norm(_braked(h.w0, el, lim.max_angular_accel_radps2)))
        p, q = step.position_m, step.quat_xyzw
        if (v == 0.0 and w == 0.0) or self._move is None:
            h.latched = Pose(p.copy(), q.copy())
            return h.latched
        goal = self._move.target
        d = np.zeros(7)
        d[:3] = _toward(goal.position_m - p, v * v / (2 * lim.max_accel_mps2))
        d[3:6] = _toward(rotvec_between(q, goal.quat_xyzw), w * w / (2 * lim.max_angular_accel_radps2))
        d = self._reach.apply(self._workspace.apply(d, step, clamps), step, clamps)
        return Pose(p + d[:3], compose_rotvec(q, d[3:6]))


def _braked(v0: np.ndarray, elapsed_s: float, accel: float) -> np.ndarray:
    """`v0` reduced in magnitude by accel * elapsed_s, not below zero."""
    n = float(np.linalg.norm(v0))
    if n == 0.0:
        return np.zeros(3)
    return v0 * (max(0.0, n - accel * max(elapsed_s, 0.0)) / n)


def _toward(offset: np.ndarray, most: float) -> np.ndarray:
    """`offset`, shortened to at most `most`."""
    n = float(np.linalg.norm(offset))
    return offset if n <= most else offset * (most / n)


def _same(a: Pose | None, b: Pose | None) -> bool:
    if a is None or b is None:
        return a is b
    return bool(np.array_equal(a.position_m, b.position_m) and np.array_equal(a.quat_xyzw, b.quat_xyzw))


def _safe_tuple(delta) -> tuple:
    try:
        arr = np.asarray(delta, dtype=float).ravel()
        return tuple(float(x) for x in arr[:16])
    except (TypeError, ValueError):
        return ()

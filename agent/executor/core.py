"""`Executor`: one control tick at a time, no threads and no sockets of its own.

Each `tick(now_ns)` takes the newest unexpired action, passes it through the safety filter
against the measured pose and hands the safe goal to the arm. With no fresh action it holds
(goal = measured pose); after `stop_after_s` without a valid action it stops and disarms.
It starts disarmed; only `arm(confirmed=True)` engages the arm, and an e-stop latches until
then. Everything it decides is returned as messages for the caller to publish.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field

import numpy as np

from safety import Pose, SafetyFilter

from ..bus.messages import Action, Command, ExecutorStatus, SafetyEvent, now_ns

log = logging.getLogger("ecot.executor")

STOPPING_MODES = ("reflex", "user_stopped")


@dataclass
class Outbox:
    """What one tick wants published."""
    commands: list = field(default_factory=list)
    events: list = field(default_factory=list)


@dataclass
class _Pending:
    action: Action
    received_mono_ns: int


class Executor:
    def __init__(self, arm, safety: SafetyFilter, *, action_ttl_s: float, stop_after_s: float,
                 hold_decel_mps2: float = 0.29, hold_lead_m: float = 0.03):
        self.arm, self.safety = arm, safety
        self.hold_decel_mps2, self.hold_lead_m = hold_decel_mps2, hold_lead_m
        self.braked = False  # armed, the session stopped by a brake; re-enabled on a fresh action
        self.ttl_ns = int(action_ttl_s * 1e9)
        self.stop_after_ns = int(stop_after_s * 1e9)
        self._lock = threading.Lock()
        self._pending: _Pending | None = None
        self._last_seq: dict[str, int] = {}
        self.state, self.reason = "disarmed", "starts disarmed"
        self.estopped = False
        self.episode_id = ""
        self._applied: Action | None = None
        self._applied_ns = 0
        self._last_valid_ns = 0
        self._hold_now = False
        self._cmd_seq = 0
        self.counters = {"ticks": 0, "overruns": 0, "stale_drops": 0, "old_seq": 0,
                         "other_episode": 0, "rejected": 0}

    # -- inputs (any thread) -----------------------------------------------------------------

    def offer(self, action: Action, received_mono_ns: int) -> None:
        """A new action from the bus; old or out-of-order sequence numbers are dropped."""
        with self._lock:
            if self.episode_id and action.episode_id != self.episode_id:
                self.counters["other_episode"] += 1
                return
            last = self._last_seq.get(action.source, -1)
            if action.seq <= last:
                self.counters["old_seq"] += 1
                return
            self._last_seq[action.source] = action.seq
            self._pending = _Pending(action, received_mono_ns)

    def policy_lost(self) -> None:
        """The policy's liveliness token went away: hold at once, without waiting for the TTL."""
        with self._lock:
            self._hold_now = True

    def set_episode(self, episode_id: str) -> None:
        with self._lock:
            self.episode_id = episode_id
            self._pending, self._applied = None, None
            self._last_seq.clear()

    # -- arming (the loop thread) ------------------------------------------------------------

    def arm_request(self, confirmed: bool, now: int, out: Outbox) -> str:
        """'' when armed, else the reason it was refused."""
        if not confirmed:
            return "arming needs the operator's confirmation"
        if self.state not in ("disarmed", "stopped", "estop"):
            return ""
        try:
            self.arm.engage()
        except Exception as e:  # the node refused: lease held, faulted, unreachable
            return f"the arm refused: {e}"
        self.estopped, self.braked = False, False
        self.state, self.reason = "holding", "armed by the operator"
        self._last_valid_ns = now
        self._pending, self._applied = None, None
        self._hold(now, out, "armed")
        out.events.append(self._event(now, "armed", "armed by the operator"))
        return ""

    def disarm(self, now: int, out: Outbox, reason: str, kind: str = "disarmed") -> None:
        if self.state in ("disarmed", "stopped", "estop") and not self.arm.engaged:
            if kind == "estop":
                self.state, self.reason, self.estopped = "estop", reason, True
            return
        if self.arm.engaged and self.state in ("moving", "holding"):
            self._hold(now, out, reason)
        self.arm.disengage()
        self.braked = False
        self.state = "estop" if kind == "estop" else ("stopped" if kind == "stop" else "disarmed")
        self.estopped = self.estopped or kind == "estop"
        self.reason = reason
        out.events.append(self._event(now, kind, reason))
        log.warning("executor: %s: %s", self.state, reason)

    # -- the tick ----------------------------------------------------------------------------

    def tick(self, now: int) -> Outbox:
        out = Outbox()
        self.counters["ticks"] += 1
        reading = self.arm.reading()
        if self.state in ("disarmed", "stopped", "estop"):
            with self._lock:  # nothing queues while disarmed
                self._pending = None
            return out
        if reading is None:
            return out
        problem = self._arm_problem(reading)
        if problem:
            self.disarm(now, out, problem, kind="stop")
            return out
        with self._lock:
            pending, self._pending = self._pending, None
            hold_now, self._hold_now = self._hold_now, False
        measured = Pose(reading.position_m, reading.quat_xyzw)
        if pending is not None and not hold_now:
            age = self._age_ns(pending, now)
            if age > self.ttl_ns:
                self.counters["stale_drops"] += 1
            else:
                self._apply(pending, age, measured, now, out)
                return out
        self._hold_if_due(now, out, hold_now)
        return out

    def _arm_problem(self, r) -> str:
        if not self.arm.engaged and not self.braked:
            return f"the node ended the session (phase {r.phase}, mode {r.robot_mode})"
        if r.robot_mode in STOPPING_MODES:
            return f"robot mode {r.robot_mode}"
        if r.has_errors:
            return "the robot reports errors"
        return ""

    def _age_ns(self, p: _Pending, now: int) -> int:
        """Age since the action was ready: its own stamp (same host), never less than the time
        since it arrived (across hosts the monotonic clocks are unrelated)."""
        since_ready = now - p.action.t_ready_mono_ns
        since_arrival = now - p.received_mono_ns
        return since_ready if 0 <= since_ready <= since_arrival + int(5e9) else since_arrival

    def _apply(self, p: _Pending, age_ns: int, measured: Pose, now: int, out: Outbox) -> None:
        a = p.action
        result = self.safety.filter(a.delta, measured)
        if not result.ok:
            self.counters["rejected"] += 1
            out.events.append(self._event(now, "rejected", result.reason, a.delta, ()))
            self._hold_if_due(now, out, False)
            return
        if self.braked:
            try:
                self.arm.engage()
            except Exception as e:  # the node refused a new session
                self.disarm(now, out, f"could not resume after a brake: {e}", "stop")
                return
            self.braked = False
            out.events.append(self._event(now, "resumed", "fresh action after a brake"))
        self.arm.set_goal(result.target.position_m, result.target.quat_xyzw)
        self.arm.set_gripper(bool(result.gripper_open))
        self._applied, self._applied_ns, self._last_valid_ns = a, now, now
        self.state, self.reason = "moving", ""
        clamps = [{"check": c.check, "reason": c.reason, "requested": list(c.requested),
                   "sent": list(c.sent)} for c in result.clamps]
        for c in result.clamps:
            out.events.append(self._event(now, f"clamp.{c.check}", c.reason, c.requested, c.sent))
        out.commands.append(self._command(
            now, "move", a, measured, result.target, bool(result.gripper_open),
            tuple(result.delta_sent), clamps, age_ns / 1e6))

    def _hold_if_due(self, now: int, out: Outbox, hold_now: bool) -> None:
        if now - self._last_valid_ns > self.stop_after_ns:
            self.disarm(now, out, f"no valid action for {self.stop_after_ns / 1e9:.1f} s", "stop")
            return
        if hold_now and self.arm.engaged:
            # The policy is gone: the node's own stop decelerates in place, fastest and exact.
            self._hold(now, out, "policy lost")
            self.arm.brake()
            self.braked = True
            out.events.append(self._event(now, "brake", "policy lost: session stopped, lease kept"))
            return
        expired = self._applied is None or now - self._applied_ns > self.ttl_ns
        if self.state == "moving" and expired:
            self._hold(now, out, "action expired")
            out.events.append(self._event(now, "hold", "action expired"))

    def _hold(self, now: int, out: Outbox, why: str) -> None:
        """Goal = where the TCP can stop from its measured velocity at `hold_decel_mps2`
        (a goal behind a moving arm makes it overshoot and come back)."""
        reading = self.arm.reading()
        if reading is None or not self.arm.engaged:
            return
        v = np.asarray(reading.velocity_mps, dtype=float)
        ahead = v * np.abs(v) / (2.0 * self.hold_decel_mps2)
        n = float(np.linalg.norm(ahead))
        if n > self.hold_lead_m:
            ahead *= self.hold_lead_m / n
        goal = Pose(reading.position_m + ahead, reading.quat_xyzw)
        self.arm.set_goal(goal.position_m, goal.quat_xyzw)
        self.state, self.reason = "holding", why
        measured = Pose(reading.position_m, reading.quat_xyzw)
        out.commands.append(self._command(now, "hold", None, measured, goal, None, (), [], 0.0))

    # -- messages ----------------------------------------------------------------------------

    def _command(self, now, kind, action, measured, goal, gripper_open, sent_delta, clamps,
                 age_ms) -> Command:
        self._cmd_seq += 1
        _, wall = now_ns()
        return Command(
            seq=self._cmd_seq, episode_id=self.episode_id,
            action_seq=action.seq if action is not None else -1, kind=kind,
            requested=tuple(action.delta) if action is not None else (),
            sent_delta=tuple(float(x) for x in sent_delta),
            goal=_pose7(goal), measured=_pose7(measured),
            gripper_open=bool(gripper_open) if gripper_open is not None else False,
            clamps=tuple(clamps), action_age_ms=float(age_ms),
            t_capture_mono_ns=action.t_capture_mono_ns if action is not None else 0,
            t_sent_mono_ns=now, t_sent_wall_ns=wall)

    def _event(self, now, kind, detail, requested=(), sent=()) -> SafetyEvent:
        _, wall = now_ns()
        return SafetyEvent(t_mono_ns=now, t_wall_ns=wall, kind=kind, detail=detail,
                           source="executor", requested=tuple(float(x) for x in requested),
                           sent=tuple(float(x) for x in sent))

    def status(self, now: int, malformed: int) -> ExecutorStatus:
        r = self.arm.reading()
        _, wall = now_ns()
        c = self.counters
        return ExecutorStatus(
            t_mono_ns=now, t_wall_ns=wall, state=self.state,
            armed=self.state in ("moving", "holding"), reason=self.reason,
            episode_id=self.episode_id,
            last_action_seq=self._applied.seq if self._applied is not None else -1,
            ticks=c["ticks"], overruns=c["overruns"], stale_drops=c["stale_drops"],
            malformed=malformed,
            ee_pose=_pose7(Pose(r.position_m, r.quat_xyzw)) if r is not None else (),
            ee_speed_mps=float(r.speed_mps) if r is not None else 0.0,
            gripper_width_m=float(r.gripper_width_m) if r is not None else 0.0)


def _pose7(p: Pose) -> tuple:
    return tuple(float(x) for x in np.r_[p.position_m, p.quat_xyzw])

"""`Executor`: one control tick at a time, no threads and no sockets of its own.

Each `tick(now_ns)` hands the newest action and the measured arm state to the safety layer
(`safety.Safety`: filter, stale-action ladder, arm monitor, e-stop) and carries out its
decision on the arm: stream the goal (move, hold), or stop the session (stop). It starts
disarmed; `arm_request(confirmed=True)` arms. Everything decided comes back as messages for
the caller to publish: a `Command` whenever the goal changes, a `SafetyEvent` per decision.

`delta_from` says what an action's translation is relative to. `measured` (the safety filter's
own rule): the TCP measured when the action is applied. `capture`: the TCP measured when its
frame was captured, which is what the policy saw and what its training data's deltas mean.
The action is then re-expressed from the pose measured now before it reaches the filter, so
the filter still clamps the step the arm will take. With a slow policy (1 s a step on a CPU)
the arm has finished the previous action (~3 cm) between a frame's capture and the next
action, and a delta from the measured pose repeats that motion: each step lands one step late
(docs/training.md, session 37). The rotation is always the measured pose's (a held
orientation is computed from the newest one, agent/reasoner/orientation.py).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from safety import ActionInput, ArmStateSummary, Pose, Safety

from ..bus.messages import Action, Command, ExecutorStatus, SafetyEvent, now_ns

log = logging.getLogger("ecot.executor")

# A sequence number further than this past the last one is not the policy counting: it is
# refused (and not remembered), so a single bogus message cannot silence the policy.
MAX_SEQ_JUMP = 100_000
# Across hosts the monotonic clocks are unrelated: an action whose monotonic age is outside
# this window is aged by the wall clocks instead.
SAME_HOST_AGE_NS = 10_000_000_000
# Dropped actions (old, out-of-order, other-episode or far-jumping sequence numbers: not
# applied) and lost ones (gaps in a policy's sequence numbers: never arrived) are told on the
# safety event key at most this often each, with the counts since the last telling.
DROP_EVENT_PERIOD_NS = 1_000_000_000
_DROP_REASONS = ("old_seq", "other_episode", "seq_jumps")
_TOLD = _DROP_REASONS + ("seq_gaps",)
# delta_from="capture": the measured positions kept (the arm reports at 100-1000 Hz; 2 s at
# 1 kHz covers the longest action TTL), and how near the capture one must be.
POSE_HISTORY = 2048
CAPTURE_POSE_MAX_GAP_NS = 50_000_000
DELTA_FROM = ("measured", "capture")


@dataclass
class Outbox:
    """What one tick wants published."""
    commands: list = field(default_factory=list)
    events: list = field(default_factory=list)


class Executor:
    def __init__(self, arm, safety: Safety, delta_from: str = "measured"):
        if delta_from not in DELTA_FROM:
            raise ValueError(f"executor.delta_from {delta_from!r}: one of {', '.join(DELTA_FROM)}")
        self.arm, self.safety, self.delta_from = arm, safety, delta_from
        self._poses = collections.deque(maxlen=POSE_HISTORY)  # (received_ns, position_m)
        self._anchored = None  # ((source, seq), delta): the newest action, re-expressed once
        self._lock = threading.Lock()
        self._newest: Action | None = None
        self._stamp_ns = 0  # the newest action's capture time on this host's monotonic clock
        self._last_seq: dict[str, int] = {}
        self.episode_id = ""
        self._cmd_seq = 0
        self._last: Action | None = None  # the action applied last
        self.state, self.reason = safety.state_name, "starts disarmed"
        self._brake_now = False
        self.braked = False  # armed, session stopped by our brake; a fresh action resumes it
        self.counters = {"ticks": 0, "overruns": 0, "old_seq": 0, "other_episode": 0,
                         "seq_jumps": 0, "seq_gaps": 0, "engage_failures": 0, "unanchored": 0}
        self._told = dict.fromkeys(_TOLD, 0)
        self._last_drop = self._last_gap = ""  # the last dropped action, the last gap: for events
        self._told_ns = {"dropped": -DROP_EVENT_PERIOD_NS, "lost": -DROP_EVENT_PERIOD_NS}

    # -- inputs (any thread) -----------------------------------------------------------------

    def offer(self, action: Action, now_mono: int, now_wall: int) -> None:
        """A new action from the bus; old or out-of-order sequence numbers are dropped."""
        with self._lock:
            last = self._last_seq.get(action.source)
            if self.episode_id and action.episode_id != self.episode_id:
                return self._drop("other_episode", action)
            if last is not None and action.seq <= last:
                return self._drop("old_seq", action)
            if last is not None and action.seq - last > MAX_SEQ_JUMP:
                return self._drop("seq_jumps", action)
            if last is not None and action.seq > last + 1:  # lost on the way: applied anyway
                self.counters["seq_gaps"] += action.seq - last - 1
                self._last_gap = f"{action.source}/{last + 1}..{action.seq - 1}"
            self._last_seq[action.source] = action.seq
            self._newest = action
            age = now_mono - action.t_capture_mono_ns
            if not 0 <= age <= SAME_HOST_AGE_NS:
                age = max(0, now_wall - action.t_capture_wall_ns)
            self._stamp_ns = now_mono - age

    def _drop(self, reason: str, action: Action) -> None:
        self.counters[reason] += 1
        self._last_drop = f"{action.source}/{action.seq}"

    def _drop_events(self, now: int) -> list[_Ev]:
        """The drops and losses since the last telling, each at most once per
        DROP_EVENT_PERIOD_NS."""
        with self._lock:
            new = {r: self.counters[r] - self._told[r] for r in _TOLD}
            last_drop, last_gap = self._last_drop, self._last_gap
        out = []
        dropped = {r: new[r] for r in _DROP_REASONS if new[r]}
        if dropped and now - self._told_ns["dropped"] >= DROP_EVENT_PERIOD_NS:
            counts = ", ".join(f"{r} {n}" for r, n in dropped.items())
            out.append(_Ev("dropped", f"{sum(dropped.values())} actions not applied ({counts}); "
                                      f"last: action {last_drop}"))
            self._told_ns["dropped"] = now
            self._told.update({r: self._told[r] + n for r, n in dropped.items()})
        if new["seq_gaps"] and now - self._told_ns["lost"] >= DROP_EVENT_PERIOD_NS:
            out.append(_Ev("lost", f"{new['seq_gaps']} actions never arrived (sequence gaps); "
                                   f"last: {last_gap}"))
            self._told_ns["lost"] = now
            self._told["seq_gaps"] += new["seq_gaps"]
        return out

    def policy_lost(self) -> None:
        """The policy's liveliness token went away: brake now, not at the TTL."""
        self.safety.hold("policy lost")
        with self._lock:
            self._brake_now = True

    def policy_back(self) -> None:
        """A (new) policy process is up: its sequence numbers start afresh."""
        with self._lock:
            self._last_seq.clear()

    def set_episode(self, episode_id: str) -> None:
        with self._lock:
            self.episode_id, self._newest = episode_id, None
            self._last_seq.clear()

    # -- operator verbs (the loop thread) ----------------------------------------------------

    def arm_request(self, confirmed: bool, now_ns: int | None = None) -> str:
        """'' when armed, else the reason it was refused. Actions captured before `now_ns`
        (default: now) are never applied."""
        if self.arm.stopping:
            return "the arm is still stopping its last session: try again in a moment"
        result = self.safety.arm(confirmed, now_ns)
        if not result.ok:
            return result.reason
        started = time.monotonic_ns()
        try:
            self.arm.engage()
        except Exception as e:  # the node refused: lease held, faulted, unreachable
            self.counters["engage_failures"] += 1
            self.safety.disarm(f"the arm refused a session: {e}")
            return f"the arm refused: {e}"
        # Engaging blocks on the node (a second or more on a loaded host): the silence before
        # the first action counts from the session's start, not from the arm request.
        took = time.monotonic_ns() - started
        self.safety.session_started((started if now_ns is None else now_ns) + took)
        return ""

    def disarm(self, reason: str) -> None:
        self.safety.disarm(reason)

    def estop(self, reason: str, source: str) -> None:
        self.safety.estop(reason, source)

    # -- the tick ----------------------------------------------------------------------------

    def tick(self, now: int) -> Outbox:
        out = Outbox()
        self.counters["ticks"] += 1
        with self._lock:
            a, stamp = self._newest, self._stamp_ns
            brake, self._brake_now = self._brake_now, False
        if brake and self.arm.engaged:
            self.arm.brake()  # the node's own stop: exact deceleration from its trajectory
            self.braked = True
            out.events.append(self._event(now, _Ev("brake", "policy lost: the node stops in "
                                                   "place, lease kept")))
        # While the node stops a session (its settle, state paused) nothing new is applied: the
        # newest action waits for the stop to be over, as it did when the loop blocked in it.
        stopping = self.arm.stopping
        reading = self.arm.reading()
        measured = summary = None
        if reading is not None:
            measured = Pose(reading.position_m, reading.quat_xyzw)
            summary = ArmStateSummary(reading.robot_mode, reading.has_errors, reading.success_rate,
                                      reading.phase, max(0.0, (now - reading.received_ns) / 1e9),
                                      settling=stopping)
        if self.delta_from == "capture" and reading is not None and \
                (not self._poses or reading.received_ns > self._poses[-1][0]):
            self._poses.append((reading.received_ns, np.asarray(reading.position_m, float)))
        action = None if a is None or stopping else \
            ActionInput(a.seq, self._delta_of(a, stamp, measured), stamp, a.ttl_s)
        d = self.safety.tick(now, measured, summary, action)
        self.state, self.reason = d.state_name, d.reason
        out.events += [self._event(now, e) for e in d.events]
        out.events += [self._event(now, e) for e in self._drop_events(now)]
        if d.kind == "stop":
            if self.arm.engaged or self.braked:
                self.arm.disengage()
                self.braked = False
                log.warning("executor: stopped the arm's session: %s", d.reason)
            return out
        if not self.arm.engaged:
            if stopping:
                return out  # the node is stopping the session: nothing to stream until it has
            if self.braked and d.kind == "move" and d.new_target:
                if not self._resume(out, now):
                    return out
            elif self.braked:
                return out  # braked and holding: nothing to stream
            else:  # the node ended the session (its watchdog, a stop): never resume alone
                if d.armed:
                    phase = reading.phase if reading is not None else "unknown"
                    self.safety.disarm(f"the node ended the arm's session (phase {phase})")
                return out
        if d.gripper_open is not None:
            self.arm.set_gripper(bool(d.gripper_open))
        if d.new_target and d.target is not None:
            self.arm.set_goal(d.target.position_m, d.target.quat_xyzw)
            applied = a if (a is not None and d.action_seq == a.seq) else None
            if applied is not None:
                self._last = applied
            out.commands.append(self._command(now, d, applied, measured))
        return out

    def _delta_of(self, a: Action, stamp_ns: int, measured: Pose | None):
        """The action's delta as the safety layer takes it, from the measured pose: the policy's
        own (`delta_from` measured), or its translation re-based from the pose measured at the
        frame's capture (`capture`; as sent where that pose is not in the history, counted)."""
        if self.delta_from != "capture" or measured is None:
            return a.delta
        key = (a.source, a.seq)
        if self._anchored is not None and self._anchored[0] == key:
            return self._anchored[1]
        at = self._pose_at(stamp_ns)
        try:
            d = np.asarray(a.delta, dtype=float)
            ok = d.shape == (7,) and at is not None
        except (TypeError, ValueError):
            ok = False  # malformed: the safety layer rejects it as sent
        if ok:
            d = d.copy()
            d[:3] += at - np.asarray(measured.position_m, float)
            delta = tuple(float(x) for x in d)
        else:
            delta = a.delta
            if at is None:
                n = self.counters["unanchored"] = self.counters["unanchored"] + 1
                if n in (1, 10, 100) or n % 1000 == 0:
                    log.warning("executor: no measured pose within %d ms of action %s/%d's "
                                "capture (%d so far): applied from the measured pose",
                                CAPTURE_POSE_MAX_GAP_NS // 1_000_000, a.source, a.seq, n)
        self._anchored = (key, delta)
        return delta

    def _pose_at(self, t_ns: int):
        """The position measured nearest `t_ns`, or None if none is within
        CAPTURE_POSE_MAX_GAP_NS."""
        if not self._poses:
            return None
        t, p = min(self._poses, key=lambda item: abs(item[0] - t_ns))
        return p if abs(t - t_ns) <= CAPTURE_POSE_MAX_GAP_NS else None

    def _resume(self, out: Outbox, now: int) -> bool:
        try:
            self.arm.engage()
        except Exception as e:  # the node refused a new session
            self.counters["engage_failures"] += 1
            self.safety.disarm(f"could not resume after a brake: {e}")
            return False
        self.braked = False
        out.events.append(self._event(now, _Ev("resumed", "fresh action after a brake")))
        return True

    # -- messages ----------------------------------------------------------------------------

    def _command(self, now, d, action: Action | None, measured: Pose | None) -> Command:
        self._cmd_seq += 1
        sent, wall = now_ns()  # the goal went to the arm just before: the real send time
        clamps = tuple({"check": c.check, "reason": c.reason, "requested": list(c.requested),
                        "sent": list(c.sent)} for c in d.clamps)
        return Command(
            seq=self._cmd_seq, episode_id=self.episode_id,
            action_seq=action.seq if action is not None else -1, kind=d.kind,
            requested=tuple(float(x) for x in d.requested) if action is not None else (),
            sent_delta=tuple(float(x) for x in d.sent) if action is not None else (),
            goal=_pose7(d.target), measured=_pose7(measured) if measured is not None else (),
            gripper_open=bool(d.gripper_open), clamps=clamps,
            action_age_ms=float(d.action_age_s) * 1e3 if action is not None else 0.0,
            t_capture_mono_ns=action.t_capture_mono_ns if action is not None else 0,
            t_sent_mono_ns=sent, t_sent_wall_ns=wall)

    def _event(self, now, e) -> SafetyEvent:
        _, wall = now_ns()
        kind = f"{e.kind}.{e.check}" if e.kind == "clamp" and e.check else e.kind
        return SafetyEvent(t_mono_ns=now, t_wall_ns=wall, kind=kind, detail=e.detail,
                           source="executor", requested=_floats(e.requested), sent=_floats(e.sent))

    def status(self, now: int, malformed: int, lateness_ms: dict | None = None) -> ExecutorStatus:
        r = self.arm.reading()
        _, wall = now_ns()
        c = self.counters
        stale = self.safety.counts.get("event.stale", 0)
        return ExecutorStatus(
            t_mono_ns=now, t_wall_ns=wall, state=self.state,
            armed=self.state in ("armed", "moving", "holding"), reason=self.reason,
            episode_id=self.episode_id,
            last_action_seq=self._last.seq if self._last is not None else -1,
            ticks=c["ticks"], overruns=c["overruns"], stale_drops=stale, malformed=malformed,
            old_seq=c["old_seq"], other_episode=c["other_episode"], seq_jumps=c["seq_jumps"],
            engage_failures=c["engage_failures"], tick_late_ms=dict(lateness_ms or {}),
            ee_pose=_pose7(Pose(r.position_m, r.quat_xyzw)) if r is not None else (),
            ee_speed_mps=float(r.speed_mps) if r is not None else 0.0,
            gripper_width_m=float(r.gripper_width_m) if r is not None else 0.0)


@dataclass(frozen=True)
class _Ev:
    """An executor event in the shape of the safety layer's."""
    kind: str
    detail: str
    requested: tuple = ()
    sent: tuple = ()
    check: str = "executor"


def _pose7(p: Pose) -> tuple:
    return tuple(float(x) for x in np.r_[p.position_m, p.quat_xyzw])


def _floats(values) -> tuple:
    try:
        return tuple(float(x) for x in np.asarray(values, dtype=float).ravel())
    except (TypeError, ValueError):
        return ()

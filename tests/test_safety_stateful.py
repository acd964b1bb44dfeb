"""Stateful tests of `Safety` over random event sequences: late, NaN and fresh actions, e-stops,
arms (confirmed or not), disarms, restarts and arm faults, against a simulated arm that follows
the targets. The invariants are the safety claims, not a second implementation of the ladder."""

import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis import event
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from safety import ActionInput, ArmStateSummary, Pose, Safety, SafetyLimits
from safety.rotation import quat_angle

MS = 1_000_000
LIM = SafetyLimits()
LO, HI = np.array(LIM.workspace_min_m), np.array(LIM.workspace_max_m)
SHOULDER = np.array(LIM.reach_center_m)
OK = ArmStateSummary("move", False, 1.0, "active")
FAULTS = [ArmStateSummary("reflex", False, 1.0, "active"),
          ArmStateSummary("user_stopped", False, 1.0, "active"),
          ArmStateSummary("move", True, 1.0, "active"),
          ArmStateSummary("move", False, 0.5, "active")]
TTL_S = 0.5

deltas = st.tuples(*[st.floats(-0.08, 0.08)] * 3, *[st.floats(-0.2, 0.2)] * 3, st.floats(0, 1))


class SafetyMachine(RuleBasedStateMachine):
    @initialize(x=st.floats(0.3, 0.75), y=st.floats(-0.35, 0.35), z=st.floats(0.05, 0.5),
                armed=st.booleans())
    def start(self, x, y, z, armed):
        self.now = 1_000 * MS
        self.measured = Pose(np.array([x, y, z]), np.array([1.0, 0.0, 0.0, 0.0]))
        self.boot()
        if armed:  # half the runs begin with an operator arming, to reach deeper states
            self.arm(True)

    def boot(self):
        self.safety = Safety(LIM)
        self.arm_state = self.seen_state = OK
        self.action = None
        self.next_seq = 1
        self.may_move = False       # an arm succeeded and nothing since took it away
        self.latched = False        # an e-stop was raised and no confirmed arm since
        self.armed_at = None
        self.applied = None         # (stamp_ns, applied_at_ns) of the last applied action
        self.reach_at_apply_m = None  # the reach bound on the last applied action's target
        self.bad = set()            # seqs of malformed actions
        self.last = None
        self.tick(0)

    # -- events -------------------------------------------------------------------------------

    @rule(delta=deltas, age_ms=st.integers(0, 450))
    def fresh_action(self, delta, age_ms):
        self.offer(delta, age_ms)

    @rule(delta=deltas, gap_ms=st.integers(1, 300), age_ms=st.integers(0, 300),
          dt_ms=st.integers(1, 250))
    def policy_step(self, delta, gap_ms, age_ms, dt_ms):
        """The common case: ticks go by, a fresh action comes, the next tick applies it."""
        self.tick(gap_ms)
        self.offer(delta, min(age_ms, gap_ms))
        self.tick(dt_ms)

    @rule(delta=deltas, age_ms=st.integers(501, 2000))
    def late_action(self, delta, age_ms):
        self.offer(delta, age_ms)

    @rule(which=st.sampled_from(["nan", "inf", "shape", "huge"]))
    def malformed_action(self, which):
        bad = {"nan": [float("nan")] * 7, "inf": [0.0] * 6 + [float("inf")],
               "shape": [0.0] * 6, "huge": [1.0] * 7}[which]
        self.bad.add(self.next_seq)
        self.offer(bad, 0)

    def offer(self, delta, age_ms):
        self.action = ActionInput(self.next_seq, delta, self.now - age_ms * MS, TTL_S)
        self.next_seq += 1

    @rule(what=st.sampled_from(["estop-operator", "estop-bus", "arm-false", "arm-none",
                                "arm-yes", "disarm", "restart", "recover"] + FAULTS))
    def disrupt(self, what):
        """The rarer events, behind one rule so that policy steps stay common."""
        if isinstance(what, ArmStateSummary):
            self.arm_state = what
        elif what.startswith("estop"):
            assert self.safety.estop("test", source=what[6:]).ok
            self.latched, self.may_move = True, False
        elif what.startswith("arm"):
            self.arm({"arm-false": False, "arm-none": None, "arm-yes": "yes"}[what])
        elif what == "disarm":
            self.safety.disarm("test")
            self.may_move = False
        elif what == "restart":
            self.boot()
            assert self.last.state_name == "disarmed" and self.last.kind == "stop"
        else:
            self.arm_state = OK

    @rule()
    def arm_confirmed(self):
        self.arm(True)

    def arm(self, confirmed):
        r = self.safety.arm(confirmed, now_ns=self.now)
        if confirmed is not True:
            assert not r.ok
        if r.ok and not self.may_move:
            assert confirmed is True and self.seen_state == OK
            self.may_move, self.latched, self.armed_at = True, False, self.now

    @rule(dt_ms=st.integers(1, 400))
    def tick(self, dt_ms):
        self.now += dt_ms * MS
        d = self.safety.tick(self.now, self.measured, self.arm_state, self.action)
        self.seen_state = self.arm_state
        event(f"decision {d.kind}{' new' if d.action_seq != -1 else ''}")
        self.check(d)
        self.follow(d, dt_ms / 1e3)
        self.last = d

    # -- the claims --------------------------------------------------------------------------

    def check(self, d):
        assert (d.kind == "stop") == (d.target is None) == (d.state_name in ("disarmed", "estop"))
        assert d.armed == (d.state_name in ("armed", "moving", "holding"))
        if self.arm_state != OK:  # a faulted arm never moves and is disarmed
            assert d.kind == "stop" and not d.armed
            self.may_move = False
        if self.latched:
            assert d.state_name == "estop"
        if not self.may_move:
            assert not d.armed
        if not d.armed:  # disarmed by the ladder itself (silence, a bad pose)
            self.may_move = False
        if d.action_seq != -1:  # applied this tick: fresh, valid, captured after arming
            assert d.action_seq not in self.bad
            a = self.action
            assert a.seq == d.action_seq and self.now - a.stamp_ns <= TTL_S * 1e9
            assert a.stamp_ns >= self.armed_at
            self.applied = (a.stamp_ns, self.now)
            self.reach_at_apply_m = self.reach_bound_m()
            assert np.linalg.norm(d.target.position_m - self.measured.position_m) <= 0.05 + 1e-9
            assert quat_angle(self.measured.quat_xyzw, d.target.quat_xyzw) <= 0.15 + 1e-9
        if d.kind == "move":
            stamp, _ = self.applied
            assert self.now - stamp <= TTL_S * 1e9, "moving on a stale action"
        if d.armed:  # silence disarms; before the first applied action, an on-time action
            # captured before the arm shows the policy alive, so the bound grows by one TTL
            fresh = not self.applied or self.applied[1] < self.armed_at
            since = self.armed_at if fresh else self.applied[1]
            grace_s = min(TTL_S, LIM.max_action_ttl_s) if fresh else 0.0
            assert self.now - since <= (LIM.stop_after_s + grace_s) * 1e9
        if d.target is not None:
            p = d.target.position_m
            assert np.all(np.isfinite(p)) and np.all(np.isfinite(d.target.quat_xyzw))
            assert np.all(p >= LO - 1e-9) and np.all(p <= HI + 1e-9)
            # Within reach, or from a pose beyond it no farther than the arm was when the target
            # was set: a move streams the target applied then, a hold is set from the pose now.
            bound = self.reach_at_apply_m if d.kind == "move" else self.reach_bound_m()
            assert np.linalg.norm(p - SHOULDER) <= bound + 1e-9
        for e in d.events:
            assert isinstance(e.kind, str) and isinstance(e.detail, str)
            assert all(isinstance(x, float) for x in e.requested + e.sent)

    def reach_bound_m(self):
        return max(LIM.reach_limit_m, float(np.linalg.norm(self.measured.position_m - SHOULDER)))

    def follow(self, d, dt_s):
        """The simulated arm: toward the target at the speed limit, orientation at once."""
        if d.target is None:
            return
        step = d.target.position_m - self.measured.position_m
        n = np.linalg.norm(step)
        most = LIM.max_speed_mps * dt_s
        p = self.measured.position_m + (step if n <= most else step * (most / n))
        self.measured = Pose(p, d.target.quat_xyzw.copy())

    @invariant()
    def measured_stays_inside(self):
        p = self.measured.position_m
        assert np.all(p >= LO - 1e-9) and np.all(p <= HI + 1e-9)


SafetyMachine.TestCase.settings = settings(
    max_examples=1000, stateful_step_count=40, deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
TestSafetyStateful = SafetyMachine.TestCase


def test_a_move_from_beyond_reach_keeps_the_bound_it_was_set_under():
    """Found by CI: from a pose beyond the reach sphere, the applied target is clamped to the arm's
    distance then; the arm cuts the chord toward it, so a tick later the streamed target is
    farther from the shoulder than the arm, and no farther than the arm was."""
    safety, now = Safety(LIM), 1_000 * MS
    start = Pose(np.array([0.75, 0.296875, 0.5]), np.array([1.0, 0.0, 0.0, 0.0]))
    r0 = float(np.linalg.norm(start.position_m - SHOULDER))
    assert r0 > LIM.reach_limit_m
    safety.tick(now, start, OK)
    assert safety.arm(True, now_ns=now).ok
    delta = (0.014792324533508275, -0.0390625, 0.0, 0.0, 0.0, 0.0, 0.0)
    now += 2 * MS
    d = safety.tick(now, start, OK, ActionInput(1, delta, now - MS, TTL_S))
    assert d.kind == "move" and "reach" in [c.check for c in d.clamps]
    goal = d.target.position_m
    assert np.linalg.norm(goal - SHOULDER) <= r0 + 1e-9
    moved = Pose(start.position_m + 0.25 * (goal - start.position_m), start.quat_xyzw)
    d = safety.tick(now + MS, moved, OK)
    assert d.kind == "move" and np.array_equal(d.target.position_m, goal)
    assert np.linalg.norm(moved.position_m - SHOULDER) < np.linalg.norm(goal - SHOULDER) <= r0 + 1e-9

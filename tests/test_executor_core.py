"""The executor's tick against a fake arm (the real arm cannot run here; the full path over the
twin is in tests/test_agent_integration.py). The safety layer is the real one."""

import time

import numpy as np
import pytest

from agent.bus.messages import Action
from agent.executor.arm import ArmReading
from agent.executor.core import Executor
from safety import Safety, SafetyLimits

MS = 1_000_000


class FakeArm:
    """Stands in for FrankaArm: records goals, reports a fixed measured pose stamped `now`."""

    def __init__(self):
        self.engaged = False
        self.goals, self.gripper = [], []
        self.position = np.array([0.5, 0.0, 0.3])
        self.mode, self.errors, self.now = "move", False, 0
        self.brakes = 0
        self.stopping = False       # a stop verb in flight (the real arm runs it on a thread)
        self.state_paused_at = None  # the node pauses its state while it settles

    def engage(self):
        self.engaged = True

    def disengage(self):
        self.engaged = False

    def brake(self):
        self.engaged = False
        self.brakes += 1

    def reading(self):
        t = self.now if self.state_paused_at is None else self.state_paused_at
        return ArmReading(self.position.copy(), np.array([1.0, 0, 0, 0]), 0.0, np.zeros(3),
                          "active" if self.engaged else "acquired", self.mode, self.errors, 1.0,
                          1, t, t, 0.08)

    def set_goal(self, p, q):
        self.goals.append((np.array(p), np.array(q)))

    def set_gripper(self, open_):
        self.gripper.append(open_)


def act(seq, t_capture, delta=(0.01, 0, 0, 0, 0, 0, 1.0), episode="e1"):
    return Action(seq=seq, episode_id=episode, frame_seq=seq, delta=tuple(delta),
                  t_capture_mono_ns=t_capture, t_capture_wall_ns=0, t_start_mono_ns=t_capture,
                  t_ready_mono_ns=t_capture, t_ready_wall_ns=0, ttl_s=0.5, source="test")


def tick(ex, t):
    ex.arm.now = t
    return ex.tick(t)


def offer(ex, action, t):
    ex.offer(action, t, 0)


@pytest.fixture
def ex():
    e = Executor(FakeArm(), Safety(SafetyLimits(), policy_period_s=0.2))
    e.set_episode("e1")
    return e


def armed(ex, t=1 * MS):
    tick(ex, t)  # the safety layer arms only after it has seen the arm's state
    assert ex.arm_request(True, t) == ""
    tick(ex, t + 1)
    return ex


def test_starts_disarmed_and_ignores_actions(ex):
    assert ex.state == "disarmed"
    offer(ex, act(1, 0), 0)
    out = tick(ex, 1 * MS)
    assert not out.commands and not ex.arm.goals and not ex.arm.engaged


def test_arming_needs_confirmation(ex):
    tick(ex, 1 * MS)
    assert "confirmation" in ex.arm_request(False, 1 * MS)
    assert not ex.arm.engaged


def test_action_moves_to_measured_plus_delta(ex):
    armed(ex)
    offer(ex, act(1, 10 * MS), 10 * MS)
    out = tick(ex, 20 * MS)
    assert ex.state == "moving" and ex.arm.engaged
    moves = [c for c in out.commands if c.kind == "move"]
    assert moves and moves[0].action_seq == 1
    np.testing.assert_allclose(ex.arm.goals[-1][0], [0.51, 0.0, 0.3], atol=1e-9)
    assert ex.arm.gripper[-1] is True


def capture_executor(delta_from):
    e = Executor(FakeArm(), Safety(SafetyLimits(), policy_period_s=0.2), delta_from=delta_from)
    e.set_episode("e1")
    return armed(e)


@pytest.mark.parametrize("delta_from,goal_x", [("capture", 0.51), ("measured", 0.53)])
def test_delta_from_capture_rebases_the_step_on_the_pose_the_policy_saw(delta_from, goal_x):
    """The frame was captured with the arm at x 0.50; it then moved 2 cm (the previous action)
    before this action came. From the capture's pose the goal is where the policy meant it
    (0.50 + 1 cm), the filter clamping the step from the pose measured now (0.52 -> 0.51: back
    1 cm); from the measured pose the 1 cm lands on top of the 2 cm."""
    ex = capture_executor(delta_from)
    tick(ex, 10 * MS)  # the arm at 0.50 around the capture
    ex.arm.position = np.array([0.52, 0.0, 0.3])
    tick(ex, 40 * MS)
    offer(ex, act(1, 10 * MS, delta=(0.01, 0.0, 0.0, 0, 0, 0, 1.0)), 60 * MS)
    out = tick(ex, 70 * MS)
    np.testing.assert_allclose(ex.arm.goals[-1][0], [goal_x, 0.0, 0.3], atol=1e-9)
    move = next(c for c in out.commands if c.kind == "move")
    np.testing.assert_allclose(move.requested[:3], [goal_x - 0.52, 0.0, 0.0], atol=1e-9)
    assert ex.counters["unanchored"] == 0


def test_delta_from_capture_is_clamped_from_the_measured_pose():
    """A rebased step is still a step from where the arm is: the filter caps it (5 cm)."""
    ex = capture_executor("capture")
    tick(ex, 10 * MS)
    ex.arm.position = np.array([0.46, 0.0, 0.3])  # pushed 4 cm back since the capture
    tick(ex, 40 * MS)
    offer(ex, act(1, 10 * MS, delta=(0.03, 0.0, 0.0, 0, 0, 0, 1.0)), 60 * MS)
    tick(ex, 70 * MS)
    dx = ex.arm.goals[-1][0][0] - 0.46
    assert 0.04 < dx <= 0.05 + 1e-9  # 7 cm asked from here, capped


def test_delta_from_capture_without_the_capture_pose_applies_it_as_sent():
    ex = capture_executor("capture")
    ex.arm.position = np.array([0.52, 0.0, 0.3])
    tick(ex, 400 * MS)
    offer(ex, act(1, 300 * MS, delta=(0.01, 0.0, 0.0, 0, 0, 0, 1.0)), 410 * MS)  # no pose near
    tick(ex, 420 * MS)
    np.testing.assert_allclose(ex.arm.goals[-1][0], [0.53, 0.0, 0.3], atol=1e-9)
    assert ex.counters["unanchored"] == 1


def test_an_unknown_delta_from_is_refused():
    with pytest.raises(ValueError, match="executor.delta_from"):
        Executor(FakeArm(), Safety(SafetyLimits(), policy_period_s=0.2), delta_from="goal")


def test_step_beyond_the_cap_is_clamped_and_reported(ex):
    armed(ex)
    offer(ex, act(1, 10 * MS, delta=(0.06, 0.0, 0, 0, 0, 0, 0)), 10 * MS)
    out = tick(ex, 20 * MS)
    dx = ex.arm.goals[-1][0] - ex.arm.position
    assert 0 < dx[0] <= 0.05 + 1e-9
    assert out.commands[-1].clamps and out.commands[-1].requested[0] == pytest.approx(0.06)
    assert any(e.kind.startswith("clamp") for e in out.events)


def test_wild_step_is_rejected_and_holds(ex):
    armed(ex)
    offer(ex, act(1, 10 * MS, delta=(0.5, 0, 0, 0, 0, 0, 0)), 10 * MS)
    out = tick(ex, 20 * MS)
    assert any(e.kind == "rejected" for e in out.events)
    assert all(np.linalg.norm(g[0] - ex.arm.position) < 1e-9 for g in ex.arm.goals)


def test_stale_action_is_not_applied(ex):
    armed(ex, 100 * MS)
    offer(ex, act(1, 101 * MS), 700 * MS)
    out = tick(ex, 700 * MS)
    assert ex.state != "moving" and any(e.kind == "stale" for e in out.events)


def test_expired_action_holds_then_silence_stops(ex):
    armed(ex)
    offer(ex, act(1, 10 * MS), 10 * MS)
    tick(ex, 20 * MS)
    tick(ex, 700 * MS)
    assert ex.state == "holding"
    tick(ex, 1200 * MS)
    assert ex.state == "disarmed" and not ex.arm.engaged


def test_policy_lost_brakes_at_once_and_resumes_on_a_fresh_action(ex):
    armed(ex)
    offer(ex, act(1, 10 * MS), 10 * MS)
    tick(ex, 20 * MS)
    ex.policy_lost()
    out = tick(ex, 40 * MS)
    assert ex.arm.brakes == 1 and not ex.arm.engaged and ex.state == "holding"
    assert any(e.kind == "brake" for e in out.events)
    tick(ex, 60 * MS)  # braked is ours, not the node's doing: still armed
    assert ex.state == "holding"
    offer(ex, act(2, 70 * MS), 70 * MS)
    out = tick(ex, 80 * MS)
    assert ex.arm.engaged and ex.state == "moving"
    assert any(e.kind == "resumed" for e in out.events)


def test_old_and_other_episode_actions_are_dropped(ex):
    offer(ex, act(5, 0), 0)
    offer(ex, act(3, 0), 0)
    offer(ex, act(9, 0, episode="old"), 0)
    assert ex.counters["old_seq"] == 1 and ex.counters["other_episode"] == 1


def test_dropped_actions_are_told_at_most_once_a_second(ex):
    ex.set_episode("e1")
    offer(ex, act(5, 0), 0)
    offer(ex, act(3, 0), 0)
    offer(ex, act(4, 0), 0)
    offer(ex, act(9, 0, episode="old"), 0)
    told = [e for e in tick(ex, 10 * MS).events if e.kind == "dropped"]
    assert len(told) == 1
    assert "3 actions not applied" in told[0].detail and "old_seq 2" in told[0].detail
    assert "other_episode 1" in told[0].detail and "action test/9" in told[0].detail
    offer(ex, act(2, 0), 0)
    assert not [e for e in tick(ex, 500 * MS).events if e.kind == "dropped"]  # within the second
    told = [e for e in tick(ex, 1100 * MS).events if e.kind == "dropped"]
    assert len(told) == 1 and told[0].detail.startswith("1 actions not applied (old_seq 1)")
    assert not [e for e in tick(ex, 2500 * MS).events if e.kind == "dropped"]  # nothing new


def test_nan_is_rejected(ex):
    armed(ex)
    offer(ex, act(1, 10 * MS, delta=(np.nan, 0, 0, 0, 0, 0, 1)), 10 * MS)
    out = tick(ex, 20 * MS)
    assert any(e.kind == "rejected" for e in out.events)
    assert all(np.all(np.isfinite(g[0])) for g in ex.arm.goals)


def test_reflex_stops_and_disarms(ex):
    armed(ex)
    ex.arm.mode = "reflex"
    tick(ex, 20 * MS)
    assert ex.state == "disarmed" and not ex.arm.engaged and "reflex" in ex.reason


def test_node_ending_the_session_disarms(ex):
    armed(ex)
    ex.arm.engaged = False  # the node's watchdog stopped it
    tick(ex, 20 * MS)
    tick(ex, 40 * MS)
    assert ex.state == "disarmed" and "node ended" in ex.reason


def test_estop_latches_until_armed(ex):
    armed(ex)
    ex.estop("test", "pytest")
    tick(ex, 20 * MS)
    assert ex.state == "estop" and not ex.arm.engaged
    offer(ex, act(1, 30 * MS), 30 * MS)
    tick(ex, 40 * MS)
    assert not ex.arm.engaged
    ex.disarm("not enough")
    tick(ex, 50 * MS)
    assert ex.state == "estop"
    assert ex.arm_request(True, 55 * MS) == ""
    tick(ex, 60 * MS)
    assert ex.state == "armed" and ex.arm.engaged


def test_sequence_gaps_are_told_as_lost_actions(ex):
    ex.set_episode("e1")
    offer(ex, act(1, 0), 0)
    offer(ex, act(4, 0), 0)  # 2 and 3 never came: 4 is still applied
    assert ex._newest.seq == 4 and ex.counters["seq_gaps"] == 2
    lost = [e for e in tick(ex, 10 * MS).events if e.kind == "lost"]
    assert len(lost) == 1 and lost[0].detail.startswith("2 actions never arrived")
    assert "test/2..3" in lost[0].detail
    assert not [e for e in tick(ex, 20 * MS).events if e.kind in ("lost", "dropped")]


def braking(ex):
    """Moving, then the policy is lost: the brake's stop is in flight from 30 ms (state paused)."""
    armed(ex)
    offer(ex, act(1, 10 * MS), 10 * MS)
    tick(ex, 20 * MS)
    ex.policy_lost()
    ex.arm.stopping, ex.arm.state_paused_at = True, 30 * MS
    tick(ex, 40 * MS)


def test_the_loop_ticks_through_the_nodes_settle_and_resumes_after_it(ex):
    """A brake returns at once; while the node settles (state paused, `stopping`) the executor
    keeps ticking without disarming on the old state, applies nothing and refuses to arm; once
    the stop is over a fresh action resumes the session."""
    braking(ex)
    assert ex.arm.brakes == 1 and ex.braked
    goals = len(ex.arm.goals)
    offer(ex, act(2, 300 * MS), 300 * MS)          # a new policy is back during the settle
    for t in (310, 500, 700):                        # state 0.28-0.67 s old: the node's settle
        out = tick(ex, t * MS)
        assert ex.state != "disarmed" and not ex.arm.engaged
    assert len(ex.arm.goals) == goals and not out.commands
    assert "stopping" in ex.arm_request(True, 700 * MS)
    ex.arm.stopping, ex.arm.state_paused_at = False, None
    offer(ex, act(3, 720 * MS), 720 * MS)
    out = tick(ex, 730 * MS)
    assert ex.arm.engaged and ex.state == "moving"
    assert any(e.kind == "resumed" for e in out.events)


def test_a_settle_longer_than_the_nodes_longest_disarms(ex):
    braking(ex)
    limit = ex.safety.limits.max_stop_settle_s
    tick(ex, int((0.03 + limit + 0.1) * 1e9))
    assert ex.state == "disarmed" and "stops the session" in ex.reason


class SlowEngageArm(FakeArm):
    """A node that takes longer than `stop_after_s` to start a session (a loaded twin)."""

    def engage(self):
        time.sleep(1.1)
        super().engage()


def test_a_slow_session_start_does_not_count_as_policy_silence():
    e = Executor(SlowEngageArm(), Safety(SafetyLimits(), policy_period_s=0.2))
    e.set_episode("e1")
    tick(e, 1 * MS)
    assert e.arm_request(True, 1 * MS) == ""
    # 1.15 s after the request, 0.05 s after the session started: armed, waiting for an action.
    tick(e, 1150 * MS)
    assert e.state != "disarmed", e.reason
    offer(e, act(1, 1140 * MS), 1140 * MS)
    tick(e, 1160 * MS)
    assert e.state == "moving"

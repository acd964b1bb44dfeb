"""The executor's tick logic, against a fake arm (the real arm cannot run here; the full path
over the twin is in tests/test_agent_integration.py)."""

import numpy as np
import pytest

from agent.bus.messages import Action
from agent.executor.arm import ArmReading
from agent.executor.core import Executor, Outbox
from safety import SafetyFilter, SafetyLimits

MS = 1_000_000


class FakeArm:
    """Stands in for FrankaArm: records goals, reports a fixed measured pose."""

    def __init__(self):
        self.engaged = False
        self.goals, self.gripper = [], []
        self.position = np.array([0.5, 0.0, 0.3])
        self.mode, self.errors = "move", False
        self.velocity = np.zeros(3)
        self.brakes = 0

    def engage(self):
        self.engaged = True

    def disengage(self):
        self.engaged = False

    def reading(self):
        return ArmReading(self.position.copy(), np.array([1.0, 0, 0, 0]), 0.0, self.velocity.copy(),
                          "active", self.mode, self.errors, 1.0, 1, 0, 0, 0.08)

    def brake(self):
        self.engaged = False
        self.brakes += 1

    def set_goal(self, p, q):
        self.goals.append((np.array(p), np.array(q)))

    def set_gripper(self, open_):
        self.gripper.append(open_)


def act(seq, t_ready, delta=(0.01, 0, 0, 0, 0, 0, 1.0), episode="e1"):
    return Action(seq=seq, episode_id=episode, frame_seq=seq, delta=tuple(delta),
                  t_capture_mono_ns=t_ready - 50 * MS, t_capture_wall_ns=0, t_start_mono_ns=t_ready,
                  t_ready_mono_ns=t_ready, t_ready_wall_ns=0, ttl_s=0.5, source="test")


@pytest.fixture
def ex():
    e = Executor(FakeArm(), SafetyFilter(SafetyLimits()), action_ttl_s=0.5, stop_after_s=1.0)
    e.set_episode("e1")
    return e


def armed(ex, now=0):
    assert ex.arm_request(True, now, Outbox()) == ""
    return ex


def test_starts_disarmed_and_ignores_actions(ex):
    assert ex.state == "disarmed"
    ex.offer(act(1, 0), 0)
    out = ex.tick(1 * MS)
    assert not out.commands and not ex.arm.goals


def test_arming_needs_confirmation(ex):
    assert "confirmation" in ex.arm_request(False, 0, Outbox())
    assert ex.state == "disarmed"


def test_action_moves_to_measured_plus_delta(ex):
    armed(ex)
    ex.offer(act(1, 10 * MS), 10 * MS)
    out = ex.tick(20 * MS)
    assert ex.state == "moving"
    assert out.commands[0].kind == "move"
    np.testing.assert_allclose(ex.arm.goals[-1][0], [0.51, 0.0, 0.3])
    assert ex.arm.gripper[-1] is True


def test_big_step_is_clamped_and_reported(ex):
    armed(ex)
    ex.offer(act(1, 0, delta=(0.5, 0, 0, 0, 0, 0, 0)), 0)
    out = ex.tick(1 * MS)
    dx = ex.arm.goals[-1][0] - ex.arm.position
    assert 0 < dx[0] <= 0.05 + 1e-9 and abs(dx[1]) < 1e-9 and abs(dx[2]) < 1e-9
    assert out.commands[0].clamps and out.commands[0].requested[0] == 0.5
    assert any(e.kind.startswith("clamp.") for e in out.events)


def test_stale_action_is_not_applied(ex):
    armed(ex)
    ex.offer(act(1, 0), 0)
    ex.tick(600 * MS)
    assert ex.state == "holding" and ex.counters["stale_drops"] == 1


def test_expired_action_holds_then_silence_stops(ex):
    armed(ex)
    ex.offer(act(1, 0), 0)
    ex.tick(1 * MS)
    out = ex.tick(600 * MS)
    assert ex.state == "holding" and out.commands[0].kind == "hold"
    np.testing.assert_allclose(ex.arm.goals[-1][0], ex.arm.position)
    ex.tick(1100 * MS)
    assert ex.state == "stopped" and not ex.arm.engaged


def test_policy_lost_brakes_at_once_and_resumes_on_a_fresh_action(ex):
    armed(ex)
    ex.offer(act(1, 0), 0)
    ex.tick(1 * MS)
    ex.policy_lost()
    out = ex.tick(21 * MS)
    assert ex.state == "holding" and out.commands[-1].kind == "hold"
    assert ex.arm.brakes == 1 and not ex.arm.engaged
    ex.tick(41 * MS)  # braked is not a node fault: still armed
    assert ex.state == "holding"
    ex.offer(act(2, 50 * MS), 50 * MS)
    out = ex.tick(60 * MS)
    assert ex.arm.engaged and ex.state == "moving"
    assert any(e.kind == "resumed" for e in out.events)


def test_hold_aims_at_the_stopping_point(ex):
    armed(ex)
    ex.offer(act(1, 0), 0)
    ex.tick(1 * MS)
    ex.arm.velocity = np.array([0.1, 0.0, 0.0])
    ex.tick(600 * MS)
    stop = ex.arm.goals[-1][0]
    np.testing.assert_allclose(stop, [0.5 + 0.1 ** 2 / (2 * 0.29), 0.0, 0.3], atol=1e-9)


def test_old_and_other_episode_actions_are_dropped(ex):
    armed(ex)
    ex.offer(act(5, 0), 0)
    ex.offer(act(3, 0), 0)
    ex.offer(act(9, 0, episode="old"), 0)
    assert ex.counters["old_seq"] == 1 and ex.counters["other_episode"] == 1


def test_nan_is_rejected_and_holds(ex):
    armed(ex)
    ex.offer(act(1, 0, delta=(np.nan, 0, 0, 0, 0, 0, 1)), 0)
    out = ex.tick(1 * MS)
    assert ex.counters["rejected"] == 1
    assert any(e.kind == "rejected" for e in out.events)
    assert all(np.all(np.isfinite(g[0])) for g in ex.arm.goals)


def test_reflex_stops(ex):
    armed(ex)
    ex.arm.mode = "reflex"
    ex.tick(1 * MS)
    assert ex.state == "stopped" and "reflex" in ex.reason


def test_estop_latches_until_armed(ex):
    armed(ex)
    ex.disarm(1 * MS, Outbox(), "test", kind="estop")
    assert ex.state == "estop" and not ex.arm.engaged
    ex.offer(act(1, 2 * MS), 2 * MS)
    ex.tick(3 * MS)
    assert not ex.arm.engaged
    armed(ex, 4 * MS)
    assert ex.state == "holding" and not ex.estopped

"""The ladder, the e-stop latch, the arm monitor and the `Safety` facade, on worked examples."""

import numpy as np
import pytest

from safety import ActionInput, ArmStateSummary, Pose, Safety, SafetyLimits

MS = 1_000_000
LIM = SafetyLimits()
OK = ArmStateSummary("move", False, 1.0, "active")
HOME = Pose(np.array([0.5, 0.0, 0.3]), np.array([1.0, 0.0, 0.0, 0.0]))


def act(seq, stamp_ms, delta=(0.01, 0, 0, 0, 0, 0, 1.0), ttl_s=0.5):
    return ActionInput(seq, delta, stamp_ms * MS, ttl_s)


def armed_safety(t_ms=0):
    s = Safety(LIM)
    s.tick(t_ms * MS, HOME, OK)
    assert s.arm(True, now_ns=t_ms * MS + 1).ok
    return s


def kinds(decision):
    return [e.kind for e in decision.events]


def test_comes_up_disarmed_and_says_so():
    s = Safety(LIM)
    d = s.tick(0, HOME, OK, act(1, 0))
    assert d.kind == "stop" and d.target is None and not d.armed and d.state_name == "disarmed"
    assert kinds(d) == ["disarm"] and "came up disarmed" in d.events[0].detail


def test_arm_needs_confirmation_and_a_healthy_arm():
    s = Safety(LIM)
    assert not s.arm(True, now_ns=0).ok  # no arm state seen yet
    s.tick(0, HOME, ArmStateSummary("reflex", False, 1.0, "active"))
    r = s.arm(True, now_ns=1)
    assert not r.ok and "reflex" in r.reason
    s.tick(2, HOME, OK)
    assert not s.arm(False, now_ns=3).ok and not s.arm("yes", now_ns=3).ok
    assert s.arm(True, now_ns=4).ok
    assert "arm_refused" in kinds(s.tick(5, HOME, OK))


def test_fresh_action_moves_once_then_keeps_its_target():
    s = armed_safety()
    d = s.tick(20 * MS, HOME, OK, act(1, 10))
    assert d.kind == "move" and d.new_target and d.action_seq == 1
    np.testing.assert_allclose(d.target.position_m, [0.51, 0, 0.3])
    moved = Pose(np.array([0.505, 0, 0.3]), HOME.quat_xyzw)
    d2 = s.tick(40 * MS, moved, OK, act(1, 10))  # the same action again: not re-applied
    assert d2.kind == "move" and not d2.new_target and d2.action_seq == -1
    np.testing.assert_allclose(d2.target.position_m, [0.51, 0, 0.3])


def test_actions_captured_before_arming_are_ignored():
    s = Safety(LIM)
    s.tick(0, HOME, OK)
    s.arm(True, now_ns=100 * MS)
    d = s.tick(110 * MS, HOME, OK, act(1, 90))
    assert d.kind == "hold" and "ignored" in kinds(d)


def test_an_on_time_action_from_before_the_arm_counts_as_the_policy_alive():
    """A slow policy's step in flight when the arm is armed is ignored (captured before the
    arm); it is not silence. The arm holds, the next action moves it, and the disarm for
    silence comes at most one TTL later than without it."""
    s = armed_safety(1000)  # armed at 1000 ms; stop_after_s 1.0, TTL 0.5 s
    d = s.tick(1400 * MS, HOME, OK, act(1, 990))  # 0.41 s old, captured before the arm
    assert d.kind == "hold" and "ignored" in kinds(d)
    assert s.tick(2300 * MS, HOME, OK).kind == "hold"  # 1.3 s after arming, still armed
    assert s.tick(2350 * MS, HOME, OK, act(2, 1900)).kind == "move"
    s = armed_safety(1000)
    s.tick(1400 * MS, HOME, OK, act(1, 990))
    assert s.tick(2401 * MS, HOME, OK).kind == "stop"  # silent since: disarmed


def test_a_stale_or_moved_pre_arm_action_does_not_count_as_alive():
    s = armed_safety(1000)
    s.tick(1400 * MS, HOME, OK, act(1, 800))  # 0.6 s old: stale, captured before the arm
    assert s.tick(2001 * MS, HOME, OK).kind == "stop"
    s = armed_safety(1000)
    s.tick(1100 * MS, HOME, OK, act(1, 1050))  # applied: moving
    s.tick(1200 * MS, HOME, OK, act(2, 999))  # older than the last stamp: not even seen
    assert s.tick(2101 * MS, HOME, OK).kind == "stop"


def test_late_action_is_not_applied():
    s = armed_safety(1000)
    d = s.tick(1700 * MS, HOME, OK, act(1, 1100))  # 0.6 s old, TTL 0.5 s
    assert d.kind == "hold" and "stale" in kinds(d)


def test_action_ttl_is_capped_by_the_limits():
    s = armed_safety(1000)
    d = s.tick(1700 * MS, HOME, OK, act(1, 1100, ttl_s=5.0))
    assert d.kind == "hold" and "stale" in kinds(d)


def test_stale_then_silence_holds_then_stops_and_disarms():
    s = armed_safety()
    s.tick(20 * MS, HOME, OK, act(1, 10))
    d = s.tick(520 * MS, HOME, OK, act(1, 10))
    assert d.kind == "hold" and d.state_name == "holding" and "hold" in kinds(d)
    d = s.tick(1021 * MS, HOME, OK, act(1, 10))
    assert d.kind == "stop" and not d.armed and "disarm" in kinds(d)
    assert "no valid action" in d.reason
    d = s.tick(1100 * MS, HOME, OK, act(2, 1090))  # a fresh action does not re-arm
    assert d.kind == "stop"


def test_armed_but_no_action_for_a_second_disarms():
    s = armed_safety()
    assert s.tick(900 * MS, HOME, OK).kind == "hold"
    assert s.tick(1001 * MS, HOME, OK).kind == "stop"


def test_nan_action_holds_at_once():
    s = armed_safety()
    s.tick(20 * MS, HOME, OK, act(1, 10))
    d = s.tick(40 * MS, HOME, OK, act(2, 30, delta=[float("nan")] * 7))
    assert d.kind == "hold" and "rejected" in kinds(d) and d.armed


def test_estop_is_latched_until_a_confirmed_arm():
    s = armed_safety()
    s.tick(20 * MS, HOME, OK, act(1, 10))
    assert s.estop("operator", source="cli").ok
    d = s.tick(30 * MS, HOME, OK, act(2, 25))
    assert d.kind == "stop" and d.state_name == "estop" and "estop" in kinds(d)
    s.disarm("operator")  # does not clear the latch
    assert s.tick(40 * MS, HOME, OK).state_name == "estop"
    assert not s.arm(False, now_ns=50 * MS).ok
    assert s.tick(60 * MS, HOME, OK).state_name == "estop"
    assert s.arm(True, now_ns=70 * MS).ok
    d = s.tick(80 * MS, HOME, OK)
    assert d.state_name == "armed" and d.kind == "hold"
    np.testing.assert_allclose(d.target.position_m, HOME.position_m)


@pytest.mark.parametrize("state,why", [
    (ArmStateSummary("reflex", False, 1.0, "active"), "reflex"),
    (ArmStateSummary("user_stopped", False, 1.0, "active"), "user_stopped"),
    (ArmStateSummary("guiding", False, 1.0, "active"), "guiding"),
    (ArmStateSummary("move", True, 1.0, "active"), "errors"),
    (ArmStateSummary("move", False, 1.0, "faulted"), "faulted"),
    (ArmStateSummary("move", False, 0.5, "active"), "success_rate"),
    (ArmStateSummary("move", False, float("nan"), "active"), "success_rate"),
    (ArmStateSummary("move", False, 1.0, "active", age_s=0.5), "old"),
    (ArmStateSummary("bogus", False, 1.0, "active"), "bogus"),
    (None, "no arm state"),
])
def test_arm_faults_stop_and_disarm_with_the_reason(state, why):
    s = armed_safety()
    d = s.tick(10 * MS, HOME, state, act(1, 5))
    assert d.kind == "stop" and not d.armed and why in d.reason


def test_bad_measured_pose_stops():
    s = armed_safety()
    bad = Pose(np.array([np.nan, 0, 0.3]), HOME.quat_xyzw)
    d = s.tick(10 * MS, bad, OK, act(1, 5))
    assert d.kind == "stop" and "measured" in d.reason


def test_success_rate_warns_then_stops():
    s = armed_safety()
    low = ArmStateSummary("move", False, 0.9, "active")
    d = s.tick(10 * MS, HOME, low)
    assert "warn" in kinds(d) and d.armed
    assert s.tick(300 * MS, HOME, low, act(1, 290)).armed
    d = s.tick(520 * MS, HOME, low)
    assert not d.armed and "success_rate" in d.reason


def test_success_rate_recovers_and_is_ignored_outside_a_session():
    s = armed_safety()
    low = ArmStateSummary("move", False, 0.9, "active")
    s.tick(10 * MS, HOME, low)
    s.tick(300 * MS, HOME, OK, act(1, 290))
    assert s.tick(600 * MS, HOME, low, act(2, 590)).armed  # the clock restarted
    idle = ArmStateSummary("idle", False, 0.0, "acquired")
    assert s.tick(700 * MS, HOME, idle, act(3, 690)).armed


def test_stopping_phase_holds_without_disarming():
    s = armed_safety()
    s.tick(20 * MS, HOME, OK, act(1, 10))
    d = s.tick(40 * MS, HOME, ArmStateSummary("move", False, 1.0, "stopping"), act(2, 30))
    assert d.kind == "hold" and d.armed


def test_gripper_toggle_rate_across_ticks():
    s = armed_safety()
    assert s.tick(20 * MS, HOME, OK, act(1, 10, delta=(0,) * 6 + (1.0,))).gripper_open is True
    d = s.tick(220 * MS, HOME, OK, act(2, 210, delta=(0,) * 6 + (0.0,)))
    assert d.gripper_open is True and any(c.check == "gripper" for c in d.clamps)
    d = s.tick(1030 * MS, HOME, OK, act(3, 1025, delta=(0,) * 6 + (0.0,)))
    assert d.gripper_open is False


def test_counts_and_events_carry_requested_and_sent():
    s = armed_safety()
    d = s.tick(20 * MS, HOME, OK, act(1, 10, delta=(0.05, 0.05, 0, 0, 0, 0, 1)))
    clamp = next(e for e in d.events if e.kind == "clamp" and e.check == "step_translation")
    assert clamp.requested == (0.05, 0.05, 0.0) and len(clamp.sent) == 3
    assert d.requested == (0.05, 0.05, 0, 0, 0, 0, 1) and len(d.sent) == 7
    assert s.counts["step_translation"] == 1 and s.counts["event.clamp"] >= 1


def test_restart_comes_up_disarmed():
    s = armed_safety()
    s.tick(20 * MS, HOME, OK, act(1, 10))
    s2 = Safety(LIM)  # what a restarted executor builds
    assert s2.tick(30 * MS, HOME, OK, act(2, 25)).kind == "stop" and s2.state_name == "disarmed"


def test_policy_period_is_checked():
    with pytest.raises(ValueError):
        Safety(LIM, policy_period_s=0.0)


def test_malformed_action_input_never_crashes_the_tick():
    s = armed_safety()
    for bad in (ActionInput(1, [0.0] * 7, float("nan"), 0.5), ActionInput("x", [0.0] * 7, 5, 0.5),
                ActionInput(2, [0.0] * 7, 10 * MS, float("nan")),
                ActionInput(3, [0.0] * 7, 900 * MS, 0.5)):  # stamped in the future
        d = s.tick(20 * MS, HOME, OK, bad)
        assert d.kind == "hold" and "rejected" in kinds(d)


def test_decision_reports_the_current_fault():
    s = armed_safety()
    d = s.tick(10 * MS, HOME, ArmStateSummary("reflex", False, 1.0, "active"))
    assert "reflex" in d.fault
    bad = Pose(np.array([np.inf, 0, 0]), HOME.quat_xyzw)
    d = s.tick(20 * MS, bad, OK)
    assert "measured" in d.fault and not s.arm(True, now_ns=21 * MS).ok
    assert s.tick(30 * MS, HOME, OK).fault == "" and s.arm(True, now_ns=31 * MS).ok


def test_safety_imports_nothing_of_ours():
    import subprocess
    import sys
    code = ("import sys, safety; bad = [m for m in sys.modules if m.split('.')[0] in "
            "('agent', 'drivers', 'sim_twin', 'zenoh', 'torch', 'franka_node')]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_future_stamp_does_not_block_later_actions():
    s = armed_safety()
    s.tick(20 * MS, HOME, OK, ActionInput(1, [0.0] * 7, 900 * MS, 0.5))
    d = s.tick(40 * MS, HOME, OK, act(2, 30))
    assert d.kind == "move" and d.action_seq == 2


def test_a_settling_state_may_be_old_but_moves_nothing_and_a_longer_pause_disarms():
    """While franka-node stops a session its state pauses: up to max_stop_settle_s that is the
    arm's state (a hold, no motion, still armed); past it, or without `settling`, a stop."""
    s = armed_safety()
    old = ArmStateSummary("move", False, 1.0, "active", age_s=1.5, settling=True)
    d = s.tick(10 * MS, HOME, old, act(1, 10))
    assert d.armed and d.kind == "hold" and d.action_seq == -1   # the action is not applied
    assert armed_safety().tick(10 * MS, HOME, OK, act(1, 10)).kind == "move"  # (it would be)
    gone = ArmStateSummary("move", False, 1.0, "active", age_s=LIM.max_stop_settle_s + 0.1,
                           settling=True)
    d = s.tick(20 * MS, HOME, gone)
    assert d.kind == "stop" and not d.armed and "while franka-node stops" in d.reason
    s = armed_safety()
    d = s.tick(10 * MS, HOME, ArmStateSummary("move", False, 1.0, "active", age_s=1.5))
    assert d.kind == "stop" and not d.armed


@pytest.mark.parametrize("bad", [0.05, 7.0, float("nan")])
def test_max_stop_settle_s_is_checked(bad):
    with pytest.raises(ValueError, match="max_stop_settle_s"):
        SafetyLimits(max_stop_settle_s=bad)


def test_silence_counts_from_the_session_start_not_the_arm_request():
    s = armed_safety()  # armed at 1 ns; the node's session took 1.5 s to come up
    s.session_started(1500 * MS)
    assert s.tick(2400 * MS, HOME, OK).kind == "hold"  # 2.4 s after arming, 0.9 s of silence
    assert s.tick(2501 * MS, HOME, OK).kind == "stop"
    s2 = armed_safety()
    s2.session_started(0)  # never moves the silence clock back
    assert s2.tick(1001 * MS, HOME, OK).kind == "stop"

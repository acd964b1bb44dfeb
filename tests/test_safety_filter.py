"""SafetyFilter, check by check, on worked examples (the properties are in
test_safety_properties.py)."""

import math

import numpy as np
import pytest

from safety import MotionContext, Pose, SafetyFilter, SafetyLimits
from safety.rotation import (canonical_quat, compose_rotvec, quat_angle, quat_from_rotvec,
                             rotvec_between, wrap_rotvec)

LIM = SafetyLimits()
DOWN = np.array([1.0, 0.0, 0.0, 0.0])  # gripper pointing down


def pose(x=0.5, y=0.0, z=0.3, q=DOWN):
    return Pose(np.array([x, y, z], float), np.array(q, float))


def f(delta, measured=None, motion=None):
    return SafetyFilter(LIM).filter(delta, measured or pose(), motion)


def checks(result):
    return [c.check for c in result.clamps]


# -- validation -------------------------------------------------------------------------------

@pytest.mark.parametrize("bad", [
    None, "abc", [0.0] * 6, [0.0] * 8, [[0.0] * 7], [0.0] * 6 + [None], [True] * 7,
    [1j] * 7, [0.0] * 6 + ["1"], [[0.0], [0.0] * 6], 0.0, {"dx": 0.0},
    [float("nan")] + [0.0] * 6, [0.0] * 6 + [float("inf")], [10 ** 30] + [0] * 6,
])
def test_malformed_actions_are_rejected(bad):
    r = f(bad)
    assert not r.ok and r.target is None and r.rejected_by == "validate" and r.reason


def test_int_and_float32_actions_are_accepted():
    assert f(np.zeros(7, dtype=np.int64)).ok
    assert f(np.array([0.01] * 6 + [1.0], dtype=np.float32)).ok


def test_normalised_range_clips_and_rejects_beyond_one_and_a_half():
    r = f([0.07, 0, 0, 0, 0, 0, 1.2])  # 1.4x the translation cap, gripper 1.2: clipped
    assert r.ok and "validate" in checks(r)
    assert r.delta_sent[0] == pytest.approx(0.05) and r.gripper_open is True
    assert not f([0.076, 0, 0, 0, 0, 0, 1]).ok  # > 1.5 x 0.05 m
    assert not f([0, 0, 0, 0.23, 0, 0, 1]).ok  # > 1.5 x 0.15 rad
    assert not f([0, 0, 0, 0, 0, 0, 1.26]).ok  # > 0.5 + 1.5 x 0.5
    assert not f([0, 0, 0, 0, 0, 0, -0.26]).ok
    assert f([0, 0, 0, 0, 0, 0, -0.24]).ok


# -- step caps against the measured pose ------------------------------------------------------

def test_translation_is_capped_and_applied_to_the_measured_pose():
    r = f([0.05, 0.05, 0, 0, 0, 0, 1], pose(0.5, 0.0, 0.3))
    assert "step_translation" in checks(r)
    assert np.linalg.norm(r.delta_sent[:3]) == pytest.approx(0.05)
    np.testing.assert_allclose(r.target.position_m, [0.5 + 0.05 / math.sqrt(2),
                                                     0.05 / math.sqrt(2), 0.3])
    c = next(c for c in r.clamps if c.check == "step_translation")
    assert c.requested == (0.05, 0.05, 0.0) and len(c.sent) == 3


def test_rotation_is_capped():
    fast = MotionContext(dt_s=0.2, angular_velocity_radps=(0.75, 0.75, 0.0))
    r = f([0, 0, 0, 0.15, 0.15, 0, 1], motion=fast)
    assert "step_rotation" in checks(r)
    assert np.linalg.norm(r.delta_sent[3:6]) == pytest.approx(0.15)
    assert quat_angle(DOWN, r.target.quat_xyzw) == pytest.approx(0.15)


def test_quaternion_sign_does_not_change_the_target():
    q = canonical_quat([0.3, -0.2, 0.9, 0.1])
    a, b = f([0.01, 0, 0, 0.1, 0, 0.05, 1], pose(q=q)), f([0.01, 0, 0, 0.1, 0, 0.05, 1], pose(q=-q))
    np.testing.assert_allclose(a.target.quat_xyzw, b.target.quat_xyzw, atol=1e-12)
    assert a.target.quat_xyzw[3] >= 0


def test_a_measured_pose_that_is_not_a_pose_is_rejected():
    for bad in (pose(x=float("nan")), pose(q=[0, 0, 0, 0]), pose(q=[1, 1, 0, 0]), None):
        r = SafetyFilter(LIM).filter(np.zeros(7), bad)
        assert not r.ok and r.rejected_by == "measured"


# -- rotation helpers: wrap-around ---------------------------------------------------------------

def test_rotvec_wraps_past_pi():
    r = np.array([0.0, 0.0, math.pi + 0.1])
    np.testing.assert_allclose(wrap_rotvec(r), [0, 0, -(math.pi - 0.1)])
    np.testing.assert_allclose(wrap_rotvec([2 * math.pi, 0, 0]), [0, 0, 0], atol=1e-12)
    q1, q2 = quat_from_rotvec(r), quat_from_rotvec(wrap_rotvec(r))
    assert abs(abs(q1 @ q2) - 1) < 1e-12


def test_rotvec_between_near_pi_and_across_the_sign():
    q = canonical_quat([0.1, 0.2, 0.3, 0.9])
    for angle in (math.pi - 1e-6, math.pi, math.pi + 1e-6, 1e-9, 0.0):
        r = np.array([0.0, angle, 0.0])
        q2 = compose_rotvec(q, r)
        back = rotvec_between(q, q2)
        assert np.linalg.norm(back) <= math.pi + 1e-12
        assert abs(abs(compose_rotvec(q, back) @ q2) - 1) < 1e-9
        np.testing.assert_allclose(rotvec_between(-q, q2), back, atol=1e-9)
        np.testing.assert_allclose(rotvec_between(q, -q2), back, atol=1e-9)


# -- workspace and reach ----------------------------------------------------------------------

def test_soft_margin_slows_motion_toward_a_wall():
    # 0.02 m above the floor (z min 0.005): at 0.015 m from the wall the step down is at most
    # 0.05 * (0.015 / 0.05)^2 = 0.0045 m.
    r = f([0, 0, -0.05, 0, 0, 0, 1], pose(z=0.02))
    assert "workspace" in checks(r)
    assert r.delta_sent[2] == pytest.approx(-0.0045)
    up = f([0, 0, 0.05, 0, 0, 0, 1], pose(z=0.02))  # away from the wall: not limited
    assert "workspace" not in checks(up) and up.delta_sent[2] == pytest.approx(0.05)


def test_at_the_wall_no_motion_outward_and_outside_only_inward():
    r = f([0.05, 0, 0, 0, 0, 0, 1], pose(x=0.80))
    assert r.delta_sent[0] == 0.0
    out = f([0.03, 0.0, 0, 0, 0, 0, 1], pose(x=0.85))  # outside the box: may only come back
    assert out.delta_sent[0] == 0.0
    back = f([-0.03, 0, 0, 0, 0, 0, 1], pose(x=0.85))
    assert back.delta_sent[0] == pytest.approx(-0.03)


def test_reach_sphere_scales_the_step():
    # (0.78, 0.38, 0.55) is inside the box but 0.90 m from the shoulder at z 0.333.
    m = pose(0.70, 0.30, 0.55)
    start = np.linalg.norm(m.position_m - [0, 0, 0.333])
    r = f([0.03, 0.03, 0.0, 0, 0, 0, 1], m)
    dist = np.linalg.norm(r.target.position_m - [0, 0, 0.333])
    assert start < 0.805 or "reach" in checks(r)
    assert dist <= max(0.805, start) + 1e-9


def test_beyond_reach_only_motion_that_comes_back():
    m = pose(0.75, 0.35, 0.60)  # 0.87 m from the shoulder
    r = f([0.01, 0.01, 0.0, 0, 0, 0, 1], m)
    assert "reach" in checks(r) and not r.delta_sent[:3].any()
    back = f([-0.02, -0.02, 0, 0, 0, 0, 1], m)
    assert "reach" not in checks(back)


# -- speed and acceleration -------------------------------------------------------------------

def test_speed_cap_uses_the_step_time():
    moving = MotionContext(dt_s=1 / 15, velocity_mps=(0.25, 0, 0))
    r = f([0.05, 0, 0, 0, 0, 0, 1], motion=moving)
    assert "speed" in checks(r)
    assert r.delta_sent[0] == pytest.approx(0.25 / 15)


def test_acceleration_from_rest_and_reversal():
    rest = MotionContext(dt_s=0.1)
    r = f([0.025, 0, 0, 0, 0, 0, 1], motion=rest)  # 0.25 m/s from rest in 0.1 s: 2.5 m/s^2
    assert "acceleration" in checks(r)
    assert r.delta_sent[0] / 0.1 == pytest.approx(1.25 * 0.1)
    fwd = MotionContext(dt_s=0.1, velocity_mps=(0.25, 0, 0))
    rev = f([-0.02, 0, 0, 0, 0, 0, 1], motion=fwd)  # a reversal that no scale can make smooth
    assert "acceleration" in checks(rev) and rev.delta_sent[0] == 0.0


def test_zero_step_time_means_no_motion():
    r = f([0.02, 0.01, 0, 0.05, 0, 0, 1], motion=MotionContext(dt_s=0.0))
    assert r.ok and not r.delta_sent[:6].any()


def test_bad_motion_context_is_rejected():
    r = f(np.zeros(7), motion=MotionContext(dt_s=float("nan")))
    assert not r.ok and r.rejected_by == "context"


# -- gripper ----------------------------------------------------------------------------------

def test_gripper_hysteresis_and_toggle_rate():
    opened = MotionContext(gripper_open=True, since_gripper_toggle_s=5.0)
    closed = MotionContext(gripper_open=False, since_gripper_toggle_s=5.0)
    assert f([0] * 6 + [0.45], motion=opened).gripper_open is True   # inside the band: stays
    assert f([0] * 6 + [0.35], motion=opened).gripper_open is False
    assert f([0] * 6 + [0.55], motion=closed).gripper_open is False
    assert f([0] * 6 + [0.65], motion=closed).gripper_open is True
    assert f([0] * 6 + [0.55]).gripper_open is True  # no earlier command: plain threshold
    soon = MotionContext(gripper_open=False, since_gripper_toggle_s=0.3)
    r = f([0] * 6 + [1.0], motion=soon)
    assert r.gripper_open is False and "gripper" in checks(r)


def test_counts_per_check():
    sf = SafetyFilter(LIM)
    sf.filter([0.05, 0.05, 0, 0, 0, 0, 1], pose())
    sf.filter([float("nan")] * 7, pose())
    assert sf.counts["step_translation"] == 1 and sf.counts["validate.rejected"] == 1

"""Properties of the safety filter and the hold, over random finite and non-finite actions, poses
and motion contexts (hypothesis, at least 1,000 examples each)."""

import math

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from safety import ActionInput, ArmStateSummary, MotionContext, Pose, Safety, SafetyFilter, SafetyLimits
from safety.rotation import compose_rotvec, quat_angle, rotvec_between, wrap_rotvec

PROPERTY = settings(max_examples=1000, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
LIM = SafetyLimits()
LO, HI = np.array(LIM.workspace_min_m), np.array(LIM.workspace_max_m)
SHOULDER = np.array(LIM.reach_center_m)
TOL = 1e-8
MS = 1_000_000

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
# Around the normalised range: mostly inside, some clipped, some past 1.5x (rejected).
plausible = st.tuples(*[st.floats(-0.08, 0.08)] * 3, *[st.floats(-0.24, 0.24)] * 3,
                      st.floats(-0.3, 1.3))
wild = st.lists(any_float, min_size=7, max_size=7)
edges = st.lists(st.sampled_from([0.0, -0.0, 0.05, -0.075, 0.0751, 0.15, 0.225, 0.2251, 1.0,
                                  1.25, -0.25, 1e-300, float("nan"), float("inf")]),
                 min_size=7, max_size=7)
actions = st.one_of(plausible, wild, edges)


@st.composite
def quats(draw):
    q = np.array(draw(st.tuples(*[st.floats(-1, 1)] * 4)))
    assume(np.linalg.norm(q) > 0.1)
    return q / np.linalg.norm(q)


@st.composite
def poses(draw, inside=False):
    lo, hi = (LO, HI) if inside else (LO - 0.15, HI + 0.15)
    p = np.array([draw(st.floats(float(a), float(b))) for a, b in zip(lo, hi)])
    return Pose(p, draw(quats()))


@st.composite
def vec(draw, most):
    v = np.array(draw(st.tuples(*[st.floats(-most, most)] * 3)))
    n = np.linalg.norm(v)
    return tuple(v * (most / n) if n > most else v)


motions = st.builds(
    MotionContext,
    dt_s=st.one_of(st.just(0.2), st.floats(0.0, 0.5)),
    velocity_mps=vec(LIM.max_speed_mps),
    angular_velocity_radps=vec(LIM.max_angular_speed_radps),
    gripper_open=st.sampled_from([None, True, False]),
    since_gripper_toggle_s=st.one_of(st.just(math.inf), st.floats(0.0, 5.0)))


def should_reject(delta) -> bool:
    d = np.asarray(delta, float)
    lo, hi = (np.array(v) for v in LIM.action_range())
    c, h = (lo + hi) / 2, (hi - lo) / 2
    return not np.all(np.isfinite(d)) or bool(np.any(np.abs(d - c) > 1.5 * h + 1e-9))


def assert_safe(r, measured: Pose, motion: MotionContext):
    p = measured.position_m
    d = r.delta_sent
    assert np.all(np.isfinite(d)) and np.all(np.isfinite(r.target.position_m))
    np.testing.assert_allclose(r.target.position_m, p + d[:3], atol=1e-12)
    t, w = np.linalg.norm(d[:3]), np.linalg.norm(d[3:6])
    assert t <= LIM.max_step_translation_m + TOL and w <= LIM.max_step_rotation_rad + TOL
    assert t <= LIM.max_speed_mps * motion.dt_s + TOL
    assert w <= LIM.max_angular_speed_radps * motion.dt_s + TOL
    target = r.target.position_m
    for i in range(3):  # inside the box, or no further out than the measured pose
        assert target[i] <= max(HI[i], p[i]) + TOL and target[i] >= min(LO[i], p[i]) - TOL
    assert np.linalg.norm(target - SHOULDER) <= max(LIM.reach_limit_m,
                                                    np.linalg.norm(p - SHOULDER)) + TOL
    q = r.target.quat_xyzw
    assert abs(np.linalg.norm(q) - 1) < 1e-9 and q[3] >= 0
    assert abs(quat_angle(measured.quat_xyzw, q) - w) < 1e-6
    dt = motion.dt_s  # the velocity change, in displacements (a tiny dt must not overflow)
    for part, prev, acc in ((slice(0, 3), motion.velocity_mps, LIM.max_accel_mps2),
                            (slice(3, 6), motion.angular_velocity_radps,
                             LIM.max_angular_accel_radps2)):
        change = np.linalg.norm(d[part] - np.asarray(prev) * dt)
        assert change <= acc * dt * dt + TOL or not d[part].any()
    assert d[6] in (0.0, 1.0) and r.gripper_open == (d[6] == 1.0)


@PROPERTY
@given(actions, poses(), motions)
def test_output_is_finite_capped_and_inside(delta, measured, motion):
    r = SafetyFilter(LIM).filter(delta, measured, motion)
    assert r.ok != should_reject(delta), r.reason
    if r.ok:
        assert_safe(r, measured, motion)
    else:
        assert r.target is None and r.delta_sent is None and r.reason and r.rejected_by


@PROPERTY
@given(plausible, poses(), motions)
def test_filter_is_idempotent(delta, measured, motion):
    sf = SafetyFilter(LIM)
    first = sf.filter(delta, measured, motion)
    assume(first.ok)
    again = sf.filter(first.delta_sent, measured, motion)
    assert again.ok and not again.clamps, again.clamps
    np.testing.assert_array_equal(again.delta_sent, first.delta_sent)
    np.testing.assert_array_equal(again.target.position_m, first.target.position_m)
    np.testing.assert_array_equal(again.target.quat_xyzw, first.target.quat_xyzw)


@PROPERTY
@given(poses(), motions, st.floats(0.0, 1.0))
def test_zero_in_gives_zero_out(measured, motion, gripper):
    r = SafetyFilter(LIM).filter([0.0] * 6 + [gripper], measured, motion)
    assert r.ok and not r.delta_sent[:6].any()
    np.testing.assert_array_equal(r.target.position_m, measured.position_m)
    assert quat_angle(measured.quat_xyzw, r.target.quat_xyzw) < 1e-9
    assert not [c for c in r.clamps if c.check != "gripper"]


@PROPERTY
@given(plausible, poses(), motions)
def test_quaternion_sign_does_not_matter(delta, measured, motion):
    flipped = Pose(measured.position_m, -measured.quat_xyzw)
    a, b = (SafetyFilter(LIM).filter(delta, m, motion) for m in (measured, flipped))
    assert a.ok == b.ok
    if a.ok:
        np.testing.assert_allclose(a.delta_sent, b.delta_sent, atol=1e-12)
        np.testing.assert_allclose(a.target.quat_xyzw, b.target.quat_xyzw, atol=1e-9)


@PROPERTY
@given(quats(), st.tuples(*[st.floats(-10, 10)] * 3))
def test_rotation_round_trip_with_wrap(q, r):
    r = np.array(r)
    q2 = compose_rotvec(q, r)
    back = rotvec_between(q, q2)
    assert np.linalg.norm(back) <= math.pi + 1e-9
    assert abs(abs(float(compose_rotvec(q, back) @ q2)) - 1) < 1e-9
    w = wrap_rotvec(r)
    assert np.linalg.norm(w) <= math.pi + 1e-9
    assert abs(abs(float(compose_rotvec(q, w) @ q2)) - 1) < 1e-9
    np.testing.assert_allclose(rotvec_between(-q, -q2), back, atol=1e-7)


# -- the hold ---------------------------------------------------------------------------------

OK_STATE = ArmStateSummary("move", False, 1.0, "active")


@PROPERTY
@given(plausible.filter(lambda d: not should_reject(d)), poses(inside=True),
       st.integers(0, 400), st.floats(0.0, 1.0),
       st.lists(st.integers(1, 120), min_size=1, max_size=12))
def test_a_stale_action_decelerates_and_holds(delta, start, age_ms, progress, gaps_ms):
    s = Safety(LIM)
    s.tick(0, start, OK_STATE)
    assert s.arm(True, now_ns=1).ok
    now = 1000 * MS
    a = ActionInput(1, delta, stamp_ns=now - age_ms * MS, ttl_s=0.5)
    d = s.tick(now, start, OK_STATE, a)
    if d.kind != "move":  # stale already, or everything clamped away: it holds where it is
        assert d.kind == "hold" and d.state_name in ("armed", "holding")
        return
    goal, v0 = d.target, np.linalg.norm(np.array(d.sent[:3])) / 0.2
    brake_s = max(v0 / LIM.max_accel_mps2,
                  np.linalg.norm(np.array(d.sent[3:6])) / 0.2 / LIM.max_angular_accel_radps2)
    # the arm got part of the way
    measured = Pose(start.position_m + progress * (goal.position_m - start.position_m),
                    start.quat_xyzw)
    applied_at, now = now, a.stamp_ns + 500 * MS + 1  # just past the TTL
    last_offset, t_hold, latched = math.inf, None, None
    for gap in [0] + gaps_ms:
        now += gap * MS
        d = s.tick(now, measured, OK_STATE, a)  # the same (now stale) action, every tick
        assert d.kind in ("hold", "stop") and d.action_seq == -1
        if d.kind == "stop":
            assert now - applied_at > LIM.stop_after_s * 1e9 and not d.armed
            break
        t_hold = now if t_hold is None else t_hold
        offset = np.linalg.norm(d.target.position_m - measured.position_m)
        remaining = np.linalg.norm(goal.position_m - measured.position_m)
        assert offset <= last_offset + 1e-12  # decelerates: the lead only shrinks
        assert offset <= remaining + 1e-12 and offset <= v0 ** 2 / (2 * LIM.max_accel_mps2) + 1e-12
        if (now - t_hold) / 1e9 >= brake_s:  # braked: a latched hold
            latched = latched or d.target
            np.testing.assert_array_equal(d.target.position_m, latched.position_m)
            assert offset == 0.0
        last_offset = offset

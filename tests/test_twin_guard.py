"""The node's guard and state machine, in process, no Zenoh: every refusal the README names."""

import numpy as np
import pytest

from safety.rotation import compose_rotvec
from sim_twin import wire
from sim_twin.guard import Guard, GuardOptions, from_the_commander
from sim_twin.machine import ACQUIRED, ACTIVE, IDLE, ArmMachine, ArmParams

POSE = np.array([0.4, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0])


def target(seq, data=POSE, client=7, kind=wire.KIND_CARTESIAN, anchor=False):
    return wire.TargetMsg(kind, wire.TARGET_ANCHOR if anchor else 0, client, seq, 0, tuple(data))


@pytest.fixture
def guard():
    g = Guard(GuardOptions(), wire.KIND_CARTESIAN, POSE)
    g.set_holder(7, 0)
    return g


def moved(dx=0.0, dy=0.0, dz=0.0):
    return POSE + [dx, dy, dz, 0, 0, 0, 0]


def test_accepts_a_small_step_and_moves_the_reference(guard):
    assert guard.check(target(1, moved(dz=0.01)), 1, POSE) is None
    assert guard.last_seq == 1 and guard.previous[2] == pytest.approx(0.31)


@pytest.mark.parametrize("msg,reason", [
    (target(1, client=8), "client 8 is not the holder"),
    (target(1, client=0), "client 0 is not the holder"),
    (target(1, kind=wire.KIND_JOINTS), "joints target in cartesian mode"),
    (target(1, kind=9), "unsupported kind 9"),
    (target(1, moved(dz=0.06)), "step 0.060 m too large"),
    (target(1, POSE * [1, 1, 1, 0.9, 1, 1, 1]), "quaternion norm 0.9000 not unit"),
    (target(1, moved(dx=float("nan"))), "not finite"),
])
def test_refusals(guard, msg, reason):
    assert guard.check(msg, 1, POSE) == reason
    assert guard.last_seq == 0 and np.array_equal(guard.previous, POSE)


def test_seq_must_increase(guard):
    assert guard.check(target(5, moved(dz=0.01)), 1, POSE) is None
    assert guard.check(target(5, moved(dz=0.02)), 2, POSE) == "seq 5 not after 5"
    assert guard.check(target(4, moved(dz=0.02)), 3, POSE) == "seq 4 not after 5"


def test_lead_is_measured_from_the_arm(guard):
    arm_behind = moved(dz=-0.03)
    assert guard.check(target(1, moved(dz=0.03)), 1, arm_behind) == "lead 0.060 m too large"


def test_rotation_step_and_lead(guard):
    turned = np.r_[POSE[:3], compose_rotvec(POSE[3:], [0.0, 0.0, 0.3])]
    assert guard.check(target(1, turned), 1, POSE) == "rotation step 0.300 rad too large"
    small = np.r_[POSE[:3], compose_rotvec(POSE[3:], [0.0, 0.0, 0.2])]
    arm_turned_away = np.r_[POSE[:3], compose_rotvec(POSE[3:], [0.0, 0.0, -0.1])]
    assert guard.check(target(1, small), 1, arm_turned_away) == "lead rotation 0.300 rad too large"


def test_anchor_steps_from_the_measured_pose(guard):
    far = moved(dx=0.2)
    assert guard.check(target(1, far), 1, far).startswith("step")
    assert guard.check(target(2, far, anchor=True), 2, far) is None


def test_rate_bucket(guard):
    options = GuardOptions(rate_hz=10.0)
    g = Guard(options, wire.KIND_CARTESIAN, POSE)
    g.set_holder(7, 0)
    results = [g.check(target(i, POSE), 0, POSE) for i in range(1, 23)]
    assert results[:20] == [None] * 20 and results[20] == "rate limit"
    assert g.check(target(30, POSE), int(0.2e9), POSE) is None  # refilled


def test_which_refusals_are_a_sign_of_life():
    assert from_the_commander("step 0.060 m too large") and from_the_commander("rate limit")
    assert not from_the_commander("client 8 is not the holder")
    assert not from_the_commander("seq 4 not after 5")
    assert not from_the_commander("joints target in cartesian mode")


def test_joint_rules():
    q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    g = Guard(GuardOptions(), wire.KIND_JOINTS, q)
    g.set_holder(7, 0)
    step = q.copy()
    step[3] += 0.25
    assert g.check(target(1, step, kind=wire.KIND_JOINTS), 1, None) == (
        "joint 4 step 0.250 rad too large")
    out = q.copy()
    out[5] = -0.1
    g.previous = out
    assert "joint 6 at -0.100 rad outside limits" == g.check(
        target(2, out, kind=wire.KIND_JOINTS), 1, None)


# -- the state machine -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim():
    from sim_twin.scene import build_model
    from sim_twin.sim import TwinSim
    from sim_twin.tasks import TASKS
    return TwinSim(build_model(1000), TASKS["pick_place_cube"], 0)


def machine_and_replies(sim):
    m = ArmMachine(ArmParams(), sim)
    replies = []

    def cmd(verb, client):
        m._command(verb, f'{{"client_id":{client}}}'.encode(), replies.append)
        return replies[-1]
    m.tick()
    return m, cmd


def test_verbs_and_their_refusals(sim):
    m, cmd = machine_and_replies(sim)
    assert cmd("acquire", 7) == b'{"ok":false,"error":"no lease"}'
    m._handle(("lease_alive", 7))
    m._handle(("lease_alive", 8))
    assert cmd("stop", 7) == b'{"ok":false,"error":"not allowed in idle"}'
    assert cmd("acquire", 7) == b'{"ok":true}' and m.phase == ACQUIRED
    assert cmd("acquire", 8) == b'{"ok":false,"error":"held by 7"}'
    assert cmd("enable", 8) == b'{"ok":false,"error":"client 8 is not the holder"}'
    assert cmd("stop", 7) == b'{"ok":false,"error":"not allowed in acquired"}'
    assert cmd("enable", 7) == b'{"ok":true}' and m.phase == ACTIVE
    assert cmd("release", 7) == b'{"ok":false,"error":"not allowed in active"}'
    assert cmd("recover", 7) == b'{"ok":false,"error":"not allowed in active"}'
    m._handle(("lease_lost", 7))  # the holder's token is gone: stop, clear the holder
    assert m.phase == IDLE and m.holder == 0
    assert cmd("acquire", 8) == b'{"ok":true}'
    assert cmd("release", 8) == b'{"ok":true}' and m.phase == IDLE


def test_watchdogs_hold_then_stop(sim):
    m, cmd = machine_and_replies(sim)
    m._handle(("lease_alive", 7))
    cmd("acquire", 7)
    cmd("enable", 7)
    m.last_accept_ns -= int(0.25e9)
    m.tick()
    assert m.holding and m.phase == ACTIVE
    m.last_target_ns -= int(2.1e9)
    m.tick()
    assert m.phase == IDLE and m.holder == 7  # stopped, the holder keeps the lease

"""The hand's orientation held for a position-only policy (agent/reasoner/orientation.py): the
step back to the ready pose's orientation replaces the action's rotation, capped; `auto` holds
for a checkpoint whose config.json says "position_only", which the trainer writes for
`--no-turn` data; the DAgger rollouts hold it as the reasoning worker does."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from agent.config import ConfigError, load_config
from agent.reasoner.orientation import HOLD_MAX_STEP_RAD, READY_XYZW, held, hold_step, holds
from safety.rotation import compose_rotvec, rotvec_between


def tilted(rotvec) -> np.ndarray:
    """The ready orientation turned by `rotvec` (base frame)."""
    return compose_rotvec(READY_XYZW, rotvec)


def tilt_rad(q) -> float:
    return float(np.linalg.norm(rotvec_between(q, READY_XYZW)))


def test_a_small_tilt_is_undone_in_one_step_and_a_large_one_at_the_cap():
    q = tilted([0.05, -0.02, 0.0])
    assert tilt_rad(compose_rotvec(q, hold_step(q))) < 1e-9
    big = tilted([0.0, 0.4, 0.3])  # 0.5 rad
    r = hold_step(big)
    assert math.isclose(float(np.linalg.norm(r)), HOLD_MAX_STEP_RAD, rel_tol=1e-9)
    assert math.isclose(tilt_rad(compose_rotvec(big, r)), 0.5 - HOLD_MAX_STEP_RAD, abs_tol=1e-9)


def test_held_steps_bring_the_hand_back_to_pointing_down():
    q = tilted([0.6, -0.3, 0.9])
    for _ in range(12):
        q = compose_rotvec(q, np.asarray(held((0.0,) * 6 + (1.0,), q)[3:6]))
    assert tilt_rad(q) < 1e-9


def test_held_keeps_the_policy_s_translation_and_gripper():
    delta = (0.01, -0.02, 0.03, 0.03, -0.03, 0.02, 0.0)
    q = tilted([0.0, 0.02, 0.0])
    out = held(delta, q)
    assert out[:3] == delta[:3] and out[6] == delta[6]
    assert np.allclose(out[3:6], [0.0, -0.02, 0.0], atol=1e-9)
    assert held(delta, READY_XYZW)[3:6] == (0.0, 0.0, 0.0)
    # the same rotation written with the opposite sign of quaternion
    assert np.allclose(held(delta, -q)[3:6], out[3:6], atol=1e-9)


@pytest.mark.parametrize("q", [None, (), (float("nan"), 0, 0, 1), (0, 0, 0, 0)])
def test_without_a_usable_orientation_the_hand_does_not_turn(q):
    assert held((0.01, 0, 0, 0.03, 0.03, 0.03, 1.0), q) == (0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


def test_held_refuses_an_action_of_the_wrong_length():
    with pytest.raises(ValueError, match="7 values"):
        held((0.0,) * 6, READY_XYZW)


def test_auto_holds_only_position_only_checkpoints():
    assert holds("auto", True) and not holds("auto", False)
    assert holds("hold", False) and not holds("policy", True)
    with pytest.raises(ValueError, match="auto, policy, hold"):
        holds("down", True)


def test_the_ready_orientation_is_the_twin_s_ready_pose():
    """The twin homes to READY_Q_RAD; its TCP then points down, x forward, as the hold's target
    (and the expert's)."""
    pytest.importorskip("mujoco")
    from sim_twin.expert import DOWN_XYZW
    from sim_twin.scene import build_model
    from sim_twin.sim import TwinSim
    from sim_twin.tasks import get_task
    assert np.allclose(DOWN_XYZW, READY_XYZW)
    sim = TwinSim(build_model(500, 64, 48), get_task("twin-object/cube_bowl"), 0)
    q = sim.reading().pose[3:7]
    assert tilt_rad(q) < 0.02  # rad


def test_a_bad_rotation_setting_names_the_key(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("policy:\n  rotation: down\n")
    with pytest.raises(ConfigError, match=r"policy.rotation.*'auto', 'policy', 'hold'"):
        load_config(path)
    path.write_text("policy:\n  rotation: hold\n")
    assert load_config(path).policy.rotation == "hold"


def _episodes(root, turns):
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": i, **({} if t is None else {"turn": t})}) + "\n"
        for i, t in enumerate(turns)))
    return root


def test_position_only_data_needs_every_episode_recorded_without_the_turn(tmp_path):
    from agent.training.data import position_only_data
    a = _episodes(tmp_path / "a", [False, False])
    b = _episodes(tmp_path / "b", [False, True])
    c = _episodes(tmp_path / "c", [False, None])  # no "turn": an older recording, unknown
    assert position_only_data(f"{a}") and position_only_data(f"{a},{a}*2")
    assert not position_only_data(f"{a},{b}")
    assert not position_only_data(f"{c}")
    assert not position_only_data(f"{a},{tmp_path / 'none'}")


class FakeReasoner:
    """A stand-in for agent.reasoner.runtime.Reasoner (no model): one fixed action, with the
    bins'-end rotation a position-only policy decodes."""
    proprio_dims = 0

    def __init__(self, position_only: bool):
        self.position_only = position_only

    def reset(self):
        pass

    def decide(self, rgb, instruction, t, proprio=None):
        return (0.01, 0.0, -0.01, 0.031, -0.031, 0.02, 1.0), None

    def policy_text(self, decision):
        return "TASK: x ACTION:"


class State:
    def __init__(self, quat):
        self.ee_pose = (0.45, 0.0, 0.2, *quat)
        self.gripper_width_m = 0.08


@pytest.mark.parametrize("rotation,position_only,hold", [
    ("auto", True, True), ("auto", False, False), ("policy", True, False), ("hold", False, True)])
def test_the_dagger_rollout_holds_the_orientation_as_the_worker_does(rotation, position_only,
                                                                       hold):
    from sim_twin.relabel import PolicyActor, PolicySpec
    spec = PolicySpec("ckpt", expert_prob=0.0, rotation=rotation)
    actor = PolicyActor(FakeReasoner(position_only), spec, "put the red cube in the bowl", 0,
                        frame=lambda step: np.zeros((224, 224, 3), np.uint8))
    q = tilted([0.1, 0.0, 0.0])
    out = actor(0, State(q), np.zeros(7))
    assert np.allclose(out[:3], (0.01, 0.0, -0.01)) and out[6] == 1.0
    if hold:
        assert np.allclose(out[3:6], [-0.1, 0.0, 0.0], atol=1e-9)
    else:
        assert np.allclose(out[3:6], (0.031, -0.031, 0.02))


def test_a_bad_policy_rotation_is_refused():
    from sim_twin.relabel import PolicySpec
    with pytest.raises(ValueError, match="--policy-rotation"):
        PolicySpec("ckpt", rotation="down")


"""SafetyLimits: defaults documented and valid; every out-of-range limit is an error that says
what to do, directly and through the YAML config loader."""

import ast
import dataclasses
import inspect
import math

import pytest

import safety.limits as limits_module
from safety import SafetyLimits


def test_defaults_are_valid_and_match_the_robot_facts():
    lim = SafetyLimits()
    assert lim.max_step_translation_m <= 0.075 and lim.max_step_rotation_rad <= 0.15  # DROID
    assert lim.max_speed_mps == 0.25  # ISO 10218-1 reduced speed
    assert lim.max_angular_speed_radps <= 2.5 and lim.max_accel_mps2 <= 13 / 2
    assert math.isclose(lim.reach_limit_m, 0.805)
    assert lim.max_action_ttl_s < lim.stop_after_s <= 2.0
    assert lim.workspace_margin_m == 0.05
    assert lim.action_range() == ((-0.05, -0.05, -0.05, -0.15, -0.15, -0.15, 0.0),
                                  (0.05, 0.05, 0.05, 0.15, 0.15, 0.15, 1.0))


def test_every_field_has_a_comment_beside_it():
    source = inspect.getsource(SafetyLimits)
    lines = source.splitlines()
    tree = ast.parse(source)
    cls = tree.body[0]
    for node in cls.body:
        if isinstance(node, ast.AnnAssign):
            i = node.lineno - 2  # fields may share the comment above a group of them
            while lines[i].strip() and not lines[i].strip().startswith("#") and ":" in lines[i]:
                i -= 1
            assert lines[i].strip().startswith("#"), f"{node.target.id} has no comment above it"


BAD = [
    ("max_step_translation_m", 0.08, "DROID"),
    ("max_step_translation_m", 0.0, "positive"),
    ("max_step_translation_m", float("nan"), "positive"),
    ("max_step_rotation_rad", 0.2, "DROID"),
    ("reject_factor", 3.0, "within"),
    ("workspace_min_m", (0.9, -0.4, 0.0), "empty"),
    ("workspace_max_m", (0.8, 0.4, float("inf")), "finite"),
    ("workspace_max_m", (3.0, 0.4, 0.6), "typo"),
    ("workspace_margin_m", 0.5, "narrowest"),
    ("reach_m", 0.9, "reach"),
    ("max_speed_mps", 0.3, "allow_above_reduced_speed"),
    ("max_speed_mps", -1.0, "positive"),
    ("max_angular_speed_radps", 1.5, "allow_above_reduced_speed"),
    ("max_accel_mps2", 10.0, "half"),
    ("max_angular_accel_radps2", 20.0, "half"),
    ("gripper_open_threshold", 1.0, "within"),
    ("gripper_hysteresis", 0.5, "band"),
    ("gripper_min_toggle_interval_s", 0.0, "within"),
    ("max_action_ttl_s", 1.0, "below stop_after_s"),
    ("stop_after_s", 3.0, "franka-node"),
    ("max_state_age_s", 0.5, "franka-node"),
    ("success_rate_warn_below", 0.7, "success_rate_stop_below"),
    ("success_rate_stop_below", 0.3, "within"),
    ("success_rate_stop_after_s", 5.0, "franka-node"),
]


@pytest.mark.parametrize("name,value,hint", BAD, ids=[f"{n}={v}" for n, v, _ in BAD])
def test_out_of_range_limits_are_errors_that_say_what_to_do(name, value, hint):
    with pytest.raises(ValueError) as e:
        SafetyLimits(**{name: value})
    assert name.split("_m")[0][:12] in str(e.value) or "workspace" in str(e.value)
    assert hint in str(e.value)


def test_a_box_out_of_reach_is_an_error():
    with pytest.raises(ValueError, match="no pose in it can be reached"):
        SafetyLimits(workspace_min_m=(0.9, -0.4, 0.0), workspace_max_m=(1.2, 0.4, 0.6))


def test_above_reduced_speed_only_when_explicitly_allowed():
    fast = SafetyLimits(max_speed_mps=0.5, max_angular_speed_radps=1.5,
                        allow_above_reduced_speed=True)
    assert fast.max_speed_mps == 0.5
    with pytest.raises(ValueError, match="1.7"):
        SafetyLimits(max_speed_mps=2.0, allow_above_reduced_speed=True)


def test_limits_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        SafetyLimits().max_speed_mps = 1.0


def test_config_loader_names_the_key():
    configload = pytest.importorskip("agent.configload")
    with pytest.raises(configload.ConfigError) as e:
        configload.load_dataclass(SafetyLimits, {"max_speed_mps": 0.5}, "safety")
    assert "safety" in str(e.value) and "max_speed_mps" in str(e.value)
    ok = configload.load_dataclass(SafetyLimits, {"max_speed_mps": 0.2}, "safety")
    assert ok.max_speed_mps == 0.2


def test_panda_constants_are_the_robot_facts():
    assert limits_module.PANDA_MAX_SPEED_MPS == 1.7
    assert limits_module.PANDA_MAX_ACCEL_MPS2 == 13.0
    assert limits_module.PANDA_MAX_ANGULAR_SPEED_RADPS == 2.5
    assert limits_module.PANDA_MAX_ANGULAR_ACCEL_RADPS2 == 25.0
    assert limits_module.PANDA_REACH_M == 0.855

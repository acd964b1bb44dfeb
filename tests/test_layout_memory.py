"""The layout memory (agent/reasoner/layoutmemory.py): an object hidden while another of its
name is seen is listed at its last box; nothing else changes."""

import pytest

from agent.reasoner.layoutmemory import LayoutMemory
from agent.reasoner.layouts import Layout

BOWL = ("a bowl", (100, 100, 130, 130))
LEFT = ("a red cube", (40, 60, 50, 70))
RIGHT = ("a red cube", (70, 60, 80, 70))
GRIP = (75, 50)


def lay(*objects, grip=GRIP):
    return Layout(tuple(objects), grip)


def test_off_is_the_heads_as_read():
    mem = LayoutMemory(0)
    for frame in (lay(BOWL, LEFT, RIGHT), lay(BOWL, LEFT)):
        assert mem.update(frame) is frame
    assert mem.kept_objects == 0


def test_a_hidden_cube_of_two_is_kept_at_its_last_box_in_the_heads_order():
    mem = LayoutMemory(3)
    for _ in range(3):
        mem.update(lay(BOWL, LEFT, RIGHT))
    # The arm over the right cube hides it; the left one is seen a little off its last box.
    moved_left = ("a red cube", (41, 61, 51, 71))
    out = mem.update(lay(BOWL, moved_left))
    assert out.objects == (BOWL, moved_left, RIGHT)  # the name's objects left to right
    assert out.gripper_px == GRIP
    assert mem.last_kept == (RIGHT,) and mem.kept_objects == 1
    # Still hidden: still kept (its count held on every frame, memory included).
    assert mem.update(lay(BOWL, moved_left)).objects == (BOWL, moved_left, RIGHT)
    # Seen again: the heads' own box, nothing kept.
    back = ("a red cube", (72, 60, 82, 70))
    assert mem.update(lay(BOWL, moved_left, back)).objects == (BOWL, moved_left, back)
    assert mem.last_kept == ()


def test_the_kept_one_is_the_one_farthest_from_the_seen_one():
    mem = LayoutMemory(2)
    for _ in range(2):
        mem.update(lay(LEFT, RIGHT))
    near_right = ("a red cube", (68, 60, 78, 70))  # the right one seen, the left one hidden
    assert mem.update(lay(near_right)).objects == (LEFT, near_right)


def test_no_count_held_for_fewer_frames_than_asked():
    mem = LayoutMemory(3)
    mem.update(lay(LEFT))
    mem.update(lay(LEFT, RIGHT))  # a second cube on one frame only: maybe an invention
    mem.update(lay(LEFT, RIGHT))
    assert mem.update(lay(LEFT)).objects == (LEFT,)


def test_a_name_seen_nowhere_is_not_kept():
    mem = LayoutMemory(2)
    for _ in range(3):
        mem.update(lay(BOWL, LEFT))
    assert mem.update(lay(BOWL)).objects == (BOWL,)


def test_a_kept_object_lasts_keep_frames_and_reset_forgets():
    mem = LayoutMemory(2, keep_frames=2)
    for _ in range(2):
        mem.update(lay(LEFT, RIGHT))
    assert len(mem.update(lay(LEFT)).objects) == 2
    assert len(mem.update(lay(LEFT)).objects) == 2
    assert mem.update(lay(LEFT)).objects == (LEFT,)  # third hidden frame: dropped
    mem.reset()
    assert mem.update(lay(LEFT)).objects == (LEFT,) and mem.kept_objects == 0


def test_no_layout_passes_through():
    assert LayoutMemory(3).update(None) is None


@pytest.mark.parametrize("frames,keep", [(-1, 10), (21, 10), (3, 0)])
def test_bad_settings_are_refused(frames, keep):
    with pytest.raises(ValueError, match="layout memory"):
        LayoutMemory(frames, keep)


def test_the_run_config_checks_its_range_and_build_reasoner_sets_it():
    from agent.config import PolicyConfig
    from agent.configload import ConfigError
    assert PolicyConfig().layout_memory_frames == 0   # off unless asked for
    with pytest.raises(ConfigError, match="policy.layout_memory_frames"):
        PolicyConfig(layout_memory_frames=21)
    from agent.reasoner.runtime import ReasonerSpec
    assert ReasonerSpec(model="twin").layout_memory_frames == 0


def test_build_reasoner_gives_the_scheduler_the_specs_memory(tmp_path):
    pytest.importorskip("torch")
    from agent.reasoner.checkpoints import tiny_checkpoint
    from agent.reasoner.runtime import ReasonerSpec, build_reasoner
    ckpt = tiny_checkpoint("twin", tmp_path / "ckpt")
    r = build_reasoner(ReasonerSpec(model=str(ckpt), mode="ecot", layout_memory_frames=4))
    try:
        assert r.scheduler.layout_memory.frames == 4
    finally:
        r.close()


def test_the_memory_and_the_layout_are_torch_free():
    from torchfree import torch_free_error
    assert torch_free_error("agent.reasoner.layoutmemory", "agent.reasoner.layouts") == ""

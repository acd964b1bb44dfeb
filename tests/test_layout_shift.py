"""agent/reasoner/layoutshift.py: the layout heads read over shifted copies of the frame
(`policy.heads_shift_px`), and their readings fused."""

import json
import shutil

import numpy as np
import pytest

from agent.reasoner.layouts import Layout
from agent.reasoner.layoutshift import MAX_SHIFT_PX, MERGE_PX, fuse, shift_image, shift_moves


def test_the_moves_are_the_frame_then_the_four_diagonals():
    assert shift_moves(0) == [(0, 0)]
    moves = shift_moves(5)
    assert moves[0] == (0, 0) and len(moves) == 5 and len(set(moves)) == 5
    assert all(abs(dx) == abs(dy) == 5 for dx, dy in moves[1:])
    for bad in (-1, MAX_SHIFT_PX + 1):
        with pytest.raises(ValueError, match="heads_shift_px"):
            shift_moves(bad)


def test_a_shifted_copy_moves_the_content_and_repeats_the_edge():
    rgb = np.zeros((20, 30, 3), np.uint8)
    rgb[5, 7] = (255, 0, 0)
    rgb[:, 0] = (0, 9, 0)                              # the left edge column
    out = shift_image(rgb, (3, -2))
    assert out.shape == rgb.shape and out.flags.c_contiguous
    assert tuple(out[3, 10]) == (255, 0, 0) and out[..., 0].sum() == 255
    assert (out[:, :3, 1] == 9).all()                 # the space left of the content: the edge
    assert (shift_image(rgb, (0, 0)) == rgb).all()


def test_the_shift_is_the_trainings_augmentation_with_that_move():
    from agent.training.data import augment_image
    rgb = np.random.default_rng(0).integers(0, 255, (224, 224, 3), dtype=np.uint8)
    for move in ((5, -5), (-8, 0), (0, 3)):
        want = augment_image(rgb, np.random.default_rng(1), 8, 0.0, move)
        assert (shift_image(rgb, move) == want).all()


def _shifted(layout: Layout, move, scale, jitter=(0.0, 0.0)) -> Layout:
    """`layout` as a reading of the copy moved by `move` image px would place it (+ jitter)."""
    dx, dy = move[0] * scale + jitter[0], move[1] * scale + jitter[1]
    objects = tuple((n, tuple(int(round(v + (dx if i % 2 == 0 else dy)))
                              for i, v in enumerate(b))) for n, b in layout.objects)
    g = layout.gripper_px
    return Layout(objects, (int(round(g[0] + dx)), int(round(g[1] + dy))))


def test_fuse_moves_each_readings_places_back_and_averages_them():
    scale = 256 / 224
    base = Layout((("a bowl", (100, 100, 140, 140)), ("a red cube", (60, 60, 70, 70))), (65, 40))
    moves = shift_moves(4)
    # Every shifted reading places the cube 4 px right of where the frame's reading does, and the
    # gripper 8 px lower: the mean moves them 4 * 4/5 and 8 * 4/5 px.
    readings = [base] + [Layout(tuple((n, (b[0] + 4, b[1], b[2] + 4, b[3]) if n == "a red cube"
                                       else b) for n, b in _shifted(base, m, scale).objects),
                                (lambda g: (g[0], g[1] + 8))(_shifted(base, m, scale).gripper_px))
                         for m in moves[1:]]
    out = fuse(readings, moves, scale)
    assert [n for n, _ in out.objects] == ["a bowl", "a red cube"]
    bowl, cube = (b for _, b in out.objects)
    assert max(abs(a - b) for a, b in zip(bowl, (100, 100, 140, 140))) <= 1  # rounding alone
    assert abs(cube[0] - (60 + 16 / 5)) <= 1 and cube[2] - cube[0] == 10  # the size kept
    assert abs(cube[1] - 60) <= 1 and cube[3] - cube[1] == 10
    assert abs(out.gripper_px[1] - (40 + 32 / 5)) <= 1 and abs(out.gripper_px[0] - 65) <= 1


def test_fuse_keeps_the_frames_objects_and_ignores_a_far_namesake():
    scale = 1.0
    base = Layout((("a red cube", (60, 60, 70, 70)),), (10, 10))
    moves = [(0, 0), (2, 0)]
    far = Layout((("a red cube", (62 + 40, 60, 72 + 40, 70)), ("a plate", (0, 0, 20, 20))), (12, 10))
    out = fuse([base, far], moves, scale)
    assert out.objects == base.objects  # the plate is the frame's to list, the far cube another
    assert out.gripper_px == (10, 10)
    near = Layout((("a red cube", (62 + 4, 60, 72 + 4, 70)),), (12, 10))
    assert fuse([base, near], moves, scale).objects == (("a red cube", (62, 60, 72, 70)),)
    assert MERGE_PX > 4
    unseen = Layout(base.objects, None)
    assert fuse([unseen, near], moves, scale).gripper_px is None
    with pytest.raises(ValueError, match="fuse"):
        fuse([base], moves, scale)
    with pytest.raises(ValueError, match="fuse"):
        fuse([base, near], [(2, 0), (0, 0)], scale)


def test_the_run_config_and_the_loop_check_the_range():
    from agent.config import PolicyConfig
    from agent.configload import ConfigError
    from agent.reasoner.runtime import ReasonerSpec
    from sim_twin.relabel import PolicySpec
    assert PolicyConfig().heads_shift_px == 0 and ReasonerSpec(model="twin").heads_shift_px == 0
    with pytest.raises(ConfigError, match="policy.heads_shift_px"):
        PolicyConfig(heads_shift_px=MAX_SHIFT_PX + 1)
    with pytest.raises(ValueError, match="--heads-shift-px"):
        PolicySpec("ckpt", heads_shift_px=-1)


def test_the_loader_reads_the_copies_in_one_more_tower_pass(tmp_path, monkeypatch):
    torch = pytest.importorskip("torch")
    from agent.reasoner.checkpoints import tiny_checkpoint
    from agent.reasoner.models import twin
    from agent.reasoner.models.heads import LayoutHeads
    from agent.reasoner.models.load import load_policy
    src = tiny_checkpoint("twin", tmp_path / "cache")
    ckpt = tmp_path / "with-heads"
    shutil.copytree(src, ckpt)
    cfg = json.loads((ckpt / "config.json").read_text())["twin"]
    heads = LayoutHeads(cfg["vision_width"], ["a bowl", "the gripper"],
                        cfg["image_size_px"] // cfg["patch_px"])
    with torch.no_grad():
        heads.box.bias.copy_(torch.tensor([0.0, 50.0, 0.0]))  # every patch: the bowl
        heads.extent.bias.fill_(0.25)
    heads.save(ckpt)
    passes = []
    real = twin.preprocess
    monkeypatch.setattr(twin, "preprocess", lambda rgb, dtype: passes.append(1) or real(rgb, dtype))
    rgb = np.random.default_rng(3).integers(0, 255, (224, 224, 3), dtype=np.uint8)
    plain = load_policy(ckpt).read_layout(rgb)
    passes.clear()
    shifted = load_policy(ckpt, heads_shift_px=6)
    lay = shifted.read_layout(rgb)
    assert len(passes) == 5                             # the frame, then its four copies
    assert [n for n, _ in lay.objects] == [n for n, _ in plain.objects] and lay.gripper_px
    shifted.encoder(rgb)                                # the encoder reuses the frame's pass
    assert len(passes) == 5
    with pytest.raises(ValueError, match="heads_shift_px"):
        load_policy(src, heads_shift_px=6)              # no layout heads to read the copies
    with pytest.raises(ValueError, match="heads_shift_px"):
        load_policy(ckpt, layout_heads=False, heads_shift_px=6)


def test_the_fusion_is_torch_free():
    from torchfree import torch_free_error
    assert torch_free_error("agent.reasoner.layoutshift") == ""

"""The layout heads (agent/reasoner/models/heads.py): VISIBLE OBJECTS and the gripper's pixel
read off the tower's tokens, and written as the traces write them."""

import numpy as np
import pytest
import torch

from agent.reasoner import ecot
from agent.reasoner.models.heads import Layout, LayoutHeads, OrderedHeads

CLASSES = ["a bowl", "a red cube", "the gripper"]
GRID = 4                      # 64 px cells
K = len(CLASSES)
WIDTH = (K + 1) + 2 * K + 2 * K + K
NEAR = 5 * K + 1  # where the near logits start in a token


def _identity_heads(near: bool = True) -> LayoutHeads:
    """Heads whose outputs are slices of the token: [box logits | offsets | extents | near]."""
    heads = LayoutHeads(WIDTH, CLASSES, GRID, near=near)
    parts = [(heads.box, 0), (heads.points, K + 1), (heads.extent, 3 * K + 1)]
    parts += [(heads.near, NEAR)] if near else []
    with torch.no_grad():
        for lin, start in parts:
            lin.weight.zero_()
            lin.bias.zero_()
            for i in range(lin.out_features):
                lin.weight[i, start + i] = 1.0
    return heads


def _tokens(marks, near=None) -> torch.Tensor:
    """marks: {patch: (class 1..K, (centre x, y) px, (half w, h) px)} -> [P, WIDTH] tokens
    whose heads say so (class logit 10, the rest 0; near logit +10 for the marked class, -10
    for the others); near: more {patch: (class, centre, half)} only the near head says."""
    cell = 256 / GRID
    t = torch.zeros(GRID * GRID, WIDTH)
    t[:, 0] = 5.0  # "nothing" wherever no class is marked
    t[:, NEAR:] = -10.0
    for p, (c, _, _) in marks.items():
        t[p, c] = 10.0
    for p, (c, (x, y), (hw, hh)) in [*marks.items(), *(near or {}).items()]:
        row, col = divmod(p, GRID)
        t[p, NEAR + c - 1] = 10.0
        t[p, K + 1 + 2 * (c - 1):K + 3 + 2 * (c - 1)] = torch.tensor(
            [x / cell - (col + 0.5), y / cell - (row + 0.5)])
        t[p, 3 * K + 1 + 2 * (c - 1):3 * K + 3 + 2 * (c - 1)] = torch.tensor([hw / cell, hh / cell])
    return t


def test_read_votes_merges_a_class_patches_and_keeps_two_objects_of_one_name_apart():
    heads = _identity_heads()
    marks = {5: (1, (128, 128), (40, 30)), 6: (1, (129, 127), (42, 30)),   # one bowl, 2 patches
             9: (1, (127, 129), (40, 31)), 10: (1, (128, 128), (40, 30)),
             0: (2, (20, 30), (5, 6)), 3: (2, (230, 40), (5, 6)),           # two red cubes
             13: (3, (90, 220), (0, 0))}                                     # the gripper
    lay = heads.read(_tokens(marks))
    bowls = [b for n, b in lay.objects if n == "a bowl"]
    cubes = sorted(b for n, b in lay.objects if n == "a red cube")
    assert bowls == [(88, 98, 168, 158)]          # centre (128, 128), median half (40, 30)
    assert cubes == [(15, 24, 25, 36), (225, 34, 235, 46)]
    assert lay.gripper_px == (90, 220)


def test_the_near_head_sees_two_classes_in_one_patch_where_the_box_head_names_one():
    """A red cube in patches 5 and 6, and a bowl's centre near them too: the box head names the
    cube there, the near head both; without the near head (heads exported before it) the bowl
    is lost. A near-only group needs NEAR_WEIGHT (three sure patches here, one is not enough),
    and one within SUPPRESS_PX of a kept object of its name is the same object, placed worse."""
    marks = {5: (2, (100, 100), (5, 5)), 6: (2, (100, 100), (5, 5)), 13: (3, (90, 220), (0, 0))}
    bowl = {5: (1, (110, 110), (30, 30)), 6: (1, (111, 110), (30, 30)),
            9: (1, (110, 111), (30, 30))}
    lay = _identity_heads().read(_tokens(marks, bowl))
    assert sorted(n for n, _ in lay.objects) == ["a bowl", "a red cube"]
    plain = _identity_heads(near=False).read(_tokens(marks, bowl))
    assert [n for n, _ in plain.objects] == ["a red cube"] and plain.gripper_px == (90, 220)
    one = _identity_heads().read(_tokens(marks, {5: bowl[5]}))
    assert [n for n, _ in one.objects] == ["a red cube"]           # one patch: too little
    twice = {9: (2, (120, 100), (5, 5)), 10: (2, (121, 100), (5, 5)),  # 20 px off the cube
             1: (2, (120, 101), (5, 5))}
    lay = _identity_heads().read(_tokens(marks, twice))
    assert [n for n, _ in lay.objects] == ["a red cube"]
    far = {15: (2, (230, 230), (5, 5)), 14: (2, (231, 230), (5, 5)),  # another cube
           11: (2, (230, 231), (5, 5))}
    lay = _identity_heads().read(_tokens(marks, far))
    assert sorted(b for n, b in lay.objects) == [(95, 95, 105, 105), (225, 225, 235, 235)]


def test_layout_text_parses_back_and_the_gripper_prefix_is_a_token_prefix():
    """What the heads write is read back by the trace's own parsers, and the gripper's opening
    encodes to the first tokens of the full list (the decoder continues it as trained)."""
    from transformers import PreTrainedTokenizerFast
    lay = Layout((("a bowl", (88, 98, 168, 158)), ("a red cube", (15, 24, 25, 36))), (90, 220))
    assert ecot.parse_boxes(lay.visible_text()) == list(lay.objects)
    full = "[90, 220, 91, 224, 93, 228, 95, 231, 97, 235]"
    assert ecot.parse_gripper(lay.gripper_prefix() + full[len("[90, 220,"):])[0] == (90, 220)
    from agent.reasoner.checkpoints import SHIPPED_TWIN
    ckpt = SHIPPED_TWIN
    tok = PreTrainedTokenizerFast.from_pretrained(ckpt)
    pre = tok.encode(" " + lay.gripper_prefix(), add_special_tokens=False)
    assert tok.encode(" " + full, add_special_tokens=False)[:len(pre)] == pre
    assert Layout((), None).gripper_prefix() == "" and Layout((), None).visible_text() == ""
    assert ecot.parse_gripper(lay.gripper_text()) == [(90, 220)]  # a one-point checkpoint's step
    assert Layout((), None).gripper_text() == ""


def test_heads_save_load_round_trip_and_the_listing_order(tmp_path):
    import json
    heads = _identity_heads()
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "ecot-twin"}))
    heads.save(tmp_path, order=["a red cube", "a bowl"])
    back = LayoutHeads.load(tmp_path)
    assert isinstance(back, OrderedHeads)
    marks = {0: (2, (20, 30), (5, 6)), 10: (1, (160, 160), (40, 30)), 15: (3, (250, 250), (0, 0))}
    lay = back.read(_tokens(marks))
    assert [n for n, _ in lay.objects] == ["a red cube", "a bowl"]  # the saved order
    assert lay == Layout(tuple(sorted(heads.read(_tokens(marks)).objects, reverse=True)),
                         (250, 250))
    (tmp_path / "heads.safetensors").unlink()
    with pytest.raises(ValueError, match="heads.safetensors is missing"):
        LayoutHeads.load(tmp_path)
    with pytest.raises(ValueError, match="last class"):
        LayoutHeads(WIDTH, ["a bowl"], GRID)
    with pytest.raises(ValueError, match="expected"):
        heads.read(torch.zeros(9, WIDTH))

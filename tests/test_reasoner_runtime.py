"""The ECoT runtime: prompt, tags, trace parsing by tag, action tokens, un-normalisation."""

import json

import numpy as np
import pytest

from agent.reasoner import corpus, ecot
from agent.reasoner.actions import (ActionStats, ActionTokenizer, action_ids_from_generated,
                                    load_stats)


def test_prompt_matches_ecot():
    assert ecot.prompt_text("Put the carrot in the pot.") == (
        "A chat between a curious user and an artificial intelligence assistant. The assistant "
        "gives helpful, detailed, and polite answers to the user's questions. USER: What action "
        "should the robot take to put the carrot in the pot? ASSISTANT:")


def test_parse_bridge_trace_by_tag():
    tr = ecot.parse_trace(corpus.BRIDGE_EXAMPLE)
    assert tr.tags == ecot.BRIDGE_ORDER
    assert tr.get(ecot.TASK) == "Put the carrot in the pot."
    assert tr.get(ecot.SUBTASK) == "Grasp the carrot."
    assert tr.get(ecot.SUBTASK_REASONING).startswith("The carrot has to be picked up")
    assert tr.get(ecot.MOVE) == "Move down left."
    assert ecot.parse_gripper(tr.get(ecot.GRIPPER))[0] == (131, 95)
    assert len(ecot.parse_gripper(tr.get(ecot.GRIPPER))) == 5
    boxes = ecot.parse_boxes(tr.get(ecot.VISIBLE))
    assert boxes[0] == ("a carrot", (108, 127, 144, 163))
    assert [b[0] for b in boxes] == ["a carrot", "a silver pot", "a yellow towel"]


def test_parse_libero_order_visible_objects_after_gripper():
    tr = ecot.parse_trace(corpus.LIBERO_EXAMPLE)
    assert tr.tags == ecot.LIBERO_ORDER
    assert tr.tags.index(ecot.VISIBLE) == tr.tags.index(ecot.GRIPPER) + 1
    assert ecot.parse_boxes(tr.get(ecot.VISIBLE))[1] == ("the middle drawer handle",
                                                         (112, 141, 142, 152))
    assert tr.get(ecot.MOVE) == "Move forward down."


def test_format_parse_roundtrip_and_glued_tags():
    tr = ecot.parse_trace(corpus.BRIDGE_EXAMPLE)
    again = ecot.parse_trace(tr.text())
    assert again == tr
    glued = "TASK: Open the drawer.PLAN: Reach, pull.SUBTASK: Reach the handle.ACTION:"
    assert ecot.parse_trace(glued).steps == ((ecot.TASK, "Open the drawer."), (ecot.PLAN, "Reach, pull."),
                                             (ecot.SUBTASK, "Reach the handle."), (ecot.ACTION, ""))


def test_action_tokens_llama_layout():
    at = ActionTokenizer(32000)
    ids = at.encode(np.array([-1.0, -0.5, 0.0, 0.5, 1.0, 0.25, 0.99]))
    assert all(31744 <= i <= 31999 for i in ids)
    assert at.encode(np.array([1.0]))[0] == 31744
    assert at.encode(np.array([-1.0]))[0] == 31999
    back = at.decode(ids)
    assert np.allclose(back, [-1, -0.5, 0, 0.5, 1, 0.25, 0.99], atol=2 / 255)


def test_strip_eos_before_last_seven():
    at = ActionTokenizer(2048)
    acts = at.encode(np.linspace(-0.9, 0.9, 7))
    generated = [101, 102] + acts + [2]  # trailing EOS
    assert action_ids_from_generated(generated, {2}) == acts
    with pytest.raises(ValueError):
        action_ids_from_generated([5, 2], {2})


def test_unnormalize_q01_q99_gripper_untouched(tmp_path):
    stats = {"bridge_orig": {"action": {"q01": [-0.02, -0.04, -0.03, -0.1, -0.1, -0.2, 0.0],
                                        "q99": [0.02, 0.04, 0.03, 0.1, 0.1, 0.2, 1.0],
                                        "mask": [True] * 6 + [False], "mean": [0] * 7}}}
    (tmp_path / "dataset_statistics.json").write_text(json.dumps(stats))
    s = load_stats(tmp_path / "dataset_statistics.json")
    out = s.unnormalize(np.array([-1.0, 1.0, 0.0, -1.0, 1.0, 0.0, 0.7]))
    assert np.allclose(out, [-0.02, 0.04, 0.0, -0.1, 0.1, 0.0, 0.7])
    with pytest.raises(ValueError, match="unnorm_key"):
        load_stats(tmp_path / "dataset_statistics.json", "libero_spatial")
    # normalize is its inverse, clipped to [-1, 1]; without a mask the gripper is kept as is
    assert np.allclose(s.normalize(out), [-1.0, 1.0, 0.0, -1.0, 1.0, 0.0, 0.7], atol=1e-6)
    assert s.normalize(np.array([0.05, -0.09, 0, 0, 0, 0, 1.0])).dtype == np.float32
    assert np.allclose(s.normalize(np.array([0.05, -0.09, 0, 0, 0, 0, 1.0]))[:2], [1.0, -1.0])
    no_mask = ActionStats.from_dict({k: v for k, v in stats["bridge_orig"]["action"].items()
                                     if k != "mask"})
    assert no_mask.mask.tolist() == [True] * 6 + [False]


def test_twin_tokenizer_layout():
    from agent.reasoner.tokenizer import build_tokenizer, tag_token_ids
    tok = build_tokenizer()
    assert len(tok) == 2048
    tags = tag_token_ids(tok)
    assert all(len(v) == 1 for v in tags.values())
    assert tok.convert_ids_to_tokens(2047).startswith("<act_") and tok.convert_ids_to_tokens(1792) == "<act_0>"
    ids = tok.encode(corpus.LIBERO_EXAMPLE, add_special_tokens=False)
    assert len(ids) < 150  # a compact ECoT vocabulary
    assert [i for i in ids if i in {v[0] for v in tags.values()}] == [tags[t][0] for t in ecot.LIBERO_ORDER]
    assert ecot.parse_trace(tok.decode(ids)) == ecot.parse_trace(corpus.LIBERO_EXAMPLE)


def test_a_short_action_is_filled_with_no_motion():
    """A model that stops early: the missing dims are the bin of 0, not id 0 (the -1 extreme)."""
    from types import SimpleNamespace
    from agent.reasoner.schedulers.base import action_of
    at = ActionTokenizer(2048)
    policy = SimpleNamespace(actions=at, eos_id=2)
    first = at.encode(np.array([0.5, -0.5, 1.0]))
    ids = action_of(policy, list(first) + [2])
    assert len(ids) == 7 and ids[:3] == list(first)
    assert np.allclose(at.decode(ids), [0.5, -0.5, 1.0, 0, 0, 0, 0], atol=2 / 255)
    assert action_of(policy, list(at.encode(np.full(7, 0.25))) + [2]) == list(at.encode(np.full(7, 0.25)))

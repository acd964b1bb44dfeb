"""The twin policy's trainer: sequences match the reasoner's request layout, a few steps lower
the loss on a tiny dataset, and --resume continues exactly where an uninterrupted run would be."""

from __future__ import annotations

import io
import json
import random
import re
import shutil
from argparse import Namespace

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("pyarrow")

from agent.reasoner import ecot  # noqa: E402
from agent.reasoner.corpus import random_steps  # noqa: E402


def _jpeg(rgb: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """Three short episodes in the recorder's layout (sim_twin.dataset's writer)."""
    from sim_twin.dataset import DatasetWriter, EpisodeData
    root = tmp_path_factory.mktemp("demos")
    rng = random.Random(0)
    instrs = ["put the red cube in the bowl", "pick up the green cube", "stack the cubes"]
    w = DatasetWriter(root, "twin_demos", fps=5, width=64, height=48, tasks=instrs)
    for e, instr in enumerate(instrs):
        n = 5
        imgs = [np.full((224, 224, 3), 40 * e + 10 * t, np.uint8) for t in range(n)]
        act = np.random.default_rng(e).uniform(-0.03, 0.03, (n, 7)).astype(np.float32)
        act[:, 6] = (np.arange(n) < 3).astype(np.float32)
        w.write(EpisodeData(
            task=f"twin-goal/t{e}", instruction=instr, seed=e,
            images_jpeg=[_jpeg(np.zeros((48, 64, 3), np.uint8))] * n,
            images_224_jpeg=[_jpeg(i) for i in imgs], state=np.zeros((n, 7), np.float32),
            action=act, action_executed=act,
            reasoning=[ecot.format_trace(random_steps(rng)) for _ in range(n)],
            phase=["approach"] * n, image_stats={}, extra={"suite": "twin-goal"}))
    return root


def _args(data, out, steps, resume=False, **kw):
    base = dict(data=str(data), out=str(out), steps=steps, resume=resume, seed=0, batch_size=4,
                lr=3e-3, warmup=2, action_weight=2.0, stale_prob=0.25, threads=1, no_bf16=True,
                log_every=1, ckpt_every=100, val_episodes=1, max_episodes=0, hidden=64, layers=1,
                no_progress=True, stop_after=0)
    base.update(kw)
    return Namespace(**base)


def _refused(capsys, args, match: str) -> None:
    """The command refuses ARGS: exit status 2 and MATCH (a regex) in its stderr."""
    from agent.training.cli import run
    assert run(args) == 2
    assert re.search(match, capsys.readouterr().err)


def test_sequence_layout_matches_the_reasoner(tiny_data):
    """ids = [BOS] + prompt + tag/content pairs + ACTION + 7 action ids + EOS; labels never on
    the prompt; the ACTION group is the 7 action ids and EOS."""
    from agent.reasoner.tokenizer import build_tokenizer
    from agent.training.data import GROUP_INDEX, IGNORE, Encoder, load_steps
    episodes, _ = load_steps(tiny_data)
    tok = build_tokenizer()
    enc = Encoder(tok)
    step = episodes[0][1]
    ids, labels, groups = enc.encode(step)
    prompt = [tok.bos_token_id] + tok.encode(ecot.prompt_text(step.instruction),
                                             add_special_tokens=False)
    assert ids[:len(prompt)] == prompt and set(labels[:len(prompt)]) == {IGNORE}
    assert ids[len(prompt)] == enc.tag_id[ecot.TASK]
    assert ids[-1] == tok.eos_token_id and ids[-9] == enc.tag_id[ecot.ACTION]
    assert all(enc.actions.is_action(i) for i in ids[-8:-1])
    assert [g for g in groups if g == GROUP_INDEX[ecot.ACTION]] == [GROUP_INDEX[ecot.ACTION]] * 8
    text = tok.decode(ids[len(prompt):-9])
    assert ecot.parse_trace(text).steps == ecot.parse_trace(step.reasoning).steps
    # A stale example: the action of this step on the previous step's trace, action labels only.
    ids2, labels2, _ = enc.encode(step, episodes[0][0])
    assert ids2[-8:] == ids[-8:]
    assert sum(lab != IGNORE for lab in labels2) == 8


def test_training_lowers_the_loss_and_resume_is_exact(tiny_data, tmp_path):
    from agent.training.cli import run
    from agent.training.report import read_log
    from agent.reasoner.models.twin import TwinPolicy

    aug = dict(shift_px=2, brightness=0.1)    # augmentation draws from the sampler's RNG
    assert run(_args(tiny_data, tmp_path / "a", steps=12, **aug)) == 0
    rows = [r for r in read_log(tmp_path / "a" / "log.jsonl") if "loss" in r]
    assert len(rows) == 12
    assert np.mean([r["loss"] for r in rows[-3:]]) < np.mean([r["loss"] for r in rows[:3]])
    assert "ACTION" in rows[0]["loss_by_tag"] and "PLAN" in rows[0]["loss_by_tag"]
    assert (tmp_path / "a" / "loss.png").stat().st_size > 1000
    model = TwinPolicy.load(tmp_path / "a" / "export")
    assert json.loads((tmp_path / "a" / "export" / "config.json").read_text())["training"]["steps"] == 12

    # Interrupted at step 6, resumed to 12: the same losses as the straight run.
    assert run(_args(tiny_data, tmp_path / "b", steps=12, stop_after=6, **aug)) == 0
    assert run(_args(tiny_data, tmp_path / "b", steps=12, resume=True, **aug)) == 0
    resumed = [r for r in read_log(tmp_path / "b" / "log.jsonl") if "loss" in r]
    assert [r["step"] for r in resumed] == list(range(1, 13))
    assert [r["loss"] for r in resumed] == pytest.approx([r["loss"] for r in rows], abs=1e-4)
    a = TwinPolicy.load(tmp_path / "a" / "export").state_dict()
    b = TwinPolicy.load(tmp_path / "b" / "export").state_dict()
    assert all(np.allclose(a[k].numpy(), b[k].numpy(), atol=1e-6) for k in a)
    assert model is not None


def test_encoder_writes_the_trace_in_its_order(tiny_data):
    """Whatever order the label wrote, a gripper-first encoder puts GRIPPER POSITION right after
    VISIBLE OBJECTS, with every step's text unchanged; an order missing a tag is refused."""
    from agent.reasoner.tokenizer import build_tokenizer
    from agent.training.data import Encoder, load_steps
    episodes, _ = load_steps(tiny_data)
    tok = build_tokenizer()
    step = episodes[1][2]
    enc = Encoder(tok, ecot.GRIPPER_FIRST_ORDER)
    ids, _, _ = enc.encode(step)
    prompt_len = 1 + len(tok.encode(ecot.prompt_text(step.instruction), add_special_tokens=False))
    written = ecot.parse_trace(tok.decode(ids[prompt_len:-9]))
    label = ecot.parse_trace(step.reasoning)
    assert list(written.tags) == [t for t in ecot.GRIPPER_FIRST_ORDER[:-1] if t in label.tags]
    assert written.tags != label.tags  # the label is in ECoT's order: this one moved a step
    assert all(written.get(t) == label.get(t) for t in label.tags if t != ecot.ACTION)
    with pytest.raises(ValueError, match="every tag once"):
        Encoder(tok, ecot.BRIDGE_ORDER[1:])


def test_a_gripper_first_run_tells_the_reasoner_its_order(tiny_data, tmp_path, capsys):
    """The checkpoint records --order; the reasoner loads it, and the ecot and fast modes write
    their decisions' traces in it. Resuming with another order is refused, naming the first one."""
    from agent.reasoner.engines import make_engine
    from agent.reasoner.models.load import load_policy
    from agent.reasoner.schedulers import Observation, make_scheduler
    from agent.training.cli import run
    out = tmp_path / "g"
    assert run(_args(tiny_data, out, steps=3, stop_after=2, order="gripper-first")) == 0
    meta = json.loads((out / "export" / "config.json").read_text())
    assert meta["order"] == "gripper-first"
    policy = load_policy(out / "export")
    assert policy.order == ecot.GRIPPER_FIRST_ORDER
    # tiny_data's episodes do not say they were recorded --no-turn: the rotation is the policy's
    assert "position_only" not in meta and not policy.position_only
    engine = make_engine("transformers", policy)
    try:
        for mode in ("ecot", "fast"):
            sched = make_scheduler(mode, engine)
            frame = np.zeros((224, 224, 3), np.uint8)
            for t in range(2):
                d = sched.step(Observation(frame, "pick up the green cube", t))
                assert [tag for tag, _ in d.steps] == list(ecot.GRIPPER_FIRST_ORDER[:-1])
            sched.close()
    finally:
        engine.close()
    _refused(capsys, _args(tiny_data, out, steps=3, resume=True), "resume with --order gripper-first")


def test_refuses_to_overwrite_a_run(tiny_data, tmp_path):
    from agent.training.cli import run
    assert run(_args(tiny_data, tmp_path / "c", steps=1)) == 0
    assert run(_args(tiny_data, tmp_path / "c", steps=2)) == 2


def test_augmentation_shifts_and_brightens_within_bounds():
    from agent.training.data import augment_image
    img = np.zeros((224, 224, 3), np.uint8)
    img[100:110, 100:110] = 200                      # a 10 px "cube"
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(40):
        out = augment_image(img, rng, shift_px=4, brightness=0.1)
        assert out.shape == img.shape and out.dtype == np.uint8
        ys, xs = np.nonzero(out[..., 0] > 100)
        assert 96 <= ys.min() <= 104 and 96 <= xs.min() <= 104   # moved by at most 4 px
        assert 180 <= out[ys[0], xs[0], 0] <= 220                # 200 * (1 +- 0.1)
        seen.add((int(ys.min()), int(xs.min())))
    assert len(seen) > 5                                          # it does move
    assert np.array_equal(augment_image(img, rng, 0, 0.0), img)


def test_shifted_labels_move_with_the_image(tiny_data):
    """`--shift-labels`: the image moved by (dx, dy) comes with its boxes and gripper points
    moved as far in the 256 px label frame (clipped to it), the rest of the trace as it was."""
    from agent.reasoner.tokenizer import build_tokenizer
    from agent.training.data import (BOX_IMAGE_PX, IMAGE_PX, Batcher, Encoder, augment_image,
                                     load_steps, shift_trace, visible_boxes)
    trace = ecot.format_trace([(ecot.TASK, "Put the cube in the bowl."),
                               (ecot.VISIBLE, "a bowl [0, 96, 200, 255], a red cube [130, 130, 140, 140]"),
                               (ecot.MOVE, "move down"),
                               (ecot.GRIPPER, "[120, 107, 119, 111, 118, 115, 117, 118, 116, 121]")])
    assert shift_trace(trace, 0, 0) == trace
    moved = ecot.parse_trace(shift_trace(trace, 5, -3))
    assert visible_boxes(moved.text()) == [("a bowl", (5, 93, 205, 252)), ("a red cube", (135, 127, 145, 137))]
    assert ecot.parse_gripper(moved.get(ecot.GRIPPER))[0] == (125, 104)
    assert moved.get(ecot.MOVE) == "move down" and moved.get(ecot.TASK) == "Put the cube in the bowl."
    assert visible_boxes(shift_trace(trace, -10, 10))[0][1] == (0, 106, 190, 255)   # clipped
    img = np.zeros((224, 224, 3), np.uint8)
    img[100, 100] = 255
    out = augment_image(img, np.random.default_rng(0), 5, 0.0, move=(3, -2))
    assert np.argwhere(out[..., 0] == 255).tolist() == [[98, 103]]
    # In the sampler: each example's trace moved by its own image's shift.
    episodes, _ = load_steps(tiny_data)
    spot = np.zeros((224, 224, 3), np.uint8)
    spot[99:102, 99:102] = 255                        # a 3 px spot centred on (100, 100)
    for ep in episodes:
        for st in ep:
            st.reasoning = ecot.format_trace([(ecot.GRIPPER, "[112, 112, 0, 0, 0, 0, 0, 0, 0, 0]")])
            st.image_jpeg = _jpeg(spot)
    tok = build_tokenizer(texts=[episodes[0][0].reasoning])
    batcher = Batcher(episodes, Encoder(tok), 6, seed=0, shift_px=5, shift_labels=True)
    batch = batcher.sample()
    for b in range(6):
        text = tok.decode(batch["input_ids"][b][batch["attention_mask"][b] > 0])
        gx, gy = ecot.parse_gripper(ecot.parse_trace(text).get(ecot.GRIPPER))[0]
        py, px = (batch["pixel_values"][b, 0] > 0.5).nonzero().float().mean(0).tolist()
        scale = BOX_IMAGE_PX / IMAGE_PX
        assert abs(gx - (112 + (px - 100) * scale)) <= 1 and abs(gy - (112 + (py - 100) * scale)) <= 1


_FLIP_TRACE = ecot.format_trace([
    (ecot.TASK, "Put the red cube in the bowl."),
    (ecot.VISIBLE, "a bowl [60, 100, 90, 130], a red cube [140, 150, 150, 160]"),
    (ecot.SUBTASK, "Move to the red cube."),
    (ecot.MOVE_REASONING, "The red cube is in front of, to the left of and below the gripper, "
                          "so the arm should move left down."),
    (ecot.MOVE, "move left down"),
    (ecot.GRIPPER, "[120, 90, 121, 95, 122, 100, 123, 105, 124, 110]")])


def test_flip_side_mirrors_the_target_about_the_gripper_and_swaps_the_sideways_word():
    """The target's box (its centre 25 px right of the gripper's column, on the image's
    "left") mirrored to 25 px the other way, the sideways word swapped, the rest as it was;
    None where the flip would not be clean."""
    from agent.training.data import flip_side
    flipped = ecot.parse_trace(flip_side(_FLIP_TRACE))
    label = ecot.parse_trace(_FLIP_TRACE)
    assert ecot.parse_boxes(flipped.get(ecot.VISIBLE)) == [("a bowl", (60, 100, 90, 130)),
                                                          ("a red cube", (90, 150, 100, 160))]
    assert flipped.get(ecot.MOVE_REASONING) == (
        "The red cube is in front of, to the right of and below the gripper, so the arm should "
        "move left down.")
    assert ecot.relation_words(flipped.get(ecot.MOVE_REASONING)) == (
        "in front of", "to the right of", "below")
    assert all(flipped.get(t) == label.get(t) for t in label.tags
               if t not in (ecot.VISIBLE, ecot.MOVE_REASONING))
    assert flip_side(flip_side(_FLIP_TRACE)) == _FLIP_TRACE  # mirrored back

    def variant(**texts):
        return ecot.format_trace([(t, texts.get(t, x)) for t, x in label.steps])
    mr = label.get(ecot.MOVE_REASONING)
    for bad in (variant(**{ecot.MOVE_REASONING: mr.replace("left of", "right of", 1)}),
                variant(**{ecot.VISIBLE: "a red cube [60, 100, 70, 110], a red cube [140, 150, 150, 160]"}),
                variant(**{ecot.VISIBLE: "a red cube [120, 150, 122, 160]"}),   # 1 px off the column
                variant(**{ecot.GRIPPER: "[30, 90]", ecot.VISIBLE: "a red cube [230, 150, 240, 160]"}),
                variant(**{ecot.MOVE_REASONING: "The red cube is below the gripper, so the arm "
                                                "should move down."})):
        assert flip_side(bad) is None, bad


def test_a_side_flipped_example_is_labelled_up_to_its_side_word_and_not_on_its_boxes(tiny_data):
    from agent.reasoner.tokenizer import build_tokenizer
    from agent.training.data import (GROUP_INDEX, IGNORE, Batcher, Encoder, flip_side,
                                     flipped_labels, load_steps, side_token_ids)
    tok = build_tokenizer(texts=[_FLIP_TRACE])
    enc = Encoder(tok, ecot.GRIPPER_FIRST_ORDER)
    assert enc.side_ids == side_token_ids(tok)
    episodes, _ = load_steps(tiny_data)
    step = episodes[0][0]
    step.reasoning = flip_side(_FLIP_TRACE)
    ids, labels, groups = enc.encode(step)
    kept = flipped_labels(enc, ids, labels, groups)
    right = tok.encode(" to the right of", add_special_tokens=False)
    k = max(j for j, lab in enumerate(kept) if lab != IGNORE)
    assert ids[k] in right and ids[k] in enc.side_ids[2:4]      # the last label: the side word
    assert groups[k] == GROUP_INDEX[ecot.MOVE_REASONING]
    assert all(lab == IGNORE for lab, g in zip(kept, groups) if g == GROUP_INDEX[ecot.VISIBLE])
    assert all(a == b for a, b, g in zip(kept[:k], labels[:k], groups[:k])
               if g != GROUP_INDEX[ecot.VISIBLE])                 # the rest as encoded
    assert any(lab != IGNORE for lab, g in zip(kept, groups) if g == GROUP_INDEX[ecot.GRIPPER])
    with pytest.raises(ValueError, match="no sideways side word"):
        step.reasoning = ecot.format_trace([(ecot.MOVE_REASONING, "The red cube is below.")])
        flipped_labels(enc, *enc.encode(step))
    # In the sampler: about half the examples flipped, each labelled only up to its side word.
    for ep in episodes:
        for st in ep:
            st.reasoning = _FLIP_TRACE
    batcher = Batcher(episodes, enc, 32, seed=0, side_flip=0.5)
    batch = batcher.sample()
    texts = [tok.decode(batch["input_ids"][b][batch["attention_mask"][b] > 0]) for b in range(32)]
    flips = [" to the right of" in t for t in texts]
    assert 8 <= sum(flips) <= 24
    for b, flip in enumerate(flips):
        action_labelled = (batch["labels"][b] != IGNORE) & (
            batch["groups"][b] == GROUP_INDEX[ecot.ACTION])
        assert bool(action_labelled.any()) != flip
    with pytest.raises(ValueError, match="a probability"):
        Batcher(episodes, enc, 4, seed=0, side_flip=1.0)
    with pytest.raises(ValueError, match="gripper-first"):
        Batcher(episodes, Encoder(tok), 4, seed=0, side_flip=0.3)


def test_a_full_side_flip_mirrors_the_path_the_move_and_the_action_with_the_side():
    """`full`: the gripper's next points mirrored about its first, left and right swapped in
    the move MOVE REASONING ends with and in MOVE; mirrored back it is the label again. A point
    mirrored off the frame is no clean flip. The action's y is mirrored in metres."""
    from agent.reasoner.actions import ActionStats
    from agent.training.data import flip_side, mirror_y
    flipped = ecot.parse_trace(flip_side(_FLIP_TRACE, full=True))
    assert ecot.parse_gripper(flipped.get(ecot.GRIPPER)) == [
        (120, 90), (119, 95), (118, 100), (117, 105), (116, 110)]
    assert flipped.get(ecot.MOVE_REASONING) == (
        "The red cube is in front of, to the right of and below the gripper, so the arm should "
        "move right down.")
    assert flipped.get(ecot.MOVE) == "move right down"
    assert ecot.parse_trace(flip_side(_FLIP_TRACE)).get(ecot.GRIPPER) == \
        ecot.parse_trace(_FLIP_TRACE).get(ecot.GRIPPER)        # the plain flip keeps the path
    assert flip_side(flip_side(_FLIP_TRACE, full=True), full=True) == _FLIP_TRACE
    far = _FLIP_TRACE.replace("[120, 90, 121, 95,", "[120, 90, 250, 95,")
    assert flip_side(far) is not None and flip_side(far, full=True) is None
    stats = {"q01": [-0.02, -0.03, -0.02, -0.1, -0.1, -0.1, 0.0],
             "q99": [0.02, 0.01, 0.02, 0.1, 0.1, 0.1, 1.0], "mask": [True] * 6 + [False]}
    norm = ActionStats.from_dict(stats)
    un = norm.unnormalize
    for y_m in (-0.025, -0.004, 0.0, 0.008):
        a = norm.normalize(np.array([0.01, y_m, -0.01, 0, 0, 0, 1], np.float32))
        m = mirror_y(a, norm)
        assert np.allclose(un(m)[1], -y_m if -y_m <= 0.01 else 0.01, atol=1e-6)  # clipped at q99
        assert np.array_equal(np.delete(m, 1), np.delete(a, 1))


def test_a_fully_flipped_example_is_labelled_all_but_its_mirrored_box(tiny_data):
    from agent.reasoner.actions import ActionStats
    from agent.reasoner.tokenizer import build_tokenizer
    from agent.training.data import (GROUP_INDEX, IGNORE, Batcher, Encoder, flip_side,
                                     flipped_labels, load_steps, mirror_y)
    tok = build_tokenizer(texts=[_FLIP_TRACE, flip_side(_FLIP_TRACE, full=True)])
    enc = Encoder(tok, ecot.GRIPPER_FIRST_ORDER)
    episodes, stats = load_steps(tiny_data)
    step = episodes[0][0]
    step.reasoning = flip_side(_FLIP_TRACE, full=True)
    ids, labels, groups = enc.encode(step)
    kept = flipped_labels(enc, ids, labels, groups, full_trace=step.reasoning)
    dropped = [j for j, (a, b) in enumerate(zip(kept, labels)) if a != b]
    assert tok.decode([ids[j] for j in dropped]).replace(" ", "") == "90,150,100,160"
    assert all(groups[j] == GROUP_INDEX[ecot.VISIBLE] for j in dropped)
    assert sum(kept[j] != IGNORE for j in range(len(ids))
               if groups[j] == GROUP_INDEX[ecot.ACTION]) == 8  # 7 action ids and EOS
    # In the sampler: the flipped examples' actions mirrored on y, labelled in full.
    for ep in episodes:
        for st in ep:
            st.reasoning = _FLIP_TRACE
            st.action_norm = given = np.array([0.1, 0.5, -0.2, 0, 0, 0, 1], np.float32)
    act = next(iter(stats.values()))["action"]
    stats_y = ActionStats.from_dict(act)
    batcher = Batcher(episodes, enc, 32, seed=0, side_flip=0.5, side_flip_full=True,
                      action_stats=act)
    batch = batcher.sample()
    flips = 0
    for b in range(32):
        text = tok.decode(batch["input_ids"][b][batch["attention_mask"][b] > 0])
        flip = "move right down" in text
        assert flip == ("[120, 90, 119, 95" in text)
        flips += flip
        action = batch["groups"][b] == GROUP_INDEX[ecot.ACTION]
        assert int((action & (batch["labels"][b] != IGNORE)).sum()) == 8
        x, y, z = enc.actions.decode(batch["input_ids"][b][action][:3].tolist())
        assert abs(x - 0.1) < 0.01 and abs(z + 0.2) < 0.01
        assert abs(y - (mirror_y(given, stats_y)[1] if flip else 0.5)) < 0.01
    assert 8 <= flips <= 24
    with pytest.raises(ValueError, match="set side_flip > 0"):
        Batcher(episodes, enc, 4, seed=0, side_flip_full=True, action_stats=act)
    with pytest.raises(ValueError, match="action_stats"):
        Batcher(episodes, enc, 4, seed=0, side_flip=0.5, side_flip_full=True)


def test_the_trainer_refuses_side_flips_it_cannot_train(tiny_data, tmp_path, capsys):
    _refused(capsys, _args(tiny_data, tmp_path / "a", steps=1, side_flip=0.5), "gripper-first")
    _refused(capsys, _args(tiny_data, tmp_path / "b", steps=1, side_flip=0.5,
                           order="gripper-first", box_weight=0.5), "side_flip with the box")
    _refused(capsys, _args(tiny_data, tmp_path / "c", steps=1, order="gripper-first",
                           side_flip_full=True), "set side_flip > 0")


def test_init_from_takes_the_decoder_and_tokenizer(tiny_data, tmp_path, capsys):
    """--init-from: the new run's decoder starts as the checkpoint's (its tokenizer copied in);
    the vision tower is new; a decoder of another shape is refused, naming the flags."""
    import torch
    from agent.training.cli import run
    from agent.reasoner.models.twin import TwinPolicy
    assert run(_args(tiny_data, tmp_path / "src", steps=2)) == 0
    src = TwinPolicy.load(tmp_path / "src" / "export")
    assert run(_args(tiny_data, tmp_path / "dst", steps=1, lr=1e-9, warmup=1, vision_stem="conv",
                     init_from=str(tmp_path / "src" / "export"))) == 0
    dst = TwinPolicy.load(tmp_path / "dst" / "export")
    assert dst.cfg.vision_stem == "conv" and src.cfg.vision_stem == "patch"
    a, b = src.llm.state_dict(), dst.llm.state_dict()
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    # Same stem: the vision tower comes along too.
    assert run(_args(tiny_data, tmp_path / "dst2", steps=1, lr=1e-9, warmup=1, vision_stem="conv",
                     init_from=str(tmp_path / "dst" / "export"))) == 0
    again = TwinPolicy.load(tmp_path / "dst2" / "export")
    v1, v2 = dst.vision.state_dict(), again.vision.state_dict()
    assert all(torch.allclose(v1[k], v2[k], atol=1e-6) for k in v1)
    assert (tmp_path / "dst" / "tokenizer" / "tokenizer.json").read_text() == \
        (tmp_path / "src" / "export" / "tokenizer.json").read_text()
    _refused(capsys, _args(tiny_data, tmp_path / "bad", steps=1, hidden=128,
                           init_from=str(tmp_path / "src" / "export")), "--hidden/--layers")


def test_number_embed_gives_number_tokens_their_values_order(tiny_data, tmp_path, capsys):
    """--number-embed: every number token's row (with and without the byte-level space) gets
    its value's waves, whose slowest sine rises with the value; no other row moves; a negative
    scale is refused."""
    import torch
    from agent.training.cli import run
    from agent.reasoner.models.twin import TwinPolicy
    from agent.reasoner.tokenizer import number_token_values
    from transformers import PreTrainedTokenizerFast
    still = dict(lr=1e-9, warmup=1)
    assert run(_args(tiny_data, tmp_path / "plain", steps=1, **still)) == 0
    assert run(_args(tiny_data, tmp_path / "waves", steps=1, number_embed=1.0, **still)) == 0
    assert "number tokens given their value's waves" in capsys.readouterr().out
    model = TwinPolicy.load(tmp_path / "waves" / "export")
    tok = PreTrainedTokenizerFast.from_pretrained(tmp_path / "waves" / "export")
    values, vocab = number_token_values(tok), {i: t for t, i in tok.get_vocab().items()}
    assert values and all(vocab[i].lstrip("\u0120") == str(v) for i, v in values.items())
    assert not any(vocab[i].startswith("<act_") for i in values)
    plain = TwinPolicy.load(tmp_path / "plain" / "export").llm.get_input_embeddings().weight
    waves = model.llm.get_input_embeddings().weight
    moved = (waves - plain).abs().amax(dim=1) > 1e-4
    assert set(torch.nonzero(moved).flatten().tolist()) == set(values)
    slowest = model.cfg.hidden // 4 - 1  # the sine of value * pi / 512
    by_value = sorted(values, key=values.get)
    rise = (waves - plain)[by_value, slowest]
    assert bool((rise[1:] >= rise[:-1] - 1e-6).all()) and rise[-1] > rise[0]
    _refused(capsys, _args(tiny_data, tmp_path / "neg", steps=1, number_embed=-1.0),
             "number_embed = -1.0")


def test_side_weight_weighs_move_reasonings_side_words_only(tiny_data, capsys, tmp_path):
    """--side-weight: the token that tells the sides apart ("Ġleft" against "Ġright") weighs
    SIDE in MOVE REASONING only; the action keeps its weight, an ignored label none; a weight
    <= 0 is refused."""
    import torch
    from agent.reasoner.tokenizer import build_tokenizer
    from agent.training.data import GROUP_INDEX, IGNORE, side_token_ids
    from agent.training.loop import label_weights
    tok = build_tokenizer()
    ids = side_token_ids(tok)
    assert len(set(ids)) == 6
    left, right = (tok.encode(" " + w, add_special_tokens=False) for w in
                   ("to the left of", "to the right of"))
    assert set(left) ^ set(right) == {ids[2], ids[3]}
    mr, sub, act = (GROUP_INDEX[t] for t in (ecot.MOVE_REASONING, ecot.SUBTASK, ecot.ACTION))
    labels = torch.tensor([[ids[3], ids[3], 5, IGNORE, 1800]])
    groups = torch.tensor([[mr, sub, mr, -1, act]])
    w = label_weights(labels, groups, 2.0, ids, 4.0)
    assert w.tolist() == [[4.0, 1.0, 1.0, 0.0, 2.0]]
    assert label_weights(labels, groups, 2.0).tolist() == [[1.0, 1.0, 1.0, 0.0, 2.0]]
    from agent.training.cli import run
    assert run(_args(tiny_data, tmp_path / "sides", steps=2, side_weight=3.0)) == 0
    _refused(capsys, _args(tiny_data, tmp_path / "zero", steps=1, side_weight=0.0),
             "side_weight = 0.0")


def test_relation_weight_weighs_the_tokens_that_decide_which_sides_are_named(tiny_data, capsys,
                                                                             tmp_path):
    """--relation-weight: in "in front of, to the left of and below the gripper" the tokens
    that decide which sides are named ("Ġto", ",", "Ġand", "Ġthe" after a phrase, and in "to
    the", where it is the only continuation) weigh W in
    MOVE REASONING only; none of them is a side id (those keep --side-weight's); a weight <= 0
    is refused."""
    import torch
    from agent.reasoner.tokenizer import build_tokenizer
    from agent.training.data import GROUP_INDEX, relation_token_ids, side_token_ids
    from agent.training.loop import label_weights
    tok = build_tokenizer()
    rel, side = relation_token_ids(tok), side_token_ids(tok)
    assert not set(rel) & set(side) and len(set(rel)) == len(rel)
    text = " in front of, to the left of and below the gripper"
    ids = tok.encode(text, add_special_tokens=False)
    pieces = [tok.decode([i]) for i in ids if i in rel]
    assert pieces == [",", " to", " the", " and", " the"], pieces  # "to the left of"'s too
    mr, sub = GROUP_INDEX[ecot.MOVE_REASONING], GROUP_INDEX[ecot.SUBTASK]
    labels = torch.tensor([ids + ids])
    groups = torch.tensor([[mr] * len(ids) + [sub] * len(ids)])
    w = label_weights(labels, groups, 1.0, side, 2.0, rel, 3.0)[0].tolist()
    expect = [3.0 if i in rel else 2.0 if i in side else 1.0 for i in ids]
    assert w == expect + [1.0] * len(ids)
    from agent.training.cli import run
    assert run(_args(tiny_data, tmp_path / "rel", steps=2, relation_weight=3.0)) == 0
    _refused(capsys, _args(tiny_data, tmp_path / "zero", steps=1, relation_weight=0.0),
             "relation_weight = 0.0")


def test_patch_labels_give_every_box_its_patches_and_the_smallest_wins():
    from agent.training.data import patch_labels, visible_boxes
    trace = ecot.format_trace([(ecot.TASK, "put the red cube in the bowl"),
                               (ecot.VISIBLE, "a bowl [96, 96, 200, 200], a red cube [130, 130, "
                                              "140, 140], a pen [0, 0, 10, 10]")])
    assert [n for n, _ in visible_boxes(trace)] == ["a bowl", "a red cube", "a pen"]
    labels = patch_labels(trace, {"a bowl": 1, "a red cube": 2}, grid=8).reshape(8, 8)
    # 32 px cells of the 256 px frame: the bowl spans cells 3..6, the cube sits in cell 4 only.
    assert labels[4, 4] == 2 and (labels == 2).sum() == 1
    assert (labels == 1).sum() == 16 - 1 and labels[3:7, 3:7].min() >= 1
    assert labels[0, 0] == 0                 # "a pen" is not a class: left out
    assert patch_labels(ecot.format_trace([(ecot.TASK, "x")]), {"a bowl": 1}, 8).sum() == 0
    # The gripper's pixel (GRIPPER POSITION's first point) is its own class, over any box.
    with_tcp = ecot.format_trace([(ecot.VISIBLE, "a bowl [96, 96, 200, 200]"),
                                  (ecot.GRIPPER, "[130, 100, 10, 10, 12, 12, 14, 14, 16, 16]")])
    labels = patch_labels(with_tcp, {"a bowl": 1}, grid=8, gripper_class=2).reshape(8, 8)
    assert labels[3, 4] == 2 and (labels == 2).sum() == 1 and (labels == 1).sum() == 15
    assert (patch_labels(with_tcp, {"a bowl": 1}, grid=8) == 2).sum() == 0


def test_recorded_grasp_and_release_steps_get_the_phase_s_gripper():
    from agent.training.data import gripper_by_phase
    acts = np.zeros((6, 7), np.float32)
    acts[:, 6] = [1, 1, 0, 0, 0, 0]
    phases = ["descend", "grasp", "grasp", "lower", "release", "release"]
    out = gripper_by_phase(acts, phases)
    assert out[:, 6].tolist() == [1, 0, 0, 0, 1, 1]
    assert acts[1, 6] == 1  # the input is left as it was
    assert np.array_equal(out[:, :6], acts[:, :6])


def test_point_targets_place_each_point_within_its_patch():
    from agent.training.data import point_targets
    trace = ecot.format_trace([(ecot.VISIBLE, "a bowl [96, 96, 200, 200], a red cube [130, 130, "
                                              "140, 140], a red cube [10, 10, 20, 20], a pen "
                                              "[0, 0, 10, 250]"),
                               (ecot.GRIPPER, "[40, 230, 10, 10, 12, 12, 14, 14, 16, 16]")])
    off, mask, ext = point_targets(trace, {"a bowl": 1, "a red cube": 2}, grid=8, gripper_class=3)
    assert off.shape == ext.shape == (64, 3, 2) and mask.shape == (64, 3)
    off, mask, ext = off.reshape(8, 8, 3, 2), mask.reshape(8, 8, 3), ext.reshape(8, 8, 3, 2)
    # The extents: each box's half size in cells, for the patches near it; none for the gripper.
    assert ext[4, 4, 0] == pytest.approx([52 / 32, 52 / 32])
    assert ext[0, 0, 1] == pytest.approx([5 / 32, 5 / 32])
    assert not ext[..., 2, :].any() and not ext[~mask].any()
    # 32 px cells: the bowl's centre (148, 148) is in cell (4, 4), 4 px right of and below its
    # centre (144, 144); the patches around it (3x3) point at it too.
    assert mask[..., 0].sum() == 9 and mask[3:6, 3:6, 0].all()
    assert off[4, 4, 0] == pytest.approx([4 / 32, 4 / 32])
    assert off[3, 5, 0] == pytest.approx([(148 - 176) / 32, (148 - 112) / 32])
    # Two red cubes: each patch points at the nearer one; their 3x3 neighbourhoods are apart.
    assert mask[..., 1].sum() == 9 + 4  # the corner cube's neighbourhood is clipped to 2x2
    assert off[0, 0, 1] == pytest.approx([(15 - 16) / 32, (15 - 16) / 32])
    assert off[4, 4, 1] == pytest.approx([(135 - 144) / 32, (135 - 144) / 32])
    # The gripper's pixel (40, 230): cell (row 7, col 1); "a pen" is not a class.
    assert off[7, 1, 2] == pytest.approx([(40 - 48) / 32, (230 - 240) / 32])
    assert mask[..., 2].sum() == 6
    empty_off, empty_mask, _ = point_targets(ecot.format_trace([(ecot.TASK, "x")]),
                                             {"a bowl": 1}, 8)
    assert not empty_mask.any() and not empty_off.any()


def test_object_order_is_the_traces_listing_order():
    from agent.training.data import Step, object_order

    def step(visible):
        return Step(episode=0, t=0, image_jpeg=b"", instruction="x",
                    reasoning=ecot.format_trace([(ecot.VISIBLE, visible)]),
                    action_norm=np.zeros(7, np.float32))
    eps = [[step("a bowl [1, 1, 9, 9], a red cube [1, 1, 2, 2], a can [3, 3, 4, 4]")],
           [step("a plate [1, 1, 9, 9], a can [3, 3, 4, 4]"), step("a bowl [1, 1, 9, 9]")]]
    assert object_order(eps) == ["a bowl", "a plate", "a red cube", "a can"]


def test_aux_losses_are_logged_validated_and_resumed_exactly(tiny_data, tmp_path, capsys):
    from agent.training.cli import run
    from agent.training.report import read_log
    aux = dict(box_weight=0.5, state_weight=1.0, point_weight=1.0)
    assert run(_args(tiny_data, tmp_path / "a", steps=6, **aux)) == 0
    log = read_log(tmp_path / "a" / "log.jsonl")
    rows = [r for r in log if "loss" in r]
    assert all(r["box_loss"] > 0 and 0 <= r["box_acc"] <= 1 and r["state_loss"] >= 0
               and r["point_loss"] > 0 and r["point_px"] > 0 for r in rows)
    assert any("val_box_acc" in r and "val_state_loss" in r and "val_point_px" in r for r in log)
    assert run(_args(tiny_data, tmp_path / "b", steps=6, stop_after=3, **aux)) == 0
    assert run(_args(tiny_data, tmp_path / "b", steps=6, resume=True, **aux)) == 0
    resumed = [r for r in read_log(tmp_path / "b" / "log.jsonl") if "loss" in r]
    for key in ("box_loss", "state_loss", "point_loss"):
        assert [r[key] for r in resumed] == pytest.approx([r[key] for r in rows], abs=1e-4)
    _refused(capsys, _args(tiny_data, tmp_path / "b", steps=8, resume=True, box_weight=0.5),
             "auxiliary heads differ")  # resumed without one
    _refused(capsys, _args(tiny_data, tmp_path / "c", steps=1, shift_px=2, box_weight=0.5),
             "shift_px")
    _refused(capsys, _args(tiny_data, tmp_path / "c", steps=1, shift_px=2, point_weight=0.5),
             "point_weight > 0 with shift_px")
    _refused(capsys, _args(tiny_data, tmp_path / "d", steps=1, state_weight=-1.0), "state_weight")


def test_state_targets_are_standardised_over_the_training_steps():
    """The state head's targets: TCP x, y, z and the gripper, minus the training steps' mean,
    over their spread."""
    from agent.training.aux import STATE_DIMS, state_norm
    from agent.training.data import AuxTargets, Step
    rng = np.random.default_rng(0)
    states = rng.normal([0.4, 0.0, 0.3, 3.1, 0.0, 0.0, 0.5], [0.1, 0.2, 0.05, 0, 0, 0, 0.5], (40, 7))
    steps = [Step(0, t, b"", "x", "", np.zeros(7, np.float32), s.astype(np.float32))
             for t, s in enumerate(states)]
    mean, std = state_norm([steps])
    assert mean == pytest.approx(states[:, list(STATE_DIMS)].mean(0), abs=1e-5)
    targets = AuxTargets(state_dims=STATE_DIMS, state_mean=mean, state_std=std)
    x = (states[:, list(STATE_DIMS)] - mean) / std
    assert np.abs(x.mean(0)).max() < 1e-5 and np.allclose(x.std(0), 1, atol=1e-4)
    assert targets.box_classes is None


def test_data_spec_weights_repeat_training_episodes_only(tiny_data, tmp_path):
    """`--data A,B*K`: B's training episodes K times, its held-out ones once; every action
    normalised with A's statistics (B's own differ); a bad weight names the fix."""
    import shutil
    from agent.training.data import load_data, load_steps, parse_data_spec
    from agent.training.loop import split_episodes
    other = tmp_path / "other"
    shutil.copytree(tiny_data, other)
    stats_path = other / "dataset_statistics.json"
    own_stats = json.loads(stats_path.read_text())
    act = next(iter(own_stats.values()))["action"]
    act["q99"] = [2 * v for v in act["q99"]]
    stats_path.write_text(json.dumps(own_stats))
    assert parse_data_spec(f"{tiny_data}, {other}*3") == [(str(tiny_data), 1), (str(other), 3)]
    with pytest.raises(ValueError, match=r"\*2"):
        parse_data_spec(f"{other}*two")
    episodes, stats, weights, counts = load_data(f"{tiny_data},{other}*3")
    assert counts == [3, 3] and weights == [1, 1, 1, 3, 3, 3] and len(episodes) == 6
    first, first_stats = load_steps(tiny_data)
    alone, _ = load_steps(other)
    assert stats == first_stats
    pairs = [(a, b, c) for ep, ref, own in zip(episodes[3:], first, alone)
             for a, b, c in zip(ep, ref, own)]
    assert all(np.array_equal(a.action_norm, b.action_norm) for a, b, _ in pairs)
    assert not all(np.array_equal(a.action_norm, c.action_norm) for a, _, c in pairs)
    train, val = split_episodes(episodes, 2, seed=0, weights=weights)
    held = {id(ep) for ep in val}
    assert len(val) == 2 and not held & {id(ep) for ep in train}
    expect = sum(w for i, w in enumerate(weights) if id(episodes[i]) not in held)
    assert len(train) == expect
    first, *_ = load_data(str(tiny_data), counts=[2])
    assert len(first) == 2
    with pytest.raises(ValueError, match="same --data"):
        load_data(str(tiny_data), counts=[2, 2])


def test_free_running_check_forces_the_demonstrated_trace_up_to_a_tag(tiny_data, tmp_path):
    """`--force-upto TAG`: the demonstration's trace up to and including TAG is given, so its
    subtask and boxes are the demonstration's whatever the (barely trained) model writes after;
    a tag that is not a reasoning tag is refused by name."""
    from agent.training.cli import run
    from agent.training.metrics import free_running_error
    assert run(_args(tiny_data, tmp_path / "m", steps=2)) == 0
    ckpt = str(tmp_path / "m" / "export")
    forced = free_running_error(ckpt, str(tiny_data), [0, 1], max_steps=3, max_new_tokens=12,
                                force_upto=ecot.MOVE)
    assert forced["n"] == 3 and forced["subtask_acc"] == 1.0
    assert forced["boxes_scored"] == 3 and forced["box_px"] == 0.0
    assert forced["small_found"] == 1.0 and forced["large_found"] == 1.0  # the given boxes
    assert set(forced["same_way"]) == {"x", "y", "z"}
    assert set(forced["side_acc"]) == {"x", "y", "z"}  # MOVE REASONING given: its sides
    assert all(v in (None, 1.0) for v in forced["side_acc"].values())
    with pytest.raises(ValueError, match="not a reasoning tag"):
        free_running_error(ckpt, str(tiny_data), [0], max_steps=1, force_upto=ecot.ACTION)
    first = free_running_error(ckpt, str(tiny_data), [0, 1], max_steps=48, max_new_tokens=4,
                               force_upto=ecot.MOVE, first_steps=2)
    assert first["n"] == 4  # 2 episodes' first 2 steps, however many steps they have
    with pytest.raises(ValueError, match="first_steps"):
        free_running_error(ckpt, str(tiny_data), [0], first_steps=-1)


def _trace_data(root, traces, n: int = 3):
    """One 3-step episode per trace (each step with that trace), black frames."""
    from sim_twin.dataset import DatasetWriter, EpisodeData
    w = DatasetWriter(root, "twin_demos", fps=5, width=64, height=48,
                      tasks=["put the red cube in the bowl"])
    for e, trace in enumerate(traces):
        act = np.zeros((n, 7), np.float32)
        w.write(EpisodeData(
            task="twin-goal/t0", instruction="put the red cube in the bowl", seed=e,
            images_jpeg=[_jpeg(np.zeros((48, 64, 3), np.uint8))] * n,
            images_224_jpeg=[_jpeg(np.zeros((224, 224, 3), np.uint8))] * n,
            state=np.zeros((n, 7), np.float32), action=act, action_executed=act,
            reasoning=[trace] * n, phase=["approach"] * n, image_stats={},
            extra={"suite": "twin-goal"}))
    return root


def test_the_free_running_check_lets_the_layout_heads_write_the_boxes(tmp_path, monkeypatch):
    """`heads`: the model writes up to the VISIBLE OBJECTS tag, then the heads' boxes (and, in
    the gripper-first order, GRIPPER POSITION's tag and opening) follow, so the box figures are
    the heads'. The heads here are a stand-in that reads the demonstration's layout, and the
    model is made to open VISIBLE OBJECTS at once (it is barely trained)."""
    from agent.reasoner.models import heads as H
    from agent.reasoner.models.twin import TwinPolicy
    from agent.training.cli import run
    from agent.training.data import Encoder
    from agent.training.metrics import free_running_error, heads_error, heads_ids
    root = _trace_data(tmp_path / "d", [_FLIP_TRACE])
    aux = dict(box_weight=0.5, point_weight=1.0)
    assert run(_args(root, tmp_path / "m", steps=1, order="gripper-first", **aux)) == 0
    ckpt = str(tmp_path / "m" / "export")
    truth = H.Layout(tuple(ecot.parse_boxes(ecot.parse_trace(_FLIP_TRACE).get(ecot.VISIBLE))),
                     (120, 90))
    monkeypatch.setattr(H.OrderedHeads, "read", lambda self, tokens: truth)
    load, calls = TwinPolicy.load, []

    def opening_at_once(*a, **kw):
        model = load(*a, **kw)
        generate = model.llm.generate

        def gen(**g):
            calls.append(g["inputs_embeds"].shape[1])
            eos = g["eos_token_id"]
            if isinstance(eos, list) and len(eos) == 2:  # the first stage: up to VISIBLE
                return torch.tensor([[eos[0]]])
            return generate(**g)
        model.llm.generate = gen
        return model
    import torch
    monkeypatch.setattr(TwinPolicy, "load", opening_at_once)
    got = free_running_error(ckpt, str(root), [0], max_steps=2, max_new_tokens=4, heads=True)
    assert got["boxes_scored"] == 2 and got["box_px"] == 0.0 and got["large_found"] == 1.0
    alone = heads_error(ckpt, str(root), [0], max_steps=2)  # the heads without the decoder
    assert alone == {"small_found": 1.0, "large_found": 1.0, "extra": 0.0, "box_px": 0.0,
                     "gripper_px": 0.0, "same_names": 1.0, "n": 2}
    from transformers import PreTrainedTokenizerFast
    tok = PreTrainedTokenizerFast.from_pretrained(ckpt)
    enc = Encoder(tok, ecot.GRIPPER_FIRST_ORDER)
    ids = heads_ids(truth, enc)
    assert calls[1] - calls[0] == 1 + len(ids)  # the tag, then the heads' ids
    prompt = tok.encode(ecot.prompt_text("put the red cube in the bowl"), add_special_tokens=False)
    n_img = TwinPolicy.load(ckpt).cfg.num_image_tokens
    assert calls[0] == 1 + n_img + len(prompt) + 1  # BOS, image, prompt, the first tag given
    assert tok.decode(ids).strip().startswith("a bowl [60, 100, 90, 130], a red cube")
    assert tok.decode(ids).strip().endswith("GRIPPER POSITION: [120, 90,")
    assert heads_ids(truth, Encoder(tok, ecot.BRIDGE_ORDER)) == \
        tok.encode(" " + truth.visible_text(), add_special_tokens=False)  # no gripper next
    bare = tmp_path / "bare"
    shutil.copytree(ckpt, bare)
    meta = json.loads((bare / "config.json").read_text())
    del meta["heads"]
    (bare / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="no layout heads"):
        free_running_error(str(bare), str(root), [0], heads=True)
    with pytest.raises(ValueError, match="force_upto"):
        free_running_error(ckpt, str(root), [0], heads=True, force_upto=ecot.SUBTASK)


def _scripted_heads_check(tmp_path, monkeypatch):
    """A 1-step checkpoint in the gripper-first order, the layout heads a stand-in that reads
    the demonstration's layout, and its model's generation scripted: `script(eos)` (the stop
    ids of a call) gives the ids to return, or None to generate. Returns (checkpoint, data,
    tokenizer, layout, script holder, the calls' prompt lengths)."""
    import torch

    from agent.reasoner.models import heads as H
    from agent.reasoner.models.twin import TwinPolicy
    from agent.training.cli import run
    from transformers import PreTrainedTokenizerFast
    root = _trace_data(tmp_path / "d", [_FLIP_TRACE])
    assert run(_args(root, tmp_path / "m", steps=1, order="gripper-first", box_weight=0.5,
                     point_weight=1.0)) == 0
    ckpt = str(tmp_path / "m" / "export")
    truth = H.Layout(tuple(ecot.parse_boxes(ecot.parse_trace(_FLIP_TRACE).get(ecot.VISIBLE))),
                     (120, 90))
    monkeypatch.setattr(H.OrderedHeads, "read", lambda self, tokens: truth)
    load, calls, script = TwinPolicy.load, [], {}

    def scripted(*a, **kw):
        model = load(*a, **kw)
        generate = model.llm.generate

        def gen(**g):
            calls.append(g["inputs_embeds"].shape[1])
            ids = script["fn"](g["eos_token_id"])
            return generate(**g) if ids is None else torch.tensor([ids])
        model.llm.generate = gen
        return model
    monkeypatch.setattr(TwinPolicy, "load", scripted)
    return ckpt, root, PreTrainedTokenizerFast.from_pretrained(ckpt), truth, script, calls


def test_the_free_running_check_opens_move_reasoning_with_the_relation_head(tmp_path,
                                                                             monkeypatch):
    """`relation` (with `heads`): the model writes up to the MOVE REASONING tag, the relation
    head's opening for the SUBTASK it wrote follows, then the model writes the rest. The model
    is made to write the SUBTASK at once (it is barely trained); the relation head is a real
    one (untrained)."""
    from agent.reasoner.models.relation import RelationHead, relation_opening
    from agent.training.metrics import free_running_error
    ckpt, root, tok, truth, script, calls = _scripted_heads_check(tmp_path, monkeypatch)
    with pytest.raises(ValueError, match="relation head"):
        free_running_error(ckpt, str(root), [0], heads=True, relation=True)
    RelationHead().save(ckpt, {"data": "none"})
    mr, sub = (tok.convert_tokens_to_ids(t) for t in (ecot.MOVE_REASONING, ecot.SUBTASK))
    subtask = [sub] + tok.encode(" Move to the red cube.", add_special_tokens=False) + [mr]
    # The second call (up to MOVE REASONING): the SUBTASK; the first (up to VISIBLE OBJECTS):
    # at once; the last generates.
    script["fn"] = lambda eos: (subtask if eos[0] == mr else [eos[0]]) \
        if isinstance(eos, list) else None
    got = free_running_error(ckpt, str(root), [0], max_steps=1, max_new_tokens=4, heads=True,
                             relation=True)
    assert got["subtask_acc"] == 1.0
    text = relation_opening(RelationHead.load(ckpt), truth, "Move to the red cube.",
                            np.zeros(3))
    assert text.startswith("The red cube is ")
    opening = tok.encode(" " + text, add_special_tokens=False)
    assert calls[2] - calls[1] == len(subtask) + len(opening)


def test_the_free_running_check_lets_the_stage_head_write_the_subtask(tmp_path, monkeypatch):
    """`stage` (with `heads`): the model writes up to the SUBTASK REASONING tag, the stage
    head's two steps for the PLAN it wrote follow (with the next tag), then the model writes the
    rest, and SUBTASK is scored on the head's. The model is made to write the PLAN at once; the
    stage head is real (untrained)."""
    from agent.reasoner.models.stage import StageHead, stage_steps
    from agent.training.metrics import free_running_error
    ckpt, root, tok, truth, script, calls = _scripted_heads_check(tmp_path, monkeypatch)
    with pytest.raises(ValueError, match="stage head"):
        free_running_error(ckpt, str(root), [0], heads=True, stage=True)
    StageHead().save(ckpt, {"data": "none"})
    tag = {t: tok.convert_tokens_to_ids(t) for t in ecot.TAGS}
    plan = "1. Move to the red cube. 2. Grasp the red cube. 3. Move the red cube to the bowl. " \
           "4. Release the red cube in the bowl."
    first = [tag[ecot.PLAN]] + tok.encode(" " + plan, add_special_tokens=False) + [tag[ecot.VISIBLE]]
    # The first call: the PLAN, up to VISIBLE OBJECTS; the second: at once to SUBTASK
    # REASONING; the last generates.
    script["fn"] = lambda eos: ([eos[0]] if eos[0] == tag[ecot.SUBTASK_REASONING] else first) \
        if isinstance(eos, list) else None
    got = free_running_error(ckpt, str(root), [0], max_steps=1, max_new_tokens=4, heads=True,
                             stage=True)
    written = stage_steps(StageHead.load(ckpt), truth, plan, np.zeros(4))
    assert set(written) == {ecot.SUBTASK_REASONING, ecot.SUBTASK}
    assert got["subtask_acc"] == float(written[ecot.SUBTASK] == "Move to the red cube.")
    ids = lambda text: tok.encode(" " + text, add_special_tokens=False)  # noqa: E731
    n = len(ids(written[ecot.SUBTASK_REASONING])) + len(ids(written[ecot.SUBTASK])) + 3
    assert calls[2] - calls[1] == n  # the SUBTASK REASONING tag, two steps, two tags


def test_the_free_running_check_scores_side_flipped_traces_against_their_flipped_side(tmp_path):
    """`flip_sides`: only the steps that flip are scored (not the episode with two red
    cubes), each against its flipped trace: forced up to MOVE REASONING (the flipped side
    written in), the sideways side is the flipped one on every step. The boxes must be given
    (only they may be: the model then writes the gripper's points)."""
    from agent.training.cli import run
    from agent.training.metrics import free_running_error
    root = tmp_path / "flip"
    two_cubes = _FLIP_TRACE.replace("a bowl [60, 100, 90, 130]", "a red cube [60, 100, 70, 110]")
    _trace_data(root, [_FLIP_TRACE, two_cubes])
    assert run(_args(root, tmp_path / "m", steps=1, order="gripper-first", side_flip=0.5,
                     side_flip_full=True)) == 0
    ckpt = str(tmp_path / "m" / "export")
    given = free_running_error(ckpt, str(root), [0, 1], max_steps=6, max_new_tokens=4,
                               force_upto=ecot.MOVE_REASONING, flip_sides=True)
    assert given["n"] == 3 and given["side_acc"]["y"] == 1.0
    full = free_running_error(ckpt, str(root), [0, 1], max_steps=6, max_new_tokens=4,
                              force_upto=ecot.MOVE_REASONING, flip_sides=True, flip_full=True)
    assert full["n"] == 3 and full["side_acc"]["y"] == 1.0
    with pytest.raises(ValueError, match="set both"):
        free_running_error(ckpt, str(root), [0], force_upto=ecot.SUBTASK, flip_full=True)
    plain = free_running_error(ckpt, str(root), [0, 1], max_steps=6, max_new_tokens=4,
                               force_upto=ecot.MOVE_REASONING)
    assert plain["n"] == 6 and plain["side_acc"]["y"] == 1.0  # each against its own trace
    with pytest.raises(ValueError, match="no step"):
        free_running_error(ckpt, str(root), [1], force_upto=ecot.SUBTASK, flip_sides=True)
    boxes = free_running_error(ckpt, str(root), [0, 1], max_steps=6, max_new_tokens=4,
                               force_upto=ecot.VISIBLE, flip_sides=True)
    assert boxes["n"] == 3  # only the mirrored box given: the model writes the points
    with pytest.raises(ValueError, match="must be given"):
        free_running_error(ckpt, str(root), [0], force_upto=ecot.PLAN, flip_sides=True)
    with pytest.raises(ValueError, match="must be given"):
        free_running_error(ckpt, str(root), [0], flip_sides=True)


def test_number_targets_spread_each_value_over_its_neighbours_of_the_same_form():
    """`number_targets`: a number token's row sums to 1, peaks at its own value, gives the
    next value more than a far one and nothing to the other form ("94" against "Ġ94") or to
    words; a word's row is empty."""
    from agent.reasoner.tokenizer import build_tokenizer
    from agent.training.loop import number_targets
    tok = build_tokenizer()
    v = tok.get_vocab()
    is_number, soft = number_targets(tok, 2.0)
    row = soft[v["\u012094"]]
    assert abs(float(row.sum()) - 1.0) < 1e-5 and int(row.argmax()) == v["\u012094"]
    assert row[v["\u012093"]] > row[v["\u012090"]] > row[v["\u0120150"]] >= 0
    assert float(row[v["94"]]) == 0.0 and float(row[v["93"]]) == 0.0
    assert bool(is_number[v["94"]]) and not bool(is_number[v["\u0120cube"]])
    assert float(soft[v["\u0120cube"]].sum()) == 0.0


def test_the_soft_number_loss_charges_a_near_miss_less_than_a_far_one():
    """`losses(..., numbers=)`: on a box's number label, a prediction one pixel off costs less
    than one 56 px off (the plain cross-entropy charges both the same); the per-group sums
    logged stay the plain cross-entropy; labels outside the coordinates are untouched."""
    from types import SimpleNamespace
    import torch
    from agent.reasoner.tokenizer import build_tokenizer
    from agent.training.data import GROUP_INDEX, IGNORE
    from agent.training.loop import losses, number_targets
    tok = build_tokenizer()
    v = tok.get_vocab()
    numbers = number_targets(tok, 2.0)
    target = v["\u012094"]

    def run(guess, group, soft):
        logits = torch.zeros(1, 3, len(tok))
        logits[0, 1, guess] = 8.0  # position 1 predicts ids[2], the number
        model = lambda *a, **k: SimpleNamespace(logits=logits)
        batch = {"input_ids": torch.tensor([[1, 5, target]]),
                 "labels": torch.tensor([[IGNORE, IGNORE, target]]),
                 "groups": torch.tensor([[-1, group, group]]),
                 "attention_mask": torch.ones(1, 3), "pixel_values": None}
        loss, sums, _, _ = losses(model, batch, 2.0, False, numbers=numbers if soft else None)
        return float(loss), float(sums[group])

    box = GROUP_INDEX[ecot.VISIBLE]
    near, far = v["\u012093"], v["\u0120150"]
    assert abs(run(near, box, False)[0] - run(far, box, False)[0]) < 1e-5
    assert run(near, box, True)[0] < run(far, box, True)[0] - 1.0
    assert run(near, box, True)[1] == pytest.approx(run(near, box, False)[1])
    plan = GROUP_INDEX[ecot.PLAN]  # no coordinates there: the plain loss
    assert run(near, plan, True)[0] == pytest.approx(run(near, plan, False)[0])


def test_number_sigma_trains_and_refuses_a_negative_width(tiny_data, tmp_path, capsys):
    from agent.training.cli import run
    assert run(_args(tiny_data, tmp_path / "soft", steps=2, number_sigma_px=2.0)) == 0
    assert (tmp_path / "soft" / "export" / "config.json").exists()
    _refused(capsys, _args(tiny_data, tmp_path / "neg", steps=1, number_sigma_px=-1.0),
             "number_sigma_px = -1.0")


def test_same_way_scores_only_the_axes_a_label_moves_along():
    from agent.training.metrics import same_way
    moves = [(np.array([0.01, -0.02, 0.0]), np.array([0.02, 0.01, 0.001])),  # x right, y wrong
             (np.array([-0.01, 0.0, 0.03]), np.array([0.02, 0.03, 0.02])),   # x wrong, y still
             (np.array([0.01, 0.01, -0.01]), np.array([0.004, 0.02, -0.02]))]  # x unscored, y right
    assert same_way(moves) == {"x": 0.5, "y": 0.333, "z": 1.0}  # not moving is not the way
    assert same_way([]) == {"x": None, "y": None, "z": None}


def test_proprio_trains_exports_and_noises_only_the_position(tiny_data, tmp_path):
    """--proprio: the exported policy takes the state, standardised with the training steps'
    statistics; the training batches carry it with noise on x, y, z only (the hand's opening
    is exact), validation batches without noise; the free-running check feeds it."""
    import torch
    from agent.reasoner.models.twin import TwinPolicy
    from agent.training.cli import run
    from agent.training.loop import Trainer, TrainConfig
    from agent.training.data import load_data
    from agent.training.metrics import free_running_error
    from transformers import PreTrainedTokenizerFast
    assert run(_args(tiny_data, tmp_path / "p", steps=2, proprio=True,
                     proprio_noise_m=0.01)) == 0
    model = TwinPolicy.load(tmp_path / "p" / "export")
    assert model.cfg.proprio_dims == 4 and model.cfg.num_image_tokens == 65
    assert model.cfg.proprio_mean == (0.0, 0.0, 0.0, 0.0)  # tiny_data's states are all zero
    episodes, stats, _, _ = load_data(str(tiny_data))
    tok = PreTrainedTokenizerFast.from_pretrained(tmp_path / "p" / "tokenizer")
    trainer = Trainer(TrainConfig(data=str(tiny_data), out=str(tmp_path / "q"), batch_size=8,
                                  hidden=64, layers=1, threads=1, proprio=True,
                                  proprio_noise_m=0.01), episodes, stats, tok)
    batch = trainer.batcher.sample()
    noise = batch["proprio"]
    assert noise.shape == (8, 4) and 0.003 < float(noise[:, :3].std()) < 0.03
    assert torch.equal(noise[:, 3], torch.zeros(8))
    from agent.training.data import collate
    val = collate(trainer.enc, [(s, None) for s in trainer.val[0]], None,
                  trainer.batcher.targets, trainer.batcher.proprio_dims)  # as validate() builds it
    assert torch.equal(val["proprio"], torch.zeros(len(trainer.val[0]), 4))
    assert trainer.validate(max_items=4)["val_loss"] > 0
    free = free_running_error(str(tmp_path / "p" / "export"), str(tiny_data), [0], max_steps=2,
                              max_new_tokens=4)
    assert free["n"] == 2


def test_vision_only_trains_the_tower_alone_and_freeze_vision_keeps_it(tiny_data, tmp_path,
                                                                      capsys):
    """--vision-only: the auxiliary heads train the vision tower, the decoder is --init-from's
    bit for bit, the log has the heads' losses and no trace tags, and the plot is drawn;
    --freeze-vision then trains the decoder and leaves that tower as it was. Both refuse the
    combinations that would train nothing or something they do not say."""
    import torch
    from agent.reasoner.models.twin import TwinPolicy
    from agent.training.cli import run
    from agent.training.report import read_log
    aux = dict(box_weight=0.5, state_weight=1.0, point_weight=1.0)
    assert run(_args(tiny_data, tmp_path / "base", steps=2)) == 0
    base = TwinPolicy.load(tmp_path / "base" / "export")
    assert run(_args(tiny_data, tmp_path / "vis", steps=4, vision_only=True,
                     init_from=str(tmp_path / "base" / "export"), **aux)) == 0
    vis = TwinPolicy.load(tmp_path / "vis" / "export")
    for (k, a), b in zip(base.llm.state_dict().items(), vis.llm.state_dict().values()):
        assert torch.equal(a, b), k
    assert any(not torch.equal(a, b) for a, b in zip(base.vision.state_dict().values(),
                                                     vis.vision.state_dict().values()))
    log = read_log(tmp_path / "vis" / "log.jsonl")
    rows = [r for r in log if "loss" in r]
    assert rows and all(r["loss_by_tag"] == {} and r["point_loss"] > 0 for r in rows)
    assert any("val_point_px" in r for r in log)
    assert all(r["extent_px"] > 0 for r in rows)
    assert (tmp_path / "vis" / "loss.png").stat().st_size > 0
    # The box, point and extent heads are exported as the layout heads; the frozen tower's
    # decoder run keeps them (the tower they read has not changed).
    from agent.reasoner.models.heads import HEADS_FILE, LayoutHeads
    heads = LayoutHeads.load(tmp_path / "vis" / "export")
    assert heads is not None and heads.heads.classes[-1] == "the gripper"
    assert LayoutHeads.load(tmp_path / "base" / "export") is None
    assert run(_args(tiny_data, tmp_path / "dec", steps=3, freeze_vision=True, image_pos=True,
                     init_from=str(tmp_path / "vis" / "export"))) == 0
    dec = TwinPolicy.load(tmp_path / "dec" / "export")
    for (k, a), b in zip(vis.vision.state_dict().items(), dec.vision.state_dict().values()):
        assert torch.equal(a, b), k
    assert any(not torch.equal(a, b) for a, b in zip(vis.llm.state_dict().values(),
                                                     dec.llm.state_dict().values()))
    assert (tmp_path / "dec" / "export" / HEADS_FILE).read_bytes() == \
        (tmp_path / "vis" / "export" / HEADS_FILE).read_bytes()
    assert LayoutHeads.load(tmp_path / "dec" / "export").heads.classes == heads.heads.classes
    from agent.reasoner.models.twin import grid_embedding
    assert dec.cfg.image_pos and not torch.equal(dec.image_pos, grid_embedding(dec.cfg))  # trained
    from agent.training.loop import Trainer, TrainConfig
    from agent.training.data import load_data
    from transformers import PreTrainedTokenizerFast
    episodes, stats, _, _ = load_data(str(tiny_data))
    again = Trainer(TrainConfig(data=str(tiny_data), out=str(tmp_path / "h"), hidden=64,
                                layers=1, threads=1, image_pos=True,
                                init_from=str(tmp_path / "dec" / "export")), episodes, stats,
                    PreTrainedTokenizerFast.from_pretrained(tmp_path / "dec" / "tokenizer"))
    assert "image_pos" in again.init_parts and torch.equal(again.model.image_pos, dec.image_pos)
    _refused(capsys, _args(tiny_data, tmp_path / "e", steps=1, vision_only=True),
             "auxiliary heads alone")
    # --vision-only with --freeze-vision: the heads alone on the fixed tower, from its
    # exported heads (the near head too, here); the tower and decoder stay as they were.
    assert run(_args(tiny_data, tmp_path / "f", steps=3, vision_only=True, freeze_vision=True,
                     init_from=str(tmp_path / "vis" / "export"), **aux)) == 0
    again_vis = TwinPolicy.load(tmp_path / "f" / "export")
    for (k, a), b in zip(vis.state_dict().items(), again_vis.state_dict().values()):
        assert torch.equal(a, b), k
    moved = LayoutHeads.load(tmp_path / "f" / "export").heads.state_dict()
    start = heads.heads.state_dict()
    assert moved.keys() == start.keys() and any(not torch.equal(moved[k], start[k]) for k in start)
    # --vision-only from a checkpoint with heads, the tower trained on too: its heads start from
    # that checkpoint's (fresh ones would pull the trained tower about), and the export has the
    # run's own (no frozen tower's to keep)
    tok = PreTrainedTokenizerFast.from_pretrained(tmp_path / "dec" / "tokenizer")
    on = Trainer(TrainConfig(data=str(tiny_data), out=str(tmp_path / "k"), hidden=64, layers=1,
                             threads=1, val_episodes=1, vision_only=True,
                             init_from=str(tmp_path / "vis" / "export"),
                             **aux), episodes, stats, tok)
    assert {"vision", "box head", "points head", "extent head"} <= set(on.init_parts)
    assert on.heads_from is None and "layout heads" not in on.init_parts
    for part in ("box", "points", "extent"):
        assert torch.equal(getattr(on.aux, part).weight, getattr(heads.heads, part).weight)
    _refused(capsys, _args(tiny_data, tmp_path / "g", steps=1, freeze_vision=True,
                           box_weight=0.5), "fixed tower")
    # a tower that --init-from cannot give (another stem, or no checkpoint) would be frozen
    # random: session 12's decoder run trained on one unnoticed
    _refused(capsys, _args(tiny_data, tmp_path / "i", steps=1, freeze_vision=True,
                           vision_stem="conv", init_from=str(tmp_path / "vis" / "export")),
             "--vision-stem is not 'conv'")
    _refused(capsys, _args(tiny_data, tmp_path / "j", steps=1, freeze_vision=True),
             "no --init-from")


def test_precision_auto_takes_bf16_only_where_the_cpu_has_it(monkeypatch):
    """--precision: auto follows the CPU (bf16 emulated on AVX2 was ~7x slower than fp32);
    --no-bf16 is fp32; the two contradicting is an error that names both."""
    import torch
    from agent.training import loop
    from agent.training.cli import use_bf16
    assert use_bf16("fp32") is False and use_bf16("bf16") is True
    assert use_bf16("auto", no_bf16=True) is False and use_bf16("fp32", no_bf16=True) is False
    for native in (False, True):
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: native)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
        assert loop.native_bf16() is native and use_bf16("auto") is native
    with pytest.raises(ValueError, match="--precision bf16 and --no-bf16"):
        use_bf16("bf16", no_bf16=True)
    with pytest.raises(ValueError, match="choose one of"):
        use_bf16("fp16")


def test_one_gripper_point_keeps_the_place_alone_and_the_checkpoint_says_so(tiny_data, tmp_path,
                                                                          capsys):
    """--gripper-points 1: GRIPPER POSITION is trained as the gripper's place alone (no path the
    side could be read off), the export records it, the reasoner and the checks load it,
    and a resume with another count is refused."""
    from transformers import PreTrainedTokenizerFast

    from agent.reasoner.models import heads as H
    from agent.reasoner.models.load import load_policy
    from agent.reasoner.tokenizer import build_tokenizer
    from agent.training.cli import run
    from agent.training.data import Encoder, keep_points, load_steps
    from agent.training.metrics import checkpoint_encoder, heads_ids
    assert keep_points("[134, 63, 134, 70, 134, 75]", 1) == "[134, 63]"
    assert keep_points("[1, 2, 3, 4, 5, 6]", 2) == "[1, 2, 3, 4]"
    assert keep_points("not seen", 1) == "not seen"
    episodes, _ = load_steps(tiny_data)
    step = episodes[1][2]
    tok = build_tokenizer()
    label = ecot.parse_trace(step.reasoning)
    path = ecot.parse_gripper(label.get(ecot.GRIPPER))
    assert len(path) > 1
    for n, want in ((1, path[:1]), (0, path)):
        ids, _, _ = Encoder(tok, ecot.GRIPPER_FIRST_ORDER, n).encode(step)
        prompt_len = 1 + len(tok.encode(ecot.prompt_text(step.instruction),
                                        add_special_tokens=False))
        written = ecot.parse_trace(tok.decode(ids[prompt_len:-9]))
        assert ecot.parse_gripper(written.get(ecot.GRIPPER)) == want
        assert written.get(ecot.MOVE) == label.get(ecot.MOVE)
    with pytest.raises(ValueError, match="gripper_points"):
        Encoder(tok, ecot.GRIPPER_FIRST_ORDER, -1)
    out = tmp_path / "one"
    assert run(_args(tiny_data, out, steps=1, order="gripper-first", gripper_points=1)) == 0
    ckpt = out / "export"
    assert json.loads((ckpt / "config.json").read_text())["gripper_points"] == 1
    assert load_policy(ckpt).gripper_points == 1
    tok = PreTrainedTokenizerFast.from_pretrained(ckpt)
    enc = checkpoint_encoder(tok, str(ckpt))
    assert enc.gripper_points == 1 and enc.order == ecot.GRIPPER_FIRST_ORDER
    lay = H.Layout((("a bowl", (60, 100, 90, 130)),), (120, 90))
    assert tok.decode(heads_ids(lay, enc)).strip().endswith("GRIPPER POSITION: [120, 90]")
    _refused(capsys, _args(tiny_data, out, steps=2, resume=True, order="gripper-first"),
             "resume with --gripper-points 1")


def test_a_run_on_no_turn_demonstrations_exports_a_position_only_checkpoint(tiny_data, tmp_path):
    """Every episode recorded `--no-turn` ("turn": false): the export says "position_only", and
    the reasoner's `policy.rotation: auto` then holds the hand's orientation."""
    from agent.reasoner.models.load import load_policy
    from agent.reasoner.orientation import holds
    from agent.training.cli import run
    data = tmp_path / "no-turn"
    shutil.copytree(tiny_data, data)
    meta = data / "meta" / "episodes.jsonl"
    rows = [json.loads(line) for line in meta.read_text().splitlines() if line.strip()]
    meta.write_text("".join(json.dumps({**row, "turn": False}) + "\n" for row in rows))
    out = tmp_path / "run"
    assert run(_args(data, out, steps=2)) == 0
    assert json.loads((out / "export" / "config.json").read_text())["position_only"] is True
    policy = load_policy(out / "export")
    assert policy.position_only and holds("auto", policy.position_only)

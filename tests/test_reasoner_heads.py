"""The layout heads in the reasoner: every mode takes VISIBLE OBJECTS from the heads (no request
for it) and starts GRIPPER POSITION with their point, on the real transformers engine."""

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("torch")

from agent.reasoner import ecot  # noqa: E402
from agent.reasoner.checkpoints import tiny_checkpoint  # noqa: E402
from agent.reasoner.engines import make_engine  # noqa: E402
from agent.reasoner.models.heads import Layout, LayoutHeads  # noqa: E402
from agent.reasoner.models.load import load_policy  # noqa: E402
from agent.reasoner.schedulers import SCHEDULERS, Observation, make_scheduler  # noqa: E402

from test_reasoner_schedulers import INSTRUCTION, SHORT, frames, spied  # noqa: E402


def _layout(rgb):
    """A stand-in reader (the scheduler seam is under test, not the heads): the frame's red
    block's column as a cube's box, the gripper above it."""
    red = np.flatnonzero((rgb[..., 0] == 220).any(0))
    x = int(red.mean() * 256 / 224) if red.size else 0
    return Layout((("a bowl", (20, 30, 60, 70)), ("a red cube", (x - 5, 120, x + 5, 130))),
                  (x, 40))


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    p = load_policy(tiny_checkpoint("twin", tmp_path_factory.getbasetemp() / "reasoner-ckpt"))
    p.read_layout = _layout
    return p


@pytest.fixture(scope="module")
def engine(policy):
    eng = make_engine("transformers", policy)
    yield eng
    eng.close()


def _check(policy, frame, d):
    written, opening = policy.written_steps(frame)
    steps = dict(d.steps)
    assert steps[ecot.VISIBLE] == written[ecot.VISIBLE]
    assert ecot.parse_boxes(policy.decode(steps[ecot.VISIBLE])) == list(_layout(frame).objects)
    if any(s.tag == ecot.GRIPPER for s in d.stats):  # written on this frame (not a cached one)
        assert steps[ecot.GRIPPER][:len(opening[ecot.GRIPPER])] == opening[ecot.GRIPPER]


@pytest.mark.parametrize("mode", sorted(m for m in SCHEDULERS if not SCHEDULERS[m].quantize))
def test_every_mode_writes_the_heads_steps_and_asks_nothing_for_them(mode, engine, policy):
    sched = make_scheduler(mode, engine, SHORT)
    fs = frames(3)
    vis = policy.tag_ids[ecot.VISIBLE][0]
    with spied(engine) as calls:
        ds = [sched.step(Observation(f, INSTRUCTION, t)) for t, f in enumerate(fs)]
        if hasattr(sched, "drain"):
            sched.drain()
    for f, d in zip(fs, ds):
        _check(policy, f, d)  # fast-async: the cached trace with this frame's heads' steps
        assert len(d.action_ids) == 7
    asked = [r for c in calls for r in c]
    assert asked or mode == "fast-exact"  # it drives a greedy session, no requests
    assert not any(r.prompt_ids[-1] == vis for r in asked)
    grip = policy.tag_ids[ecot.GRIPPER][0]
    for r in asked:  # every prompt holds the heads' boxes of its frame, never a generated list
        if vis in r.prompt_ids:
            after = policy.decode(r.prompt_ids[r.prompt_ids.index(vis) + 1:])
            assert after.startswith("a bowl [20, 30, 60, 70], a red cube [")
        if r.tag == ecot.GRIPPER:
            assert grip in r.prompt_ids and r.prompt_ids[-1] != grip  # the opening follows
    sched.close()


@pytest.mark.parametrize("budget", [SHORT, None], ids=["forced", "natural"])
def test_fast_exact_still_reproduces_ecot_with_heads(engine, budget):
    fs = frames(3)
    ref, got = (make_scheduler(m, engine, budget) for m in ("ecot", "fast-exact"))
    ref_d = [ref.step(Observation(f, INSTRUCTION, t)) for t, f in enumerate(fs)]
    got_d = [got.step(Observation(f, INSTRUCTION, t)) for t, f in enumerate(fs)]
    for a, b in zip(ref_d, got_d):
        assert a.steps == b.steps and a.action_ids == b.action_ids


def test_a_checkpoint_with_heads_loads_its_reader_unless_told_not_to(tmp_path):
    import torch
    src = tiny_checkpoint("twin", tmp_path / "cache")
    ckpt = tmp_path / "with-heads"
    shutil.copytree(src, ckpt)
    twin = json.loads((ckpt / "config.json").read_text())["twin"]
    grid = twin["image_size_px"] // twin["patch_px"]
    heads = LayoutHeads(twin["vision_width"], ["a bowl", "the gripper"], grid)
    with torch.no_grad():
        heads.box.bias.copy_(torch.tensor([0.0, 50.0, 0.0]))  # every patch: the bowl
        heads.extent.bias.fill_(0.25)
    heads.save(ckpt)
    p = load_policy(ckpt)
    lay = p.read_layout(frames(1)[0])
    assert lay.objects and all(n == "a bowl" for n, _ in lay.objects) and lay.gripper_px
    written, opening = p.written_steps(frames(1)[0])
    assert p.decode(written[ecot.VISIBLE]).startswith("a bowl [")
    assert p.decode(opening[ecot.GRIPPER]) == lay.gripper_prefix()
    assert load_policy(ckpt, layout_heads=False).read_layout is None
    assert load_policy(src).written_steps(frames(1)[0]) == ({}, {})


def test_the_encoder_and_the_heads_share_one_tower_pass_a_frame(tmp_path, monkeypatch):
    import torch

    from agent.reasoner.models import twin
    ckpt = tmp_path / "with-heads"
    shutil.copytree(tiny_checkpoint("twin", tmp_path / "cache"), ckpt)
    cfg = json.loads((ckpt / "config.json").read_text())["twin"]
    LayoutHeads(cfg["vision_width"], ["a bowl", "the gripper"],
                cfg["image_size_px"] // cfg["patch_px"]).save(ckpt)
    passes = []
    real = twin.preprocess
    monkeypatch.setattr(twin, "preprocess", lambda rgb, dtype: passes.append(1) or real(rgb, dtype))
    p = load_policy(ckpt)
    a, b = frames(2)
    emb = p.encoder(a)
    p.read_layout(a)
    assert len(passes) == 1
    p.read_layout(b)
    assert len(passes) == 2
    p.encoder(a)  # back to the first frame: its pass again
    p.read_layout(a.copy())  # the same pixels in a new array: that pass's output
    assert len(passes) == 3
    model = twin.TwinPolicy.load(ckpt, torch.float32)
    with torch.no_grad():
        direct = model.image_embeds(real(a, torch.float32))[0]
    assert torch.allclose(emb, direct, atol=1e-5)


@pytest.mark.parametrize("mode", ["ecot", "fast", "fast-async", "fast-exact"])
def test_one_point_checkpoint_takes_the_whole_gripper_step_from_the_heads(mode, policy):
    """A checkpoint trained on the gripper's place alone (`"gripper_points": 1`): the heads
    write GRIPPER POSITION whole, `[x, y]`, and no request is sent for it."""
    from dataclasses import replace
    one = replace(policy, gripper_points=1)
    eng = make_engine("transformers", one)
    sched = make_scheduler(mode, eng, SHORT)
    grip = one.tag_ids[ecot.GRIPPER][0]
    fs = frames(2)
    try:
        with spied(eng) as calls:
            ds = [sched.step(Observation(f, INSTRUCTION, t)) for t, f in enumerate(fs)]
            if hasattr(sched, "drain"):
                sched.drain()
        for f, d in zip(fs, ds):
            written, opening = one.written_steps(f)
            assert opening == {}
            assert one.decode(written[ecot.GRIPPER]) == _layout(f).gripper_text()
            assert dict(d.steps)[ecot.GRIPPER] == written[ecot.GRIPPER]
        assert not any(r.tag == ecot.GRIPPER or r.prompt_ids[-1] == grip
                       for c in calls for r in c)
    finally:
        sched.close()
        eng.close()


@pytest.mark.parametrize("mode", ["ecot", "ecot-5step", "fast", "fast-async", "fast-exact",
                                  "fast-tail", "fast-async-tail"])
def test_a_relation_head_opens_move_reasoning_in_every_mode(mode, policy, monkeypatch):
    """With a relation head (models/relation.py) MOVE REASONING starts with its opening for
    the SUBTASK its request follows, in every mode; the decoder goes on from it (no request
    ends at the bare tag). The head's reading is a stand-in here: the seam is under test."""
    from dataclasses import replace

    from agent.reasoner.models import relation
    seen = []

    def opening(head, layout, subtask, proprio):
        seen.append((subtask, proprio))
        return "The bowl is at the gripper,"

    monkeypatch.setattr(relation, "relation_opening", opening)
    rel = replace(policy, relate=relation.RelationHead())
    eng = make_engine("transformers", rel)
    sched = make_scheduler(mode, eng, SHORT)
    mr = rel.tag_ids[ecot.MOVE_REASONING][0]
    want = rel.content_ids("The bowl is at the gripper,")
    fs = frames(3)
    try:
        with spied(eng) as calls:
            ds = [sched.step(Observation(f, INSTRUCTION, t, proprio=(0.5, 0.0, 0.3, 1.0)))
                  for t, f in enumerate(fs)]
            if hasattr(sched, "drain"):
                sched.drain()
        for d in ds:
            assert dict(d.steps)[ecot.MOVE_REASONING][:len(want)] == want
        assert seen and all(p == (0.5, 0.0, 0.3, 1.0) for _, p in seen)
        assert not any(r.prompt_ids[-1] == mr for c in calls for r in c)
        for r in (r for c in calls for r in c if r.tag == ecot.MOVE_REASONING):
            assert list(r.prompt_ids[-len(want):]) == want
    finally:
        sched.close()
        eng.close()


def test_without_a_relation_head_move_reasoning_has_no_opening(policy):
    sched_engine = make_engine("transformers", policy)
    sched = make_scheduler("ecot", sched_engine, SHORT)
    mr = policy.tag_ids[ecot.MOVE_REASONING][0]
    try:
        with spied(sched_engine) as calls:
            sched.step(Observation(frames(1)[0], INSTRUCTION, 0))
        asked = [r for c in calls for r in c if r.tag == ecot.MOVE_REASONING]
        assert asked and all(r.prompt_ids[-1] == mr for r in asked)
    finally:
        sched.close()
        sched_engine.close()


@pytest.mark.parametrize("mode", ["ecot", "ecot-5step", "ecot-async", "fast", "fast-async",
                                  "fast-exact", "fast-tail", "fast-async-tail"])
def test_a_stage_head_writes_the_subtask_steps_in_every_mode(mode, policy, monkeypatch):
    """With a stage head (models/stage.py) SUBTASK REASONING and SUBTASK are written steps of
    every frame once the trace (or the cached one) holds a PLAN: no request for them, every
    prompt holds the head's text, and the relation head reads the SUBTASK its request's prompt
    holds (this frame's, also where the request is built on the cached trace). The heads'
    readings are stand-ins here (a new SUBTASK each frame; the relation's opening repeats the
    SUBTASK it was given): the seam is under test."""
    from dataclasses import replace

    from agent.reasoner.models import relation, stage
    plans, subtasks = [], []

    def steps(head, layout, plan_text, proprio, hold=None):
        plans.append(plan_text)
        return {ecot.SUBTASK_REASONING: "The gripper has reached the bowl.",
                ecot.SUBTASK: f"Grasp the bowl {len(plans)}."}

    def opening(head, layout, subtask, proprio):
        subtasks.append(subtask.strip())
        return f"The bowl is at the gripper, {subtask.strip()}"

    monkeypatch.setattr(stage, "stage_steps", steps)
    monkeypatch.setattr(relation, "relation_opening", opening)
    p = replace(policy, stage=stage.StageHead(), relate=relation.RelationHead())
    eng = make_engine("transformers", p)
    sched = make_scheduler(mode, eng, SHORT)
    reason = p.content_ids("The gripper has reached the bowl.")
    fs = frames(3)
    try:
        with spied(eng) as calls:
            ds = [sched.step(Observation(f, INSTRUCTION, t, proprio=(0.5, 0.0, 0.3, 1.0)))
                  for t, f in enumerate(fs)]
            if hasattr(sched, "drain"):
                sched.drain()
        texts = {p.decode(p.content_ids(f"Grasp the bowl {n}.")).strip()
                 for n in range(1, len(plans) + 1)}
        for d in ds:
            got = dict(d.steps)
            assert got[ecot.SUBTASK_REASONING] == reason
            assert p.decode(got[ecot.SUBTASK]).strip() in texts
            if mode == "fast-exact":  # no requests: the step's opening is its own SUBTASK's
                assert p.decode(got[ecot.MOVE_REASONING]).strip().startswith(
                    "The bowl is at the gripper, " + p.decode(got[ecot.SUBTASK]).strip())
        subtask_steps = (ecot.SUBTASK_REASONING, ecot.SUBTASK)
        written = [s for d in ds for s in d.stats if s.tag in subtask_steps]
        assert written and all(s.extra.get("written_by") == "stage head" for s in written)
        assert plans and subtasks and set(subtasks) <= texts
        asked = [r for c in calls for r in c]
        assert not any(r.tag in subtask_steps for r in asked)
        sub, mr = p.tag_ids[ecot.SUBTASK][0], p.tag_ids[ecot.MOVE_REASONING][0]
        for r in asked:  # a prompt past SUBTASK holds a head's text after its tag
            ids = list(r.prompt_ids)
            if sub not in ids:
                continue
            said = p.decode(ids[ids.index(sub) + 1:ids.index(mr) if mr in ids else None]).strip()
            assert said in texts
            if r.tag == ecot.MOVE_REASONING:  # its opening: the relation of that SUBTASK
                assert p.decode(ids[ids.index(mr) + 1:]).strip() == \
                    "The bowl is at the gripper, " + said
    finally:
        sched.close()
        eng.close()


@pytest.mark.parametrize("mode", ["ecot", "fast", "fast-async"])
def test_the_layout_memory_lists_a_hidden_cube_of_two_in_every_mode(mode, policy):
    """With `policy.layout_memory_frames` (build_reasoner sets the scheduler's LayoutMemory):
    frames 0-2 show two red cubes, frame 3 one; its trace lists both, the hidden one at its
    last box, and `reset` (a new episode) forgets them."""
    from dataclasses import replace
    from agent.reasoner.layoutmemory import LayoutMemory
    left, right = ("a red cube", (40, 120, 50, 130)), ("a red cube", (70, 120, 80, 130))
    reads = iter([(left, right)] * 3 + [(left,), (left,)])
    two = replace(policy, read_layout=lambda rgb: Layout(next(reads), (75, 40)))
    eng = make_engine("transformers", two)
    sched = make_scheduler(mode, eng, SHORT)
    sched.layout_memory = LayoutMemory(3)
    try:
        ds = [sched.step(Observation(f, INSTRUCTION, t)) for t, f in enumerate(frames(4))]
        if hasattr(sched, "drain"):
            sched.drain()
        listed = [ecot.parse_boxes(two.decode(dict(d.steps)[ecot.VISIBLE])) for d in ds]
        assert listed == [[left, right]] * 4
        assert sched.layout_memory.kept_objects == 1
        sched.reset()
        d = sched.step(Observation(frames(1)[0], INSTRUCTION, 0))
        assert ecot.parse_boxes(two.decode(dict(d.steps)[ecot.VISIBLE])) == [left]
    finally:
        sched.close()
        eng.close()

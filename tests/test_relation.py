"""The relation head (agent/reasoner/models/relation.py) and its fitting command
(agent/training/relation.py): its reading of the subtask and the boxes, its opening's text and
tokens, and a fit on a real recording that beats the labels' most common side."""

import json
import shutil
from argparse import Namespace

import numpy as np
import pytest

pytest.importorskip("torch")

from agent.reasoner import ecot  # noqa: E402
from agent.reasoner.models.heads import Layout  # noqa: E402
from agent.reasoner.models.relation import (FEATURES, RelationHead, features, find_box,  # noqa: E402
                                            fit_image_axes, pick_box, relation_opening,
                                            target_of)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Two expert episodes recorded for real, in a child process (MuJoCo's GL context and
    this process's torch threads are kept apart, as the reasoner and the twin are at run time)."""
    import subprocess
    import sys
    out = tmp_path_factory.mktemp("relation-demos")
    subprocess.run([sys.executable, "-m", "sim_twin.record", "--suite", "twin-goal",
                    "--episodes", "2", "--out", str(out), "--workers", "1", "--seed", "7",
                    "--width", "320", "--height", "240", "--no-progress"],
                   check=True, capture_output=True, timeout=240)
    return out


def test_the_subtasks_with_a_relation_name_their_object():
    assert target_of("Move to the red cube.") == ("red cube", False)
    assert target_of(" Move the red cube to the bowl.") == ("bowl", True)
    assert target_of("Move the green cube over the plate.") == ("plate", True)
    for other in ("Grasp the red cube.", "Lift the red cube.", "Release the red cube in the bowl.",
                  "Place the cube on the plate.", ""):
        assert target_of(other) is None


def test_the_box_is_found_by_its_name_with_the_article_and_the_nearer_of_two():
    objects = (("a bowl", (10, 10, 50, 50)), ("a red cube", (200, 100, 210, 110)),
               ("a red cube", (90, 100, 100, 110)))
    assert find_box(objects, "bowl", (0, 0)) == (10, 10, 50, 50)
    assert find_box(objects, "red cube", (80, 100)) == (90, 100, 100, 110)
    assert find_box(objects, "red cube", (220, 100)) == (200, 100, 210, 110)
    assert find_box(objects, "green cube", (0, 0)) is None


def test_every_twin_spatial_phrase_picks_the_cube_its_task_means():
    """The phrases of sim_twin's twin-spatial suite, on random layouts seen through the twin's
    camera: `pick_box`, through an affine fit of projected TCP positions, picks the box of the
    cube the task's own `select` picks."""
    from sim_twin.annotate import Camera, box_of
    from sim_twin.suites import SPATIAL
    rng = np.random.default_rng(0)
    camera = Camera((1.2, 0.0, 0.75), (0.45, 0.0, 0.22), 65.0, 640, 480)
    tcp = np.c_[rng.uniform(0.3, 0.7, 200), rng.uniform(-0.3, 0.3, 200),
                rng.uniform(0.02, 0.4, 200)]
    axes = fit_image_axes(camera.project(tcp), tcp)
    assert axes.shape == (2, 4)
    up = np.array([0.0, 0.0, 0.0, 1.0])
    for task in SPATIAL.tasks:
        phrase, decided = task.extra["target"], 0
        for _ in range(60):
            poses = {b: np.r_[rng.uniform(0.35, 0.65), rng.uniform(-0.25, 0.25), 0.02, up]
                     for b in ("red_cube", "red_cube_2", "bowl", "plate")}
            meant = task.select(poses)
            if meant is None:
                continue
            boxes = {b: box_of(b, p, camera) for b, p in poses.items()}
            names = {"red_cube": "a red cube", "red_cube_2": "a red cube", "bowl": "a bowl",
                     "plate": "a plate"}
            objects = tuple((names[b], box) for b, box in boxes.items())
            gripper = tuple(camera.project([[0.5, 0.0, 0.3]])[0])
            assert pick_box(objects, phrase, gripper, axes) == boxes[meant], (phrase, poses)
            decided += 1
        assert decided >= 10, phrase


def test_a_phrase_picks_no_box_it_cannot_tell():
    axes = np.array([[0.0, 160.0, 0.0, 128.0], [150.0, 0.0, -170.0, 97.0]])
    two = (("a red cube", (100, 100, 110, 110)), ("a red cube", (150, 100, 160, 110)))
    assert pick_box(two, "red cube on the left", (0, 0), axes) == (150, 100, 160, 110)
    assert pick_box(two, "red cube on the right", (0, 0), axes) == (100, 100, 110, 110)
    assert pick_box(two, "red cube on the left", (0, 0), None) is None  # no camera fit
    assert pick_box(two[:1], "red cube on the left", (0, 0), axes) is None  # one in view
    assert pick_box(two, "red cube next to the plate", (0, 0), axes) is None  # no plate
    assert pick_box(two, "red cube under the table", (0, 0), axes) is None  # not a phrase
    assert fit_image_axes(np.zeros((5, 2)), np.zeros((5, 3))) is None  # too few pairs
    assert fit_image_axes(np.ones((20, 2)), np.c_[np.ones(20), np.arange(20), np.ones(20)]) is None


def test_features_of_one_step_and_of_many_agree():
    one = features((90, 100, 100, 110), (80, 60), (0.5, -0.1, 0.3), True)
    assert one.shape == (len(FEATURES),) and one[-1] == 1.0
    assert one[FEATURES.index("dx")] == pytest.approx((95 - 80) / 64)
    many = features(np.array([[90, 100, 100, 110]] * 3), np.array([[80, 60]] * 3),
                    np.array([[0.5, -0.1, 0.3, 1.0]] * 3), np.ones(3))
    assert many.shape == (3, len(FEATURES)) and np.allclose(many, one)


def test_the_phrase_is_the_labellers():
    from sim_twin.annotate import _relation
    for delta, text in [((0.02, 0.02, -0.02), "in front of, to the left of and below"),
                        ((0.0, 0.0, 0.0), "at"), ((-0.02, -0.03, 0.0), "behind and to the right of"),
                        ((0.0, 0.0, 0.05), "above")]:
        assert _relation(np.array(delta)) == text
        sides = [0 if abs(d) <= 0.015 else int(np.sign(d)) for d in delta]
        assert ecot.relation_phrase(sides) == text


def test_the_opening_is_a_token_prefix_of_the_labelled_step():
    from agent.reasoner.tokenizer import build_tokenizer
    tok = build_tokenizer()
    head = RelationHead()
    lay = Layout((("a red cube", (90, 100, 100, 110)),), (80, 60))
    text = relation_opening(head, lay, "Move to the red cube.", (0.5, 0.0, 0.3, 1.0))
    assert text.startswith("The red cube is ") and text.endswith(" the gripper,")
    full = text + " so the arm should move forward left down."
    a = tok.encode(" " + text, add_special_tokens=False)
    b = tok.encode(" " + full, add_special_tokens=False)
    assert b[:len(a)] == a
    # No opening where the decoder has to write the step: another subtask, the target not
    # found, no gripper point, no arm state.
    assert relation_opening(head, lay, "Grasp the red cube.", (0.5, 0.0, 0.3, 1.0)) == ""
    assert relation_opening(head, lay, "Move to the bowl.", (0.5, 0.0, 0.3, 1.0)) == ""
    assert relation_opening(head, Layout(lay.objects, None), "Move to the red cube.",
                            (0.5, 0.0, 0.3, 1.0)) == ""
    assert relation_opening(head, lay, "Move to the red cube.", None) == ""


def test_a_fit_on_a_recording_beats_the_commonest_side_and_loads_with_the_policy(demos,
                                                                                tmp_path):
    from agent.reasoner.checkpoints import tiny_checkpoint
    from agent.reasoner.make_tiny import make_twin
    from agent.reasoner.models.heads import LayoutHeads
    from agent.reasoner.models.load import load_policy
    from agent.training.data import episode_files
    from agent.training.relation import examples, fit, run, scores
    ex = examples(episode_files(demos))
    assert len(ex["sides"]) > 50 and ex["box"].shape == (len(ex["sides"]), 4)
    head = fit(ex, steps=400, batch=128, lr=3e-3, noise_px=0.0, seed=0, progress=False)
    got = scores(head, ex)
    for a, axis in enumerate("xyz"):
        commonest = np.bincount(ex["sides"][:, a], minlength=3).max() / len(ex["sides"])
        assert got[axis]["accuracy"] > commonest or got[axis]["accuracy"] == 1.0, (axis, got)

    args = Namespace(data=str(demos), checkpoint="", steps=50, batch_size=64, lr=3e-3,
                     noise_px=2.0, val_episodes=1, seed=0, no_progress=True)
    blind = tmp_path / "blind"  # a policy without the arm's state: refused
    shutil.copytree(tiny_checkpoint("twin", tmp_path / "cache"), blind)
    ckpt = make_twin(tmp_path / "ckpt", proprio=True)
    for bad in (blind, ckpt):  # ... and one without layout heads
        args.checkpoint = str(bad)
        assert run(args) == 2
    for d in (blind, ckpt):
        cfg = json.loads((d / "config.json").read_text())["twin"]
        LayoutHeads(cfg["vision_width"], ["a bowl", "the gripper"],
                    cfg["image_size_px"] // cfg["patch_px"]).save(d)
    args.checkpoint = str(blind)
    assert run(args) == 2
    args.checkpoint, args.test = str(ckpt), str(demos)
    assert run(args) == 0
    meta = json.loads((ckpt / "config.json").read_text())["relation"]
    assert meta["features"] == list(FEATURES) and meta["val_examples"] > 0
    assert set(meta["val"]) == {"x", "y", "z"}
    assert meta["test"][str(demos)]["examples"] == len(ex["sides"])
    p = load_policy(ckpt)
    assert isinstance(p.relate, RelationHead)
    # The camera's fit is stored with the head: the twin's image x grows to the robot's left.
    axes = np.array(meta["image_from_tcp"])
    assert axes.shape == (2, 4) and np.allclose(p.relate.image_from_tcp, axes)
    assert axes[0, 1] > 10 * abs(axes[0, 0])
    assert load_policy(ckpt, layout_heads=False).relate is None
    meta_all = json.loads((ckpt / "config.json").read_text())
    meta_all["relation"]["hidden"] = 7
    (ckpt / "config.json").write_text(json.dumps(meta_all))
    with pytest.raises(ValueError, match="refit it"):
        load_policy(ckpt)


def test_boxes_heads_fits_on_the_layout_heads_reading_of_each_frame(demos, tmp_path):
    """`--boxes heads` (agent/training/heads_read.py): the examples' boxes and point are what
    the checkpoint's layout heads read off each recorded frame, cached per episode file; the
    sides stay the labels'."""
    import pyarrow.parquet as pq
    from agent.reasoner.make_tiny import make_twin
    from agent.reasoner.models.heads import LayoutHeads
    from agent.training.data import episode_files
    from agent.training.head_fit import recorded_steps
    from agent.training.heads_read import HeadsReader, with_layout
    from agent.training.relation import examples, run
    files = episode_files(demos)
    frames = len(pq.read_table(files[0], columns=["reasoning"]))

    class Fixed:  # one known layout on every frame: the bowl at the same box, the gripper left
        def of_file(self, path):
            n = len(pq.read_table(path, columns=["reasoning"]))
            return [Layout((("a bowl", (100, 100, 130, 130)),), (60, 115))] * n

    steps = list(recorded_steps(files[:1], Fixed()))
    assert len(steps) == frames
    assert all(t[ecot.VISIBLE] == "a bowl [100, 100, 130, 130]" and t[ecot.GRIPPER] == "[60, 115]"
               for t, _ in steps)
    labels = examples(files)
    heads = examples(files, None, Fixed())
    if len(heads["sides"]):  # every bowl step's box is the reader's, its sides the label's
        assert (heads["box"] == np.array([100, 100, 130, 130], np.float32)).all()
        assert (heads["grip"] == np.array([60, 115], np.float32)).all()
    assert len(heads["sides"]) <= len(labels["sides"])  # only the bowl's steps: one object seen
    assert with_layout({ecot.GRIPPER: "[1, 2, 3, 4]"}, Layout((), None))[ecot.GRIPPER] == ""

    ckpt = make_twin(tmp_path / "ckpt", proprio=True)
    with pytest.raises(ValueError, match="no layout heads"):
        HeadsReader(ckpt, tmp_path / "cache")
    cfg = json.loads((ckpt / "config.json").read_text())["twin"]
    LayoutHeads(cfg["vision_width"], ["a bowl", "a plate", "the gripper"],
                cfg["image_size_px"] // cfg["patch_px"]).save(ckpt)
    reader = HeadsReader(ckpt, tmp_path / "cache", progress=False)
    first = reader.of_file(files[0])
    assert len(first) == frames and reader.read_frames == frames
    assert all(isinstance(lay, Layout) for lay in first)
    again = HeadsReader(ckpt, tmp_path / "cache", progress=False)
    assert again.of_file(files[0]) == first and again.read_frames == 0  # from the cache
    args = Namespace(data=str(demos), checkpoint=str(ckpt), steps=20, batch_size=64, lr=3e-3,
                     noise_px=2.0, val_episodes=1, seed=0, no_progress=True, boxes="heads",
                     heads_cache=str(tmp_path / "cache"), test="")
    code = run(args)  # random heads may list no bowl anywhere: refused with the reason, or fitted
    if code == 0:
        assert json.loads((ckpt / "config.json").read_text())["relation"]["boxes"] == "heads"
    else:
        assert code == 2

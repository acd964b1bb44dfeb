"""The stage head (agent/reasoner/models/stage.py), the plan it reads (agent/reasoner/plan.py) and
its fitting command (agent/training/stage.py): the plan read back from every suite's task and
from recorded traces, the texts it writes against the labeller's, its features, and a fit on a
real two-stage recording that beats the commonest step and loads with the policy."""

import json
import shutil
from argparse import Namespace

import numpy as np
import pytest

pytest.importorskip("torch")

from agent.reasoner import ecot  # noqa: E402
from agent.reasoner.models.heads import Layout  # noqa: E402
from agent.reasoner.models.stage import (FEATURES, SLOTS, StageHead, StageInput,  # noqa: E402
                                         features, slot_mask, stage_input, stage_steps)
from agent.reasoner.plan import (MAX_STEPS, flat_index, locate, parse_plan,  # noqa: E402
                                 plan_steps, subtask_reason)

PLAN = ("1. Move to the red cube. 2. Grasp the red cube. 3. Move the red cube to the bowl. "
        "4. Release the red cube in the bowl. 5. Move to the blue cube. 6. Grasp the blue cube. "
        "7. Lift the blue cube.")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Two twin-long expert episodes recorded for real, in a child process (as in
    test_relation.py)."""
    import subprocess
    import sys
    out = tmp_path_factory.mktemp("stage-demos")
    subprocess.run([sys.executable, "-m", "sim_twin.record", "--suite", "twin-long",
                    "--episodes", "1", "--out", str(out), "--workers", "1", "--seed", "3",
                    "--width", "320", "--height", "240", "--no-progress"],
                   check=True, capture_output=True, timeout=600)
    return out


def test_the_plan_reads_back_into_its_stages():
    stages = parse_plan(PLAN)
    assert [(s.goal, s.obj, s.place) for s in stages] == [("in", "red cube", "bowl"),
                                                          ("lift", "blue cube", "")]
    assert flat_index(stages, "Grasp the blue cube.") == 5 and locate(stages, 5) == (1, 1)
    assert flat_index(stages, " Release the red cube in the bowl") == 3
    assert locate(stages, 3) == (0, 3)
    assert flat_index(stages, "Grasp the green cube.") is None
    with pytest.raises(IndexError):
        locate(stages, 7)
    spatial = parse_plan("1. Move to the red cube next to the plate. 2. Grasp the red cube next "
                         "to the plate. 3. Move the red cube next to the plate over the bowl. "
                         "4. Place the red cube next to the plate on the bowl.")
    assert [(s.goal, s.obj, s.place) for s in spatial] == [("on", "red cube next to the plate",
                                                            "bowl")]
    for bad in ("", "1. Grasp the red cube.", "1. Move to the red cube. 3. Grasp the red cube.",
                "1. Move to the red cube. 2. Grasp the green cube. 3. Lift the green cube.",
                "1. Move to the red cube. 2. Grasp the red cube.",
                "a red cube [1, 2, 3, 4]"):
        assert parse_plan(bad) is None, bad


def test_every_suites_tasks_plan_reads_back():
    from sim_twin.objects import spec
    from sim_twin.suites import SUITES
    for suite in SUITES.values():
        for task in suite.tasks:
            text, n = [], 0
            want = []
            for st in task.stages:
                place = spec(st.place).name() if st.place else ""
                obj = task.extra.get("target", "red cube") if st.object.startswith("@") \
                    else spec(st.object).name()  # a spatial phrase, or the OOD's leftmost cube
                steps = plan_steps(st.goal, obj, place)
                text += [f"{n + i + 1}. {s}." for i, s in enumerate(steps)]
                n += len(steps)
                want.append(({"stack": "on"}.get(st.goal, st.goal), obj, place))
            got = parse_plan(" ".join(text))
            assert got is not None and [(s.goal, s.obj, s.place) for s in got] == want, task.name


def test_the_head_writes_the_labellers_texts(demos):
    """On every recorded step the label's SUBTASK is a step of its PLAN and its SUBTASK
    REASONING is `subtask_reason` of that step: what the stage head writes for the slot."""
    from agent.training.data import episode_files
    from agent.training.head_fit import recorded_steps
    seen = set()
    for trace, _ in recorded_steps(episode_files(demos)):
        stages = parse_plan(trace[ecot.PLAN])
        assert stages is not None and len(stages) == 2
        index = flat_index(stages, trace[ecot.SUBTASK])
        assert index is not None
        s, k = locate(stages, index)
        st = stages[s]
        assert subtask_reason(st.goal, st.obj, st.place, k, s) == trace[ecot.SUBTASK_REASONING]
        seen.add((s, k))
    assert {(0, 0), (0, 1), (1, 0)} <= seen


def test_features_mask_and_the_written_steps():
    stages = parse_plan(PLAN)
    objects = (("a bowl", (20, 30, 60, 70)), ("a red cube", (90, 100, 100, 110)))
    x = stage_input(stages, objects, (80, 60), (0.5, 0.0, 0.3, 1.0))
    f = features(x)
    assert f.shape == (len(FEATURES),)
    assert f[FEATURES.index("s0_obj_seen")] == 1 and f[FEATURES.index("s0_place_seen")] == 1
    assert f[FEATURES.index("s1_obj_seen")] == 0  # no blue cube in view
    assert f[FEATURES.index("s0_obj_dx")] == pytest.approx((95 - 80) / 64)
    assert f[FEATURES.index("s1_goal_lift")] == 1 and f[FEATURES.index("gripper_open")] == 1
    mask = slot_mask(x.exists, x.goal).reshape(-1)
    assert mask.shape == (SLOTS,) and mask.tolist() == [True] * 4 + [True] * 3 + [False]
    batch = StageInput(*(np.stack([getattr(x, name)] * 3) for name in StageInput.__dataclass_fields__))
    many = features(batch)
    assert many.shape == (3, len(FEATURES)) and np.allclose(many, f)
    assert np.allclose(features(batch.take([0])), f[None])
    head = StageHead()
    lay = Layout(objects, (80, 60))
    written = stage_steps(head, lay, PLAN, (0.5, 0.0, 0.3, 1.0))
    s, k = divmod(head.slot(x), MAX_STEPS)
    assert mask[s * MAX_STEPS + k]
    st = stages[s]
    assert written == {ecot.SUBTASK_REASONING: subtask_reason(st.goal, st.obj, st.place, k, s),
                       ecot.SUBTASK: st.steps[k] + "."}
    # The decoder's where the head cannot read: not a twin plan, no gripper, no arm state.
    assert stage_steps(head, lay, "1. Grasp it.", (0.5, 0.0, 0.3, 1.0)) == {}
    assert stage_steps(head, Layout(objects, None), PLAN, (0.5, 0.0, 0.3, 1.0)) == {}
    assert stage_steps(head, lay, PLAN, None) == {}
    assert stage_steps(head, lay, PLAN, (0.5, 0.0, 0.3)) == {}


def test_a_fit_on_a_recording_beats_the_commonest_step_and_loads_with_the_policy(demos,
                                                                                 tmp_path):
    from agent.reasoner.make_tiny import make_twin
    from agent.reasoner.models.heads import LayoutHeads
    from agent.reasoner.models.load import load_policy
    from agent.training.data import episode_files
    from agent.training.stage import examples, fit, run, scores
    ex = examples(episode_files(demos))
    n = len(ex["slot"])
    assert n > 50 and ex["obj_box"].shape == (n, 2, 4) and ex["state"].shape == (n, 4)
    assert set(np.unique(ex["slot"])) >= {0, 1, 4}
    none = examples([])  # a directory without a twin plan: empty, but shaped to join the rest
    assert all(none[k].shape == (0, *ex[k].shape[1:]) for k in ex)
    head = fit(ex, steps=600, batch=128, lr=3e-3, noise_px=0.0, seed=0, progress=False)
    got = scores(head, ex)
    commonest = np.bincount(ex["slot"]).max() / n
    assert got["accuracy"] > commonest + 0.1, got
    # With every box left unseen in training the head has only the arm's state to go on.
    blind = fit(ex, steps=600, batch=128, lr=3e-3, noise_px=0.0, seed=0, progress=False,
                drop=0.999)
    assert scores(blind, ex)["accuracy"] < got["accuracy"]

    args = Namespace(data=str(demos), checkpoint="", steps=50, batch_size=64, lr=3e-3,
                     noise_px=2.0, val_episodes=0, seed=0, no_progress=True, test="")
    ckpt = make_twin(tmp_path / "ckpt", proprio=True)
    args.checkpoint = str(ckpt)
    assert run(args) == 2  # no layout heads: refused
    cfg = json.loads((ckpt / "config.json").read_text())["twin"]
    LayoutHeads(cfg["vision_width"], ["a bowl", "the gripper"],
                cfg["image_size_px"] // cfg["patch_px"]).save(ckpt)
    args.val_episodes = 1
    assert run(args) == 2  # one episode: none left to train on
    args.val_episodes, args.test, args.drop = 0, str(demos), 1.0
    assert run(args) == 2  # every object dropped: refused
    args.drop = 0.1
    assert run(args) == 0
    meta = json.loads((ckpt / "config.json").read_text())["stage"]
    assert meta["features"] == list(FEATURES) and meta["examples"] == n and meta["drop"] == 0.1
    assert meta["test"][str(demos)]["examples"] == n and "step_0" in meta["test"][str(demos)]
    p = load_policy(ckpt)
    assert isinstance(p.stage, StageHead) and p.stage.image_from_tcp.shape == (2, 4)
    assert load_policy(ckpt, layout_heads=False).stage is None
    copy = tmp_path / "copy"
    shutil.copytree(ckpt, copy)
    (copy / "stage.safetensors").unlink()
    with pytest.raises(ValueError, match="stage.safetensors is missing"):
        load_policy(copy)
    meta_all = json.loads((ckpt / "config.json").read_text())
    meta_all["stage"]["hidden"] = 7
    (ckpt / "config.json").write_text(json.dumps(meta_all))
    with pytest.raises(ValueError, match="refit it"):
        load_policy(ckpt)

"""`StageHold` (agent/reasoner/stagehold.py): the stage head's plan step kept across frames
until a new one has held for `confirm_steps` frames; and the seam, through the real schedulers
and `stage_steps`, with the head's picks scripted."""

import pytest

from agent.reasoner.plan import parse_plan
from agent.reasoner.stagehold import MAX_CONFIRM_STEPS, StageHold

PLAN = ("1. Move to the red cube. 2. Grasp the red cube. 3. Move the red cube to the bowl. "
        "4. Release the red cube in the bowl.")
STAGES = parse_plan(PLAN)


def run(hold, picks, stages=STAGES):
    return [hold.slot(stages, p) for p in picks]


def test_one_frame_takes_every_pick():
    picks = [0, 1, 0, 1, 2, 1, 3]
    assert run(StageHold(1), picks) == picks


def test_a_two_frame_cycle_is_held_at_its_first_step():
    hold = StageHold(2)
    assert run(hold, [0, 1, 0, 1, 0, 1, 0, 1]) == [0] * 8
    assert hold.held_frames == 4


def test_a_new_step_is_taken_on_its_nth_frame_in_a_row():
    assert run(StageHold(3), [0, 1, 1, 1, 1, 2, 2, 1, 2, 2, 2]) == \
        [0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 2]


def test_a_frame_back_on_the_held_step_restarts_the_count():
    assert run(StageHold(2), [1, 2, 1, 2, 2, 3]) == [1, 1, 1, 1, 2, 2]


def test_another_candidate_restarts_the_count():
    assert run(StageHold(2), [0, 1, 2, 1, 1]) == [0, 0, 0, 0, 1]


def test_the_same_plan_parsed_again_is_the_same_plan():
    hold = StageHold(2)
    assert [hold.slot(parse_plan(PLAN), p) for p in (0, 1, 0)] == [0, 0, 0]


def test_a_new_plan_and_reset_start_from_the_heads_pick():
    hold = StageHold(3)
    run(hold, [0, 0])
    lift = parse_plan("1. Move to the blue cube. 2. Grasp the blue cube. 3. Lift the blue cube.")
    assert hold.slot(lift, 2) == 2
    assert run(hold, [1, 1]) == [1, 1]   # back on the first plan: a new plan again
    assert run(hold, [0]) == [1]
    hold.reset()
    assert hold.held_frames == 0 and run(hold, [3, 0]) == [3, 3]


@pytest.mark.parametrize("n", [0, MAX_CONFIRM_STEPS + 1])
def test_out_of_range_is_refused(n):
    with pytest.raises(ValueError, match="confirm_steps"):
        StageHold(n)


def test_the_run_config_checks_its_range():
    from agent.config import PolicyConfig
    from agent.configload import ConfigError
    assert PolicyConfig().stage_confirm_steps == 1   # off unless asked for
    with pytest.raises(ConfigError, match="policy.stage_confirm_steps"):
        PolicyConfig(stage_confirm_steps=0)


@pytest.mark.parametrize("mode", ["ecot", "ecot-async", "fast", "fast-async", "fast-tail",
                                  "fast-async-tail"])
def test_schedulers_write_the_held_step_and_forget_it_at_reset(mode, tmp_path, monkeypatch):
    """The head's picks scripted as a two-frame cycle (approach, grasp); with a 2-frame hold
    every frame's SUBTASK stays at the approach, its reason with it, marked as held; at reset
    (a new episode) the next pick is taken at once. The real `stage_steps`, plan parsing and
    text; the head's features and scores are not under test."""
    pytest.importorskip("torch")
    from dataclasses import replace

    from agent.reasoner import ecot, plan
    from agent.reasoner.checkpoints import tiny_checkpoint
    from agent.reasoner.engines import make_engine
    from agent.reasoner.models import stage
    from agent.reasoner.models.heads import Layout
    from agent.reasoner.models.load import load_policy
    from agent.reasoner.schedulers import Observation, make_scheduler
    from test_reasoner_schedulers import INSTRUCTION, SHORT, frames

    picks = iter([0, 1, 0, 1, 1, 1])   # flat slots: stage 0, steps 0 / 1
    monkeypatch.setattr(stage, "parse_plan", lambda text: plan.parse_plan(PLAN))
    monkeypatch.setattr(stage, "stage_input", lambda *a: object())
    monkeypatch.setattr(stage.StageHead, "slot", lambda self, x: next(picks))
    p = load_policy(tiny_checkpoint("twin", tmp_path / "ckpt"))
    p.read_layout = lambda rgb: Layout((("a red cube", (100, 120, 110, 130)),), (105, 40))
    p = replace(p, stage=stage.StageHead())
    eng = make_engine("transformers", p)
    sched = make_scheduler(mode, eng, SHORT)
    sched.stage_hold = StageHold(2)
    move, grasp = "Move to the red cube.", "Grasp the red cube."

    def step(t, f):
        d = sched.step(Observation(f, INSTRUCTION, t, proprio=(0.5, 0.0, 0.3, 1.0)))
        if hasattr(sched, "drain"):
            sched.drain()
        by = {s.tag: s.extra.get("written_by") for s in d.stats}
        return p.decode(dict(d.steps)[ecot.SUBTASK]).strip(), by.get(ecot.SUBTASK)

    try:
        fs = frames(6)
        got = [step(t, f) for t, f in enumerate(fs[:4])]
        assert [s for s, _ in got] == [p.decode(p.content_ids(move)).strip()] * 4
        # fast-async's foreground steps report the action's stats only (fast-async-tail's the
        # tail's and the action's; the first, sequential step all of them); the trace's SUBTASK
        # above is the held one all the same.
        want = ["stage head", "stage head, held", "stage head", "stage head, held"]
        async_ = mode in ("fast-async", "fast-async-tail")
        assert [b for _, b in got if b] == (want[:1] if async_ else want)
        assert sched.stage_hold.held_frames == 2
        sched.reset()
        assert step(0, fs[4]) == (p.decode(p.content_ids(grasp)).strip(), "stage head")
    finally:
        sched.close()
        eng.close()


def test_the_run_config_reaches_the_scheduler(tmp_path):
    """policy.stage_confirm_steps -> ReasonerSpec -> the built reasoner's scheduler's hold."""
    pytest.importorskip("torch")
    from agent.config import load_config
    from agent.evaluation.plan import EvalSettings, Job, write_job_config
    from agent.reasoner.runtime import build_reasoner, spec_from_config
    cfg = load_config(write_job_config(Job("fast", "twin-object", "twin-object/cube_bowl", 1, 0),
                                       EvalSettings(checkpoint="tiny", stage_confirm_steps=3),
                                       tmp_path / "job"))
    spec = spec_from_config(cfg)
    assert spec.stage_confirm_steps == 3
    from dataclasses import replace
    r = build_reasoner(replace(spec, cache_dir=str(tmp_path / "cache")))
    try:
        assert r.scheduler.stage_hold.confirm_steps == 3
    finally:
        r.close()

"""The evaluation: plan, aggregation and report units, the ablation scheduler on the tiny
checkpoint, and one real closed-loop episode through the full agent (tiny random checkpoint: it
fails the task; the plumbing is what is tested)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_spread_runs_task_i_mod_n():
    from agent.evaluation.plan import spread
    assert spread(["a", "b", "c"], 7) == [("a", 3), ("b", 2), ("c", 2)]
    assert spread(["a", "b", "c"], 2) == [("a", 1), ("b", 1)]


def test_job_config_sets_the_evaluation_safety_and_own_ports(tmp_path):
    from agent.config import load_config
    from agent.evaluation.plan import EvalSettings, Job, write_job_config
    s = EvalSettings(checkpoint="tiny", action_ttl_s=1.2, stop_after_s=1.6)
    a = load_config(write_job_config(Job("ecot", "twin-object", "twin-object/cube_bowl", 2, 0),
                                     s, tmp_path / "a"))
    b = load_config(write_job_config(Job("fast", "twin-object", "twin-object/cube_bowl", 2, 0),
                                     s, tmp_path / "b"))
    assert a.safety.max_action_ttl_s == 1.2 and a.safety.stop_after_s == 1.6
    assert a.policy.action_ttl_s == 1.2 and a.policy.kind == "reasoner" and a.policy.mode == "ecot"
    assert a.episodes.count == 2 and a.twin.task == "twin-object/cube_bowl"
    assert a.camera.depth is False  # the twin policy reads color; depth would cost it CPU
    assert a.episodes.max_steps == 150 and a.episodes.max_duration_s == 300.0
    long = load_config(write_job_config(Job("ecot", "twin-long", "twin-long/x", 1, 0), s,
                                        tmp_path / "long"))
    assert long.episodes.max_steps == 300  # two stages
    assert a.policy.settle_s == 0.0  # the base config's, unless the evaluation sets it
    settled = load_config(write_job_config(Job("ecot", "twin-object", "twin-object/cube_bowl", 1, 0),
                                           EvalSettings(checkpoint="tiny", settle_s=0.2,
                                                        stage_confirm_steps=3,
                                                        layout_memory_frames=0,
                                                        hand_hold_steps=4, heads_shift_px=5),
                                           tmp_path / "settled"))
    assert settled.policy.settle_s == 0.2 and settled.policy.stage_confirm_steps == 3
    assert settled.policy.layout_memory_frames == 0 and settled.policy.hand_hold_steps == 4
    assert settled.policy.heads_shift_px == 5 and a.policy.heads_shift_px == 0
    # the base config's (configs/sim.yaml: the memory on, the hold off), unless overridden
    assert a.policy.stage_confirm_steps == 1 and a.policy.layout_memory_frames == 5
    assert a.policy.hand_hold_steps == 0
    assert a.bus.anchor != b.bus.anchor and a.arm.endpoint != b.arm.endpoint and a.robot != b.robot
    with pytest.raises(Exception):  # the safety layer's own checks still apply
        write_job_config(Job("ecot", "s", "twin-object/cube_bowl", 1, 0),
                         EvalSettings(action_ttl_s=1.5, stop_after_s=2.5), tmp_path / "c")


def test_the_ablation_reuses_table_1s_runs_of_the_same_mode_task_and_seed():
    """With Table 1 running `ecot` and `fast` on the ablation's suite, the ablation's 1/1 and Fast
    ECoT rows are those runs (not run twice); a row of another seed or suite still runs, and a
    reused result reaches the ablation's summary under its own label."""
    from agent.evaluation.ablation import ABLATION_ROWS
    from agent.evaluation.plan import EvalSettings, make_jobs, reuse_results, split_reused
    from agent.evaluation.report import summarize
    registry = {"twin-object": {"twin-object/a": "", "twin-object/b": ""},
                "twin-goal": {"twin-goal/c": ""}}
    s = EvalSettings(episodes=3)
    labels = {m: k for k, m in ABLATION_ROWS.items()}
    table1 = make_jobs(registry, ["twin-object", "twin-goal"], ["ecot", "fast"], s)
    ablation = make_jobs(registry, ["twin-object"], list(ABLATION_ROWS.values()), s, "ablation",
                         labels)
    run, reused = split_reused(table1, ablation)
    assert {j.mode for j in reused} == {"ecot", "fast"} and len(reused) == 4  # 2 tasks each
    assert {j.mode for j in run} == set(ABLATION_ROWS.values()) - {"ecot", "fast"}
    assert len(run) + len(reused) == len(ablation)
    other_seed = make_jobs(registry, ["twin-object"], ["ecot"], EvalSettings(episodes=3, seed=1),
                           "ablation", labels)
    assert split_reused(table1, other_seed) == (other_seed, [])
    results = [{**_result(j.mode, j.suite, [j.mode == "fast"] * j.episodes, [100]), "task": j.task}
               for j in table1]
    copied = reuse_results(results, reused)
    assert all(r["group"] == "ablation" and r["reused"] for r in copied)
    table4 = summarize(results + copied, "ablation")
    assert table4["fast"]["label"] == "Fast ECoT" and table4["fast"]["success_rate"] == 1.0
    assert table4["ecot"]["label"] == "1/1" and table4["ecot"]["suites"]["twin-object"] == \
        {"success_rate": 0.0, "episodes": 3}
    assert summarize(results + copied, "table1")["ecot"]["suites"]["twin-goal"]["episodes"] == 3
    from agent.evaluation.report import table4_md
    assert "`fast` (Table 1's runs)" in table4_md(table4, {})
    assert "`ecot-5step` (Table 1" not in table4_md(summarize(
        [_result("ecot-5step", "twin-object", [True], [300], "ablation")], "ablation"), {})


def test_suite_stages_match_the_twins_registry():
    """The evaluation's per-stage step budget knows the twin's multi-stage suites (the agent does
    not import sim_twin, so the table is its own)."""
    from agent.evaluation.plan import SUITE_STAGES
    from sim_twin.suites import SUITES
    for name, suite in SUITES.items():
        stages = {len(t.stages) for t in suite.tasks}
        assert stages == {SUITE_STAGES.get(name, 1)}, name


def _result(mode, suite, successes, ms, group="table1"):
    return {"mode": mode, "suite": suite, "task": f"{suite}/t", "group": group, "label": "",
            "episodes": [{"success": x} for x in successes],
            "steps": [{"ms": m} for m in ms], "error": None}


def test_summary_and_report(tmp_path):
    from agent.evaluation.report import summarize, write_report
    counted = _result("fast", "twin-goal", [False, True], [500])
    counted["episodes"][0].update(steps=100, actions_applied=60, actions_late=30)
    counted["episodes"][1].update(steps=50, actions_applied=50, actions_late=0)
    counted["follows_move"] = {"steps": 40, "followed": 30, "rate": 0.75}
    more = _result("fast", "twin-object", [True], [400, 600])
    more["follows_move"] = {"steps": 60, "followed": 60, "rate": 1.0}
    results = [_result("ecot", "twin-object", [True, False], [900, 1100]), counted,
               _result("ecot", "twin-goal", [True, True], [1000]),
               _result("ecot", "twin-ood", [False], [1000]), more]
    modes = summarize(results, "table1")
    assert modes["ecot"]["suites"]["twin-object"]["success_rate"] == 0.5
    assert modes["ecot"]["success_rate"] == pytest.approx(0.75)  # mean over main suites, no OOD
    assert modes["ecot"]["ood_success_rate"] == 0.0
    assert modes["ecot"]["latency_ms"] == {"mean": 1000.0, "std": pytest.approx(70.7, abs=0.1), "n": 4}
    af = {"ecot": {"mean": [0.5, 0.2, 0.0], "std": [0.1, 0.1, 0.0], "n": 3,
                   "tags": ["nothing", "TASK:", "PLAN:"]}}
    summary = {"modes": modes, "ablation": summarize([_result("ecot-5step", "twin-object", [True],
                                                              [300], "ablation")], "ablation"),
               "ablation_skipped": {"ecot-every-5-2": "not registered"}, "faithfulness": af}
    path = write_report(tmp_path, summary, {"ood": True, "ablation_suite": "twin-object"})
    text = path.read_text()
    assert "| ecot | 50 | 100 | 75 | 0 | 1000 ± 71 | – | – |" in text  # results without counts
    assert modes["fast"]["follows_move"] == {"steps": 100, "rate": 0.9}  # pooled over the steps
    assert modes["fast"]["actions"] == {"published": 150, "applied_rate": 0.7333,
                                        "late_rate": 0.2}
    assert "| fast | 100 | 50 | 75 | – | 500 ± 82 | 73 / 20 | 90 |" in text
    assert "| 5 | 1 | `ecot-5step` | 100 |" in text and "not run: not registered" in text
    assert (tmp_path / "table1.png").exists() and (tmp_path / "faithfulness.png").exists()
    assert json.loads((tmp_path / "summary.json").read_text())["modes"]["fast"]["success_rate"] == 0.75


def test_the_host_speed_figure_grows_with_the_work():
    from agent.evaluation.report import python_loop_ms
    small, large = python_loop_ms(20_000, 3), python_loop_ms(400_000, 3)
    assert 0 < small < large


def test_ablation_scheduler_refresh_pattern(tmp_path):
    pytest.importorskip("torch")
    from agent.reasoner.schedulers.periodic import PERIODIC as ABLATION_SCHEDULERS
    from agent.reasoner.runtime import ReasonerSpec, build_reasoner
    from agent.reasoner.schedulers.base import Observation
    r = build_reasoner(ReasonerSpec(model="tiny", cache_dir=str(tmp_path), mode="ecot"))
    try:
        sched = ABLATION_SCHEDULERS["ecot-every-5-2"](r.engine, r.scheduler.budget)
        rgb = np.zeros((224, 224, 3), np.uint8)
        fresh = []
        for t in range(6):
            d = sched.step(Observation(rgb, "put the red cube in the bowl", t))
            fresh.append((d.extra["high_level_fresh"], d.extra["low_level_fresh"]))
            assert len(d.action_ids) == 7
        assert fresh == [(True, True), (False, False), (False, True), (False, False),
                         (False, True), (True, False)]
        never = ABLATION_SCHEDULERS["ecot-every-inf-inf"](r.engine, r.scheduler.budget)
        d0 = never.step(Observation(rgb, "x", 0))
        d1 = never.step(Observation(rgb, "x", 1))
        assert d1.steps == d0.steps and len(d1.stats) == 1  # only the action was generated
    finally:
        r.close()


@pytest.mark.timeout(300)
def test_one_episode_through_the_full_agent(tmp_path):
    """`python -m agent.evaluation` on the tiny checkpoint: 1 episode, --json, report, AF."""
    pytest.importorskip("torch")
    from sim_twin.dataset import DatasetWriter, EpisodeData  # a 1-episode dataset for AF
    from tests.test_training import _jpeg
    from agent.reasoner import ecot
    demos = tmp_path / "demos"
    w = DatasetWriter(demos, "twin_demos", fps=5, width=64, height=48, tasks=["stack the cubes"])
    trace = ecot.format_trace([(t, "x") for t in ecot.BRIDGE_ORDER if t != ecot.ACTION])
    w.write(EpisodeData("twin-goal/stack", "stack the cubes", 0, [_jpeg(np.zeros((48, 64, 3), np.uint8))],
                        [_jpeg(np.zeros((224, 224, 3), np.uint8))], np.zeros((1, 7), np.float32),
                        np.zeros((1, 7), np.float32), np.zeros((1, 7), np.float32), [trace],
                        ["approach"], {}, {}))
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
               ECOT_CACHE_DIR=str(tmp_path / "cache"))
    out = subprocess.run(
        [sys.executable, "-m", "agent.evaluation", "--suites", "twin-object", "--modes",
         "fast-async", "--episodes", "1", "--checkpoint", "tiny", "--max-steps", "6",
         "--max-duration-s", "40",
         "--af-data", str(demos), "--af-episodes", "1", "--af-window", "1", "--af-modes", "ecot",
         "--report", str(tmp_path / "report"), "--json"],
        capture_output=True, text=True, timeout=280, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    m = summary["modes"]["fast-async"]
    assert m["suites"]["twin-object"]["episodes"] == 1 and m["errors"] == []
    assert m["success_rate"] is not None and m["latency_ms"]["n"] >= 1
    assert summary["faithfulness"]["ecot"]["n"] == 1
    assert (tmp_path / "report" / "REPORT.md").exists()
    assert summary["settings"]["python_loop_ms"] > 0
    assert "max_action_ttl_s 1.5 s (default 0.5)" in out.stderr
    # The budget is in policy steps: the episode ends at its 6th action, not at the wall cap.
    (result,) = (tmp_path / "report" / "jobs").glob("*/result.json")
    (episode,) = json.loads(result.read_text())["episodes"]
    assert episode["end_reason"] == "step limit" and 6 <= episode["steps"] <= 9
    # Read off the job's own MCAP (the random model's MOVE may name no motion: 0 steps).
    assert set(json.loads(result.read_text())["follows_move"]) == {"steps", "followed", "rate"}
    # Late: the steps that took longer than the 1.5 s TTL (the first one can, warming up; the
    # step's time leaves out the frame's age at its start, under ~0.2 s). The on-time ones are
    # applied, but for the last (cut by the end of the episode) or one captured before the arm.
    ms = [st["ms"] for st in json.loads(result.read_text())["steps"]]
    late, applied = episode["actions_late"], episode["actions_applied"]
    assert sum(m > 1500 for m in ms) <= late <= sum(m > 1300 for m in ms), (episode, ms)
    assert episode["steps"] - late - 2 <= applied <= episode["steps"] - late, (episode, ms)
    assert episode["duration_s"] < 20

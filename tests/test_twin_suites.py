"""The suites' registry (a smoke test per task), seeded episodes, the spatial rules, the OOD set,
the staged expert in closed loop (one task of each kind) and noise injection."""

import numpy as np
import pytest

from sim_twin.expert import Expert, ExpertParams
from sim_twin.objects import POOL, UNSEEN_COLOURS, spec
from sim_twin.rollout import (NOISE_KINDS, DescentParams, DriftParams, NoiseParams, Perturber,
                              StartParams, WideDescentParams, run_episode)
from sim_twin.scene import build_model
from sim_twin.services import parse_reset, twin_state
from sim_twin.sim import TwinSim
from sim_twin.suites import SUITES, TRAIN_SUITES, resolve_suites
from sim_twin.tasks import TASKS

SUITE_TASKS = sorted(n for n in TASKS if "/" in n)


@pytest.fixture(scope="module")
def model():
    return build_model(1000)


@pytest.fixture(scope="module")
def fast_model():
    """The recorder's physics rate (500 Hz): the closed-loop tests run twice as fast."""
    return build_model(500)


def test_four_training_suites_of_five_tasks_and_an_ood_set():
    assert TRAIN_SUITES == ("twin-spatial", "twin-object", "twin-goal", "twin-long")
    assert not SUITES["twin-ood"].train and len(resolve_suites("all")) == 4
    for suite in SUITES.values():
        assert len(suite.tasks) >= 5
        for task in suite.tasks:
            assert task.name.startswith(suite.name + "/") and TASKS[task.name] is task
            assert task.instruction and task.instruction == task.instruction.lower()
    assert "pick_place_cube" in TASKS
    assert all(len(t.stages) == 2 for t in SUITES["twin-long"].tasks)
    with pytest.raises(KeyError, match="twin-goal"):
        resolve_suites("twin-nope")


@pytest.mark.parametrize("name", SUITE_TASKS)
def test_every_suite_task_lays_out_a_reproducible_reachable_episode(model, name):
    task = TASKS[name]
    a, b, c = task.episode(11), task.episode(11), task.episode(12)
    assert all(np.array_equal(a.poses[k], b.poses[k]) for k in POOL)
    assert (a.camera_pos_m, a.light_scale, a.stages) == (b.camera_pos_m, b.light_scale, b.stages)
    assert not np.array_equal(a.poses[a.on_table[0]], c.poses[c.on_table[0]])
    assert a.camera_pos_m != c.camera_pos_m  # camera jitter, small
    assert np.max(np.abs(np.subtract(a.camera_pos_m, (1.2, 0.0, 0.75)))) <= 0.02
    assert 0.9 <= a.light_scale <= 1.1
    for s in a.stages:
        assert s.object in a.on_table and spec(s.object).movable
        assert s.goal == "lift" or s.place in a.on_table
    on = a.on_table
    for i, p in enumerate(on):  # inside the safety box, no two footprints overlapping
        x, y = a.poses[p][:2]
        assert 0.30 <= x <= 0.75 and -0.35 <= y <= 0.35
        for q in on[i + 1:]:
            assert np.hypot(*(a.poses[p][:2] - a.poses[q][:2])) > spec(p).footprint_m + spec(q).footprint_m
    sim = TwinSim(model, task, 11)
    sim.step(300)
    state = twin_state(sim)
    assert not state.success and state.task == name and state.info["stages"]
    for body in on:  # everything on the table stays there
        assert state.objects[body][2] > -0.01


@pytest.mark.parametrize("short,axis,larger", [("left_cube_bowl", 1, True),
                                               ("right_cube_bowl", 1, False),
                                               ("far_cube_plate", 0, True),
                                               ("near_cube_plate", 0, False)])
def test_spatial_targets_follow_the_layout(short, axis, larger):
    task = SUITES["twin-spatial"].task(short)
    for seed in range(8):
        ep = task.episode(seed)
        target = ep.stages[0].object
        other = "red_cube_2" if target == "red_cube" else "red_cube"
        diff = ep.poses[target][axis] - ep.poses[other][axis]
        assert (diff > 0.05) if larger else (diff < -0.05)


def test_goal_suite_shares_one_layout_per_seed():
    tasks = SUITES["twin-goal"].tasks
    first = tasks[0].episode(4)
    for task in tasks[1:]:
        ep = task.episode(4)
        assert all(np.array_equal(ep.poses[k], first.poses[k]) for k in POOL)


def test_ood_recolours_with_unseen_colours(model):
    task = TASKS["twin-ood/purple_cube_bowl"]
    sim = TwinSim(model, task, 3)
    geoms = np.flatnonzero(model.geom_bodyid == model.body("yellow_cube").id)
    assert np.allclose(model.geom_rgba[geoms[0]][:3], (0.55, 0.20, 0.70))
    assert sim.episode.names["yellow_cube"] == "purple cube"
    train = " ".join(t.instruction for n in TRAIN_SUITES for t in SUITES[n].tasks)
    assert not any(c in train for c in UNSEEN_COLOURS) and "bottle" not in train
    sim.reset(TASKS["pick_place_cube"], 3)  # the next episode gets the nominal colours back
    assert np.allclose(model.geom_rgba[geoms[0]][:3], (0.92, 0.82, 0.12))


def test_reset_takes_a_suite_task_id():
    task, seed, _ = parse_reset(b'{"seed": 2, "task": "twin-long/stack_then_bowl"}', "pick_place_cube")
    assert task == "twin-long/stack_then_bowl" and seed == 2


@pytest.mark.parametrize("name,seed,noise,sync", [("twin-object/bar_bowl", 1, False, False),
                                                  ("twin-goal/stack_blue_red", 2, True, False),
                                                  ("twin-long/bowl_then_lift", 3, False, False),
                                                  ("twin-goal/stack_blue_red", 2, True, True),
                                                  ("twin-long/bowl_then_lift", 3, False, True)])
def test_expert_solves_each_kind_of_task(fast_model, name, seed, noise, sync):
    """`sync`: the phase read from the state every step, as when it relabels a policy's
    rollout; on the expert's own path it must change nothing that matters."""
    sim = TwinSim(fast_model, TASKS[name], seed)
    result = run_episode(sim, Expert(), max_sim_s=40.0 * len(TASKS[name].stages),
                         noise=NoiseParams(start_probability=0.3) if noise else None, sync=sync)
    assert result.success, result
    assert result.refused == 0
    assert (result.perturbed_steps > 0) == noise


def test_noise_bursts_are_seeded_and_stay_in_free_space_phases():
    label = np.r_[0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    runs = []
    for _ in range(2):
        p = Perturber(NoiseParams(start_probability=0.5), seed=4)
        runs.append([p("approach", label) for _ in range(30)])
    assert all(np.array_equal(a, b) for a, b in zip(*runs))
    assert any(not np.array_equal(a, label) for a in runs[0])
    p = Perturber(NoiseParams(start_probability=1.0), seed=4)
    assert np.array_equal(p("grasp", label), label)
    off = p("approach", label) - label
    assert np.linalg.norm(off[:3]) == pytest.approx(0.015) and not off[3:].any()


def test_drift_holds_a_steady_offset_through_the_descent_and_the_carry():
    label = np.r_[0.0, 0.0, -0.01, 0.0, 0.0, 0.0, 1.0]
    p = Perturber(DriftParams(start_probability=1.0, burst_steps=(5, 5)), seed=3)
    offsets = [p("descend", label) - label for _ in range(5)]
    size = np.linalg.norm(offsets[0][:3])
    assert 0.004 <= size <= 0.012 and not offsets[0][3:].any()
    assert all(np.array_equal(o, offsets[0]) for o in offsets)  # one direction for the drift
    assert not np.array_equal(p("carry", label) - label, offsets[0])  # the next drift: a new one
    assert np.array_equal(p("grasp", label), label)  # never while the hand closes or opens
    assert np.array_equal(p("release", label), label)


@pytest.mark.parametrize("name,seed", [("twin-object/cube_bowl", 5),
                                       ("twin-long/stack_then_bowl", 6)])
def test_expert_recovers_from_drift(fast_model, name, seed):
    """Drift reads the phase from the state (its `sync`): the expert still solves the task."""
    sim = TwinSim(fast_model, TASKS[name], seed)
    result = run_episode(sim, Expert(), max_sim_s=40.0 * len(TASKS[name].stages),
                         noise=DriftParams(start_probability=0.2))
    assert result.success, result
    assert result.perturbed_steps >= 10


def test_a_start_push_begins_at_the_first_step_mostly_sideways_and_only_once():
    label = np.r_[0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    sizes, rises = [], []
    for seed in range(20):
        p = Perturber(StartParams(), seed=seed)
        offsets = [p("approach", label) - label for _ in range(40)]
        pushed = [o for o in offsets if o.any()]
        assert offsets[0].any() and 3 <= len(pushed) <= 8  # from the first step, one push
        assert all(np.array_equal(o, offsets[0]) for o in pushed)
        assert not any(o.any() for o in offsets[len(pushed):])  # then the expert alone
        sizes.append(np.linalg.norm(offsets[0][:3]))
        rises.append(abs(offsets[0][2]) / sizes[-1])
    assert 0.01 <= min(sizes) and max(sizes) <= 0.02
    assert np.mean(rises) < 0.35  # mostly sideways (vertical_scale 0.3)
    late = Perturber(StartParams(), seed=0)
    assert np.array_equal(late("grasp", label), label)  # not in the approach: no push at all
    assert not any((late("approach", label) - label).any() for _ in range(20))
    drift = Perturber(DriftParams(start_probability=0.0), seed=0)  # the others: only if drawn
    assert np.array_equal(drift("approach", label), label)


def test_expert_recovers_from_a_start_push(fast_model):
    sim = TwinSim(fast_model, TASKS["twin-spatial/left_cube_bowl"], 7)
    result = run_episode(sim, Expert(), max_sim_s=40.0, noise=StartParams())
    assert result.success, result
    assert 3 <= result.perturbed_steps <= 8


@pytest.mark.parametrize("params", [DescentParams(), WideDescentParams()],
                         ids=["descent", "descent-wide"])
def test_descent_pushes_are_sideways_and_only_in_the_descent(params):
    label = np.r_[0.0, 0.0, -0.02, 0.0, 0.0, 0.0, 1.0]
    low, high = params.magnitude_m
    for seed in range(20):
        p = Perturber(params, seed=seed)
        assert not any((p(phase, label) - label).any()
                       for phase in ("approach", "grasp", "lift", "carry") for _ in range(5))
        offsets = [p("descend", label) - label for _ in range(8)]
        pushed = [o for o in offsets if o.any()]
        assert pushed, seed  # 8 descent steps at 0.5 a step: a push began
        for o in pushed:
            assert o[2] == 0.0 and low <= np.linalg.norm(o[:3]) <= high  # sideways only
            assert not o[3:].any()


@pytest.mark.parametrize("params,off_m", [(DescentParams(), None), (WideDescentParams(), 0.03)],
                         ids=["descent", "descent-wide"])
def test_expert_recovers_from_descent_pushes_low_and_off_the_object(fast_model, params, off_m):
    """The pushes leave the hand below the hover point and off the object (the states a
    policy that descends too early gets into), and the expert still grasps and solves it.
    The wide pushes leave it further off: over 3 cm (the plain ones: ~2 cm on this layout)."""
    from sim_twin.annotate import RELATION_M
    sim = TwinSim(fast_model, TASKS["twin-object/cube_bowl"], 5)
    body, off_low = sim.episode.stages[0].object, []

    def observe(step, state, label, executed):
        ee, obj = np.asarray(state.ee_pose[:3]), np.asarray(state.objects[body][:3])
        if ee[2] < obj[2] + 0.08:  # 2 cm under the hover point (ExpertParams.hover_m, 0.10)
            off_low.append(float(np.linalg.norm(ee[:2] - obj[:2])))
    result = run_episode(sim, Expert(), max_sim_s=40.0, noise=params, observer=observe)
    assert result.success, result
    assert result.perturbed_steps >= 2
    assert max(off_low) > (off_m or RELATION_M)  # low and off it by more than a side's threshold


def test_a_down_first_expert_crosses_the_hover_height_off_the_object_and_solves(fast_model):
    """Down first, the approach's first labels go straight down, and the hand is at the hover
    height well off the object (labels going sideways there): states the straight-line
    expert never shows on this layout."""
    far_at_hover, first_label = {}, {}
    for down_first in (False, True):
        sim = TwinSim(fast_model, TASKS["twin-spatial/left_cube_bowl"], 7)
        body, labels, far = sim.episode.stages[0].object, [], []

        def observe(step, state, label, executed):
            ee, obj = np.asarray(state.ee_pose[:3]), np.asarray(state.objects[body][:3])
            labels.append(label)
            if ee[2] < obj[2] + 0.12 and np.linalg.norm(ee[:2] - obj[:2]) > 0.05:
                far.append(np.linalg.norm(label[:2]))
        expert = Expert(ExpertParams(turn=False, down_first=down_first))
        result = run_episode(sim, expert, max_sim_s=40.0, observer=observe)
        assert result.success, (down_first, result)
        far_at_hover[down_first], first_label[down_first] = far, labels[0]
    assert not far_at_hover[False]
    assert len(far_at_hover[True]) >= 5 and np.median(far_at_hover[True]) > 0.01  # sideways
    down = first_label[True]
    assert np.linalg.norm(down[:2]) < 1e-6 and down[2] < 0  # straight down first


def test_the_cli_offers_every_noise_kind():
    import argparse
    from agent.commands.twin_cmd import add_noise_kind_argument
    parser = argparse.ArgumentParser()
    add_noise_kind_argument(parser)
    choices = next(a.choices for a in parser._actions if a.dest == "noise_kind")
    assert set(choices) == set(NOISE_KINDS)

"""Tasks, the scripted expert in closed loop (in process, no bus) and the expert worker's
decisions."""

import time
from dataclasses import replace

import numpy as np
import pytest

from agent.bus.messages import Frame, Instruction
from sim_twin.expert import Expert, ExpertParams, grasp_yaw
from sim_twin.expert_worker import ExpertPolicy
from sim_twin.rollout import run_episode
from sim_twin.scene import build_model
from sim_twin.services import parse_reset, twin_state
from sim_twin.sim import TwinSim
from sim_twin.tasks import LEGACY_TASKS, TASKS, get_task


@pytest.fixture(scope="module")
def model():
    return build_model(1000)


@pytest.mark.parametrize("name", sorted(LEGACY_TASKS))  # suite tasks: test_twin_suites.py
def test_every_legacy_task_lays_out_reproducibly_and_starts_unsolved(model, name):
    task = TASKS[name]
    a, b = task.layout(5), task.layout(5)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(task.layout(6)[task.object], a[task.object])
    sim = TwinSim(model, task, 5)
    sim.step(200)
    state = twin_state(sim)
    assert not state.success and state.task == name
    for body in sim.episode.on_table:  # inside the safety workspace's x/y box
        pose = state.objects[body]
        assert 0.25 <= pose[0] <= 0.80 and -0.40 <= pose[1] <= 0.40


def test_unknown_task_names_the_known_ones():
    with pytest.raises(KeyError, match="pick_place_cube"):
        get_task("stack")


@pytest.mark.parametrize("seed", [0, 7, 21])
def test_expert_solves_pick_place_cube_in_closed_loop(model, seed):
    sim = TwinSim(model, TASKS["pick_place_cube"], seed)
    result = run_episode(sim, Expert(), max_sim_s=30.0)
    assert result.success, result
    assert result.refused == 0


def test_expert_solves_the_green_variant(model):
    sim = TwinSim(model, TASKS["pick_place_green"], 3)
    assert run_episode(sim, Expert(), max_sim_s=30.0).success


def test_the_agents_timing_applies_each_action_late_and_spaces_the_frames(model):
    """AgentTiming: the action is applied `latency_s` after its frame (the arm has not moved on
    it by the next frame when that comes first), frames come `latency_s + settle_s` apart (or a
    policy period, whichever is longer), and the step budget is kept whatever the timing."""
    from sim_twin.rollout import AgentTiming
    runs = {}
    for timing in (AgentTiming(), AgentTiming(latency_s=0.3), AgentTiming(0.3, 0.2),
                   AgentTiming(settle_s=0.1)):
        sim, seen = TwinSim(model, TASKS["pick_place_cube"], 1), []
        result = run_episode(sim, Expert(), max_sim_s=1.0, timing=timing,
                             actor=lambda step, state, label: np.r_[0.02, 0, 0, 0, 0, 0, 1.0],
                             observer=lambda step, state, label, executed: seen.append(
                                 (sim.data.time, state.ee_pose[0])))
        assert not result.success and result.policy_steps == 5 and len(seen) == 5
        times, xs = np.array(seen).T
        runs[timing] = np.diff(times), xs - xs[0]
    gaps, moved = runs[AgentTiming()]
    assert gaps == pytest.approx(0.2) and moved[1] > 0.003  # on its tick: moving by the next
    gaps, moved = runs[AgentTiming(latency_s=0.3)]
    assert gaps == pytest.approx(0.3) and abs(moved[1]) < 0.001 and moved[3] > 0.02
    assert runs[AgentTiming(0.3, 0.2)][0] == pytest.approx(0.5)
    assert runs[AgentTiming(settle_s=0.1)][0] == pytest.approx(0.2)  # within a policy period
    for bad, words in (({"latency_s": 2.5}, "--policy-latency-s 2.5"),
                       ({"settle_s": -0.1}, "--policy-settle-s -0.1")):
        with pytest.raises(ValueError, match=words):
            AgentTiming(**bad)


def test_grasp_yaw_folds_to_a_quarter_turn():
    assert grasp_yaw(0.0) == pytest.approx(0.0)
    assert grasp_yaw(np.pi / 2 + 0.1) == pytest.approx(0.1)
    assert abs(grasp_yaw(-1.3)) <= np.pi / 4


def test_the_expert_that_never_turns_still_solves_and_keeps_its_yaw(model):
    """ExpertParams(turn=False): the hand keeps the ready pose's yaw (no rotation asked for on
    any step) and the grasp still holds; the turning expert does turn on the same layout."""
    rotations = {}
    for turn in (True, False):
        sim, seen = TwinSim(model, TASKS["pick_place_cube"], 4), []
        result = run_episode(sim, Expert(ExpertParams(turn=turn)), max_sim_s=30.0,
                             observer=lambda step, state, label, executed: seen.append(label))
        assert result.success, turn
        rotations[turn] = np.abs(np.array(seen)[:, 3:6]).max()
    assert rotations[True] > 0.05 and rotations[False] < 0.02


def test_the_hand_closes_on_the_step_the_expert_reaches_the_object(model):
    """No step is recorded in `grasp` with the hand still open, nor in `release` still closed:
    the step that reaches the object closes it (a policy at the object would otherwise see
    both labels for the same picture)."""
    sim, expert, seen = TwinSim(model, TASKS["pick_place_cube"], 2), Expert(), []
    result = run_episode(sim, expert, max_sim_s=30.0,
                         observer=lambda step, state, label, executed:
                         seen.append((expert.phase, label[6])))
    assert result.success
    phases = [ph for ph, _ in seen]
    assert "grasp" in phases and "release" in phases
    assert all(g == 0.0 for ph, g in seen if ph == "grasp")
    assert all(g == 1.0 for ph, g in seen if ph == "release")
    first = phases.index("grasp")
    assert seen[first - 1] == ("descend", 1.0)  # open until the step that reaches it


def test_expert_actions_are_bounded(model):
    sim = TwinSim(model, TASKS["pick_place_cube"], 2)
    action = Expert().act(twin_state(sim))
    assert action.shape == (7,) and np.linalg.norm(action[:3]) <= 0.03 + 1e-9
    assert action[6] == 1.0


def test_policy_waits_for_an_instruction_and_its_episode(model):
    sim = TwinSim(model, TASKS["pick_place_cube"], 2, )
    sim.reset(TASKS["pick_place_cube"], 2, "ep-1")
    state = twin_state(sim)
    policy = ExpertPolicy(ttl_s=0.5)
    frame = Frame(seq=9, camera="front", t_capture_mono_ns=time.monotonic_ns(),
                  t_capture_wall_ns=time.time_ns(), width=4, height=4, encoding="rgb8", data=b"")
    assert policy.decide(None, state, frame) is None
    other = Instruction(seq=1, episode_id="ep-0", text="put the red cube in the bowl",
                        t_wall_ns=time.time_ns())
    assert policy.decide(other, state, frame) is None  # the twin is in another episode
    mine = Instruction(seq=2, episode_id="ep-1", text="put the red cube in the bowl",
                       t_wall_ns=time.time_ns())
    action = policy.decide(mine, state, frame)
    assert action.source == "expert" and action.episode_id == "ep-1" and action.frame_seq == 9
    assert action.t_capture_mono_ns == frame.t_capture_mono_ns and action.ttl_s == 0.5
    assert len(action.delta) == 7


@pytest.mark.parametrize("payload,error", [
    (b'{"episode_id":"e","seed":3}', None),
    (b'{"episode_id":"e","seed":3,"task":"pick_place_green"}', None),
    (b'{"episode_id":"e","seed":"3"}', "seed"),
    (b'{"episode_id":"e","seed":3,"task":"nope"}', "unknown task"),
    (b'{"episode_id":"e","seed":3,"colour":1}', "unknown fields"),
])
def test_reset_requests(payload, error):
    if error is None:
        task, seed, episode = parse_reset(payload, "pick_place_cube")
        assert seed == 3 and episode == "e" and task in TASKS
    else:
        with pytest.raises(ValueError, match=error):
            parse_reset(payload, "pick_place_cube")


def test_a_relabelling_expert_follows_an_arm_that_skips_its_hover_point(model):
    """DAgger: a driver that comes down to 3 cm over the cube (never the labeller's 10 cm
    hover point) grasps and places it; the labeller reads its phase from the state each step
    (`Expert.sync`), so while the cube is in the hand it labels the hand closed and carries,
    instead of "open, up to the hover point" from a stale `approach`."""
    sim = TwinSim(model, TASKS["pick_place_cube"], 3)
    driver, labeller = Expert(ExpertParams(hover_m=0.03, turn=False)), Expert(ExpertParams(turn=False))
    driver.reset()
    seen = []

    def drive(step, state, label):
        held = state.info["held"][state.info["object"]]
        seen.append((held, labeller.phase, label[6]))
        return driver.act(state)

    result = run_episode(sim, labeller, max_sim_s=30.0, actor=drive)
    assert result.success
    held_steps = [(ph, g) for held, ph, g in seen if held]
    assert len(held_steps) > 5
    assert {ph for ph, _ in held_steps} <= {"grasp", "lift", "carry", "lower", "release"}
    assert {"lift", "carry", "lower"} <= {ph for ph, _ in held_steps}
    assert all(g == (1.0 if ph == "release" else 0.0) for ph, g in held_steps)


def test_sync_reads_drops_and_placements_from_the_state(model):
    sim = TwinSim(model, TASKS["pick_place_cube"], 3)
    state = twin_state(sim)
    cube = state.info["object"]
    assert state.info["held"][cube] is False and state.info["stages_done"] == [False]

    def with_info(**kw):
        return replace(state, info={**state.info, **kw})

    expert = Expert()
    expert.sync(state)
    assert expert.phase == "approach"  # the ready pose: nothing to read
    expert.sync(with_info(held={**state.info["held"], cube: True}))
    assert expert.phase == "carry"  # held, high up: carry it (the ready pose is above the lift)
    expert.sync(state)
    assert expert.phase == "approach" and expert.attempts == 1  # dropped: go back for it
    expert.sync(with_info(stages_done=[True]))
    assert expert.phase == "done"
    legacy = Expert()
    legacy.phase = "carry"
    legacy.sync(replace(state, info={k: v for k, v in state.info.items() if k != "held"}))
    assert legacy.phase == "carry"  # states without the keys: left alone


@pytest.mark.parametrize("side_m,under_hover_m,phase", [
    (0.008, 0.01, "descend"),  # just under the hover point, over it: down
    (0.03, 0.01, "approach"),  # just under it, 3 cm off: back up to the hover point
    (0.03, 0.05, "descend"),  # well under it, 3 cm off: on down to it, as a pushed descent
    (0.07, 0.05, "approach"),  # well under it, 7 cm off: back up
    (0.008, -0.02, "approach")])  # above the hover point: the approach goes on
def test_sync_reads_an_arm_under_the_hover_point_near_the_object_as_descending(
        model, side_m, under_hover_m, phase):
    sim = TwinSim(model, TASKS["pick_place_cube"], 3)
    state = twin_state(sim)
    expert = Expert()
    obj = np.asarray(state.objects[state.info["object"]][:3], float)
    tcp = obj + [0.0, side_m, expert.params.hover_m - under_hover_m]
    expert.sync(replace(state, ee_pose=tuple(np.r_[tcp, state.ee_pose[3:]])))
    assert expert.phase == phase


@pytest.mark.parametrize("away_m,phase,stage", [
    (0.0, "retreat", 0),  # over the release point, on the way up: the retreat goes on
    (0.03, "retreat", 0),  # drifted a little: still backing away
    (0.12, "approach", 1)])  # gone on towards the next object: the next stage
def test_sync_ends_a_retreat_the_arm_has_left(model, away_m, phase, stage):
    """After a placed first stage, a policy's arm that goes on to the second object without
    the expert's climb to the retreat point is in the second stage's approach, not still
    "released, backing away" (the retreat point is never reached)."""
    sim = TwinSim(model, TASKS["twin-long/blue_plate_yellow_bowl"], 1)
    state = twin_state(sim)
    place = state.info["stages"][0][2]
    expert = Expert()
    expert.phase = "retreat"
    tcp = np.asarray(state.objects[place][:3], float) + [0.0, away_m, 0.12]
    expert.sync(replace(state, ee_pose=tuple(np.r_[tcp, state.ee_pose[3:]]),
                        info={**state.info, "stages_done": [True, False]}))
    assert (expert.phase, expert.stage) == (phase, stage)


def test_sync_lifts_rather_than_carries_in_a_lift_stage(model):
    """A lift stage has no place to carry to: held up high it stays in `lift` (which ends the
    stage) and its action is finite."""
    sim = TwinSim(model, TASKS["twin-goal/lift_green"], 1)
    state = twin_state(sim)
    body = state.info["stages"][0][0]
    expert = Expert()
    expert.sync(replace(state, info={**state.info, "held": {**state.info["held"], body: True}}))
    assert expert.phase == "lift"
    assert np.isfinite(expert.act(state)).all()


@pytest.mark.parametrize("grasp_xy_m,side_m,closes", [
    (0.0, 0.004, True),     # within the 8 mm waypoint check: closes, as always
    (0.0, 0.012, False),    # 1.2 cm off: goes on to the centre
    (0.015, 0.012, True),   # ... unless grasp_xy_m allows it: the fingers hold it from there
    (0.015, 0.02, False)])  # 2 cm off is outside 1.5 cm
def test_grasp_xy_m_closes_the_hand_beside_the_centre_at_its_height(
        model, grasp_xy_m, side_m, closes):
    sim = TwinSim(model, TASKS["pick_place_cube"], 3)
    state = twin_state(sim)
    expert = Expert(ExpertParams(turn=False, grasp_xy_m=grasp_xy_m))
    expert.phase = "descend"
    obj = np.asarray(state.objects[state.info["object"]][:3], float)
    at = replace(state, ee_pose=tuple(np.r_[obj + [side_m, 0.0, 0.002], state.ee_pose[3:]]))
    action = expert.act(at)
    assert bool(action[6] == 0.0) is closes
    assert expert.phase == ("grasp" if closes else "descend")
    high = replace(state, ee_pose=tuple(np.r_[obj + [0.004, 0.0, 0.02], state.ee_pose[3:]]))
    expert.phase = "descend"
    assert expert.act(high)[6] == 1.0  # over it but 2 cm up: still descending, open


def test_grasp_xy_m_beyond_what_the_fingers_hold_is_refused():
    from sim_twin.expert import check_grasp_xy
    check_grasp_xy(0.015)
    with pytest.raises(ValueError, match="--grasp-xy-m 0.05"):
        check_grasp_xy(0.05)

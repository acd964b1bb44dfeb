"""The demonstration recorder end to end: a small dataset recorded for real (MuJoCo, rendering,
labels), loaded back into arrays of the right shapes with reasoning that parses into every ECoT
tag (the reasoner's parser); the labels' primitives and projections; the reasoning statistics;
and a recorder killed mid-run that loses no completed episode."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch._dynamo  # noqa: F401  before any EGL context: its import of triton crashes after one

from agent.reasoner import ecot
from sim_twin import dataset
from sim_twin.annotate import Camera, describe_move, move_vector
from sim_twin.reasoning_stats import reasoning_stats, update_ratio

W, H = 320, 240  # a small camera keeps the test fast; the shapes follow it
LABEL_TAGS = [t for t in ecot.BRIDGE_ORDER if t != ecot.ACTION]
MOVE_WORDS = {"move", "forward", "backward", "left", "right", "up", "down", "tilt", "rotate",
              "clockwise", "counterclockwise", "close", "open", "gripper", "stop"}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from sim_twin.record import record
    from sim_twin.serve import choose_gl
    choose_gl()
    out = tmp_path_factory.mktemp("demos")
    report = record("twin-goal", 2, str(out), workers=1, width=W, height=H, noise_fraction=0.5,
                    seed0=5, progress=False)
    assert report["episodes_written"] == 2 and not report["skipped"]
    return out


def test_dataset_loads_back_into_arrays_with_parseable_reasoning(demos):
    info = json.loads((demos / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["fps"] == 5.0 and info["total_episodes"] == 2
    assert info["features"]["observation.images.front"]["shape"] == [H, W, 3]
    for index in range(2):
        ep = dataset.load_episode(demos, index)
        n = len(ep["action"])
        assert n > 20
        assert ep["images"].shape == (n, H, W, 3) and ep["images"].dtype == np.uint8
        assert ep["images_224"].shape == (n, 224, 224, 3)
        assert ep["state"].shape == (n, 7) and ep["action"].shape == (n, 7)
        assert np.all(np.abs(ep["action_normalized"][:, :6]) <= 1.0)
        assert set(np.unique(ep["action"][:, 6])) <= {0.0, 1.0}  # gripper: 1 open, not rescaled
        assert len(ep["reasoning"]) == n
        for text in ep["reasoning"]:
            trace = ecot.parse_trace(text)
            assert list(trace.tags) == LABEL_TAGS and all(trace.get(t) for t in LABEL_TAGS)
            boxes = ecot.parse_boxes(trace.get(ecot.VISIBLE))
            assert len(boxes) >= 3 and all(0 <= v <= 255 for _, b in boxes for v in b)
            assert all(b[0] <= b[2] and b[1] <= b[3] for _, b in boxes)
            points = ecot.parse_gripper(trace.get(ecot.GRIPPER))
            assert len(points) == 5 and all(0 <= v <= 255 for p in points for v in p)
            assert set(trace.get(ecot.MOVE).replace(",", " ").split()) <= MOVE_WORDS
            assert trace.get(ecot.PLAN).startswith("1. ")
        assert ecot.parse_trace(ep["reasoning"][0]).get(ecot.TASK) == \
            ep["instruction"][0].upper() + ep["instruction"][1:] + "."


def test_statistics_files_follow_openvla_and_lerobot(demos):
    stats = json.loads((demos / "dataset_statistics.json").read_text())
    s = stats["twin_demos"]
    assert set(s["action"]) == {"mean", "std", "max", "min", "q01", "q99", "mask"}
    assert s["action"]["mask"] == [True] * 6 + [False] and len(s["proprio"]["q99"]) == 7
    lines = (demos / "meta" / "episodes.jsonl").read_text().splitlines()
    assert s["num_trajectories"] == len(lines) == 2
    assert s["num_transitions"] == sum(json.loads(line)["length"] for line in lines)
    from agent.reasoner.actions import load_stats  # the reasoner reads it as is
    assert load_stats(demos / "dataset_statistics.json").q99.shape == (7,)


def test_high_level_tags_change_far_less_than_low_level_ones(demos):
    out = reasoning_stats(dataset.load_reasoning(demos))["tags"]
    for high in ("TASK", "PLAN"):
        for low in ("MOVE", "GRIPPER POSITION"):
            assert out[high]["update_ratio_mean"] < 0.5 * out[low]["update_ratio_mean"]
    assert out["GRIPPER POSITION"]["tokens_mean"] == 10  # whitespace: ten numbers
    assert update_ratio([1, 2, 3, 4], [1, 2, 3, 4]) == 0.0 and update_ratio([1, 2], [3, 4]) == 1.0


def test_move_primitives_are_ecots():
    assert describe_move([1, 1, -1, 0, 0, 0, 0]) == "move forward left down"
    assert describe_move([0, -1, 0, 0, 0, -1, -1]) == "move right, rotate clockwise, close gripper"
    assert describe_move([0, 0, 0, 0, 1, 0, 0]) == "tilt up"
    assert describe_move([0] * 7) == "stop"
    labels = np.zeros((4, 7))
    labels[:, 2], labels[:, 6] = -0.03, 1.0
    assert list(move_vector(labels, 0)) == [0, 0, -1, 0, 0, 0, 0]
    labels[2, 6] = 0.0  # the hand is told to close within the window
    assert move_vector(labels, 0)[6] == -1


def test_step_hand_labels_name_the_hand_only_where_the_action_changes_it():
    """`step_hand` (the recorder's --step-hand-labels): "close gripper" only on the step whose
    own action closes, and "open gripper" only where it opens; ECoT's window names the close
    from two steps before it (the pairing of "close gripper" with an open hand)."""
    labels = np.zeros((8, 7))
    labels[:, 2] = -0.03
    labels[:, 6] = [1, 1, 1, 0, 0, 0, 1, 1]  # closes at step 3, opens at step 6
    window = [move_vector(labels, t)[6] for t in range(8)]
    step = [move_vector(labels, t, step_hand=True)[6] for t in range(8)]
    assert window == [0, -1, -1, -1, 1, 1, 1, 0]
    assert step == [0, 0, 0, -1, 0, 0, 1, 0]
    assert [list(move_vector(labels, t, True)[:6]) for t in range(8)] == \
        [list(move_vector(labels, t)[:6]) for t in range(8)]  # the motion is ECoT's either way


def test_camera_projects_its_look_at_point_to_the_image_centre():
    cam = Camera((1.2, 0.0, 0.75), (0.45, 0.0, 0.22), 65.0, 640, 480)
    assert np.allclose(cam.project([[0.45, 0.0, 0.22]]), [[128, 128]], atol=1e-6)
    left, right = cam.project([[0.45, 0.1, 0.22], [0.45, -0.1, 0.22]])
    assert left[0] > 128 > right[0]  # facing the robot: its left is the image's right


def test_a_killed_recorder_loses_no_completed_episode(tmp_path):
    out = tmp_path / "demos"
    cmd = [sys.executable, "-m", "sim_twin.record", "--suite", "twin-goal", "--episodes", "6",
           "--workers", "1", "--out", str(out), "--no-progress", "--width", str(W),
           "--height", str(H)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    episodes = out / "meta" / "episodes.jsonl"
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if episodes.exists() and len(episodes.read_text().splitlines()) >= 2:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        os.kill(proc.pid, signal.SIGKILL)  # mid-episode: the third is being recorded
    finally:
        proc.kill()
        proc.wait()
    listed = [json.loads(line) for line in episodes.read_text().splitlines()]
    assert len(listed) >= 2
    for meta in listed:  # every episode the recorder completed is there, whole
        ep = dataset.load_episode(out, meta["episode_index"], images=True)
        assert len(ep["action"]) == meta["length"] == len(ep["images"])
    paths = dataset.episode_paths(out)  # one more if the kill fell between rename and line
    assert len(listed) <= len(paths) <= len(listed) + 1
    assert all(dataset.read_table(p, ["action"])["action"] for p in paths)
    from sim_twin.dataset import DatasetWriter
    again = DatasetWriter(out, "twin_demos", 5.0, W, H, [])  # a restart resumes after them
    assert again.next_index == len(listed)
    assert not list(out.rglob("*.tmp"))


def test_the_writer_refuses_policy_traces_it_was_not_set_up_for(tmp_path):
    """A dataset either carries every episode's policy traces or none of them, one per step."""
    from sim_twin.dataset import DatasetWriter, EpisodeData
    blob = b"not decoded by the writer"

    def episode(traces):
        z = np.zeros((2, 7), np.float32)
        return EpisodeData("twin-goal/t", "stack the cubes", 0, [blob] * 2, [blob] * 2, z, z, z,
                           ["", ""], ["approach"] * 2, {}, {}, policy_reasoning=traces)
    plain = DatasetWriter(tmp_path / "plain", "twin_demos", 5.0, W, H, ["stack the cubes"])
    with pytest.raises(ValueError, match="policy traces given"):
        plain.write(episode(["a", "b"]))
    rollouts = DatasetWriter(tmp_path / "rollouts", "twin_demos", 5.0, W, H, ["stack the cubes"],
                             policy_reasoning=True)
    with pytest.raises(ValueError, match="policy traces missing"):
        rollouts.write(episode(None))
    with pytest.raises(ValueError, match="1 policy traces for 2 steps"):
        rollouts.write(episode(["a"]))
    assert rollouts.next_index == 0  # nothing half-written


def _cube_bowl_scene():
    """twin-object/cube_bowl at seed 3: (its episode, the label camera, the object poses as
    StepRecord takes them, the cube's position)."""
    from sim_twin.scene import CAMERA_FOVY_DEG, build_model
    from sim_twin.sim import TwinSim
    from sim_twin.tasks import get_task
    sim = TwinSim(build_model(500, W, H), get_task("twin-object/cube_bowl"), 3)
    ep = sim.episode
    cam = Camera(ep.camera_pos_m, ep.camera_look_at_m, CAMERA_FOVY_DEG, W, H)
    objects = {k: [float(v) for v in p] for k, p in sim.object_poses().items()}
    return ep, cam, objects, np.array(objects[ep.stages[0].object][:3])


def test_planned_path_labels_follow_the_experts_labels_not_the_executed_path():
    """A relabelled rollout's GRIPPER POSITION: this step's TCP, then where the expert's labels
    lead from it; a demonstration's: the TCP's recorded positions at the next steps."""
    from sim_twin.annotate import GRIPPER_POINTS, Labeler, StepRecord
    ep, cam, objects, _ = _cube_bowl_scene()
    label = np.array([0.02, 0.0, -0.01, 0, 0, 0, 1.0])
    # The executed path goes the other way from the labels (a policy that moves wrongly).
    tcps = [np.array([0.45 - 0.02 * t, 0.0, 0.3]) for t in range(8)]
    records = [StepRecord(tcp, objects, label, "approach", 0) for tcp in tcps]
    labeler = Labeler(ep, cam)
    for planned in (True, False):
        text = labeler.label(records, planned_path=planned)[0]
        points = np.array(ecot.parse_gripper(ecot.parse_trace(text).get(ecot.GRIPPER)))
        expect = ([tcps[0] + k * label[:3] for k in range(GRIPPER_POINTS)] if planned
                  else tcps[:GRIPPER_POINTS])
        assert np.abs(points - np.round(cam.project(np.array(expect)))).max() <= 1, planned


def test_move_reasoning_sides_read_back_as_the_target_lies_from_the_gripper():
    """`ecot.relation_words` reads the labeler's MOVE REASONING back: per axis, the side the
    target lies on from the TCP (beyond RELATION_M), None where it is level."""
    from sim_twin.annotate import RELATION_M, Labeler, StepRecord
    ep, cam, objects, cube = _cube_bowl_scene()
    offsets = [np.array(o) for o in ([0.1, 0.1, 0.1], [-0.1, -0.1, -0.1], [0.1, -0.1, 0.0],
                                     [0.0, 0.0, -0.2], [-0.05, 0.08, 0.05])]
    records = [StepRecord(cube - o, objects, np.zeros(7), "descend", 0) for o in offsets]
    for off, text in zip(offsets, Labeler(ep, cam).label(records)):
        words = ecot.relation_words(ecot.parse_trace(text).get(ecot.MOVE_REASONING))
        for axis, (neg, pos) in enumerate(ecot.RELATION_PAIRS):
            expect = None if abs(off[axis]) <= RELATION_M else pos if off[axis] > 0 else neg
            assert words[axis] == expect, (off, text)


def test_approach_says_below_only_above_the_hover_height():
    """With `hover_m` (the recorder's --hover-labels), the vertical side while approaching is
    the hover point's, not the object's: "below" above that height, no vertical side at it or
    under it, and the sideways sides as before; without it, "below" all the way down."""
    from sim_twin.annotate import RELATION_M, Labeler, StepRecord
    from sim_twin.expert import ExpertParams
    ep, cam, objects, cube = _cube_bowl_scene()
    hover = ExpertParams().hover_m
    labeler = Labeler(ep, cam, hover_m=hover)
    # (the TCP's height over the cube, whether "below" is named)
    cases = [(hover + 0.2, True), (hover + 2 * RELATION_M, True), (hover + RELATION_M / 2, False),
             (hover, False), (hover - 0.05, False), (0.02, False)]
    records = [StepRecord(cube + [-0.1, 0.1, z], objects, np.zeros(7), "approach", 0)
               for z, _ in cases]
    for (z, below), text in zip(cases, labeler.label(records)):
        words = ecot.relation_words(ecot.parse_trace(text).get(ecot.MOVE_REASONING))
        assert words == ("in front of", "to the right of", "below" if below else None), (z, text)
    for (z, _), text in zip(cases, Labeler(ep, cam).label(records)):
        words = ecot.relation_words(ecot.parse_trace(text).get(ecot.MOVE_REASONING))
        assert words == ("in front of", "to the right of", "below"), (z, text)


def test_drifted_demonstrations_label_the_experts_path_not_the_pushed_one(tmp_path):
    """`--noise-kind drift`: the executed path is pushed off the labels' for several steps at a
    time; GRIPPER POSITION's next points are where the expert's labels lead from each step's
    TCP (the fix), not the TCP's next positions (the push)."""
    from sim_twin.annotate import GRIPPER_POINTS
    from sim_twin.record import record
    from sim_twin.scene import CAMERA_FOVY_DEG, build_model
    from sim_twin.serve import choose_gl
    from sim_twin.sim import TwinSim
    from sim_twin.tasks import get_task
    choose_gl()
    out = tmp_path / "drift"
    report = record("twin-object", 1, str(out), workers=1, width=W, height=H,
                    noise_fraction=1.0, seed0=11, progress=False, noise_kind="drift")
    assert report["episodes_written"] == 1
    meta = json.loads((out / "meta" / "episodes.jsonl").read_text().splitlines()[0])
    assert meta["noise_kind"] == "drift" and meta["perturbed_steps"] >= 5
    t = dataset.read_table(dataset.episode_paths(out)[0],
                           ["action", "action.executed", "observation.state", "reasoning"])
    label, tcp = np.array(t["action"]), np.array(t["observation.state"])[:, :3]
    assert (np.abs(label - np.array(t["action.executed"])).max(axis=1) > 1e-6).sum() >= 5
    ep = TwinSim(build_model(500, W, H), get_task(meta["twin_task"]), meta["seed"]).episode
    cam = Camera(ep.camera_pos_m, ep.camera_look_at_m, CAMERA_FOVY_DEG, W, H)
    n, worst, pushed = len(label), 0.0, 0.0
    for i, text in enumerate(t["reasoning"]):
        points = np.array(ecot.parse_gripper(ecot.parse_trace(text).get(ecot.GRIPPER)))
        idx = [min(i + k, n - 1) for k in range(GRIPPER_POINTS)]
        planned = tcp[i] + np.cumsum([np.zeros(3)] + [label[j, :3] for j in idx[:-1]], 0)
        worst = max(worst, np.abs(points - np.round(cam.project(planned))).max())
        pushed = max(pushed, np.abs(points - np.round(cam.project(tcp[idx]))).max())
    assert worst <= 1, worst
    assert pushed > 2, pushed  # the executed path is another one: the check can tell them apart


def test_a_down_first_recording_says_so_and_its_labels_go_straight_down_first(tmp_path):
    """`--down-first` reaches the recorder's expert: the episode's metadata names it, and the
    first labels go straight down (no sideways move) from the ready pose."""
    from sim_twin.record import record
    from sim_twin.serve import choose_gl
    choose_gl()
    out = tmp_path / "down"
    report = record("twin-object", 1, str(out), workers=1, width=W, height=H,
                    noise_fraction=0.0, seed0=11, progress=False, turn=False, down_first=True)
    assert report["episodes_written"] == 1
    meta = json.loads((out / "meta" / "episodes.jsonl").read_text().splitlines()[0])
    assert meta["down_first"] is True
    label = np.array(dataset.read_table(dataset.episode_paths(out)[0], ["action"])["action"])
    assert np.abs(label[:3, :2]).max() < 1e-6 and (label[:3, 2] < 0).all()
    assert np.abs(label[:, :2]).max() > 0.01  # and then it goes over the object


def test_a_step_hand_recording_names_the_hand_where_its_action_changes_it(tmp_path):
    """`--step-hand-labels` reaches the labeller: the metadata names it, MOVE has a hand word
    exactly on the steps whose labelled action opens or closes the hand, and the episode closes
    at least once (a grasp)."""
    from sim_twin.record import record
    from sim_twin.serve import choose_gl
    choose_gl()
    out = tmp_path / "hand"
    report = record("twin-object", 1, str(out), workers=1, width=W, height=H,
                    noise_fraction=0.0, seed0=11, progress=False, turn=False,
                    step_hand_labels=True)
    assert report["episodes_written"] == 1
    meta = json.loads((out / "meta" / "episodes.jsonl").read_text().splitlines()[0])
    assert meta["step_hand_labels"] is True
    t = dataset.read_table(dataset.episode_paths(out)[0], ["action", "reasoning"])
    hand = np.array(t["action"])[:, 6] > 0.5
    changed = hand != np.r_[True, hand[:-1]]  # the hand starts open
    moves = [ecot.parse_trace(text).get(ecot.MOVE) for text in t["reasoning"]]
    assert [("close gripper" in m) for m in moves] == list(changed & ~hand)
    assert [("open gripper" in m) for m in moves] == list(changed & hand)
    assert (changed & ~hand).sum() >= 1


def test_policy_rollouts_are_recorded_with_the_experts_labels(tmp_path):
    """`record --policy`: the shipped twin policy drives (the expert on --expert-prob of the
    steps), every step is labelled with the expert's action and ECoT reasoning, and the episode
    is kept though it fails."""
    from agent.reasoner.checkpoints import SHIPPED_TWIN
    out = tmp_path / "relabelled"
    cmd = [sys.executable, "-m", "sim_twin.record", "--suite", "twin-object", "--episodes", "1",
           "--workers", "1", "--out", str(out), "--no-progress", "--width", str(W), "--height",
           str(H), "--policy", str(SHIPPED_TWIN), "--policy-mode", "fast", "--expert-prob", "0.5",
           "--stage-s", "3", "--seed", "7", "--policy-latency-s", "0.3", "--heads-shift-px", "4"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["policy_success_rate"] == 0.0
    assert report["policy_phases_reached"]["approach"] == 1.0      # every episode starts there
    assert report["policy_phases_reached"]["done"] == 0.0
    from sim_twin.agreement import agreement, load_rollouts
    assert report["policy_agreement"] == json.loads(json.dumps(agreement(*load_rollouts(out))))
    meta = json.loads((out / "meta" / "episodes.jsonl").read_text().splitlines()[0])
    # only the policy's own steps are scored; the expert's are named in the episode's line
    assert report["policy_agreement"]["all"]["steps"] == meta["policy_steps"]
    assert len(meta["expert_steps"]) == 15 - meta["policy_steps"]
    assert meta["policy_mode"] == "fast" and meta["success"] is False and not meta["noise"]
    assert meta["length"] == 15  # 3 simulated seconds at 5 Hz: the steps, whatever the latency
    assert meta["policy_latency_s"] == 0.3 and meta["policy_settle_s"] == 0.0
    assert meta["heads_shift_px"] == 4
    assert 0 < meta["policy_steps"] < 15 and meta["perturbed_steps"] == meta["policy_steps"]
    t = dataset.read_table(dataset.episode_paths(out)[0], ["action", "action.executed", "reasoning"])
    label, executed = np.array(t["action"]), np.array(t["action.executed"])
    differs = np.abs(label - executed).max(axis=1) > 1e-6
    assert differs.sum() <= meta["policy_steps"] and differs.any()
    assert not differs[meta["expert_steps"]].any()  # the expert's steps ran its labels
    assert set(np.unique(label[:, 6])) <= {0.0, 1.0}
    for text in t["reasoning"]:
        assert list(ecot.parse_trace(text).tags) == LABEL_TAGS
    # the policy's own trace beside the label: written on its steps, none on the expert's
    info = json.loads((out / "meta" / "info.json").read_text())
    assert dataset.POLICY_REASONING_KEY in info["features"]
    own = dataset.read_table(dataset.episode_paths(out)[0],
                             [dataset.POLICY_REASONING_KEY])[dataset.POLICY_REASONING_KEY]
    assert len(own) == 15
    written = [i for i, text in enumerate(own) if text]
    assert sorted(written + meta["expert_steps"]) == list(range(15))
    for i in written:
        assert own[i].endswith(ecot.ACTION) and ecot.parse_trace(own[i]).get(ecot.TAGS[0]), own[i]
    from sim_twin.agreement import load_traces, reasoning_agreement
    scored = reasoning_agreement(*load_traces(out))
    assert scored["steps"] == meta["policy_steps"] and 0.0 <= scored["subtask"] <= 1.0


def test_forced_reasoning_is_the_given_trace_up_to_the_tag():
    """`--force-upto`: the given trace's steps up to the tag go into the prompt as the training
    data tokenises them, the model writes the later steps one by one and then the action; the
    model's own greedy trace, given back whole, gives its own greedy action (on a frame whose
    trace tokenises back to the ids the model wrote: on synthetic frames the decoder's text is
    often digit runs that do not)."""
    from agent.reasoner.benchframes import synthetic
    from agent.reasoner.checkpoints import SHIPPED_TWIN
    from agent.reasoner.runtime import ReasonerSpec, build_reasoner
    from sim_twin.relabel import PolicySpec, decide_forced
    # The decoder writes every step (no heads), on the arm's mean state (twin-v3 takes it).
    reasoner = build_reasoner(ReasonerSpec(model=str(SHIPPED_TWIN), mode="ecot",
                                           layout_heads=False))
    instruction, state = "put the red cube in the bowl", reasoner.policy.proprio_mean or None
    tok = reasoner.policy.tokenizer

    def round_trips(decision) -> bool:
        given = ecot.parse_trace(reasoner.policy_text(decision))
        return all(tok.encode(" " + (given.get(tag) or ""), add_special_tokens=False) == list(ids)
                   for tag, ids in decision.steps)

    for frame in synthetic(6):
        own, decision = reasoner.decide(frame, instruction, 0, state)
        if round_trips(decision):
            break
    else:
        pytest.fail("no synthetic frame's greedy trace tokenises back to its own ids")
    own_text = reasoner.policy_text(decision)
    engine, prompts = reasoner.scheduler.engine, []
    real_generate = engine.generate

    def spy(requests):
        prompts.extend(r.prompt_ids for r in requests)
        return real_generate(requests)

    engine.generate = spy
    order = list(reasoner.scheduler.order)
    last = order[-1]  # the scheduler's order: the reasoning steps, ACTION not among them
    assert decide_forced(reasoner, frame, instruction, 0, own_text, last, state) == own
    assert len(prompts) == 1  # the action only
    prompts.clear()
    tok, tags = reasoner.policy.tokenizer, reasoner.policy.tag_ids
    given = ecot.format_trace([(ecot.TASK, "Lift the green bar."), (ecot.PLAN, "Grasp it, lift it."),
                               (ecot.VISIBLE, "a green bar [10, 20, 30, 40]")])
    decide_forced(reasoner, frame, instruction, 0, given, ecot.VISIBLE, state)
    later = order[order.index(ecot.VISIBLE) + 1:]
    assert len(prompts) == len(later) + 1  # each later reasoning step, then the action
    forced = list(tags[ecot.VISIBLE]) + tok.encode(" a green bar [10, 20, 30, 40]",
                                                   add_special_tokens=False)
    first = list(prompts[0])
    assert first[-1] == tags[later[0]][0]
    assert first[-1 - len(forced):-1] == forced
    assert all(list(p[:len(first)]) == first for p in prompts[1:])  # each extends the last
    with pytest.raises(ValueError, match="--force-upto"):
        PolicySpec(str(SHIPPED_TWIN), force_upto="ACTION:")


def test_bad_policy_options_name_the_option(tmp_path):
    from agent.reasoner.checkpoints import SHIPPED_TWIN
    base = [sys.executable, "-m", "sim_twin.record", "--suite", "twin-goal", "--episodes", "1",
            "--out", str(tmp_path / "x"), "--no-progress"]
    for extra, words in ((["--policy", str(tmp_path)], "not a checkpoint directory"),
                         (["--policy", str(SHIPPED_TWIN), "--policy-mode", "slow"], "--policy-mode"),
                         (["--policy", str(SHIPPED_TWIN), "--expert-prob", "1.5"], "--expert-prob"),
                         (["--policy", str(SHIPPED_TWIN), "--force-upto", "ACTION:"], "--force-upto"),
                         (["--policy", str(SHIPPED_TWIN), "--layout-memory", "30"],
                          "--layout-memory 30"),
                         (["--policy", str(SHIPPED_TWIN), "--stage-confirm-steps", "0"],
                          "--stage-confirm-steps 0"),
                         (["--policy", str(SHIPPED_TWIN), "--policy-latency-s", "3"],
                          "--policy-latency-s 3.0"),
                         (["--policy", str(SHIPPED_TWIN), "--policy-settle-s", "-0.1"],
                          "--policy-settle-s -0.1"),
                         (["--policy", str(SHIPPED_TWIN), "--heads-shift-px", "20"],
                          "--heads-shift-px 20"),
                         (["--grasp-xy-m", "0.05"], "--grasp-xy-m 0.05")):
        done = subprocess.run(base + extra, capture_output=True, text=True, timeout=120)
        assert done.returncode == 2 and words in done.stderr, done.stderr[-500:]
    assert not (tmp_path / "x").exists()

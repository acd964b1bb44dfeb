"""The closed-loop agreement of a policy's moves with the expert's labels (`sim_twin.agreement`)."""

import numpy as np
import pytest

from sim_twin.agreement import agreement, main, parse_windows


def _rollout(t: int, rng) -> np.ndarray:
    a = np.zeros((t, 7))
    a[:, :3] = rng.uniform(-0.02, 0.02, (t, 3))
    a[:, 6] = rng.integers(0, 2, t)
    return a


def test_the_expert_itself_agrees_everywhere_and_its_mirror_nowhere():
    rng = np.random.default_rng(0)
    labels = [_rollout(40, rng), _rollout(25, rng)]
    same = agreement(labels, labels)
    assert same["all"]["steps"] == 65
    for axis in "xyz":
        assert same["all"][axis]["same_way"] == 1.0 and same["all"][axis]["corr"] == 1.0
    assert same["all"]["gripper"] == 1.0
    mirror = [np.c_[-lab[:, :6], 1 - lab[:, 6]] for lab in labels]
    back = agreement(mirror, labels)
    assert back["all"]["y"]["same_way"] == 0.0 and back["all"]["y"]["corr"] == -1.0
    assert back["all"]["gripper"] == 0.0


def test_windows_split_the_steps_and_small_label_moves_are_not_scored():
    rng = np.random.default_rng(1)
    labels = [_rollout(40, rng)]
    labels[0][:10, 1] = 0.001                       # under 5 mm: not a move to agree with
    executed = [labels[0].copy()]
    executed[0][10:, 1] *= -1                        # sideways wrong after step 10
    res = agreement(executed, labels)
    assert res["steps 0-9"]["steps"] == 10 and res["steps 0-9"]["y"]["same_way"] is None
    assert res["steps 0-9"]["y"]["n"] == 0
    assert res["steps 10-29"]["y"]["same_way"] == 0.0 and res["steps 30-"]["steps"] == 10
    assert res["steps 0-9"]["x"]["same_way"] == 1.0


def test_the_steps_handed_to_the_expert_are_not_scored():
    """With --expert-prob, the expert's own steps agree by construction; left out, the figure is
    the policy's alone."""
    rng = np.random.default_rng(3)
    labels = [_rollout(20, rng)]
    labels[0][:, :3] = np.sign(labels[0][:, :3]) * 0.01  # every step a move to agree with
    executed = [labels[0].copy()]
    executed[0][::2, :3] *= -1                       # the policy: the wrong way on even steps
    executed[0][::2, 6] = 1 - executed[0][::2, 6]
    odd = list(range(1, 20, 2))                      # the expert acted on the odd ones
    mixed = agreement(executed, labels)
    alone = agreement(executed, labels, [odd])
    assert mixed["all"]["steps"] == 20 and mixed["all"]["x"]["same_way"] == 0.5
    assert alone["all"]["steps"] == 10 and alone["all"]["x"]["same_way"] == 0.0
    assert alone["all"]["gripper"] == 0.0 and alone["steps 0-9"]["steps"] == 5
    with pytest.raises(ValueError, match="outside a 20-step rollout"):
        agreement(executed, labels, [[3, 20]])
    with pytest.raises(ValueError, match="expert-step lists"):
        agreement(executed, labels, [])


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="same length"):
        agreement([np.zeros((5, 7))], [np.zeros((4, 7))])
    with pytest.raises(ValueError, match="executed sequences"):
        agreement([np.zeros((5, 7))], [])
    assert parse_windows("0:10, 30:") == ((0, 10), (30, None))
    for bad in ("10", "a:b", "5:5"):
        with pytest.raises(ValueError, match="--windows"):
            parse_windows(bad)


def test_the_command_refuses_a_directory_without_episodes(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([str(tmp_path)])
    assert "no recorded episodes" in capsys.readouterr().err



def test_the_command_scores_each_directory_over_the_default_windows(tmp_path, capsys, monkeypatch):
    import json
    import sim_twin.agreement as A
    rng = np.random.default_rng(2)
    labels = [_rollout(35, rng)]
    monkeypatch.setattr(A, "load_rollouts", lambda root: (labels, labels, [[]]))
    assert main([str(tmp_path)]) == 0
    report = json.loads(capsys.readouterr().out)[str(tmp_path)]
    assert list(report) == ["all", "steps 0-9", "steps 10-29", "steps 30-"]
    assert report["steps 30-"]["steps"] == 5


def _trace(subtask: str, relation: str, move: str, boxes: str = "", points: str = "") -> str:
    from agent.reasoner import ecot
    seen = [(ecot.VISIBLE, boxes), (ecot.GRIPPER, points)] if boxes or points else []
    return ecot.format_trace(seen + [(ecot.SUBTASK, subtask), (ecot.MOVE_REASONING, relation),
                                     (ecot.MOVE, move)])


def test_the_policys_trace_is_scored_against_the_labels_on_its_own_steps_only():
    from sim_twin.agreement import reasoning_agreement
    go = "Move to the red cube."
    above = _trace(go, "The red cube is in front of and below the gripper, so the arm should "
                       "move forward.", "move forward")
    dives = _trace(go, "The red cube is below the gripper, so the arm should move down.",
                   "move down")
    behind = _trace(go, "The red cube is behind and below the gripper, so the arm should move "
                        "back.", "move back")
    labels = [[above, above, above], [behind]]
    own = [[above, dives, ""], [above]]  # the third step was the expert's
    r = reasoning_agreement(own, labels)
    assert r["steps"] == 3 and r["subtask"] == 1.0 and r["move"] == round(1 / 3, 3)
    # x: the labels name a side on all 3 scored steps; the policy names it once, and the
    # wrong one once; the labels name no y side; z ("below") is named the same on all 3
    assert r["side"] == {"x": round(1 / 3, 3), "y": None, "z": 1.0}
    with pytest.raises(ValueError, match="rollout 1: 2 policy traces for 1 steps"):
        reasoning_agreement([[above] * 3, [above, above]], labels)
    with pytest.raises(ValueError, match="1 policy trace sequences against 2"):
        reasoning_agreement([[above]], labels)


def test_the_sides_are_split_by_whether_the_policys_own_boxes_and_point_were_right():
    from sim_twin.agreement import reasoning_agreement
    go, rel = "Move to the red cube.", "The red cube is {} and below the gripper, so the arm should move."
    cube, bowl = "a red cube [100, 150, 110, 160], a bowl [60, 100, 90, 130]", "[128, 90, 128, 96]"
    left, right, under = (rel.format(w) for w in ("to the left of", "to the right of", "under"))
    label = _trace(go, left, "move left", cube, bowl)
    near = _trace(go, right, "move right", "a red cube [103, 153, 113, 163], a bowl [60, 100, 90, 130]",
                  "[130, 92, 130, 98]")  # centres 4.2 / 2.8 px off: grounded, the side wrong
    off_box = _trace(go, left, "move left", "a red cube [110, 150, 120, 160], a bowl [60, 100, 90, 130]",
                     bowl)  # the cube's centre 10 px off
    no_bowl = _trace(go, under.replace("under", "below").replace(" and below", ""), "move down",
                     "a red cube [100, 150, 110, 160]", bowl)  # the bowl not listed; no y side named
    off_point = _trace(go, left, "move left", cube, "[140, 90, 140, 96]")  # the point 12 px off
    r = reasoning_agreement([[near, off_box, no_bowl, off_point]], [[label] * 4])
    assert r["steps"] == 4 and r["side"]["y"] == 0.5 and r["side_none"]["y"] == 0.25
    assert r["grounded"] == {"steps": 1, "side": {"x": None, "y": 0.0, "z": 1.0},
                             "side_none": {"x": None, "y": 0.0, "z": 0.0}}
    assert r["ungrounded"]["steps"] == 3
    assert r["ungrounded"]["side"]["y"] == round(2 / 3, 3)
    assert r["ungrounded"]["side_none"]["y"] == round(1 / 3, 3)
    # a label without boxes or points leaves every step ungrounded
    bare = _trace(go, left, "move left")
    assert reasoning_agreement([[near]], [[bare]])["grounded"]["steps"] == 0

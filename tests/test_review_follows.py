"""Action follows MOVE (agent/review/follows.py): MOVE's words against the action's delta."""

import pytest

from agent.review.follows import FOLLOW_MIN_M, follows, follows_move, named_axes

OPEN, CLOSED = 1.0, 0.0


def delta(dx=0.0, dy=0.0, dz=0.0, hand=OPEN):
    return (dx, dy, dz, 0.0, 0.0, 0.0, hand)


def test_move_words_name_axes_in_the_action_frame():
    assert named_axes("move forward left down, rotate clockwise, close gripper") == \
        {0: 1, 1: 1, 2: -1}
    assert named_axes("move backward right up") == {0: -1, 1: -1, 2: 1}
    assert named_axes("stop") == {} and named_axes(None) == {} and named_axes("tilt up") == {}


@pytest.mark.parametrize("move, d, want", [
    ("move down", delta(dz=-0.01), True),
    ("move down", delta(dz=-FOLLOW_MIN_M / 2), False),       # under the 3 mm counted
    ("move down", delta(dz=0.01), False),
    ("move forward down", delta(dx=0.01, dz=-0.01), True),
    ("move forward down", delta(dx=0.01), False),             # every named axis must move
    ("move left, close gripper", delta(dy=0.01, hand=CLOSED), True),
    ("move left, close gripper", delta(dy=0.01, hand=OPEN), False),
    ("open gripper", delta(hand=0.9), True),
    ("stop", delta(dx=0.05), None),                           # names nothing: not counted
    ("rotate clockwise", delta(), None),
])
def test_a_step_follows_when_every_named_axis_and_the_hand_do(move, d, want):
    assert follows(move, d) is want


def test_traces_pair_with_their_actions_by_episode_and_seq():
    traces = [{"episode_id": "a", "action_seq": 1, "text": "TASK: x MOVE: move up"},
              {"episode_id": "a", "action_seq": 2, "text": "TASK: x MOVE: move up"},
              {"episode_id": "b", "action_seq": 1, "text": "MOVE: close gripper ACTION:"},
              {"episode_id": "b", "action_seq": 2, "text": "MOVE: stop"},
              {"episode_id": "b", "action_seq": 3, "text": "MOVE: move up"}]  # no action
    actions = [{"episode_id": "a", "seq": 1, "delta": delta(dz=0.01)},
               {"episode_id": "a", "seq": 2, "delta": delta(dz=-0.01)},
               {"episode_id": "b", "seq": 1, "delta": delta(hand=CLOSED)},
               {"episode_id": "b", "seq": 2, "delta": delta()}]
    assert follows_move(traces, actions) == {"steps": 3, "followed": 2, "rate": 0.6667}
    assert follows_move([], actions) == {"steps": 0, "followed": 0, "rate": None}

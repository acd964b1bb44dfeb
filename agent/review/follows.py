"""Does the action do what its own MOVE says? Read off a recording's traces and actions.

ECoT's MOVE step names the motion the next action should make ("move forward left down, close
gripper"; sim_twin/annotate.py `describe_move`). A step *follows* its MOVE when every axis MOVE
names moved that way by more than FOLLOW_MIN_M in the action's delta, and a hand MOVE names
("close gripper", "open gripper") is the action's hand. Steps whose MOVE names no axis and no
hand ("stop", rotations only, no MOVE at all) are not counted. Under `ecot` the action reads the
MOVE decoded on its own frame; under `fast` and `fast-async` the previous frame's (docs/training.md,
session 41: twin-v3's action follows MOVE on 0.99 of `ecot`'s steps and 0.79 of `fast-async`'s).

Pure Python (the robot side): `ecot-agent review` and the evaluation report use it.
"""

from __future__ import annotations

from ..reasoner import ecot
from ..reasoner.handmove import CLOSED, named_hand

FOLLOW_MIN_M = 0.003  # an axis moved "that way" by more than this in the action's delta
# MOVE's words -> (axis of the delta, sign): the action frame (annotate.py's _NAMES).
_AXIS_WORDS = {"forward": (0, 1), "backward": (0, -1), "left": (1, 1), "right": (1, -1),
               "up": (2, 1), "down": (2, -1)}


def named_axes(move: str | None) -> dict[int, int]:
    """{axis: sign} of the translation MOVE names ("move forward down, close gripper" ->
    {0: 1, 2: -1}); empty if it names none."""
    axes: dict[int, int] = {}
    for part in (move or "").lower().split(","):
        words = part.strip().rstrip(".").split()
        if words[:1] != ["move"]:
            continue
        for w in words[1:]:
            if w in _AXIS_WORDS:
                axis, sign = _AXIS_WORDS[w]
                axes[axis] = sign
    return axes


def follows(move: str | None, delta, min_m: float = FOLLOW_MIN_M) -> bool | None:
    """Whether `delta` (dx, dy, dz, rx, ry, rz, hand: 0 closed .. 1 open) does what `move` says;
    None when `move` names no axis and no hand."""
    axes, hand = named_axes(move), named_hand(move)
    if not axes and hand is None:
        return None
    moved = all(sign * float(delta[axis]) > min_m for axis, sign in axes.items())
    if hand is None:
        return moved
    closed = float(delta[6]) < 0.5
    return moved and closed == (hand == CLOSED)


def follows_move(traces: list[dict], actions: list[dict]) -> dict:
    """{"steps": steps counted, "followed": of them, "rate": followed / steps (None if none)}
    over Trace messages (`episode_id`, `action_seq`, `text`) paired with their Action messages
    (`episode_id`, `seq`, `delta`); a trace without its action is skipped."""
    by_seq = {(a.get("episode_id"), a.get("seq")): a for a in actions}
    steps = followed = 0
    for t in traces:
        a = by_seq.get((t.get("episode_id"), t.get("action_seq")))
        delta = a.get("delta") if a else None
        if not delta or len(delta) != 7:
            continue
        got = follows(ecot.parse_trace(t.get("text", "")).get(ecot.MOVE) or None, delta)
        if got is None:
            continue
        steps += 1
        followed += got
    return {"steps": steps, "followed": followed,
            "rate": round(followed / steps, 4) if steps else None}


def follows_in(target) -> dict | None:
    """`follows_move` over every recording of `target` (a file or a run directory); None when
    it holds no recording (a run with the logger off)."""
    from .reader import recordings, scan
    try:
        scans = [scan(p) for p in recordings(target)]
    except FileNotFoundError:
        return None
    if not scans:
        return None
    return follows_move([o for s in scans for _, o in s.of("/policy/trace")],
                        [o for s in scans for _, o in s.of("/policy/action")])

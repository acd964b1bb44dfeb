"""The hand as the trace's own MOVE names it (`policy.hand: move`).

In the twin policy's traces MOVE often says "close gripper" while the action's hand stays open:
under `ecot`, twin-v2 closed the hand on 77 of 587 such steps over 8 episodes, and then on one
layout only (docs/training.md, session 40). The labels explain it. MOVE names the hand's change
over the next three labelled actions (sim_twin/annotate.py, `move_vector`), so on two of the
three steps that say "close gripper" the demonstration's own action is still open. A decoder
that learned that pairing keeps the hand open for as long as the frame looks the same: low
beside the object, 100 steps of "close gripper" with the hand open.

With `hand: move` the reasoning worker sets the action's hand as MOVE says, where MOVE names
the hand ("close gripper" -> 0, "open gripper" -> 1), before the action leaves it; MOVE
naming no hand change leaves the decoded hand. The action stays conditioned on its reasoning
as ECoT's is meant to be; the safety filter sees the result as any other action.

    hand: policy   the hand as the policy decoded it (default)
          move     as the trace's MOVE names it, where it names it

Torch-free (the robot side).
"""

from __future__ import annotations

from .actions import as_delta7

HAND_MODES = ("policy", "move")
CLOSED, OPEN = 0.0, 1.0  # the action's hand: 0 closed .. 1 open (agent/reasoner/actions.py)
_NAMED = {"close gripper": CLOSED, "open gripper": OPEN}


def named_hand(move: str | None) -> float | None:
    """The hand MOVE's text names ("move down, close gripper" -> 0.0), or None if it names none
    (or both, which no label does)."""
    if not move:
        return None
    said = {_NAMED[p] for p in (part.strip().rstrip(".").lower() for part in move.split(","))
            if p in _NAMED}
    return said.pop() if len(said) == 1 else None


def hand_from_move(delta, move: str | None) -> tuple[float, ...]:
    """`delta` (dx, dy, dz, rx, ry, rz, hand) with its hand set as `move` names it."""
    d = as_delta7(delta)
    hand = named_hand(move)
    return d if hand is None else d[:6] + (hand,)

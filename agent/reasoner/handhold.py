"""`HandHold`: once the action's hand changes (open <-> closed), it keeps the new hand for a few
steps (`policy.hand_hold_steps`; SimplerEnv's "sticky gripper" for OpenVLA).

The gripper takes about a second to open or close all the way, five steps at 5 Hz. A policy
that reads the hand's opening from the frame or the arm's state can flip its hand every step
near a boundary it learned from that opening: twin-v4's stage head reads a hand closed on
nothing above the object (opening 0.02) as "Move to the X" and opens it, the same hand opening
through 0.24 as "Grasp the X" and closes it, and each step's action undoes the other's ("move
up" / "move down", 7 of its 30 failures in the in-process loop; docs/training.md, session 45). With
`hold_steps` = n > 1 the action keeps the hand it changed to for the n - 1 steps after the
change, whatever the policy decodes, so the hand finishes its motion and the next frame shows
it done; n = 0 or 1: each step's hand as decoded.

Only the hand: the motion, and the trace the action was conditioned on, are the policy's own.
`Reasoner.decide` applies it to every action; the worker's `policy.hand: move` (handmove.py)
comes after, so a hand MOVE names wins. One per reasoner: `reset()` at a new episode.
Torch-free (the robot side).
"""

from __future__ import annotations

from .actions import as_delta7

MAX_HOLD_STEPS = 15  # 3 s at 5 Hz: the gripper's whole stroke many times over
OPEN_ABOVE = 0.5     # the action's hand: 0 closed .. 1 open (agent/reasoner/actions.py)


class HandHold:
    def __init__(self, hold_steps: int = 0):
        if not 0 <= hold_steps <= MAX_HOLD_STEPS:
            raise ValueError(f"hold_steps must be within 0..{MAX_HOLD_STEPS} (0 or 1: off), "
                             f"got {hold_steps}")
        self.hold_steps = hold_steps
        self.reset()

    def reset(self) -> None:
        self._open: bool | None = None  # the hand of the last action out
        self._value = 1.0               # its value, kept while held
        self._left = 0                  # steps the hand is still held for
        self.held_steps = 0             # steps this episode whose decoded hand the hold replaced

    def apply(self, delta: tuple[float, ...]) -> tuple[float, ...]:
        """`delta` (dx, dy, dz, rx, ry, rz, hand) with its hand held, if a change is held."""
        d = as_delta7(delta)
        if self.hold_steps <= 1:
            return d
        is_open = d[6] > OPEN_ABOVE
        if self._open is not None and self._left > 0:
            self._left -= 1
            if is_open != self._open:
                self.held_steps += 1
                return d[:6] + (self._value,)
            return d
        if self._open is not None and is_open != self._open:
            self._left = self.hold_steps - 1  # a change: held for the steps after this one
        self._open, self._value = is_open, d[6]
        return d

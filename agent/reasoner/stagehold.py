"""`StageHold`: the stage head's plan step, changed only once it has held for a few frames.

The stage head (models/stage.py) reads each frame on its own. Near a state boundary it can
flip between two steps of the plan every frame: a hand closed on nothing reads as "Move to the
X", the same hand opening again, through 0.5, as "Grasp the X" (a held object's opening), and
each step's action undoes the other's (docs/training.md, session 36: 115 gripper flips in 150
steps). With `confirm_steps` = n > 1 the trace keeps the step it holds until the head has
picked one other step on n frames in a row; n = 1 takes every frame's pick (no hold).

One per scheduler, per episode: `reset()` at a new episode, and a new plan (its parsed stages,
plan.parse_plan: the same plan re-worded by the decoder is the same plan) starts afresh. A frame
where the head writes nothing (no gripper seen, no arm state) leaves the count as it is.
Torch-free.
"""

from __future__ import annotations

MAX_CONFIRM_STEPS = 10


class StageHold:
    def __init__(self, confirm_steps: int = 1):
        if not 1 <= confirm_steps <= MAX_CONFIRM_STEPS:
            raise ValueError(f"confirm_steps must be within 1..{MAX_CONFIRM_STEPS}, "
                             f"got {confirm_steps}")
        self.confirm_steps = confirm_steps
        self.reset()

    def reset(self) -> None:
        self._plan: tuple | None = None
        self._held: int | None = None
        self._candidate: int | None = None
        self._count = 0
        self.held_frames = 0   # frames this episode where the hold overrode the head's pick
        self.last_held = False  # whether the last `slot` call overrode it

    def slot(self, stages: tuple, picked: int) -> int:
        """The (stage, step) slot the trace takes this frame under the plan's `stages`, given
        the head's `picked`."""
        self.last_held = False
        if stages != self._plan or self._held is None:
            self._plan, self._held, self._candidate, self._count = stages, picked, None, 0
            return picked
        if picked == self._held:
            self._candidate, self._count = None, 0
            return picked
        self._count = self._count + 1 if picked == self._candidate else 1
        self._candidate = picked
        if self._count >= self.confirm_steps:
            self._held, self._candidate, self._count = picked, None, 0
            return picked
        self.held_frames += 1
        self.last_held = True
        return self._held

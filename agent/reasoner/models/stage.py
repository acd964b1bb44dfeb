"""The stage head: SUBTASK REASONING and SUBTASK read off the layout heads' numbers and the arm's
state, instead of written by the decoder.

In the closed loop the decoder's SUBTASK is the label's on about half of the steps: it moves on
to the release with the object in the air, or to the second object before the first is held
(docs/training.md, sessions 27-28). Which step of the plan the task is at is a function of
where the gripper is against the stage's object and place, whether the hand is open, and how
high it is: what the layout heads read (~2 px) and the arm reports. A checkpoint that ships
`stage.safetensors` (written by `python -m agent.training.stage`) has the reasoner write both
steps from the plan the trace holds: the head picks the step of the plan (`plan.parse_plan`),
and its text and reason follow (`plan.subtask_reason`, the labeller's own). Where the PLAN is
not a twin plan, the gripper was not seen or the arm's state is missing, the decoder writes
them.

The features (`features`), per stage of the plan (up to `plan.MAX_STAGES`): whether it exists,
its goal, its object's box (centre and size, px / 256) and its offset from the gripper's point,
its place's box and its offset from the object; then the gripper's point, the TCP's position
(m) and the hand's opening (0..1). An object the heads did not find has its box zeroed and its
seen flag 0. The head scores every (stage, step) slot; slots the plan does not have are masked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .. import ecot
from ..plan import GOALS, MAX_STAGES, MAX_STEPS, parse_plan, subtask_reason
from .fitted import FittedHead
from .relation import pick_box

STAGE_FILE = "stage.safetensors"
LABEL_PX = 256
BLOCK = ("exists", *(f"goal_{g}" for g in GOALS), "obj_seen", "obj_cx", "obj_cy", "obj_w",
         "obj_h", "obj_dx", "obj_dy", "place_seen", "place_cx", "place_cy", "place_w", "place_h",
         "place_dx", "place_dy")
FEATURES = (*(f"s{s}_{name}" for s in range(MAX_STAGES) for name in BLOCK),
            "grip_x", "grip_y", "tcp_x_m", "tcp_y_m", "tcp_z_m", "gripper_open")
SLOTS = MAX_STAGES * MAX_STEPS


@dataclass
class StageInput:
    """The raw numbers of one or many steps (leading dims alike), before `features`:
    `exists` [..., S], `goal` [..., S] (index into `GOALS`), `obj_box` / `place_box`
    [..., S, 4] px, `obj_seen` / `place_seen` [..., S], `grip` [..., 2] px, `state` [..., 4]
    (TCP x, y, z m, hand opening)."""
    exists: np.ndarray
    goal: np.ndarray
    obj_box: np.ndarray
    obj_seen: np.ndarray
    place_box: np.ndarray
    place_seen: np.ndarray
    grip: np.ndarray
    state: np.ndarray

    def jittered(self, rng, noise_px: float) -> "StageInput":
        """The boxes and the point moved by Gaussian noise (the heads write them to ~2 px)."""
        j = lambda a: (a + rng.normal(0, noise_px, a.shape)).astype(np.float32)  # noqa: E731
        return StageInput(self.exists, self.goal, j(self.obj_box), self.obj_seen,
                          j(self.place_box), self.place_seen, j(self.grip), self.state)

    def dropped(self, rng, p: float) -> "StageInput":
        """Each object and place unseen with probability `p` (the heads miss a fifth of the
        small objects on new layouts)."""
        keep = lambda a: (a * (rng.random(a.shape) >= p)).astype(np.float32)  # noqa: E731
        return StageInput(self.exists, self.goal, self.obj_box, keep(self.obj_seen),
                          self.place_box, keep(self.place_seen), self.grip, self.state)

    def take(self, idx) -> "StageInput":
        return StageInput(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


def stage_input(stages, objects, gripper_px, state, image_from_tcp=None) -> StageInput | None:
    """One step's `StageInput` from the parsed plan (`plan.parse_plan`), VISIBLE OBJECTS'
    (name, box) pairs, the gripper's point and the arm's state; None where the plan has more
    stages than the head takes."""
    if len(stages) > MAX_STAGES:
        return None
    s = MAX_STAGES
    out = StageInput(np.zeros(s, np.float32), np.zeros(s, np.int64), np.zeros((s, 4), np.float32),
                     np.zeros(s, np.float32), np.zeros((s, 4), np.float32),
                     np.zeros(s, np.float32), np.asarray(gripper_px, np.float32)[:2],
                     np.asarray(state, np.float32)[:4])
    for i, st in enumerate(stages):
        out.exists[i], out.goal[i] = 1.0, GOALS.index(st.goal)
        for name, box, seen in ((st.obj, out.obj_box, out.obj_seen),
                                (st.place, out.place_box, out.place_seen)):
            b = pick_box(objects, name, gripper_px, image_from_tcp) if name else None
            if b is not None:
                box[i], seen[i] = b, 1.0
    return out


def features(x: StageInput) -> np.ndarray:
    """`FEATURES` (float32) of one or many steps."""
    s = float(LABEL_PX)

    def box_cols(box, seen):
        cx, cy = (box[..., 0] + box[..., 2]) / 2, (box[..., 1] + box[..., 3]) / 2
        cols = np.stack([cx / s, cy / s, (box[..., 2] - box[..., 0]) / s,
                         (box[..., 3] - box[..., 1]) / s], -1)
        return cols * seen[..., None], np.stack([cx, cy], -1)

    obj, obj_c = box_cols(x.obj_box, x.obj_seen)
    place, place_c = box_cols(x.place_box, x.place_seen)
    grip = x.grip[..., None, :]
    obj_d = (obj_c - grip) / 64 * x.obj_seen[..., None]
    place_d = (place_c - obj_c) / 64 * (x.place_seen * x.obj_seen)[..., None]
    goal = np.eye(len(GOALS), dtype=np.float32)[x.goal] * x.exists[..., None]
    block = np.concatenate([x.exists[..., None], goal, x.obj_seen[..., None], obj, obj_d,
                            x.place_seen[..., None], place, place_d], -1)  # [..., S, BLOCK]
    flat = block.reshape(*block.shape[:-2], -1)
    return np.concatenate([flat, x.grip / s, x.state], -1).astype(np.float32)


def slot_mask(exists: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """[..., SLOTS] bool: the (stage, step) slots the plan has (a lift stage has three steps)."""
    steps = np.where(goal == GOALS.index("lift"), 3, MAX_STEPS) * (exists > 0)
    return np.arange(MAX_STEPS) < steps[..., None]  # [..., S, MAX_STEPS]


class StageHead(FittedHead):
    """An MLP from `features` to a score for each (stage, step) slot of the plan, stage-major
    (models/fitted.py)."""
    FILE, KEY, FEATURES = STAGE_FILE, "stage", FEATURES
    OUTPUTS, FIT = SLOTS, "python -m agent.training.stage"

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """[B, len(FEATURES)], mask [B, SLOTS] -> logits [B, SLOTS], -inf off the plan."""
        return self.scores(x).masked_fill(~mask, float("-inf"))

    @torch.no_grad()
    def slot(self, x: StageInput) -> int:
        """One step's (stage, step) slot, stage * MAX_STEPS + step."""
        mask = torch.as_tensor(slot_mask(x.exists, x.goal).reshape(-1))[None]
        return int(self(torch.as_tensor(features(x))[None], mask)[0].argmax())


def stage_steps(head: StageHead, layout, plan_text: str, proprio, hold=None) -> dict[str, str]:
    """{SUBTASK REASONING: text, SUBTASK: text} for this frame's `layout` (the layout heads')
    under the trace's PLAN, or {} where the decoder writes them: not a twin plan, no gripper
    point, or no arm state (`proprio`: TCP x, y, z m and the hand's opening). `hold`: a
    StageHold (agent/reasoner/stagehold.py) that keeps the step across frames, or None."""
    stages = parse_plan(plan_text)
    if not stages or layout is None or layout.gripper_px is None or proprio is None \
            or len(proprio) < 4:
        return {}
    x = stage_input(stages, layout.objects, layout.gripper_px, proprio, head.image_from_tcp)
    if x is None:
        return {}
    slot = head.slot(x)
    if hold is not None:
        slot = hold.slot(stages, slot)
    s, k = divmod(slot, MAX_STEPS)
    st = stages[s]
    return {ecot.SUBTASK_REASONING: subtask_reason(st.goal, st.obj, st.place, k, s),
            ecot.SUBTASK: st.steps[k] + "."}

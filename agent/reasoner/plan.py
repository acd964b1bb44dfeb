"""The twin's PLAN, read back into stages, and the texts of its SUBTASK steps (torch-free: the
labeller, sim_twin/annotate.py, writes with the same functions the stage head writes with).

A twin PLAN lists each stage of the task as its steps, numbered across stages:

    1. Move to the red cube. 2. Grasp the red cube. 3. Move the red cube to the bowl.
    4. Release the red cube in the bowl.

A stage that lifts its object has three steps ("Lift the X" last); one that puts it in a place
four ("Release the X in the P", "Place the X on the P" last). SUBTASK is one step of the plan,
SUBTASK REASONING its reason (`subtask_reason`), both fixed by the stage and the step's index in
it (`Stage.steps[k]`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

# A stage's goal kinds as the plan tells them apart ("stack" is written as "on").
GOALS = ("lift", "in", "on")
MAX_STAGES = 2   # the twin suites' longest task (twin-long) has two
MAX_STEPS = 4    # a stage's steps: move to, grasp, move / lift, release / place

_ITEM = re.compile(r"(\d+)\.\s+(.+?)\.(?=\s+\d+\.\s|\s*$)")
_MOVE_TO = re.compile(r"^Move to the (.+)$")


def plan_steps(goal: str, obj: str, place: str = "") -> list[str]:
    """One stage's plan steps, without their full stops: `goal` one of `GOALS` (or "stack")."""
    if goal == "lift":
        return [f"Move to the {obj}", f"Grasp the {obj}", f"Lift the {obj}"]
    if goal == "in":
        return [f"Move to the {obj}", f"Grasp the {obj}", f"Move the {obj} to the {place}",
                f"Release the {obj} in the {place}"]
    return [f"Move to the {obj}", f"Grasp the {obj}", f"Move the {obj} over the {place}",
            f"Place the {obj} on the {place}"]


def subtask_reason(goal: str, obj: str, place: str, k: int, stage_index: int) -> str:
    """SUBTASK REASONING for step `k` of a stage (`goal`, its object and place), the
    `stage_index`-th of the task."""
    where = {"in": f"in the {place}", "on": f"on the {place}", "stack": f"on the {place}",
             "lift": "up"}[goal]
    done = "The first part of the task is done. " if stage_index > 0 else ""
    return done + [
        f"The {obj} has to be grasped before it can be put {where}, and the gripper is not at it yet.",
        f"The gripper has reached the {obj}, so it can close around it and pick it up.",
        (f"The {obj} is held, so it can be carried over the {place}." if goal != "lift"
         else f"The {obj} is held, so lifting it finishes the task."),
        f"The {obj} is over the {place}, so it can be lowered and let go {where}.",
    ][k]


@dataclass(frozen=True)
class Stage:
    goal: str              # one of GOALS
    obj: str               # "red cube", or a twin-spatial phrase ("red cube on the left")
    place: str             # "" for a lift
    steps: tuple[str, ...]  # its plan steps, as written, without full stops


def parse_plan(text: str) -> tuple[Stage, ...] | None:
    """PLAN text -> its stages, or None where it is not a twin plan (items out of number order,
    a stage that does not open with "Move to the X", or steps that are not its goal's)."""
    items = [(int(n), s.strip()) for n, s in _ITEM.findall(text.strip())]
    if not items or [n for n, _ in items] != list(range(1, len(items) + 1)):
        return None
    stages, i, texts = [], 0, [s for _, s in items]
    while i < len(texts):
        m = _MOVE_TO.match(texts[i])
        if m is None:
            return None
        obj = m.group(1)
        third = texts[i + 2] if i + 2 < len(texts) else ""
        goal, place = ("lift", "") if third == f"Lift the {obj}" else ("", "")
        for kind, lead in (("in", f"Move the {obj} to the "), ("on", f"Move the {obj} over the ")):
            if not goal and third.startswith(lead):
                goal, place = kind, third[len(lead):]
        if not goal:
            return None
        steps = plan_steps(goal, obj, place)
        if texts[i:i + len(steps)] != steps:
            return None
        stages.append(Stage(goal, obj, place, tuple(steps)))
        i += len(steps)
    return tuple(stages)


def flat_index(stages, subtask: str) -> int | None:
    """The index of SUBTASK's text (its full stop optional) among the plan's steps, numbered
    across stages as the PLAN numbers them (0-based), or None where it is not one of them."""
    text = subtask.strip().rstrip(".")
    flat = [s for st in stages for s in st.steps]
    return flat.index(text) if text in flat else None


def locate(stages, index: int) -> tuple[int, int]:
    """(stage, step within it) of the plan's `index`-th step (`flat_index`)."""
    for s, st in enumerate(stages):
        if index < len(st.steps):
            return s, index
        index -= len(st.steps)
    raise IndexError(f"plan step {index} beyond the plan's {sum(len(s.steps) for s in stages)}")

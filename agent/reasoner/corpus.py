"""Realistic ECoT traces (Bridge and LIBERO shapes) and a seeded generator of ECoT-style text.

Used to train the twin's tokenizer, in tests, and as the fallback text of benchmarks. The
generator writes traces in exactly the format the twin policy is trained on.
"""

from __future__ import annotations

import random

from . import ecot

BRIDGE_EXAMPLE = (
    "TASK: Put the carrot in the pot. "
    "PLAN: Move to the carrot, grasp the carrot, move to the pot, release the carrot. "
    "VISIBLE OBJECTS: a carrot [108, 127, 144, 163], a silver pot [150, 96, 208, 150], "
    "a yellow towel [33, 145, 98, 205] "
    "SUBTASK REASONING: The carrot has to be picked up before it can be placed in the pot. "
    "SUBTASK: Grasp the carrot. "
    "MOVE REASONING: The carrot is below and to the left of the gripper, so the arm must move "
    "down and to the left. "
    "MOVE: Move down left. "
    "GRIPPER POSITION: [131, 95, 126, 104, 121, 113, 117, 121, 114, 127] "
    "ACTION:"
)

LIBERO_EXAMPLE = (
    "TASK: Open the middle drawer of the cabinet. "
    "PLAN: Approach the cabinet, grasp the middle drawer handle, pull the drawer open. "
    "SUBTASK REASONING: The gripper is above the cabinet and must first reach the handle. "
    "SUBTASK: Move to the middle drawer handle. "
    "MOVE REASONING: The handle is in front of and below the gripper. "
    "MOVE: Move forward down. "
    "GRIPPER POSITION: [118, 84, 121, 92, 124, 99, 126, 105, 127, 110] "
    "VISIBLE OBJECTS: a wooden cabinet [60, 70, 190, 230], the middle drawer handle "
    "[112, 141, 142, 152], a black bowl [170, 180, 214, 214] "
    "ACTION:"
)

_OBJECTS = ["carrot", "silver pot", "yellow towel", "red cube", "blue cube", "green block",
            "black bowl", "white plate", "wooden spoon", "banana", "orange cup", "mug",
            "drawer handle", "cabinet", "sponge", "purple cloth", "metal bowl", "eggplant",
            "corn", "strawberry", "knife", "fork", "lid", "basket", "toy sink", "stove"]
_PLACES = ["in the pot", "on the plate", "in the bowl", "on the towel", "in the basket",
           "on the left burner", "to the right of the sink", "in the drawer"]
_MOVES = ["move forward", "move backward", "move left", "move right", "move up", "move down",
          "rotate clockwise", "rotate counterclockwise", "close gripper", "open gripper", "stop"]
_SIDES = ["left", "right", "above", "below", "in front", "behind"]


def _box(rng: random.Random) -> str:
    x1, y1 = rng.randrange(0, 200), rng.randrange(0, 200)
    return f"[{x1}, {y1}, {min(255, x1 + rng.randrange(12, 60))}, {min(255, y1 + rng.randrange(12, 60))}]"


def random_steps(rng: random.Random, order: tuple[str, ...] = ecot.BRIDGE_ORDER) -> list[tuple[str, str]]:
    """One ECoT trace (without the ACTION text) as (tag, text) pairs."""
    obj, dst = rng.choice(_OBJECTS), rng.choice(_PLACES)
    objs = rng.sample(_OBJECTS, rng.randrange(2, 5))
    if obj not in objs:
        objs[0] = obj
    move = " ".join(rng.sample(_MOVES, rng.randrange(1, 3)))
    pts = [rng.randrange(40, 220) for _ in range(10)]
    texts = {
        ecot.TASK: f"Put the {obj} {dst}.",
        ecot.PLAN: f"Move to the {obj}, grasp the {obj}, move {dst}, release the {obj}.",
        ecot.VISIBLE: ", ".join(f"a {o} {_box(rng)}" for o in objs),
        ecot.SUBTASK_REASONING: f"The {obj} has to be grasped before it can be placed {dst}.",
        ecot.SUBTASK: rng.choice([f"Grasp the {obj}.", f"Move the {obj} {dst}.",
                                  f"Release the {obj}.", f"Move to the {obj}."]),
        ecot.MOVE_REASONING: (f"The {obj} is {rng.choice(_SIDES)} and {rng.choice(_SIDES)} of "
                              f"the gripper, so the arm must {move}."),
        ecot.MOVE: move.capitalize() + ".",
        ecot.GRIPPER: "[" + ", ".join(str(p) for p in pts) + "]",
    }
    return [(tag, texts[tag]) for tag in order if tag != ecot.ACTION]


def corpus(n: int = 2000, seed: int = 0) -> list[str]:
    """`n` ECoT-style prompts + traces, both tag orders, for tokenizer training."""
    rng = random.Random(seed)
    out = [BRIDGE_EXAMPLE, LIBERO_EXAMPLE]
    for i in range(n):
        order = ecot.LIBERO_ORDER if i % 4 == 3 else ecot.BRIDGE_ORDER
        steps = random_steps(rng, order)
        out.append(ecot.prompt_text(steps[0][1]) + " " + ecot.format_trace(steps) + " ACTION:")
    out.append(" ".join(str(i) for i in range(256)))
    return out

"""The task suites, modelled on LIBERO's, as an explicit registry (`SUITES`, name -> `Suite`).

    twin-spatial  the same objects (two red cubes); the target is picked out by the layout
    twin-object   a different object each task, the others as distractors
    twin-goal     the same layout (a seed lays out the same scene for every task), different goals
    twin-long     two-stage tasks
    twin-ood      held out: unseen colours, an unseen object, paraphrased instructions

Directions are the robot's (its base frame: forward = +x, left = +y), the same as the MOVE
primitives of the labels. A task is addressed as `<suite>/<task>`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .layout import SceneSpec, Stage, Task

CUBES4 = ("red_cube", "green_cube", "blue_cube", "yellow_cube")
# Spatial relations must hold with this margin, or the layout is re-drawn.
MARGIN_M = 0.06


@dataclass(frozen=True)
class Suite:
    name: str
    description: str
    tasks: tuple[Task, ...]
    train: bool = True  # part of `all` (recorded for training); the OOD set is not

    def task(self, short: str) -> Task:
        return next(t for t in self.tasks if t.name == f"{self.name}/{short}")


# -- twin-spatial ----------------------------------------------------------------------------

def _pick(key, larger: bool):
    """The red cube whose `key(pose)` is larger (or smaller), when the two differ by the margin."""
    def select(poses) -> str | None:
        a, b = key(poses["red_cube"], poses), key(poses["red_cube_2"], poses)
        if abs(a - b) < MARGIN_M:
            return None
        return "red_cube" if (a > b) == larger else "red_cube_2"
    return select


def _dist_to(body):
    return lambda p, poses: -math.dist(p[:2], poses[body][:2])


def _left_of(body):
    """One red cube left of `body` and the other right of it; the left one."""
    def select(poses) -> str | None:
        ref = poses[body][1]
        ys = {c: poses[c][1] - ref for c in ("red_cube", "red_cube_2")}
        left = [c for c, dy in ys.items() if dy > MARGIN_M / 2]
        right = [c for c, dy in ys.items() if dy < -MARGIN_M / 2]
        return left[0] if len(left) == 1 and len(right) == 1 else None
    return select


_SPATIAL_SCENE = SceneSpec(("red_cube", "red_cube_2", "bowl", "plate"),
                           distractors=("green_cube", "blue_cube"), n_distractors=(0, 2))


def _spatial(short, phrase, goal, place, select) -> Task:
    """"put the {phrase} in the bowl"; the labels name the target by `phrase` too."""
    instruction = f"put the {phrase} {'in' if goal == 'in' else 'on'} the {place}"
    return Task(f"twin-spatial/{short}", instruction, (Stage("@target", goal, place),),
                _SPATIAL_SCENE, select=select, extra={"target": phrase})


SPATIAL = Suite("twin-spatial", "two red cubes; the instruction picks one out by the layout", (
    _spatial("left_cube_bowl", "red cube on the left", "in", "bowl",
             _pick(lambda p, _: p[1], larger=True)),
    _spatial("right_cube_bowl", "red cube on the right", "in", "bowl",
             _pick(lambda p, _: p[1], larger=False)),
    _spatial("far_cube_plate", "red cube farther from the robot", "on",
             "plate", _pick(lambda p, _: p[0], larger=True)),
    _spatial("near_cube_plate", "red cube closer to the robot", "on", "plate",
             _pick(lambda p, _: p[0], larger=False)),
    _spatial("cube_by_plate_bowl", "red cube next to the plate", "in", "bowl",
             _pick(_dist_to("plate"), larger=True)),
    _spatial("cube_left_of_bowl_plate", "red cube left of the bowl", "on",
             "plate", _left_of("bowl")),
))

# -- twin-object -----------------------------------------------------------------------------

OBJECT_BODIES = ("red_cube", "green_bar", "blue_can", "orange_block", "white_cube")


def _object(short, body, noun) -> Task:
    others = tuple(b for b in OBJECT_BODIES if b != body)
    return Task(f"twin-object/{short}", f"put the {noun} in the bowl", (Stage(body, "in", "bowl"),),
                SceneSpec((body, "bowl"), distractors=others, n_distractors=(2, 3)))


OBJECT = Suite("twin-object", "a different object each task, the others as distractors", (
    _object("cube_bowl", "red_cube", "red cube"),
    _object("bar_bowl", "green_bar", "green bar"),
    _object("can_bowl", "blue_can", "blue can"),
    _object("block_bowl", "orange_block", "orange block"),
    _object("small_cube_bowl", "white_cube", "small white cube"),
))

# -- twin-goal -------------------------------------------------------------------------------

_GOAL_SCENE = SceneSpec(("red_cube", "green_cube", "blue_cube", "bowl", "plate"))


def _goal(short, instruction, *stages) -> Task:
    return Task(f"twin-goal/{short}", instruction, tuple(Stage(*s) for s in stages), _GOAL_SCENE)


GOAL = Suite("twin-goal", "one layout per seed for every task; the goal differs", (
    _goal("red_bowl", "put the red cube in the bowl", ("red_cube", "in", "bowl")),
    _goal("green_plate", "put the green cube on the plate", ("green_cube", "on", "plate")),
    _goal("stack_blue_red", "stack the blue cube on the red cube", ("blue_cube", "stack", "red_cube")),
    _goal("lift_green", "pick up the green cube", ("green_cube", "lift")),
    _goal("blue_bowl", "put the blue cube in the bowl", ("blue_cube", "in", "bowl")),
    _goal("red_plate", "put the red cube on the plate", ("red_cube", "on", "plate")),
))

# -- twin-long -------------------------------------------------------------------------------

_LONG_SCENE = SceneSpec(CUBES4 + ("bowl", "plate"))


def _long(short, instruction, *stages) -> Task:
    return Task(f"twin-long/{short}", instruction, tuple(Stage(*s) for s in stages), _LONG_SCENE)


LONG = Suite("twin-long", "two stages in one episode", (
    _long("red_bowl_green_plate", "put the red cube in the bowl and the green cube on the plate",
          ("red_cube", "in", "bowl"), ("green_cube", "on", "plate")),
    _long("blue_plate_yellow_bowl", "put the blue cube on the plate and the yellow cube in the bowl",
          ("blue_cube", "on", "plate"), ("yellow_cube", "in", "bowl")),
    _long("stack_then_bowl", "stack the green cube on the blue cube and put the red cube in the bowl",
          ("green_cube", "stack", "blue_cube"), ("red_cube", "in", "bowl")),
    _long("bowl_then_lift", "put the yellow cube in the bowl and then pick up the blue cube",
          ("yellow_cube", "in", "bowl"), ("blue_cube", "lift")),
    _long("green_bowl_red_plate", "put the green cube in the bowl and the red cube on the plate",
          ("green_cube", "in", "bowl"), ("red_cube", "on", "plate")),
))

# -- twin-ood --------------------------------------------------------------------------------


def _ood(short, instruction, stage, scene, select=None) -> Task:
    return Task(f"twin-ood/{short}", instruction, (Stage(*stage),), scene, select=select)


OOD = Suite("twin-ood", "held out: unseen colours and objects, paraphrased instructions", (
    _ood("purple_cube_bowl", "put the purple cube in the bowl", ("yellow_cube", "in", "bowl"),
         SceneSpec(("yellow_cube", "bowl"), ("red_cube", "green_cube"), (1, 2),
                   recolour=(("yellow_cube", "purple"),))),
    _ood("cyan_bar_plate", "put the cyan bar on the plate", ("green_bar", "on", "plate"),
         SceneSpec(("green_bar", "plate"), ("red_cube", "blue_can"), (1, 2),
                   recolour=(("green_bar", "cyan"),))),
    _ood("bottle_bowl", "put the bottle in the bowl", ("cyan_bottle", "in", "bowl"),
         SceneSpec(("cyan_bottle", "bowl"), ("red_cube", "blue_cube"), (1, 2))),
    _ood("crimson_basin", "drop the crimson block into the basin", ("red_cube", "in", "bowl"),
         SceneSpec(("red_cube", "bowl"), ("green_cube", "blue_cube"), (1, 2))),
    _ood("green_onto_plate", "could you set the green cube down on the plate",
         ("green_cube", "on", "plate"), SceneSpec(("green_cube", "plate", "bowl"), ("red_cube",),
                                                  (0, 1))),
    _ood("leftmost_red", "move whichever red cube is leftmost into the bowl",
         ("@target", "in", "bowl"), _SPATIAL_SCENE, select=_pick(lambda p, _: p[1], larger=True)),
), train=False)

SUITES: dict[str, Suite] = {s.name: s for s in (SPATIAL, OBJECT, GOAL, LONG, OOD)}
TRAIN_SUITES: tuple[str, ...] = tuple(n for n, s in SUITES.items() if s.train)


def resolve_suites(name: str) -> list[Suite]:
    """`all` (the training suites) or one suite by name; KeyError naming the known ones."""
    if name == "all":
        return [SUITES[n] for n in TRAIN_SUITES]
    if name not in SUITES:
        raise KeyError(f"unknown suite {name!r}; known: all, {', '.join(SUITES)}")
    return [SUITES[name]]

"""Task definitions: what an episode lays out and when it is solved. A `Task` is a list of `Stage`s (pick a
body, put it in / on / onto a place, or lift it) over a `SceneSpec` (which bodies stand on the
table, the distractors, recolours, how much lighting and camera jitter). `Task.episode(seed)`
is one seeded, reproducible `Episode`: every body's pose, the resolved target bodies, the labels'
object names and the visual jitter. The same seed gives the same episode, bit for bit.

The registries are in `tasks` (`TASKS`) and `suites` (`SUITES`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from .objects import (BOWL_RADIUS_M, BOWL_WALL_HEIGHT_M, COLOURS, PLATE_HALF_HEIGHT_M,
                      PLATE_RADIUS_M, POOL, park_pose, spec)

# Where objects may be placed, base frame, m: inside the safety workspace, reachable.
REGION_X_M = (0.36, 0.66)
REGION_Y_M = (-0.27, 0.27)
GAP_M = 0.05  # free table between two footprints (the open fingers need it)
MAX_YAW_RAD = 0.6
LIFT_SUCCESS_Z_M = 0.10
# The legacy tasks' layout (kept bit-identical: tests and logged runs refer to its seeds).
LEGACY_REGION_X_M, LEGACY_REGION_Y_M = (0.40, 0.62), (-0.25, 0.25)
LEGACY_SEPARATION_M, LEGACY_BOWL_CLEARANCE_M = 0.12, 0.16

GOALS = ("in", "on", "stack", "lift")


@dataclass(frozen=True)
class Stage:
    object: str  # a body of the pool, or "@target" (resolved by the task's `select`)
    goal: str  # one of GOALS
    place: str = ""  # the body it goes in/on/onto; "" for lift


@dataclass(frozen=True)
class Jitter:
    """Per-episode visual randomisation, uniform ± these."""
    camera_pos_m: float = 0.02
    camera_look_at_m: float = 0.02
    light: float = 0.08  # diffuse and ambient intensity


NO_JITTER = Jitter(0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SceneSpec:
    always: tuple[str, ...]  # bodies on the table in every episode
    distractors: tuple[str, ...] = ()  # a seeded subset of these joins them
    n_distractors: tuple[int, int] = (0, 0)  # inclusive range
    recolour: tuple[tuple[str, str], ...] = ()  # (body, colour): unseen colours (OOD)
    jitter: Jitter = Jitter()


@dataclass(frozen=True)
class Episode:
    task: str
    seed: int
    instruction: str
    stages: tuple[Stage, ...]  # resolved bodies
    poses: dict  # every pool body -> [x, y, z, qx, qy, qz, qw]
    on_table: tuple[str, ...]
    names: dict  # on-table body -> "red cube"
    rgba: dict  # body -> (r, g, b, a), recoloured bodies only
    camera_pos_m: tuple = (1.20, 0.0, 0.75)
    camera_look_at_m: tuple = (0.45, 0.0, 0.22)
    light_scale: float = 1.0

    def success(self, objects: dict, speed_of: Callable[[str], float],
                held_of: Callable[[str], bool]) -> bool:
        """Every stage's goal holds now (the earlier stages' too)."""
        return all(stage_done(s, objects, speed_of, held_of) for s in self.stages)


@dataclass(frozen=True)
class Task:
    name: str
    instruction: str
    stages: tuple[Stage, ...]
    scene: SceneSpec
    # Spatial tasks: picks "@target" from the laid-out poses, or None when the layout leaves it
    # ambiguous (the layout is then re-drawn).
    select: Callable[[dict], str | None] | None = None
    legacy: bool = False
    description: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def object(self) -> str:
        """The first stage's body (legacy interface; "@target" for spatial tasks)."""
        return self.stages[0].object

    @property
    def place(self) -> str:
        return self.stages[0].place

    def layout(self, seed: int) -> dict[str, np.ndarray]:
        """Every body's pose [x, y, z, qx, qy, qz, qw] for episode `seed`."""
        return self.episode(seed).poses

    def episode(self, seed: int) -> Episode:
        rng = np.random.default_rng(seed)
        if self.legacy:
            poses, on_table = _legacy_layout(rng), ("bowl", "red_cube", "green_cube", "blue_cube")
            stages, jitter = self.stages, NO_JITTER
        else:
            for _ in range(200):
                poses, on_table = _layout(rng, self.scene)
                target = self.select(poses) if self.select else None
                if self.select is None or target is not None:
                    break
            else:
                raise RuntimeError(f"{self.name}: no unambiguous layout in 200 draws")
            stages = tuple(replace(s, object=target) if s.object == "@target" else s
                           for s in self.stages)
            jitter = self.scene.jitter
        colours = dict(self.scene.recolour)
        names = {b: spec(b).name(colours.get(b)) for b in on_table}
        cam, look, light = _visual_jitter(rng, jitter)
        return Episode(self.name, seed, self.instruction, stages, poses, tuple(on_table), names,
                       {b: COLOURS[c] for b, c in colours.items()}, cam, look, light)


def stage_done(s: Stage, objects, speed_of, held_of) -> bool:
    obj, o = np.asarray(objects[s.object]), spec(s.object)
    if s.goal == "lift":
        return bool(held_of(s.object) and obj[2] > LIFT_SUCCESS_Z_M)
    if held_of(s.object) or speed_of(s.object) >= 0.05:
        return False
    place, p = np.asarray(objects[s.place]), spec(s.place)
    dxy, dz = float(np.linalg.norm(obj[:2] - place[:2])), float(obj[2] - place[2])
    if s.goal == "in":
        return dxy < BOWL_RADIUS_M - 0.01 and dz < BOWL_WALL_HEIGHT_M + o.half_height_m
    if s.goal == "on":
        rest = 2 * PLATE_HALF_HEIGHT_M + o.half_height_m
        return dxy < PLATE_RADIUS_M - 0.01 and abs(dz - rest) < 0.01
    rest = p.half_height_m + o.half_height_m  # stack: onto a body centred at its half height
    return dxy < 0.025 and abs(dz - rest) < 0.012


def _pose(x, y, z, yaw) -> np.ndarray:
    return np.array([x, y, z, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])


def _parked() -> dict[str, np.ndarray]:
    return {b: _pose(*park_pose(i), 0.0) for i, b in enumerate(POOL)}


def _rest_z(body: str) -> float:
    """z of the body's frame when it stands on the table (the bowl and plate: their base)."""
    s = spec(body)
    return 0.0 if s.geom in ("bowl", "plate") else s.half_height_m


def _layout(rng, scene: SceneSpec) -> tuple[dict, list[str]]:
    pool = list(scene.distractors)
    lo, hi = scene.n_distractors
    n = int(rng.integers(lo, hi + 1)) if hi > 0 else 0
    extra = [pool[i] for i in sorted(rng.choice(len(pool), size=n, replace=False))] if n else []
    bodies = list(scene.always) + extra
    # Big bodies first: they are the hardest to fit.
    bodies.sort(key=lambda b: -spec(b).footprint_m)
    for _ in range(100):
        placed = _place_all(rng, bodies)
        if placed is not None:
            break
    else:
        raise RuntimeError(f"no free layout for {bodies}; the region is too small")
    poses = _parked()
    for body, (x, y) in placed.items():
        yaw = 0.0 if not spec(body).movable else rng.uniform(-MAX_YAW_RAD, MAX_YAW_RAD)
        poses[body] = _pose(x, y, _rest_z(body), yaw)
    return poses, bodies


def _place_all(rng, bodies) -> dict | None:
    placed: dict[str, tuple[float, float]] = {}
    for body in bodies:
        r = spec(body).footprint_m
        for _ in range(60):
            x, y = rng.uniform(*REGION_X_M), rng.uniform(*REGION_Y_M)
            if all(math.hypot(x - px, y - py) >= r + spec(b).footprint_m + GAP_M
                   for b, (px, py) in placed.items()):
                placed[body] = (x, y)
                break
        else:
            return None
    return placed


def _legacy_layout(rng) -> dict[str, np.ndarray]:
    """The original pick_place_cube layout: the bowl, then the red, green and blue cubes."""
    poses = _parked()
    bowl = _legacy_sample(rng, [], LEGACY_BOWL_CLEARANCE_M)
    poses["bowl"] = _pose(*bowl, 0.0, 0.0)
    taken = [np.array(bowl)]
    for name in ("red_cube", "green_cube", "blue_cube"):
        x, y = _legacy_sample(rng, taken, LEGACY_SEPARATION_M, bowl=taken[0])
        taken.append(np.array([x, y]))
        poses[name] = _pose(x, y, spec(name).half_height_m, rng.uniform(-MAX_YAW_RAD, MAX_YAW_RAD))
    return poses


def _legacy_sample(rng, taken, separation, bowl=None):
    for _ in range(1000):
        x, y = rng.uniform(*LEGACY_REGION_X_M), rng.uniform(*LEGACY_REGION_Y_M)
        if bowl is not None and np.linalg.norm(np.subtract((x, y), bowl)) < LEGACY_BOWL_CLEARANCE_M:
            continue
        if all(np.linalg.norm(np.subtract((x, y), t)) >= separation for t in taken):
            return x, y
    raise RuntimeError("no free spot for an object; the region is too small")


def _visual_jitter(rng, j: Jitter):
    """Camera position and look-at, and a light scale: drawn after the layout (so a layout does
    not depend on the jitter's size)."""
    from .scene import CAMERA_LOOK_AT_M, CAMERA_POS_M
    u = rng.uniform(-1.0, 1.0, size=7)
    cam = tuple(float(v) for v in np.add(CAMERA_POS_M, u[:3] * j.camera_pos_m))
    look = tuple(float(v) for v in np.add(CAMERA_LOOK_AT_M, u[3:6] * j.camera_look_at_m))
    return cam, look, float(1.0 + u[6] * j.light)

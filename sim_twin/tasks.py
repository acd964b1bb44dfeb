"""Tasks: an explicit registry (name -> `Task`), each with a seeded layout and a success
predicate over object poses. `TASKS["pick_place_cube"]` is "put the red cube in the bowl"."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import BOWL_RADIUS_M, BOWL_WALL_HEIGHT_M, CUBE_HALF_M, CUBES

# Where objects may be placed, base frame, m: inside the safety workspace, reachable.
REGION_X_M = (0.40, 0.62)
REGION_Y_M = (-0.25, 0.25)
MIN_SEPARATION_M = 0.12
BOWL_CLEARANCE_M = 0.16
MAX_YAW_RAD = 0.6


@dataclass(frozen=True)
class Task:
    name: str
    instruction: str
    # The object to move and the body it must end up in.
    object: str
    place: str

    def layout(self, seed: int) -> dict[str, np.ndarray]:
        """Object poses [x, y, z, qx, qy, qz, qw] for episode `seed`; the same seed, the same
        layout."""
        rng = np.random.default_rng(seed)
        poses = {self.place: _pose(*_sample(rng, [], BOWL_CLEARANCE_M), 0.0, 0.0)}
        taken = [poses[self.place][:2]]
        for name in CUBES:
            x, y = _sample(rng, taken, MIN_SEPARATION_M, bowl=taken[0])
            taken.append(np.array([x, y]))
            poses[name] = _pose(x, y, CUBE_HALF_M, rng.uniform(-MAX_YAW_RAD, MAX_YAW_RAD))
        return poses

    def success(self, objects: dict[str, np.ndarray], object_speed_mps: float) -> bool:
        """The object rests inside the place body's rim."""
        obj, place = objects[self.object], objects[self.place]
        inside = np.linalg.norm(obj[:2] - place[:2]) < BOWL_RADIUS_M - CUBE_HALF_M * 0.5
        low = obj[2] - place[2] < BOWL_WALL_HEIGHT_M + CUBE_HALF_M
        return bool(inside and low and object_speed_mps < 0.05)


def _sample(rng, taken, separation, bowl=None):
    for _ in range(1000):
        x, y = rng.uniform(*REGION_X_M), rng.uniform(*REGION_Y_M)
        near = [np.linalg.norm(np.subtract((x, y), t)) for t in taken]
        if bowl is not None and np.linalg.norm(np.subtract((x, y), bowl)) < BOWL_CLEARANCE_M:
            continue
        if all(d >= separation for d in near):
            return x, y
    raise RuntimeError("no free spot for an object; the region is too small")


def _pose(x, y, z, yaw, *_):
    return np.array([x, y, z, 0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])


TASKS: dict[str, Task] = {
    "pick_place_cube": Task("pick_place_cube", "put the red cube in the bowl", "red_cube", "bowl"),
    "pick_place_green": Task("pick_place_green", "put the green cube in the bowl", "green_cube",
                             "bowl"),
}


def get_task(name: str) -> Task:
    if name not in TASKS:
        raise KeyError(f"unknown twin task {name!r}; known: {', '.join(sorted(TASKS))}")
    return TASKS[name]
